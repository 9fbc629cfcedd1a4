"""README.md is what users copy: its commands must be the ones CI runs, and its numbers must be generated."""

from __future__ import annotations

import re
import subprocess
import sys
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


def test_readme_generated_blocks_are_up_to_date():
    result = subprocess.run(
        [sys.executable, str(REPO / "benchmarks" / "readme_tables.py"), "--check"], capture_output=True, text=True
    )
    assert result.returncode == 0, result.stderr
