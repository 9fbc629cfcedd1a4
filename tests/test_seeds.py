"""Issue 14: ``sb3_cbear.train_seeds`` and ``sb3-cbear train --seeds``.

``train_seeds`` trains the seeds together (the member-batched engine, ``common/stacking.py``; its own tests are in
``test_members.py``): member k is the separate run ``algo_class(..., seed=k).learn(n)`` within float32 rounding, with
exactly its random stream, whatever else trained in the process; with ``together=False`` it is that run bit for bit.
Every member is an ordinary model (save, load, learn on). ``train --seeds`` trains the seeds together too (each seed's
folder is its ``--seed`` run within float32 rounding); ``--sequential`` runs them one after another, exactly.
"""

from __future__ import annotations

import contextlib
import io
import json
import os
import zipfile

import numpy as np
import pytest
import torch as th

import sb3_cbear
from sb3_cbear import BEAR, CBEAR, HybridBEAR, OfflineDataset, train_seeds
from sb3_cbear.common import seeds as seeds_module
from sb3_cbear.common.members import SINGLE
from tests.algo_fixtures import ALGO_IDS, ALGOS, pendulum_dataset, small_kwargs
from tests.cli_helpers import one_line, run_main, write_tiny_pendulum
from tests.member_checks import assert_member_close, saved_state

STEPS = 6


def _kwargs(algo, **overrides) -> dict:
    """Small-model constructor arguments without ``seed`` (train_seeds gives it); BEAR with a short warm-up and a
    fast dual step, so that its actor's Q term and log α both move within the few steps."""
    extra = dict(alpha_learning_rate=0.05, warmup_steps=2) if algo is BEAR else {}
    kwargs = small_kwargs(**extra, **overrides)
    kwargs.pop("seed")
    return kwargs


def _tensors(model) -> dict[str, object]:
    """Every saved tensor and number of a model (``member_checks.saved_state``), plus the model's own torch stream."""
    return {**saved_state(model), "rng": model.torch_rng_state()}


def _assert_same(a, b) -> None:
    ta, tb = _tensors(a), _tensors(b)
    assert ta.keys() == tb.keys()
    different = [k for k in ta if not (th.equal(ta[k], tb[k]) if isinstance(ta[k], th.Tensor) else ta[k] == tb[k])]
    assert not different, f"{len(different)} of {len(ta)} tensors differ, e.g. {different[:3]}"
    assert a.num_timesteps == b.num_timesteps and a._n_updates == b._n_updates


def _assert_close(a, b) -> None:
    """Equal within float32 rounding (``member_checks.assert_member_close``); the random streams exactly."""
    assert_member_close(a, b)


def _assert_same_format(path_a, path_b) -> None:
    """Two model zips with the same entries, and in every tensor entry the same names, dtypes and shapes."""
    with zipfile.ZipFile(path_a) as za, zipfile.ZipFile(path_b) as zb:
        assert sorted(za.namelist()) == sorted(zb.namelist())
        for name in za.namelist():
            if name.endswith(".pth"):
                ta = th.load(io.BytesIO(za.read(name)), weights_only=True)
                tb = th.load(io.BytesIO(zb.read(name)), weights_only=True)
                assert _layout(ta) == _layout(tb), name


def _layout(value: object) -> object:
    if isinstance(value, dict):
        return {k: _layout(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_layout(v) for v in value]
    if isinstance(value, th.Tensor):
        return (str(value.dtype), tuple(value.shape))
    return type(value).__name__


@pytest.mark.parametrize("algo", ALGOS, ids=ALGO_IDS)
def test_member_equals_its_single_seed_run(algo):
    dataset = pendulum_dataset()
    members = train_seeds(algo, [3, 0, 11], STEPS, dataset=dataset, **_kwargs(algo))
    assert [m.seed for m in members] == [3, 0, 11]
    assert all(type(m) is algo and m.num_timesteps == STEPS for m in members)
    for seed, member in zip([3, 0, 11], members, strict=True):
        single = algo("MlpPolicy", dataset=dataset, seed=seed, **_kwargs(algo)).learn(STEPS)
        _assert_close(member, single)
    # the seeds do give different runs (else the comparison above proves nothing)
    assert not th.equal(next(members[0].actor.parameters()), next(members[1].actor.parameters()))


@pytest.mark.parametrize("algo", ALGOS, ids=ALGO_IDS)
def test_one_after_another_is_the_single_seed_run_exactly(algo):
    dataset = pendulum_dataset()
    members = train_seeds(algo, [3, 0, 11], STEPS, together=False, dataset=dataset, **_kwargs(algo))
    assert [m.seed for m in members] == [3, 0, 11]
    assert all(type(m) is algo and m.num_timesteps == STEPS for m in members)
    for seed, member in zip([3, 0, 11], members, strict=True):
        single = algo("MlpPolicy", dataset=dataset, seed=seed, **_kwargs(algo)).learn(STEPS)
        _assert_same(member, single)
    # the seeds do give different runs (else the comparison above proves nothing)
    assert not th.equal(next(members[0].actor.parameters()), next(members[1].actor.parameters()))


def test_another_model_trained_in_between_changes_nothing():
    dataset = pendulum_dataset()
    member = train_seeds(CBEAR, [5], STEPS, together=False, dataset=dataset, **_kwargs(CBEAR))[0]
    single = CBEAR("MlpPolicy", dataset=dataset, seed=5, **_kwargs(CBEAR))
    # built, then another model (another seed, another algorithm) trains, then the first one trains in two parts
    # with yet another model trained between them
    BEAR("MlpPolicy", dataset=dataset, seed=9, **_kwargs(BEAR)).learn(3)
    single.learn(STEPS // 2)
    HybridBEAR("MlpPolicy", dataset=dataset, seed=5, **_kwargs(HybridBEAR)).learn(2)
    th.rand(17)  # and the process's own generator moved
    single.learn(STEPS - STEPS // 2, reset_num_timesteps=False)
    _assert_same(member, single)


@pytest.mark.parametrize("algo", ALGOS, ids=ALGO_IDS)
def test_every_member_saves_loads_and_learns_on(algo, tmp_path):
    dataset = pendulum_dataset()
    members = train_seeds(algo, [0, 1], STEPS, dataset=dataset, **_kwargs(algo))
    observations = dataset.observations[:5]
    for k, member in enumerate(members):
        path = tmp_path / f"member-{k}.zip"
        member.save(path)
        loaded = algo.load(path, dataset=dataset, device="cpu")
        _assert_same(loaded, member)
        # the zip of a member is a single-seed zip: the same entries, the same tensor names and shapes
        single_path = tmp_path / f"single-{k}.zip"
        algo("MlpPolicy", dataset=dataset, seed=k, **_kwargs(algo)).learn(STEPS).save(single_path)
        _assert_same_format(path, single_path)
        np.testing.assert_array_equal(loaded.predict(observations, deterministic=True)[0],
                                      member.predict(observations, deterministic=True)[0])
        loaded.learn(2, reset_num_timesteps=False)
        member.learn(2, reset_num_timesteps=False)
        _assert_same(loaded, member)


def test_a_dataset_path_is_loaded_once_and_shared_unchanged(tmp_path, monkeypatch):
    path = str(tmp_path / "tiny.hdf5")
    pendulum_dataset().save(path)
    calls = []
    real_load = seeds_module.load_dataset
    monkeypatch.setattr(seeds_module, "load_dataset", lambda spec: calls.append(spec) or real_load(spec))
    members = train_seeds(CBEAR, [0, 1], STEPS, dataset=path, **_kwargs(CBEAR))
    assert calls == [path]
    shared = members[0].dataset
    assert isinstance(shared, OfflineDataset) and members[1].dataset is shared
    # each model's replay buffer is its own (a member that trained stacked builds it when it learns alone); the
    # read-only neighbor index of the same rows is built once and shared (NeighborIndex.shared)
    members[1].ensure_replay_buffer()
    assert members[0].replay_buffer is not members[1].replay_buffer
    assert members[0].neighbor_index is not None and members[0].neighbor_index is members[1].neighbor_index
    # no model changed the shared dataset: it is what a fresh load of the file gives
    fresh = real_load(path)
    for key, array in fresh.arrays().items():
        np.testing.assert_array_equal(shared.arrays()[key], array, err_msg=key)
    # and member k is the separate run that loads the path itself
    _assert_close(members[1], CBEAR("MlpPolicy", dataset=path, seed=1, **_kwargs(CBEAR)).learn(STEPS))


def test_shared_dataset_unchanged_by_training():
    """The replay buffer's tensors are views of the dataset's arrays where no conversion is needed (the rewards
    always, the actions of a [-1, 1] action space): no algorithm may write through them."""
    dataset = pendulum_dataset()
    before = {k: v.copy() for k, v in dataset.arrays().items()}
    for algo in ALGOS:
        members = train_seeds(algo, [0, 1], 3, dataset=dataset, **_kwargs(algo))
        assert np.shares_memory(members[0].replay_buffer.rewards, dataset.rewards)  # what makes the check matter
    for key, array in before.items():
        np.testing.assert_array_equal(dataset.arrays()[key], array, err_msg=key)


def test_exported_lazily():
    assert "train_seeds" in sb3_cbear.__all__ and "train_seeds" in dir(sb3_cbear)
    assert sb3_cbear.train_seeds is seeds_module.train_seeds
    assert "member-batched run" in (train_seeds.__doc__ or "")


@pytest.mark.parametrize(
    ("seeds", "error", "words"),
    [
        ([], ValueError, "empty"),
        ([1, 2, 1], ValueError, "1 is given twice"),
        ([-1], ValueError, "out of range"),
        ([2**32], ValueError, "out of range"),
        ([0, 1.5], TypeError, "1.5 is not an integer"),
        ([True], TypeError, "True is not an integer"),
        (3, TypeError, "got 3"),
        ("012", TypeError, "got '012'"),
        (None, TypeError, "got None"),
        (np.zeros((2, 2), int), ValueError, "shape (2, 2)"),
    ],
)
def test_bad_seeds_are_refused(seeds, error, words):
    with pytest.raises(error, match="train_seeds: seeds must be a non-empty sequence of distinct integers") as e:
        train_seeds(CBEAR, seeds, 2, dataset=pendulum_dataset())
    assert words in str(e.value)


def test_seed_arrays_and_ranges_are_accepted():
    members = train_seeds(BEAR, np.array([4, 2**32 - 1]), 1, dataset=pendulum_dataset(), **_kwargs(BEAR))
    assert [m.seed for m in members] == [4, 2**32 - 1]
    assert [m.seed for m in train_seeds(BEAR, range(2), 1e0, dataset=pendulum_dataset(), **_kwargs(BEAR))] == [0, 1]


@pytest.mark.parametrize(("steps", "error"), [(0, ValueError), (-5, ValueError), (2.5, ValueError),
                                              (float("inf"), ValueError), ("10", TypeError), (True, TypeError)])
def test_bad_total_timesteps_are_refused(steps, error):
    with pytest.raises(error, match="train_seeds: total_timesteps must be an integer >= 1"):
        train_seeds(CBEAR, [0], steps, dataset=pendulum_dataset())


def test_seed_in_model_kwargs_and_a_bad_class_are_refused():
    with pytest.raises(ValueError, match=r"train_seeds: seed=3 is given in model_kwargs"):
        train_seeds(CBEAR, [0, 1], 2, dataset=pendulum_dataset(), seed=3)
    for bad in ("cbear", CBEAR("MlpPolicy", dataset=pendulum_dataset(), **_kwargs(CBEAR)), dict):
        with pytest.raises(TypeError, match="train_seeds: algo_class must be an algorithm class"):
            train_seeds(bad, [0], 2, dataset=pendulum_dataset())


def test_policy_keyword_is_the_policy():
    from sb3_cbear.cbear import CBEARPolicy

    member = train_seeds(CBEAR, [0], 1, policy=CBEARPolicy, dataset=pendulum_dataset(), **_kwargs(CBEAR))[0]
    assert isinstance(member.policy, CBEARPolicy)


# ---------------------------------------------------------------------------------------------------------------
# the command line
# ---------------------------------------------------------------------------------------------------------------
CLI_STEPS = ["-n", "4", "--eval-freq", "2", "--eval-episodes", "1", "--no-progress-bar", "--verbose", "0"]


@pytest.fixture(scope="module")
def tiny_file(tmp_path_factory):
    return write_tiny_pendulum(tmp_path_factory.mktemp("data") / "tiny.hdf5")


def _train_main(args: list) -> tuple[int, str]:
    from sb3_cbear import cli

    stdout = io.StringIO()
    with contextlib.redirect_stdout(stdout):
        code = cli.main([str(a) for a in args])
    return code, stdout.getvalue()


@pytest.fixture(scope="module", params=["together", "sequential"])
def seeds_run(request, tiny_file, tmp_path_factory):
    """``train --seeds 2 0`` (together, and with --sequential) once for the CLI tests below: (how, exit code, stdout,
    its --out folder)."""
    out = tmp_path_factory.mktemp("seeds") / "out"
    extra = ["--sequential"] if request.param == "sequential" else []
    code, stdout = _train_main(["train", "--dataset", tiny_file, *CLI_STEPS, "--save-freq", "2", "--seeds", "2", "0",
                                "--out", out, *extra])
    return request.param, code, stdout, out


def test_cli_seeds_writes_a_run_folder_per_seed_and_seeds_json(seeds_run):
    how, code, stdout, out = seeds_run
    assert code == 0, stdout[-3000:]
    names = set(os.listdir(out))
    if how == "together":  # the group's log of training values (the members' means), CSV and TensorBoard
        assert {"seed-0", "seed-2", "seeds.json", "progress.csv"} <= names
        assert all(n.startswith("events.out.tfevents") for n in names - {"seed-0", "seed-2", "seeds.json",
                                                                          "progress.csv"}), names
    else:
        assert names == {"seed-0", "seed-2", "seeds.json"}
    finals = []
    for seed in (2, 0):
        folder = out / f"seed-{seed}"
        for name in ("model.zip", "results.json", "progress.csv", "learning_curve.png", "checkpoint_2.zip",
                     "checkpoint_4.zip"):
            assert (folder / name).is_file(), f"seed-{seed}/{name}"
        results = json.loads((folder / "results.json").read_text())
        assert results["seed"] == seed and results["steps_done"] == 4 and len(results["eval_history"]) == 2
        assert results["trained_together_with"] == ([2, 0] if how == "together" else None)
        finals.append(results["final_mean_return"])
    summary = json.loads((out / "seeds.json").read_text())
    assert summary["seeds"] == [2, 0] and summary["complete"] is True and summary["algo"] == "cbear"
    assert summary["trained"] == ("together (one member-batched run)" if how == "together" else "one after another")
    assert [run["seed"] for run in summary["runs"]] == [2, 0]
    assert [run["folder"] for run in summary["runs"]] == [str(out / "seed-2"), str(out / "seed-0")]
    assert [run["final_mean_return"] for run in summary["runs"]] == pytest.approx(finals)
    assert summary["final_mean_return"]["mean"] == pytest.approx(np.mean(finals))
    assert summary["final_mean_return"]["std"] == pytest.approx(np.std(finals, ddof=1))
    # the summary table: a row per seed with its folder, then the mean over the seeds
    table = stdout[stdout.index(": 2 seeds"):]
    assert table.index("seed-2") < table.index("seed-0")
    assert f"{np.mean(finals):.1f} ± {np.std(finals, ddof=1):.1f}" in table


def test_cli_seeds_together_logs_each_seed_s_own_values_and_the_means_once(seeds_run):
    import pandas as pd

    how, code, _, out = seeds_run
    if how != "together":
        pytest.skip("the logs of seeds trained together")
    assert code == 0
    group = pd.read_csv(out / "progress.csv")
    assert "train/critic_loss" in group.columns and group["time/gradient_steps"].tolist() == [4]
    train_keys = [c for c in group.columns if c.startswith("train/")]
    own = {}
    for seed in (2, 0):
        log = pd.read_csv(out / f"seed-{seed}" / "progress.csv")
        results = json.loads((out / f"seed-{seed}" / "results.json").read_text())
        evals = log[log["eval/mean_reward"].notna()]
        assert evals["time/gradient_steps"].tolist() == [2, 4]  # one row per evaluation, the seed's own
        assert evals["eval/mean_reward"].tolist() == pytest.approx([e["mean_reward"] for e in results["eval_history"]])
        assert "monitor/ood_rate" in log.columns
        # its own training values, in a row of their own at the group's log step (the run's end here)
        trained = log[log["train/critic_loss"].notna()]
        assert trained["time/gradient_steps"].tolist() == [4] and set(train_keys) <= set(log.columns)
        own[seed] = trained.iloc[0]
    assert own[2]["train/critic_loss"] != own[0]["train/critic_loss"]
    for key in train_keys:  # the group's row is the seeds' mean
        assert group[key].iloc[0] == pytest.approx((own[2][key] + own[0][key]) / 2, rel=1e-5), key


def test_cli_seed_folder_is_the_single_seed_run(seeds_run, tiny_file, tmp_path):
    how, code, _, out = seeds_run
    assert code == 0
    single = tmp_path / "single"
    assert _train_main(["train", "--dataset", tiny_file, *CLI_STEPS, "--save-freq", "2", "--seed", "0", "--out",
                        single])[0] == 0
    a, b = (json.loads((d / "results.json").read_text()) for d in (out / "seed-0", single))
    for name in ("model.zip", "checkpoint_2.zip"):
        member, alone = CBEAR.load(out / "seed-0" / name), CBEAR.load(single / name)
        if how == "sequential":  # exactly the --seed run
            _assert_same(member, alone)
        else:  # within float32 rounding, its random stream exactly
            assert_member_close(member, alone)
    if how == "sequential":
        assert a["eval_history"] == b["eval_history"]
    else:
        assert [e["step"] for e in a["eval_history"]] == [e["step"] for e in b["eval_history"]]
        assert [e["mean_reward"] for e in a["eval_history"]] == pytest.approx(
            [e["mean_reward"] for e in b["eval_history"]], rel=1e-2)


def test_cli_seeds_together_interrupted_saves_every_seed_at_the_same_step(tiny_file, tmp_path, monkeypatch):
    real_step = CBEAR._train_step

    def interrupted_at_step_3(self, batch, indices):
        if self._n_updates == 3:
            raise KeyboardInterrupt
        return real_step(self, batch, indices)

    monkeypatch.setattr(CBEAR, "_train_step", interrupted_at_step_3)
    out = tmp_path / "out"
    code, _ = _train_main(["train", "--dataset", tiny_file, *CLI_STEPS, "-n", "10", "--seeds", "4", "5",
                           "--out", out])
    assert code == 130
    summary = json.loads((out / "seeds.json").read_text())
    assert summary["complete"] is False and [r["steps_done"] for r in summary["runs"]] == [3, 3]
    for seed in (4, 5):
        results = json.loads((out / f"seed-{seed}" / "results.json").read_text())
        assert results["interrupted"] is True and results["steps_done"] == 3
        model = CBEAR.load(out / f"seed-{seed}" / "model.zip")
        assert model.num_timesteps == 3 and model._members is SINGLE


def test_cli_seeds_auto_out_and_numbering(tiny_file, tmp_path, monkeypatch):
    from sb3_cbear import cli

    monkeypatch.chdir(tmp_path)
    earlier = tmp_path / "runs" / "cbear-Pendulum-v1-seeds"
    earlier.mkdir(parents=True)
    (earlier / "seeds.json").write_text("{}")  # an earlier --seeds run: kept, the new one is numbered
    with contextlib.redirect_stdout(io.StringIO()):
        assert cli.main(["train", "--dataset", tiny_file, *CLI_STEPS, "-n", "1", "--seeds", "7"]) == 0
    assert (earlier / "seeds.json").read_text() == "{}"
    numbered = tmp_path / "runs" / "cbear-Pendulum-v1-seeds_1"
    assert (numbered / "seed-7" / "model.zip").is_file() and (numbered / "seeds.json").is_file()


@pytest.mark.parametrize(
    ("extra", "words"),
    [
        (["--seed", "1", "--seeds", "0", "1"], "--seed and --seeds are exclusive"),
        (["--seeds", "0", "1", "--seed", "0"], "--seed and --seeds are exclusive"),
        (["--seeds", "0", "1", "-i", "model.zip"], "--seeds is not used with -i/--trained-agent"),
        (["--seeds", "0", "1", "--optimize"], "--seeds is not used with --optimize"),
        (["--seeds", "3", "1", "3"], "--seeds: seed 3 is given twice"),
        (["--sequential"], "--sequential says how --seeds trains its seeds"),
    ],
)
def test_cli_seeds_refusals(extra, words, tiny_file, tmp_path, capsys):
    out = tmp_path / "out"
    code, _, err = run_main(["train", "--dataset", tiny_file, *CLI_STEPS, "--out", out, *extra], capsys)
    assert code == 2 and words in one_line(err)
    assert not out.exists()
