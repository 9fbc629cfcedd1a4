"""Helpers of the CLI tests: run ``sb3-cbear`` in-process and check the one-line error contract."""

from __future__ import annotations

from sb3_cbear import cli


def run_main(args: list, capsys) -> tuple[int, str, str]:
    """``cli.main(args)`` in-process; argparse's own errors arrive as SystemExit. Returns (code, stdout, stderr)."""
    try:
        code = cli.main([str(a) for a in args])
    except SystemExit as exc:
        code = exc.code
    out, err = capsys.readouterr()
    return code, out, err


def one_line(err: str) -> str:
    """The single non-empty stderr line of a user error (no traceback)."""
    lines = [line for line in err.splitlines() if line.strip()]
    assert len(lines) == 1, err
    assert "Traceback" not in err
    return lines[0]
