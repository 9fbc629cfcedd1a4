"""Issue 11, part 2: ``train --optimize`` (Optuna). Two worker processes share one study (SQLite in the default suite,
a real PostgreSQL server in the ``slow`` one), the best trial's hyperparameters round-trip into ``train
--hyperparams``, the pruner stops trials, and the tuning options' errors are one line, exit 2.

The PostgreSQL test (``pytest -m slow tests/test_tuning.py``) needs Debian's server binaries and a driver::

    apt-get install -y postgresql          # /usr/lib/postgresql/<version>/bin/{initdb,pg_ctl}
    pip install -e '.[tune-postgres]'      # psycopg (SQLAlchemy 2.1) / psycopg2 (SQLAlchemy 2.0)

It then makes its own cluster: initdb and pg_ctl in a temporary folder, on a free port of 127.0.0.1, as the user
running the tests or, under root (PostgreSQL refuses to run as root), as ``nobody``; the server is stopped at the end.
Without the binaries or a driver it skips, saying which is missing. ``PG_BIN=/path/to/bin`` picks the binaries.
"""

from __future__ import annotations

import glob
import os
import shutil
import socket
import subprocess
import sys
import tempfile
import time

import optuna
import pytest
import yaml

from sb3_cbear import algorithm_class, tuning
from sb3_cbear.cli.params import check_hyperparam_keys
from sb3_cbear.cli.shared import make_cli_env
from tests.cli_helpers import one_line, run_main, write_tiny_pendulum

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
SMALL = ["-params", "batch_size:16", "policy_kwargs:{net_arch: [16], classifier_net_arch: [16]}"]
# 20 gradient steps, evaluated (and reported to the pruner) at steps 10 and 20, one episode each
BUDGET = ["-n", "20", "--eval-freq", "10", "--eval-episodes", "1", "--seed", "3"]
QUIET = ["--verbose", "0", "--no-progress-bar"]


@pytest.fixture(scope="module")
def data_file(tmp_path_factory) -> str:
    return write_tiny_pendulum(tmp_path_factory.mktemp("tuning") / "pendulum.hdf5")


def _worker(data_file: str, storage: str, out: str, n_trials: int, study: str = "shared") -> subprocess.Popen:
    """``python -m sb3_cbear train --optimize ...`` as its own process."""
    env = dict(os.environ, PYTHONPATH=REPO + os.pathsep + os.environ.get("PYTHONPATH", ""), OMP_NUM_THREADS="1")
    cmd = [sys.executable, "-m", "sb3_cbear", "train", "--optimize", "--dataset", data_file, *BUDGET, *QUIET, *SMALL,
           "--n-trials", str(n_trials), "--n-startup-trials", "1", "--storage", storage, "--study-name", study,
           "--out", out]
    return subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env, cwd=REPO)


def _run_two_workers(data_file: str, storage: str, root: str, n1: int, n2: int) -> list[str]:
    """Start two workers on one study at once; return their run folders once both have exited with code 0."""
    outs = [os.path.join(root, "w1"), os.path.join(root, "w2")]
    procs = [_worker(data_file, storage, outs[0], n1), _worker(data_file, storage, outs[1], n2)]
    try:
        results = [p.communicate(timeout=240) for p in procs]
    finally:
        for p in procs:
            if p.poll() is None:
                p.kill()
    for p, (stdout, stderr) in zip(procs, results, strict=True):
        assert p.returncode == 0, (stdout[-2000:], stderr[-3000:])
        assert "Traceback" not in stderr, stderr[-3000:]
    return outs


def _check_shared_study(storage: str, outs: list[str], n_trials: int) -> optuna.Study:
    """Both workers' trials are in the study, numbered without collision, finished, each reported its evaluations."""
    study = optuna.load_study(study_name="shared", storage=storage)
    trials = study.get_trials()
    assert len(trials) == n_trials, [(t.number, t.state) for t in trials]
    assert sorted(t.number for t in trials) == list(range(n_trials))
    finished = (optuna.trial.TrialState.COMPLETE, optuna.trial.TrialState.PRUNED)
    assert all(t.state in finished for t in trials), [t.state for t in trials]
    assert len({t.user_attrs["worker"] for t in trials}) == 2  # both processes ran trials
    for t in trials:
        steps = sorted(t.intermediate_values)
        # the pruner saw every evaluation: steps 10 and 20, or 10 only when it pruned the trial there (a trial pruned at
        # its last evaluation, step 20, has both)
        assert steps == [10, 20] or (steps == [10] and t.state == optuna.trial.TrialState.PRUNED), (t.state, steps)
        if t.state == optuna.trial.TrialState.COMPLETE:
            assert t.value == pytest.approx(t.intermediate_values[20])  # the objective is the last evaluation
    assert study.user_attrs["algo"] == "cbear" and study.user_attrs["n_timesteps"] == 20
    for out in outs:
        assert os.path.isfile(os.path.join(out, tuning.BEST_FILE)) and os.path.isfile(os.path.join(out, "trials.csv"))
    return study


def _best_file_of(study: optuna.Study, outs: list[str]) -> str:
    """The workers' best_hyperparams.yml that holds the study's best trial (the worker that finished last saw it)."""
    best = study.best_trial
    for out in outs:
        path = os.path.join(out, tuning.BEST_FILE)
        with open(path, encoding="utf-8") as f:
            if f"trial {best.number}," in f.readline():
                return path
    raise AssertionError(f"no worker wrote the best trial {best.number}")


@pytest.fixture(scope="module")
def sqlite_study(data_file, tmp_path_factory):
    root = str(tmp_path_factory.mktemp("study"))
    storage = f"sqlite:///{os.path.join(root, 'study.db')}"
    outs = _run_two_workers(data_file, storage, root, 2, 3)
    return storage, outs


def test_two_workers_share_one_sqlite_study(sqlite_study):
    storage, outs = sqlite_study
    _check_shared_study(storage, outs, 2 + 3)


def test_best_hyperparams_round_trip_into_train(sqlite_study, data_file, tmp_path, capsys):
    """best_hyperparams.yml is a --hyperparams file holding the trial's full set; training with it at the study's
    budget and seed gives the best trial's return again."""
    storage, outs = sqlite_study
    study = optuna.load_study(study_name="shared", storage=storage)
    best = study.best_trial
    path = _best_file_of(study, outs)
    with open(path, encoding="utf-8") as f:
        data = yaml.safe_load(f)
    assert list(data) == ["cbear"]
    assert data["cbear"] == best.user_attrs["hyperparams"]
    assert {k: data["cbear"][k] for k in best.params} == best.params
    assert data["cbear"]["batch_size"] == 16  # -params of the workers are part of the set
    out = tmp_path / "retrain"
    code, _, err = run_main(["train", "--dataset", data_file, *BUDGET, *QUIET, "--hyperparams", path, "--out", out],
                            capsys)
    assert code == 0, err
    import json

    results = json.loads((out / "results.json").read_text())
    assert results["hyperparams"] == best.user_attrs["hyperparams"]
    assert results["final_mean_return"] == pytest.approx(best.value, abs=1e-6)


def test_pruner_stops_training(data_file):
    """A trial the pruner stops at its first evaluation trains no further (learn ends) and is PRUNED."""
    from sb3_cbear import CBEAR, load_dataset

    class PruneAll(optuna.pruners.BasePruner):
        def prune(self, study, trial) -> bool:
            return True

    steps_trained: list[int] = []

    class Recording(CBEAR):
        def learn(self, *args, **kwargs):
            try:
                return super().learn(*args, **kwargs)
            finally:
                steps_trained.append(int(self.num_timesteps))

    config = tuning.TuningConfig(
        algo="cbear", algo_cls=Recording, env_id="Pendulum-v1", dataset=load_dataset(data_file), make_env=make_cli_env,
        base_hyperparams={"batch_size": 16, "policy_kwargs": {"net_arch": [16], "classifier_net_arch": [16]}},
        search_space=tuning.load_search_space("cbear"), search_space_path=tuning.SEARCH_SPACES_PATH, n_timesteps=40,
        eval_freq=10, eval_episodes=1,
    )
    study = optuna.create_study(direction="maximize", pruner=PruneAll())
    study.optimize(lambda trial: tuning.objective(trial, config), n_trials=1)
    trial = study.trials[0]
    assert trial.state == optuna.trial.TrialState.PRUNED
    assert list(trial.intermediate_values) == [10]
    assert steps_trained == [10]


@pytest.mark.parametrize("algo", ["cbear", "bear", "hybrid"])
def test_packaged_search_spaces_fit_the_constructors(algo):
    space = tuning.load_search_space(algo)
    check_hyperparam_keys(algo, algorithm_class(algo), space, tuning.SEARCH_SPACES_PATH)  # raises if not
    study = optuna.create_study(sampler=optuna.samplers.RandomSampler(seed=0))
    for _ in range(30):
        params = tuning.suggest(study.ask(), space, n_timesteps=1000)
        assert set(params) == set(space)
        for name, value in params.items():
            spec = space[name]
            scale = 1000 if spec.get("scale") == "n_timesteps" else 1
            if spec["type"] != "categorical":
                assert spec["low"] * scale <= value <= spec["high"] * scale, (name, value)
    if algo == "bear":  # warm-up ranges over 0..40% of the budget, as an int
        assert isinstance(params["warmup_steps"], int)


def _space_file(tmp_path, text: str) -> str:
    path = tmp_path / "space.yml"
    path.write_text(text)
    return str(path)


@pytest.mark.parametrize(
    ("extra", "expected"),
    [
        (["--storage", "not a url"], ["--storage", "not a database URL"]),
        (["--storage", "nosuchdb://host/db"], ["--storage", "unknown database"]),
        (["--storage", "sqlite:////no/such/folder/study.db"], ["--storage", "does not exist"]),
        (["--sampler", "cmaes"], ["--sampler", "invalid choice"]),
        (["--pruner", "halving"], ["--pruner", "invalid choice"]),
        (["--save-freq", "5"], ["--save-freq", "--optimize"]),
        (["--search-space", "SPACE:cbear: {quality_wieght: {type: float, low: 0, high: 1}}"],
         ["space.yml", "quality_wieght", "did you mean quality_weight?"]),
        (["--search-space", "SPACE:cbear: {quality_weight: {type: float, low: 1, high: 0}}"],
         ["space.yml", "cbear.quality_weight", "above high"]),
        (["--search-space", "SPACE:bear: {}"], ["space.yml", "no search space for cbear"]),
        (["--search-space", "SPACE:[1"], ["space.yml", "YAML"]),
        # a searched setting the configuration's parts do not read would fail every trial
        (["-params", "backbone:td3", "--search-space", "SPACE:cbear: {entropy_weight: {type: float, low: 0, high: 1}}"],
         ["space.yml", "cbear.entropy_weight", "a setting of backbone='sac'"]),
    ],
)
def test_tuning_errors_one_line_exit_2(extra, expected, data_file, tmp_path, capsys):
    extra = [_space_file(tmp_path, e[len("SPACE:"):]) if e.startswith("SPACE:") else e for e in extra]
    out = tmp_path / "study"
    code, _, err = run_main(["train", "--optimize", "--dataset", data_file, *BUDGET, *QUIET, "--out", out, *extra], capsys)
    assert code == 2, err
    line = one_line(err)
    assert line.startswith("sb3-cbear train: error:"), line
    for part in expected:
        assert part in line, line
    assert not out.exists()  # refused before the study folder was made


def test_missing_driver_names_the_extra(data_file, tmp_path, capsys, monkeypatch):
    import builtins

    real_import = builtins.__import__

    def no_postgres_driver(name, *args, **kwargs):
        if name.split(".")[0] in ("psycopg", "psycopg2"):
            raise ModuleNotFoundError(f"No module named {name!r}", name=name.split(".")[0])
        return real_import(name, *args, **kwargs)

    monkeypatch.setattr(builtins, "__import__", no_postgres_driver)
    out = tmp_path / "study"
    code, _, err = run_main(["train", "--optimize", "--dataset", data_file, *BUDGET, *QUIET, "--out", out,
                             "--storage", "postgresql://user:secret@127.0.0.1:1/db"], capsys)
    assert code == 2
    line = one_line(err)
    assert "--storage" in line and "tune-postgres" in line and "secret" not in line, line
    assert not out.exists()


def test_packaged_space_leaves_out_what_the_configuration_does_not_read(data_file, tmp_path, capsys):
    # The packaged space searches the "sac" backbone's β; under "td3" it is left out, with a line saying so.
    out = tmp_path / "study"
    code, stdout, err = run_main(["train", "--optimize", "--dataset", data_file, *BUDGET, *QUIET, *SMALL, "backbone:td3",
                                  "--n-trials", "1", "--out", out], capsys)
    assert code == 0, err
    assert "search space: entropy_weight left out (a setting of backbone='sac'" in stdout
    trials = optuna.load_study(study_name="cbear-Pendulum-v1", storage=f"sqlite:///{out / tuning.STUDY_FILE}").trials
    assert trials and "entropy_weight" not in trials[0].params and "quality_weight" in trials[0].params


def test_tuning_option_needs_optimize(capsys):
    code, _, err = run_main(["train", "--n-trials", "3"], capsys)
    assert code == 2 and "--n-trials is a tuning option: add --optimize" in one_line(err)


def test_study_of_another_algorithm_is_refused(data_file, tmp_path, capsys):
    storage = f"sqlite:///{tmp_path / 'study.db'}"
    base = ["train", "--optimize", "--dataset", data_file, "-n", "4", "--eval-freq", "0", "--eval-episodes", "1",
            *QUIET, *SMALL, "--n-trials", "1", "--storage", storage, "--study-name", "one"]
    code, stdout, err = run_main(base + ["--out", tmp_path / "a"], capsys)
    assert code == 0, err
    assert "best hyperparameters:" in stdout
    code, _, err = run_main(base + ["-n", "8", "--out", tmp_path / "b"], capsys)  # the same study, another budget
    assert code == 2
    line = one_line(err)
    assert "--study-name one" in line and "n_timesteps" in line, line


# ---------------------------------------------------------------------------------- PostgreSQL (slow)
def _pg_bin() -> str | None:
    for folder in [os.environ.get("PG_BIN", "")] + sorted(glob.glob("/usr/lib/postgresql/*/bin"), reverse=True):
        if folder and os.path.isfile(os.path.join(folder, "initdb")) and os.path.isfile(os.path.join(folder, "pg_ctl")):
            return folder
    found = shutil.which("initdb")
    return os.path.dirname(found) if found and shutil.which("pg_ctl") else None


def _pg_driver() -> str | None:
    import importlib.util

    for module, dialect in (("psycopg", "postgresql+psycopg"), ("psycopg2", "postgresql+psycopg2")):
        if importlib.util.find_spec(module) is not None:
            return dialect
    return None


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.mark.slow
@pytest.mark.timeout(600)
def test_two_workers_share_one_postgresql_study(data_file):
    pg_bin, dialect = _pg_bin(), _pg_driver()
    if pg_bin is None:
        pytest.skip("PostgreSQL server binaries (initdb, pg_ctl) not found: apt-get install -y postgresql, or PG_BIN=")
    if dialect is None:
        pytest.skip("no PostgreSQL driver for SQLAlchemy: pip install -e '.[tune-postgres]'")
    run_as: dict = {}
    root = tempfile.mkdtemp(prefix="sb3cbear-pg-")  # under /tmp: a folder `nobody` can reach (pytest's tmp is 0700)
    if os.geteuid() == 0:  # initdb and postgres refuse to run as root
        import pwd

        try:
            user = pwd.getpwnam("nobody")
        except KeyError:
            pytest.skip("running as root and there is no user 'nobody' to run PostgreSQL as")
        os.chown(root, user.pw_uid, user.pw_gid)

        def demote() -> None:
            os.setgid(user.pw_gid)
            os.setuid(user.pw_uid)

        run_as = {"preexec_fn": demote}
    data, port = os.path.join(root, "data"), _free_port()

    def pg(*args: str) -> subprocess.CompletedProcess:
        return subprocess.run([os.path.join(pg_bin, args[0]), *args[1:]], capture_output=True, text=True, timeout=120,
                              cwd=root, env=dict(os.environ, LC_ALL="C"), **run_as)

    res = pg("initdb", "-D", data, "-U", "postgres", "--auth=trust", "-E", "UTF8")
    assert res.returncode == 0, res.stderr
    res = pg("pg_ctl", "-D", data, "-w", "-l", os.path.join(root, "server.log"), "-o",
             f"-p {port} -k {root} -c listen_addresses=127.0.0.1", "start")
    assert res.returncode == 0, res.stderr + res.stdout
    try:
        storage = f"{dialect}://postgres@127.0.0.1:{port}/postgres"
        outs_root = tempfile.mkdtemp(prefix="sb3cbear-pg-runs-")
        try:
            t0 = time.time()
            outs = _run_two_workers(data_file, storage, outs_root, 2, 3)
            study = _check_shared_study(storage, outs, 2 + 3)
            assert study.best_trial.user_attrs["hyperparams"]["batch_size"] == 16, time.time() - t0
        finally:
            shutil.rmtree(outs_root, ignore_errors=True)
    finally:
        pg("pg_ctl", "-D", data, "-m", "immediate", "stop")
        shutil.rmtree(root, ignore_errors=True)


def test_sigterm_marks_the_running_trial_failed(data_file, tmp_path):
    """SIGTERM (or Ctrl-C) stops the worker with exit code 130 and no traceback; the trial it was running is marked
    failed in the study, not left running for ever."""
    import signal

    storage = f"sqlite:///{tmp_path / 'study.db'}"
    env = dict(os.environ, PYTHONPATH=REPO + os.pathsep + os.environ.get("PYTHONPATH", ""), OMP_NUM_THREADS="1",
               PYTHONUNBUFFERED="1")
    cmd = [sys.executable, "-m", "sb3_cbear", "train", "--optimize", "--dataset", data_file, "-n", "1000000",
           "--eval-freq", "100000", "--eval-episodes", "1", *QUIET, *SMALL, "--n-trials", "2", "--storage", storage,
           "--study-name", "stopped", "--out", str(tmp_path / "out")]
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env, cwd=REPO)
    try:
        line = ""
        deadline = time.time() + 120
        while time.time() < deadline and proc.poll() is None and not line.startswith("Tuning"):
            line = proc.stdout.readline()
        assert line.startswith("Tuning"), line
        time.sleep(1.5)  # into the first trial's gradient steps
        proc.send_signal(signal.SIGTERM)
        stdout, stderr = proc.communicate(timeout=120)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 130, stderr[-3000:]
    assert "Traceback" not in stderr and "interrupted" in stderr, stderr[-3000:]
    states = [t.state for t in optuna.load_study(study_name="stopped", storage=storage).trials]
    assert states == [optuna.trial.TrialState.FAIL], states


def test_default_storage_in_out_continues_and_n_jobs(data_file, tmp_path, capsys):
    """Without --storage the study is <out>/study.db; a second --optimize into the same --out (not numbered) adds its
    trials to it, here two at once in threads (--n-jobs 2)."""
    out = tmp_path / "study"
    base = ["train", "--optimize", "--dataset", data_file, "-n", "10", "--eval-freq", "5", "--eval-episodes", "1",
            *QUIET, *SMALL, "--out", out, "--pruner", "none"]
    code, stdout, err = run_main(base + ["--n-trials", "1"], capsys)
    assert code == 0, err
    assert (out / "study.db").is_file() and (out / tuning.BEST_FILE).is_file()
    code, stdout, err = run_main(base + ["--n-trials", "2", "--n-jobs", "2"], capsys)
    assert code == 0, err
    assert not (tmp_path / "study_1").exists()
    study = optuna.load_study(study_name="cbear-Pendulum-v1", storage=f"sqlite:///{out / 'study.db'}")
    assert [t.state for t in study.trials] == [optuna.trial.TrialState.COMPLETE] * 3
    assert "3 trial(s): 3 complete" in stdout
    import csv

    with open(out / "trials.csv", encoding="utf-8") as f:
        assert len(list(csv.DictReader(f))) == 3
