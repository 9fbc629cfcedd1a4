"""benchmarks/mixed_datasets.py: the six mixed sets' collect commands, and a tiny Pendulum set made on first use."""

from __future__ import annotations

import pytest

from bench_modules import load_benchmark

mixed = load_benchmark("mixed_datasets")


@pytest.mark.parametrize("env_id", sorted(mixed.SAC_STEPS))
@pytest.mark.parametrize("kind", mixed.KINDS)
def test_each_set_is_one_valid_seeded_collect_command(env_id, kind):
    from sb3_cbear.cli import build_parser

    settings = mixed.Settings(env_id, kind, mixed.SAC_STEPS[env_id])
    command = settings.command("out.hdf5")
    assert command[:3] == ["-m", "sb3_cbear", "collect"]
    args = build_parser().parse_args(command[2:])
    assert (args.env, args.dataset_kind, args.seed, args.eval_interval) == (env_id, kind, 0, 10_000)
    assert args.sac_steps == {"HalfCheetah-v5": 120_000, "Hopper-v5": 210_000, "Walker2d-v5": 240_000}[env_id]
    if kind == "medium-expert":
        assert (args.steps, args.epsilon) == (100_000, 0.1)
    else:  # the buffer's rows: collect refuses --steps and --epsilon here
        assert not hasattr(args, "steps") and not hasattr(args, "epsilon")
    assert mixed.file_name(settings) == f"{env_id.split('-')[0].lower()}-{kind}.hdf5"


def test_a_set_is_made_on_first_use_and_kept(tmp_path, capsys):
    from sb3_cbear.data import load_dataset

    tiny = ["--env", "Pendulum-v1", "--kind", "medium-replay", "--sac-steps", "160", "--eval-interval", "80",
            "--eval-episodes", "1", "--out", str(tmp_path)]
    assert mixed.main(tiny) == 0
    path = tmp_path / "pendulum-medium-replay.hdf5"
    dataset = load_dataset(str(path))
    assert dataset.metadata["dataset_kind"] == "medium-replay" and int(dataset.metadata["sac_steps"]) == 160
    assert dataset.metadata["command"].startswith("python -m sb3_cbear collect --env Pendulum-v1")
    made = path.stat().st_mtime_ns
    capsys.readouterr()
    assert mixed.main(tiny) == 0  # kept: no second SAC run
    assert "kept" in capsys.readouterr().out and path.stat().st_mtime_ns == made
    assert mixed.main([*tiny, "--sac-steps", "240"]) == 1  # another budget: refused, not replaced
    assert "sac_steps 160 (wanted 240)" in capsys.readouterr().err and path.stat().st_mtime_ns == made
