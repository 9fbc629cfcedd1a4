"""``train --optimize`` against hostile or broken surroundings: a database server that accepts the connection and never
answers, a storage URL's password (never in any output or file), and SIGTERM while trials run in threads.

No database server is needed: the server that never answers is a thread with a listening socket on 127.0.0.1, reached
through a stand-in PostgreSQL driver registered with SQLAlchemy (``postgresql+hangtest://``) that behaves as libpq does:
it waits for the server's first byte for ``connect_timeout`` seconds when given one, for ever when not.
"""

from __future__ import annotations

import os
import signal
import socket
import subprocess
import sys
import threading
import time
import types

import optuna
import pytest

from tests.cli_helpers import one_line, run_main, write_tiny_pendulum

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
SMALL = ["-params", "batch_size:16", "policy_kwargs:{net_arch: [16], classifier_net_arch: [16]}"]
QUIET = ["--verbose", "0", "--no-progress-bar"]
PASSWORD = "s3cr3t-Pa55w0rd"  # unlike anything else a run prints or writes


@pytest.fixture(scope="module")
def data_file(tmp_path_factory) -> str:
    return write_tiny_pendulum(tmp_path_factory.mktemp("data") / "pendulum.hdf5")


# ------------------------------------------------------------------------- a server that never answers
class _Silent:
    """A TCP server on 127.0.0.1 that accepts every connection and never sends a byte (closed at the end)."""

    def __init__(self) -> None:
        self.server = socket.socket()
        self.server.bind(("127.0.0.1", 0))
        self.server.listen(8)
        self.port = self.server.getsockname()[1]
        self.accepted: list[socket.socket] = []
        self.thread = threading.Thread(target=self._accept, daemon=True)
        self.thread.start()

    def _accept(self) -> None:
        while True:
            try:
                connection, _ = self.server.accept()
            except OSError:  # closed
                return
            self.accepted.append(connection)

    def close(self) -> None:
        self.server.close()
        for connection in self.accepted:
            connection.close()


def _hang_dbapi() -> types.ModuleType:
    """A DB-API module whose ``connect`` opens a TCP connection and waits for the server's greeting, as libpq does:
    ``connect_timeout`` seconds when given (then its OperationalError, as libpq's "timeout expired"), else for ever."""
    module = types.ModuleType("hangtest_dbapi")
    module.paramstyle, module.apilevel, module.threadsafety = "pyformat", "2.0", 1
    module.Warning = type("Warning", (Exception,), {})
    module.Error = type("Error", (Exception,), {})
    for name in ("InterfaceError", "DatabaseError"):
        setattr(module, name, type(name, (module.Error,), {}))
    for name in ("DataError", "OperationalError", "IntegrityError", "InternalError", "ProgrammingError",
                 "NotSupportedError"):
        setattr(module, name, type(name, (module.DatabaseError,), {}))
    module.calls = []

    def connect(*args, **kwargs):
        module.calls.append(dict(kwargs))
        timeout = kwargs.get("connect_timeout")
        sock = socket.create_connection((kwargs["host"], int(kwargs["port"])))
        sock.settimeout(None if timeout is None else float(timeout))
        try:
            sock.recv(1)
        except socket.timeout:
            raise module.OperationalError(
                f'connection to server at "{kwargs["host"]}", port {kwargs["port"]} failed: timeout expired') from None
        finally:
            sock.close()
        raise module.OperationalError("server closed the connection unexpectedly")

    module.connect = connect
    return module


HANG_DBAPI = _hang_dbapi()


def _register_hang_driver() -> None:
    from sqlalchemy.dialects import registry
    from sqlalchemy.dialects.postgresql.base import PGDialect

    class HangDialect(PGDialect):
        driver = "hangtest"
        supports_statement_cache = True

        @classmethod
        def import_dbapi(cls):
            return HANG_DBAPI

    sys.modules[__name__].HangDialect = HangDialect
    registry.register("postgresql.hangtest", __name__, "HangDialect")


@pytest.fixture
def silent_server():
    _register_hang_driver()
    server = _Silent()
    yield server
    server.close()


@pytest.mark.timeout(60)
def test_storage_that_never_answers_is_given_up(silent_server, data_file, tmp_path, capsys):
    from sb3_cbear import tuning

    out = tmp_path / "study"
    url = f"postgresql+hangtest://optuna:{PASSWORD}@127.0.0.1:{silent_server.port}/db"
    t0 = time.monotonic()
    code, stdout, err = run_main(["train", "--optimize", "--dataset", data_file, "-n", "4", "--eval-freq", "0",
                                  "--eval-episodes", "1", *QUIET, *SMALL, "--n-trials", "1", "--storage", url,
                                  "--out", out], capsys)
    elapsed = time.monotonic() - t0
    assert code == 2, err
    line = one_line(err)
    assert "--storage" in line and "timeout" in line, line
    assert elapsed < tuning.CONNECT_TIMEOUT_S + 5, elapsed
    assert HANG_DBAPI.calls and HANG_DBAPI.calls[-1]["connect_timeout"] == tuning.CONNECT_TIMEOUT_S
    assert PASSWORD not in stdout + err
    assert not out.exists()  # the study folder this run made is removed


def test_every_server_storage_gets_a_connect_timeout():
    from sb3_cbear import tuning

    _register_hang_driver()
    assert tuning.storage_engine_kwargs("postgresql+hangtest://u@h/db") == {
        "connect_args": {"connect_timeout": tuning.CONNECT_TIMEOUT_S}}
    assert tuning.storage_engine_kwargs("sqlite:///study.db") == {"connect_args": {"timeout": 60}}


def test_a_server_is_given_up_when_the_driver_has_no_timeout(monkeypatch):
    """A driver whose timeout does not cover the server's greeting (PyMySQL's bounds the TCP connect only) still ends:
    the first connection is made in a thread given CONNECT_TIMEOUT_S (+1 s for the driver's own to fire first)."""
    from sb3_cbear import tuning

    release = threading.Event()
    monkeypatch.setattr(tuning, "CONNECT_TIMEOUT_S", 0.5)
    monkeypatch.setattr(tuning, "_connect_once", lambda *a: release.wait(30))
    t0 = time.monotonic()
    _register_hang_driver()
    with pytest.raises(tuning.TuningError) as refused:
        tuning.make_storage(f"postgresql+hangtest://u:{PASSWORD}@h/db")
    assert str(refused.value) == ("--storage postgresql+hangtest://u:***@h/db: the database did not accept the "
                                  "connection within 1.5 s")
    assert time.monotonic() - t0 < 5
    release.set()


# ------------------------------------------------------------------------------------- the storage's password
def _register_password_sqlite() -> None:
    """``pwdb://user:password@host//path.db``: SQLite behind a URL with credentials, as a server's would have (SQLite
    itself refuses them), so that a whole study runs with a password in its --storage."""
    from sqlalchemy.dialects import registry
    from sqlalchemy.dialects.sqlite.pysqlite import SQLiteDialect_pysqlite

    class PasswordSQLite(SQLiteDialect_pysqlite):
        supports_statement_cache = True

        def create_connect_args(self, url):
            from sqlalchemy.engine import URL

            return super().create_connect_args(URL.create("sqlite", database=url.database))

    sys.modules[__name__].PasswordSQLite = PasswordSQLite
    registry.register("pwdb", __name__, "PasswordSQLite")


def _files_holding(root, secret: str) -> list[str]:
    from urllib.parse import quote

    found = []
    for folder, _, names in os.walk(root):
        for name in names:
            with open(os.path.join(folder, name), "rb") as f:
                blob = f.read()
            if secret.encode() in blob or quote(secret, safe="").encode() in blob:
                found.append(os.path.join(folder, name))
    return found


def test_the_storage_password_is_in_no_output_or_file(data_file, tmp_path, capsys):
    _register_password_sqlite()
    url = f"pwdb://optuna:{PASSWORD}@localhost/{tmp_path / 'db' / 'study.db'}"
    (tmp_path / "db").mkdir()
    outs, printed = tmp_path / "runs", []
    worker = ["train", "--optimize", "--dataset", data_file, "-n", "10", "--eval-freq", "5", "--eval-episodes", "1",
              *SMALL, "--n-trials", "2", "--storage", url, "--study-name", "secret", "--pruner", "none"]
    code, stdout, err = run_main(worker + ["--out", outs / "first", "--verbose", "1"], capsys)
    printed.append(stdout + err)
    assert code == 0, err
    assert "optuna:***@localhost" in stdout  # the storage is named, masked
    trials = optuna.load_study(study_name="secret", storage=f"sqlite:///{tmp_path / 'db' / 'study.db'}").trials
    assert [t.state for t in trials] == [optuna.trial.TrialState.COMPLETE] * 2
    # a worker refused by the study, and errors raised with --debug
    code, stdout, err = run_main(worker + ["--out", outs / "second", "--eval-episodes", "2", "--debug"], capsys)
    printed.append(stdout + err)
    assert code == 2 and "--eval-episodes" in err
    for bad in (url.replace("pwdb://", "nosuchdb://"), url.replace("pwdb://", "postgres ql://"),
                url.replace("pwdb://", "sqlite://")):
        code, stdout, err = run_main(worker + ["--out", outs / "third", "--storage", bad, "--debug"], capsys)
        printed.append(stdout + err)
        assert code == 2 and "--storage" in err, err
    assert not any(PASSWORD in text for text in printed), [t for t in printed if PASSWORD in t]
    assert _files_holding(tmp_path, PASSWORD) == []
    assert os.path.isfile(outs / "first" / "best_hyperparams.yml") and os.path.isfile(outs / "first" / "trials.csv")


def test_a_driver_echoing_its_arguments_is_masked(monkeypatch):
    """A driver whose error message echoes the connection arguments (password included) is shown without it."""
    from sb3_cbear import tuning

    _register_hang_driver()

    def echo(*args, **kwargs):
        raise HANG_DBAPI.OperationalError(f"could not connect with {kwargs}")

    monkeypatch.setattr(HANG_DBAPI, "connect", echo)
    with pytest.raises(tuning.TuningError) as refused:
        tuning.make_storage(f"postgresql+hangtest://u:{PASSWORD}@127.0.0.1:1/db")
    assert PASSWORD not in str(refused.value) and "'password': '***'" in str(refused.value), refused.value


# ------------------------------------------------------------------------------------- SIGTERM with --n-jobs
@pytest.mark.timeout(240)
def test_sigterm_stops_the_trials_of_every_thread(data_file, tmp_path):
    """SIGTERM with --n-jobs 2: both running trials stop within seconds (they would train a million steps) and are
    marked failed with the signal named, none left running; exit code 130, no traceback, the report is written."""
    storage = f"sqlite:///{tmp_path / 'study.db'}"
    env = dict(os.environ, PYTHONPATH=REPO + os.pathsep + os.environ.get("PYTHONPATH", ""), OMP_NUM_THREADS="1",
               PYTHONUNBUFFERED="1")
    cmd = [sys.executable, "-m", "sb3_cbear", "train", "--optimize", "--dataset", data_file, "-n", "1000000",
           "--eval-freq", "100000", "--eval-episodes", "1", *QUIET, *SMALL, "--n-trials", "2", "--n-jobs", "2",
           "--storage", storage, "--study-name", "stopped", "--out", str(tmp_path / "out")]
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env, cwd=REPO)
    try:
        deadline = time.monotonic() + 120
        running = 0
        while time.monotonic() < deadline and proc.poll() is None and running < 2:
            time.sleep(0.5)
            try:
                trials = optuna.load_study(study_name="stopped", storage=storage).trials
            except (KeyError, ValueError, optuna.exceptions.OptunaError):  # not made yet
                continue
            running = sum(t.state == optuna.trial.TrialState.RUNNING for t in trials)
        assert running == 2, proc.poll()
        time.sleep(2)  # into both trials' gradient steps
        t0 = time.monotonic()
        proc.send_signal(signal.SIGTERM)
        stdout, stderr = proc.communicate(timeout=60)
        stopped_after = time.monotonic() - t0
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 130, stderr[-3000:]
    assert stopped_after < 15, stopped_after
    assert "Traceback" not in stderr and "interrupted" in stderr, stderr[-3000:]
    trials = optuna.load_study(study_name="stopped", storage=storage).trials
    assert [t.state for t in trials] == [optuna.trial.TrialState.FAIL] * 2
    assert [t.user_attrs.get("stopped") for t in trials] == ["SIGTERM"] * 2
    assert os.path.isfile(tmp_path / "out" / "trials.csv")
