"""One rule for the files the commands write (``sb3_cbear/cli/files.py``).

- No command replaces a file it did not create in this run unless ``--overwrite`` is given (``export``, ``collect``;
  ``train`` numbers its run folder), and none ever writes over its own input, even with ``--overwrite``: the model of
  ``export`` and ``train -i``, the ``--policy`` of ``collect``, the ``--hyperparams`` of ``train --optimize``;
  ``enjoy --record-video`` keeps an earlier run's videos unless ``--overwrite``. A refusal is one line on stderr
  naming the file and what to do, exit code 2, and leaves the file as it was.
- ``export --out DIR`` is refused the same way (the help says ``--out`` is a file).
- ``results.json``, ``seeds.json``, ``trials.csv`` and ``best_hyperparams.yml`` are written atomically
  (``sb3_cbear.fileio``), and a second Ctrl-C (or SIGTERM) during the final save waits until the files are written.
"""

from __future__ import annotations

import json
import os
import signal

import pytest

from sb3_cbear import CBEAR
from tests.cli_helpers import one_line, run_main, write_tiny_pendulum

TINY = ["--eval-episodes", "1", "--no-progress-bar", "--verbose", "0", "--eval-freq", "0"]
SMALL = ["-params", "batch_size:16", "policy_kwargs:{net_arch: [16, 16], classifier_net_arch: [16, 16]}"]
COLLECT = ["collect", "--policy", "random", "--steps", "50", "--no-progress-bar"]


@pytest.fixture(scope="module")
def pendulum_file(tmp_path_factory) -> str:
    return write_tiny_pendulum(tmp_path_factory.mktemp("files") / "p.hdf5")


@pytest.fixture(scope="module")
def model_file(pendulum_file, tmp_path_factory) -> str:
    """A CBEAR model of 4 gradient steps, saved by ``train``."""
    out = tmp_path_factory.mktemp("files") / "run"
    from sb3_cbear import cli

    assert cli.main(["train", "--dataset", pendulum_file, "-n", "4", "--out", str(out), *TINY, *SMALL]) == 0
    return str(out / "model.zip")


def _copy(source: str, target) -> str:
    with open(source, "rb") as f, open(target, "wb") as g:
        g.write(f.read())
    return str(target)


def _refused(args: list, capsys) -> str:
    code, _, err = run_main(args, capsys)
    assert code == 2, err
    return one_line(err)


# ------------------------------------------------------------------------------------------ export
def test_export_never_writes_over_its_model(model_file, tmp_path, capsys):
    """A TorchScript file is a zip: written over the model it left a zip the package refuses, with exit code 0."""
    model = _copy(model_file, tmp_path / "m.zip")
    link = tmp_path / "link.zip"
    link.symlink_to(model)
    before = open(model, "rb").read()
    for out, extra in ((model, []), (model, ["--overwrite"]), (str(link), ["--overwrite"])):
        line = _refused(["export", model, "--out", out, *extra], capsys)
        assert out in line and "input" in line and "choose another --out" in line, line
    assert open(model, "rb").read() == before
    assert CBEAR.load(model).num_timesteps == 4


def test_export_keeps_an_existing_file_unless_overwrite(model_file, pendulum_file, tmp_path, capsys):
    dataset = _copy(pendulum_file, tmp_path / "p.hdf5")
    before = open(dataset, "rb").read()
    line = _refused(["export", model_file, "--out", dataset], capsys)
    assert dataset in line and "--overwrite" in line, line
    assert open(dataset, "rb").read() == before
    code, stdout, err = run_main(["export", model_file, "--out", dataset, "--overwrite"], capsys)
    assert code == 0, err
    assert open(dataset, "rb").read() != before
    # the auto --out (actor.pt next to the model) follows the same rule
    auto = tmp_path / "auto"
    auto.mkdir()
    model = _copy(model_file, auto / "m.zip")
    assert run_main(["export", model], capsys)[0] == 0 and (auto / "actor.pt").is_file()
    assert "actor.pt" in _refused(["export", model], capsys)


def test_export_out_folder_is_a_clear_error(model_file, tmp_path, capsys):
    line = _refused(["export", model_file, "--out", tmp_path], capsys)
    assert str(tmp_path) in line and "folder" in line and os.path.join(str(tmp_path), "actor.pt") in line, line
    assert os.listdir(tmp_path) == []


def test_failed_export_with_overwrite_leaves_the_old_file(model_file, tmp_path, monkeypatch, capsys):
    """The actor is written next to --out and renamed onto it once checked against predict: an export that fails
    the check, with --overwrite, leaves the earlier file as it was (it was replaced by the failed one), and no
    temporary file."""
    import torch

    def differs(path):
        return lambda obs: torch.full((obs.shape[0], 1), 5.0)

    monkeypatch.setattr(torch.jit, "load", differs)
    out = tmp_path / "actor.pt"
    out.write_bytes(b"an earlier export")
    code, _, err = run_main(["export", model_file, "--out", out, "--overwrite"], capsys)
    assert code == 1 and "differs from" in one_line(err)
    assert out.read_bytes() == b"an earlier export"
    assert os.listdir(tmp_path) == ["actor.pt"]


# ------------------------------------------------------------------------------------------ collect
def test_collect_keeps_an_existing_dataset_unless_overwrite(pendulum_file, tmp_path, capsys):
    """It replaced a 200-row dataset with 50 rows, exit code 0; now it refuses before recording, and replaces it with
    --overwrite."""
    from sb3_cbear.data import load_dataset

    dataset = _copy(pendulum_file, tmp_path / "p.hdf5")
    before = open(dataset, "rb").read()
    line = _refused([*COLLECT, "--out", dataset], capsys)
    assert dataset in line and "--overwrite" in line, line
    assert open(dataset, "rb").read() == before
    code, _, err = run_main([*COLLECT, "--out", dataset, "--overwrite"], capsys)
    assert code == 0, err
    assert len(load_dataset(dataset).observations) == 50


def test_collect_never_writes_over_its_policy_nor_into_a_folder(tmp_path, capsys):
    policy = tmp_path / "sac.zip"
    policy.write_bytes(b"a saved SAC model")
    line = _refused(["collect", "--policy", policy, "--steps", "10", "--out", policy, "--overwrite"], capsys)
    assert str(policy) in line and "--policy" in line and "input" in line, line
    assert policy.read_bytes() == b"a saved SAC model"
    line = _refused([*COLLECT, "--out", tmp_path], capsys)
    assert str(tmp_path) in line and "folder" in line, line


def test_collect_overwrite_is_refused_for_minari(capsys):
    line = _refused([*COLLECT, "--format", "minari", "--out", "sb3cbear/unused-v0", "--overwrite"], capsys)
    assert "Minari" in line and "--overwrite" in line, line


# ------------------------------------------------------------------------------------------ enjoy
def test_enjoy_keeps_the_videos_of_an_earlier_run_unless_overwrite(model_file, tmp_path, capfd, monkeypatch):
    """RecordVideo wrote over <algo>-<env>-episode-<k>.mp4 of an earlier run in the folder (with a warning only)."""
    videos = tmp_path / "videos"
    videos.mkdir()
    earlier = videos / "cbear-Pendulum-v1-episode-0.mp4"
    earlier.write_bytes(b"an earlier video")
    base = ["enjoy", model_file, "-n", "1", "--max-episode-steps", "5", "--record-video", videos]
    code, _, err = run_main(base, capfd)
    assert code == 2, err
    line = one_line(err)
    assert str(videos) in line and earlier.name in line and "--overwrite" in line, line
    assert earlier.read_bytes() == b"an earlier video"
    import importlib.util

    if importlib.util.find_spec("moviepy") is None or importlib.util.find_spec("pygame") is None:
        return  # the refusal needs neither; recording does
    monkeypatch.delenv("DISPLAY", raising=False)
    code, _, err = run_main([*base, "--overwrite"], capfd)
    assert code == 0, err
    assert earlier.read_bytes()[4:8] == b"ftyp"  # replaced by this run's MP4


# ------------------------------------------------------------------------------------------ train
def test_train_overwrite_never_writes_over_its_input_model(model_file, pendulum_file, tmp_path, capsys):
    run = tmp_path / "run"
    run.mkdir()
    model = _copy(model_file, run / "model.zip")
    before = open(model, "rb").read()
    base = ["train", "-i", model, "-n", "2", *TINY]
    line = _refused([*base, "--out", run, "--overwrite"], capsys)
    assert model in line and "-i" in line and "--overwrite" in line, line
    assert open(model, "rb").read() == before and sorted(os.listdir(run)) == ["model.zip"]
    # without --overwrite the run goes to run_1; into another folder --overwrite is fine
    assert run_main([*base, "--out", run], capsys)[0] == 0 and (tmp_path / "run_1" / "model.zip").is_file()
    assert run_main([*base, "--out", tmp_path / "run_1", "--overwrite"], capsys)[0] == 0
    assert open(model, "rb").read() == before


def test_a_folder_holding_a_learning_curve_is_numbered(pendulum_file, tmp_path, capsys):
    out = tmp_path / "run"
    out.mkdir()
    (out / "learning_curve.png").write_bytes(b"an earlier plot")
    code, stdout, err = run_main(["train", "--dataset", pendulum_file, "-n", "2", "--out", out, *TINY, *SMALL], capsys)
    assert code == 0, err
    assert (out / "learning_curve.png").read_bytes() == b"an earlier plot"
    assert (tmp_path / "run_1" / "results.json").is_file()


def test_optimize_never_writes_over_its_hyperparams_file(pendulum_file, tmp_path, capsys):
    pytest.importorskip("optuna")
    out = tmp_path / "tune"
    out.mkdir()
    best = out / "best_hyperparams.yml"
    best.write_text("cbear:\n  batch_size: 16\n")
    line = _refused(["train", "--optimize", "--dataset", pendulum_file, "-n", "2", "--n-trials", "1", *TINY,
                     "--hyperparams", best, "--out", out], capsys)
    assert str(best) in line and "--hyperparams" in line, line
    assert best.read_text() == "cbear:\n  batch_size: 16\n" and sorted(os.listdir(out)) == ["best_hyperparams.yml"]


# ------------------------------------------------------------------------------------------ atomic results
def test_results_json_write_is_atomic(tmp_path):
    """A record that fails to serialize truncated the earlier results.json; now it is left whole, with no temporary
    file, and a written file has the usual permissions."""
    from sb3_cbear.cli.training_run import write_json

    path = tmp_path / "results.json"
    write_json(str(path), {"steps_done": 4})
    before = path.read_text()
    with pytest.raises(TypeError):
        write_json(str(path), {"steps_done": 8, "unserializable": object()})
    assert path.read_text() == before and json.loads(before) == {"steps_done": 4}
    assert os.listdir(tmp_path) == ["results.json"]
    umask = os.umask(0)
    os.umask(umask)
    assert path.stat().st_mode & 0o777 == 0o666 & ~umask


def test_atomic_write_text_failure_keeps_the_old_file(tmp_path, monkeypatch):
    from sb3_cbear import fileio, tuning

    path = tmp_path / "trials.csv"
    tuning.write_atomic(str(path), "number,value\n0,1.0\n")

    def fail(src, dst):
        raise OSError("disk full")

    monkeypatch.setattr(fileio.os, "replace", fail)
    with pytest.raises(OSError, match="disk full"):
        fileio.atomic_write_text(path, "half")
    assert path.read_text() == "number,value\n0,1.0\n" and os.listdir(tmp_path) == ["trials.csv"]


# ------------------------------------------------------------------------------------------ a second signal
def _signal_at_step(monkeypatch, step: int, signum: int) -> None:
    """Deliver ``signum`` to this process at gradient step ``step`` (the first Ctrl-C)."""
    real_step = CBEAR._train_step

    def step_then_signal(self, batch, indices):
        if self._n_updates == step:
            os.kill(os.getpid(), signum)
        return real_step(self, batch, indices)

    monkeypatch.setattr(CBEAR, "_train_step", step_then_signal)


def _signal_during_plot(monkeypatch, signum: int) -> list[int]:
    """Deliver ``signum`` while the run's plot is drawn: after the model zip, before ``results.json``."""
    from sb3_cbear.cli import training_run

    real_plot = training_run.plot_learning_curve
    calls: list[int] = []

    def plot_with_a_signal(*args, **kwargs):
        calls.append(signum)
        os.kill(os.getpid(), signum)
        return real_plot(*args, **kwargs)

    monkeypatch.setattr(training_run, "plot_learning_curve", plot_with_a_signal)
    return calls


@pytest.mark.parametrize("second", ["SIGINT", "SIGTERM"])
def test_second_signal_during_the_final_save_waits_for_it(second, pendulum_file, tmp_path, monkeypatch, capfd):
    """Ctrl-C, then Ctrl-C (or SIGTERM) again during the save: results.json was lost; now the save finishes, then the
    command exits with code 130, and the signal handlers are back as they were. (capfd: the note on stderr is
    written straight to file descriptor 2, which is safe inside a signal handler.)"""
    handlers = signal.getsignal(signal.SIGINT), signal.getsignal(signal.SIGTERM)
    _signal_at_step(monkeypatch, 3, signal.SIGINT)
    calls = _signal_during_plot(monkeypatch, getattr(signal, second))
    out = tmp_path / "run"
    code, _, err = run_main(["train", "--dataset", pendulum_file, "-n", "1000", "--out", out, *TINY, *SMALL], capfd)
    assert calls and code == 130, err
    assert "Traceback" not in err and "once its files are written" in err
    results = json.loads((out / "results.json").read_text())
    assert results["interrupted"] is True and results["steps_done"] == 3
    assert CBEAR.load(str(out / "model.zip")).num_timesteps == 3
    assert (signal.getsignal(signal.SIGINT), signal.getsignal(signal.SIGTERM)) == handlers


def test_signal_during_the_save_of_a_finished_run(pendulum_file, tmp_path, monkeypatch, capsys):
    """A run that finished is saved whole (``"interrupted": false``), then exits with code 130 for the signal."""
    _signal_during_plot(monkeypatch, signal.SIGINT)
    out = tmp_path / "run"
    code, _, err = run_main(["train", "--dataset", pendulum_file, "-n", "3", "--out", out, *TINY, *SMALL], capsys)
    assert code == 130, err
    results = json.loads((out / "results.json").read_text())
    assert results["interrupted"] is False and results["steps_done"] == 3


def test_second_signal_during_a_seeds_save_saves_every_seed(pendulum_file, tmp_path, monkeypatch, capsys):
    """Seeds trained together: the second Ctrl-C arrives while the first seed is saved; the other seed is still
    saved and seeds.json written (before: the first seed's results.json, the second seed and seeds.json were lost)."""
    _signal_at_step(monkeypatch, 3, signal.SIGINT)
    calls = _signal_during_plot(monkeypatch, signal.SIGINT)
    out = tmp_path / "seeds"
    code, _, err = run_main(["train", "--dataset", pendulum_file, "-n", "1000", "--seeds", "4", "5", "--out", out,
                             *TINY, *SMALL], capsys)
    assert code == 130, err
    assert len(calls) == 2  # a signal during each seed's save
    summary = json.loads((out / "seeds.json").read_text())
    assert summary["complete"] is False and [r["steps_done"] for r in summary["runs"]] == [3, 3]
    for seed in (4, 5):
        assert json.loads((out / f"seed-{seed}" / "results.json").read_text())["interrupted"] is True


def test_second_signal_while_seeds_are_written_back_is_ignored(pendulum_file, tmp_path, monkeypatch, capfd):
    """Seeds trained together: the second Ctrl-C arrives while the first one unwinds the member-batched run (the
    members' weights are written back into their models). It cut the write-back short, so the seeds were saved
    at the wrong step or not at all; now it is ignored and each seed is saved at the step the first one stopped."""
    from sb3_cbear.common import stacking

    real_write_back = stacking._StackedModels.write_back
    unwinding: list[bool] = []

    def write_back_with_a_signal(self):
        if not unwinding:  # the first write-back: one segment, ended by the first signal
            unwinding.append(True)
            os.kill(os.getpid(), signal.SIGINT)
        return real_write_back(self)

    monkeypatch.setattr(stacking._StackedModels, "write_back", write_back_with_a_signal)
    _signal_at_step(monkeypatch, 3, signal.SIGINT)
    out = tmp_path / "seeds"
    code, _, err = run_main(["train", "--dataset", pendulum_file, "-n", "1000", "--seeds", "4", "5", "--out", out,
                             *TINY, *SMALL], capfd)
    assert unwinding and code == 130, err
    for seed in (4, 5):
        results = json.loads((out / f"seed-{seed}" / "results.json").read_text())
        assert results["interrupted"] is True and results["steps_done"] == 3
        assert CBEAR.load(str(out / f"seed-{seed}" / "model.zip")).num_timesteps == 3
    assert "Traceback" not in err and "once its files are written" in err


def test_stop_handlers_stop_once_and_keep_an_ignored_sigint():
    from sb3_cbear.cli.runs import install_stop_handlers, restore_signal_handlers

    before = signal.getsignal(signal.SIGINT), signal.getsignal(signal.SIGTERM)
    previous = install_stop_handlers()
    try:
        with pytest.raises(KeyboardInterrupt):  # the first stops training
            os.kill(os.getpid(), signal.SIGTERM)
            sum(range(1000))  # the handler runs between bytecodes
        os.kill(os.getpid(), signal.SIGINT)  # a later one is ignored
        sum(range(1000))
    finally:
        restore_signal_handlers(previous)
    assert (signal.getsignal(signal.SIGINT), signal.getsignal(signal.SIGTERM)) == before
    # a job started in the background ignores SIGINT: it goes on ignoring it
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    try:
        previous = install_stop_handlers()
        assert signal.getsignal(signal.SIGINT) is signal.SIG_IGN and signal.SIGINT not in previous
        restore_signal_handlers(previous)
    finally:
        signal.signal(signal.SIGINT, before[0])


def test_signals_deferred_records_and_restores():
    from sb3_cbear.cli.runs import signals_deferred

    before = signal.getsignal(signal.SIGINT), signal.getsignal(signal.SIGTERM)
    with signals_deferred() as received:
        os.kill(os.getpid(), signal.SIGINT)
        os.kill(os.getpid(), signal.SIGTERM)
    assert received == [signal.SIGINT, signal.SIGTERM]
    assert (signal.getsignal(signal.SIGINT), signal.getsignal(signal.SIGTERM)) == before
    with pytest.raises(KeyboardInterrupt):  # Ctrl-C acts again after the block
        os.kill(os.getpid(), signal.SIGINT)
        sum(range(1000))  # the handler runs between bytecodes
