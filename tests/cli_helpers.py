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


def write_tiny_pendulum(path) -> str:
    """A 200-row Pendulum-v1 dataset (2 episodes of 100 steps, with reference returns) written as D4RL HDF5 at
    ``path``, for CLI runs that take seconds. Returns the path."""
    from sb3_cbear.data import OfflineDataset
    from tests.data_fixtures import pendulum_arrays

    arrays = pendulum_arrays(n_episodes=2, steps=100)
    path = str(path)
    OfflineDataset.from_arrays(
        arrays["observations"], arrays["actions"], arrays["rewards"], arrays["terminals"],
        timeouts=arrays["timeouts"], next_observations=arrays["next_observations"],
        metadata=dict(env_id="Pendulum-v1", random_return=-1200.0, expert_return=-150.0), source=path,
    ).save(path)
    return path
