"""The documentation site (``docs/``) builds with warnings as errors, and its pages say nothing internal.

The build is the command ``docs/index.md`` gives users, ``python -m sphinx -W --keep-going -b html docs DIR``: a
broken cross-reference, a page outside the table of contents or a docstring that does not render fails it. It needs
the ``docs`` extra (``pip install -e '.[docs]'``; the CI install, ``requirements-ci.txt``, has it).
"""

from __future__ import annotations

import importlib.util
import re
import subprocess
import sys
import warnings
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
DOCS = REPO / "docs"

#: what a user should never read: work-item numbers, paths into this project's workspace, machine paths
INTERNAL_REFERENCES = {
    "work-item number": re.compile(r"issues? #?[0-9]+", re.IGNORECASE),
    "../shared path": re.compile(r"\.\./shared"),
    "machine path": re.compile(r"/work/"),
}
#: a commit hash in prose: 7-40 hex digits with at least one digit and one letter (docs/ only: code may hold digests)
COMMIT_HASH = re.compile(r"\b(?=[0-9a-f]*[0-9])(?=[0-9a-f]*[a-f])[0-9a-f]{7,40}\b")
TEXT_SUFFIXES = {".md", ".rst", ".py", ".txt", ".yml", ".yaml", ".toml", ".cfg", ".ini"}


def _text_files(root: Path) -> list[Path]:
    if root.is_file():
        return [root]
    return sorted(p for p in root.rglob("*") if p.is_file() and p.suffix in TEXT_SUFFIXES
                  and "_build" not in p.parts and "__pycache__" not in p.parts)


def _hits(root: Path, patterns: dict[str, re.Pattern[str]]) -> list[str]:
    hits = []
    for path in _text_files(root):
        for number, line in enumerate(path.read_text(encoding="utf-8").splitlines(), 1):
            for what, pattern in patterns.items():
                for match in pattern.finditer(line):
                    hits.append(f"{path.relative_to(REPO)}:{number}: {what} {match.group(0)!r}: {line.strip()[:120]}")
    return hits


def test_docs_build_with_warnings_as_errors(tmp_path):
    missing = [name for name in ("sphinx", "furo", "myst_parser", "sphinxarg") if importlib.util.find_spec(name) is None]
    assert not missing, f"the docs build needs {missing}: pip install -e '.[docs]'"
    cmd = [sys.executable, "-m", "sphinx", "-W", "--keep-going", "-q", "-b", "html", str(DOCS), str(tmp_path / "html")]
    res = subprocess.run(cmd, capture_output=True, text=True, cwd=REPO, timeout=240)
    assert res.returncode == 0, f"{' '.join(cmd)} failed (exit {res.returncode}):\n{res.stdout}\n{res.stderr}"
    for page in ("index", "getting-started", "loading-data", "cli", "algorithms/cbear", "algorithms/bear",
                 "algorithms/hybrid", "classifier", "tuning", "seeds", "save-load", "reliability", "faq", "api"):
        assert (tmp_path / "html" / f"{page}.html").is_file(), f"{page}.html was not built"
    cli = (tmp_path / "html" / "cli.html").read_text(encoding="utf-8")
    # the reference is generated from the real parser: every command and a train option are in it
    for name in ("train", "collect", "evaluate", "enjoy", "export", "info", "--n-timesteps", "--optimize"):
        assert name in cli, f"cli.html lacks {name!r}: is the sphinx-argparse directive still there?"


def test_docs_pages_have_no_internal_references():
    """docs/ is what users read: no work-item numbers, no ``../shared`` or machine paths, no commit hashes in prose.

    README.md, sb3_cbear/ and examples/ are counted and reported (a warning), not failed: they are being cleaned
    elsewhere; move each folder into the assertion once it is clean."""
    hits = _hits(DOCS, {**INTERNAL_REFERENCES, "commit hash": COMMIT_HASH})
    assert not hits, "internal references in docs/:\n" + "\n".join(hits)
    counts = {name: len(_hits(REPO / name, INTERNAL_REFERENCES)) for name in ("README.md", "sb3_cbear", "examples")}
    print("internal references outside docs/ (not failed yet):", counts)
    if any(counts.values()):
        warnings.warn(f"internal references outside docs/ (to clean): {counts}", stacklevel=1)
