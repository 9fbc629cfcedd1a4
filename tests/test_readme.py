"""README.md is what users copy: its commands must be the ones CI runs.

That its numbers are generated (``benchmarks/readme_tables.py --check``) is checked with the benchmark scripts, in
``benchmarks/tests/test_readme_tables.py``.
"""

from __future__ import annotations

import re
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]


def _bash_blocks(text: str) -> list[str]:
    return [block.strip() for block in re.findall(r"```bash\n(.*?)```", text, re.S)]


def test_ci_runs_the_readme_install_and_test_commands():
    readme = (REPO / "README.md").read_text(encoding="utf-8")
    install, run, test = _bash_blocks(readme)[:3]
    ci = (REPO / ".ci" / "run").read_text(encoding="utf-8").splitlines()
    assert install in ci, f"README's install command {install!r} is not a line of .ci/run"
    assert test in ci, f"README's test command {test!r} is not a line of .ci/run"
    assert run == "python -m sb3_cbear train"
