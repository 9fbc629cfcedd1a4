"""Hyperparameter tuning with Optuna: ``sb3-cbear train --optimize``.

After rl-baselines3-zoo's ``--optimize`` (``rl_zoo3/exp_manager.py``): one Optuna study, maximized; each trial
samples the algorithm's search space (``sb3_cbear/hyperparams/search_spaces.yml``, or ``--search-space FILE``)
on top of the env's hyperparameter file, trains ``n_timesteps`` gradient steps on the dataset, evaluates
every ``eval_freq`` steps with the package's :func:`~sb3_cbear.common.evaluation.evaluate_policy` and reports
each mean return to the trial, so that the pruner can stop it; the objective is the mean evaluation return at
the end. A trial whose training diverges is pruned (rl-zoo prunes its NaN trials too).

The study lives in an Optuna RDB storage: by default a SQLite file in the run folder, or any URL
(``postgresql://user:pw@host/db``, ``mysql+pymysql://...``), so that workers on many machines, each running
the same command, share one study (``load_if_exists``). Each worker runs ``n_trials`` trials.

This module imports Optuna, torch and Stable-Baselines3 at the top: the CLI imports it only for ``--optimize``.
"""

from __future__ import annotations

import importlib.util
import logging
import math
import os
import re
import socket
import threading
import time
import warnings
from dataclasses import dataclass, field
from typing import Any, Callable

import optuna
import yaml
from stable_baselines3.common.callbacks import BaseCallback
from stable_baselines3.common.logger import Logger

from sb3_cbear.common.messages import short_repr, shorten
from sb3_cbear.fileio import atomic_write_text
from sb3_cbear.hyperparams import read_yaml

SEARCH_SPACES_PATH = os.path.join(os.path.dirname(os.path.abspath(__file__)), "hyperparams", "search_spaces.yml")
SAMPLERS = ("tpe", "random")
PRUNERS = ("median", "none")
BEST_FILE = "best_hyperparams.yml"
TRIALS_FILE = "trials.csv"
STUDY_FILE = "study.db"
_TYPES = ("float", "int", "categorical")
_SCALES = ("n_timesteps",)


class TuningError(ValueError):
    """A user error of the tuning set-up (search space, storage, study): its message names the argument."""


# ---------------------------------------------------------------------------------------- search space
def _check_distribution(where: str, spec: Any) -> dict[str, Any]:
    """Check one search-space entry and return it with its defaults filled in.

    :param where: ``FILE: key ALGO.NAME``, for the messages
    :param spec: the entry read from the YAML file
    :raises TuningError: an entry Optuna could not sample
    """
    if not isinstance(spec, dict):
        raise TuningError(f"{where}: expected a mapping with a type ({', '.join(_TYPES)}), got {short_repr(spec)}")
    kind = spec.get("type")
    if kind not in _TYPES:
        raise TuningError(f"{where}: type must be one of {', '.join(_TYPES)}, got {short_repr(kind)}")
    allowed = {"type", "choices"} if kind == "categorical" else {"type", "low", "high", "log", "step", "scale"}
    unknown = sorted(set(spec) - allowed, key=str)
    if unknown:
        raise TuningError(f"{where}: unknown field(s) {shorten(', '.join(map(str, unknown)))} for type {kind}")
    if kind == "categorical":
        choices = spec.get("choices")
        if not isinstance(choices, list) or not choices:
            raise TuningError(f"{where}: choices must be a non-empty list")
        if not all(c is None or isinstance(c, (bool, int, float, str)) for c in choices):
            raise TuningError(f"{where}: choices must be scalars (Optuna stores None, bool, int, float, str)")
        return dict(spec)
    return _check_range(where, kind, {"log": False, "step": None, "scale": None, **spec})


def _check_range(where: str, kind: str, out: dict[str, Any]) -> dict[str, Any]:
    """The checks of an int or float entry of :func:`_check_distribution` (defaults filled in)."""
    for bound in ("low", "high"):
        value = out.get(bound)
        if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
            raise TuningError(f"{where}: {bound} must be a finite number, got {short_repr(value)}")
    if not out["low"] <= out["high"]:
        raise TuningError(f"{where}: low {out['low']} is above high {out['high']}")
    if not isinstance(out["log"], bool):
        raise TuningError(f"{where}: log must be true or false, got {short_repr(out['log'])}")
    if out["log"] and out["low"] <= 0:
        raise TuningError(f"{where}: a log-scale range needs low > 0, got {out['low']}")
    if out["log"] and out["step"] is not None:
        raise TuningError(f"{where}: step and log cannot be combined (Optuna refuses it)")
    if out["step"] is not None and (isinstance(out["step"], bool) or not isinstance(out["step"], (int, float))
                                    or not out["step"] > 0):
        raise TuningError(f"{where}: step must be a number > 0, got {short_repr(out['step'])}")
    if out["scale"] is not None and out["scale"] not in _SCALES:
        raise TuningError(f"{where}: scale must be {' or '.join(_SCALES)}, got {short_repr(out['scale'])}")
    if kind == "int" and out["scale"] is None and not all(float(out[b]).is_integer() for b in ("low", "high")):
        raise TuningError(f"{where}: an int range needs integer bounds (or scale: n_timesteps)")
    return out


def load_search_space(algo: str, path: str | None = None) -> dict[str, dict[str, Any]]:
    """The search space of ``algo``: a mapping of constructor argument to a checked distribution.

    :param algo: ``cbear``, ``bear`` or ``hybrid``
    :param path: a YAML file of the layout of :data:`SEARCH_SPACES_PATH`; None for that packaged file
    :raises FileNotFoundError: no such file
    :raises TuningError: not YAML, not that layout, no entry for ``algo``, or an entry Optuna cannot sample
    """
    path = path or SEARCH_SPACES_PATH
    data = read_yaml(path, f"--search-space: file not found: {path}", TuningError)
    if not isinstance(data, dict):
        raise TuningError(f"{path}: expected a mapping with keys cbear, bear, hybrid")
    space = data.get(algo)
    if not isinstance(space, dict) or not space:
        raise TuningError(f"{path}: no search space for {algo} (a non-empty mapping under the key {algo})")
    return {str(name): _check_distribution(f"{path}: key {algo}.{shorten(str(name))}", spec) for name, spec in space.items()}


def _range(spec: dict[str, Any], n_timesteps: int) -> tuple[Any, Any]:
    """The bounds an int or float entry is sampled between (``scale: n_timesteps`` applied, int bounds rounded
    inwards)."""
    low, high = spec["low"], spec["high"]
    if spec["scale"] == "n_timesteps":
        low, high = low * n_timesteps, high * n_timesteps
    if spec["type"] == "int":
        low, high = int(math.ceil(low)), int(math.floor(high))
        return low, max(low, high)
    return float(low), float(high)


def suggest(trial: optuna.Trial, space: dict[str, dict[str, Any]], n_timesteps: int) -> dict[str, Any]:
    """Sample one value of each entry of ``space`` (checked by :func:`load_search_space`).

    :param trial: the Optuna trial
    :param space: the search space
    :param n_timesteps: the trial's gradient steps, the unit of ``scale: n_timesteps`` bounds
    :return: the sampled constructor arguments
    """
    params: dict[str, Any] = {}
    for name, spec in space.items():
        kind = spec["type"]
        if kind == "categorical":
            params[name] = trial.suggest_categorical(name, spec["choices"])
            continue
        low, high = _range(spec, n_timesteps)
        if kind == "int":
            step = int(spec["step"]) if spec["step"] else 1
            params[name] = trial.suggest_int(name, low, high, step=max(1, step), log=spec["log"])
        else:
            params[name] = trial.suggest_float(name, low, high, step=spec["step"], log=spec["log"])
    return params


def check_space_values(space: dict[str, dict[str, Any]], algo_cls: type, algo: str, path: str,
                       n_timesteps: int) -> None:
    """Refuse a search space that can sample a value the constructor refuses, before any trial: each range's bounds
    and each categorical choice go through the constructor's rule (``argument_checks()``; its ranges are intervals,
    so a range whose two bounds pass samples only values that pass). Otherwise the first trial to draw
    ``gamma: 1.03`` from ``{low: 0.5, high: 1.5}`` would end the study.

    :param space: from :func:`load_search_space`
    :param algo_cls: the algorithm class
    :param algo: its section name, for the messages
    :param path: the search-space file, for the messages
    :param n_timesteps: the trial budget (``scale: n_timesteps`` bounds)
    :raises TuningError: naming the file, the key, the bound or choice and the constructor's rule
    """
    checks = algo_cls.argument_checks()
    for name, spec in space.items():
        check = checks.get(name)
        if check is None:
            continue
        if spec["type"] == "categorical":
            values = [("choice", choice) for choice in spec["choices"]]
        else:
            values = list(zip(("low", "high"), _range(spec, n_timesteps), strict=True))
        for what, value in values:
            try:
                check(algo_cls.__name__, name, value)
            except (TypeError, ValueError) as e:
                message = str(e).strip().splitlines()[0]
                raise TuningError(f"{path}: key {algo}.{shorten(name)}: {what} {short_repr(value)} is refused: "
                                  f"{message}") from None


# ------------------------------------------------------------------------------ sampler, pruner, storage
def make_sampler(name: str, seed: int | None = None, n_startup_trials: int = 5) -> optuna.samplers.BaseSampler:
    """``tpe`` (multivariate, as rl-zoo) or ``random``.

    :param name: the ``--sampler`` value
    :param seed: the sampler's seed; None (the CLI's choice) lets workers sharing a study draw different points
    :param n_startup_trials: TPE's random trials before it models the results
    :raises TuningError: an unknown name
    """
    if name == "tpe":
        return optuna.samplers.TPESampler(n_startup_trials=n_startup_trials, seed=seed, multivariate=True)
    if name == "random":
        return optuna.samplers.RandomSampler(seed=seed)
    raise TuningError(f"--sampler: expected one of {', '.join(SAMPLERS)}, got {name!r}")


def make_pruner(name: str, n_startup_trials: int = 5, n_warmup_steps: int = 0) -> optuna.pruners.BasePruner:
    """``median`` (rl-zoo's: no pruning in the first ``n_startup_trials`` trials nor before ``n_warmup_steps``
    gradient steps) or ``none``.

    :raises TuningError: an unknown name
    """
    if name == "median":
        return optuna.pruners.MedianPruner(n_startup_trials=n_startup_trials, n_warmup_steps=n_warmup_steps)
    if name == "none":
        return optuna.pruners.NopPruner()
    raise TuningError(f"--pruner: expected one of {', '.join(PRUNERS)}, got {name!r}")


# user:password@ in anything that looks like a URL (scheme://...), for text SQLAlchemy cannot parse
_CREDENTIALS = re.compile(r"(://[^:/@\s]*):[^@\s]*@")


def shown_url(url: str) -> str:
    """``url`` with its password masked (``postgresql://user:***@host/db``), for messages and files; a text SQLAlchemy
    cannot parse as a URL is masked the same way wherever it looks like one."""
    try:
        from sqlalchemy.engine import make_url

        return make_url(url).render_as_string(hide_password=True)
    except Exception:  # not a URL SQLAlchemy reads
        return _CREDENTIALS.sub(r"\1:***@", url)


def without_password(text: str, url: str) -> str:
    """``text`` (a driver's error message, say) with the password of ``url`` masked wherever it appears, as typed or
    URL-encoded: a storage URL's password never reaches an output or a file the package writes.

    :param text: the text to show
    :param url: the ``--storage`` URL
    """
    from urllib.parse import quote, quote_plus

    from sqlalchemy.engine import make_url

    try:
        password = make_url(url).password
    except Exception:  # not a URL SQLAlchemy reads: mask what looks like credentials
        return _CREDENTIALS.sub(r"\1:***@", text)
    if password:
        for form in sorted({str(password), quote(str(password), safe=""), quote_plus(str(password))}, key=len,
                           reverse=True):
            text = text.replace(form, "***")
    return text


_DEFAULT_DRIVERS = {"postgresql": "psycopg", "mysql": "MySQLdb"}  # what a URL without "+driver" loads
_DRIVER_HINTS = {"psycopg2": "pip install 'sb3-cbear[tune-postgres]'", "psycopg": "pip install 'sb3-cbear[tune-postgres]'",
                 "pymysql": "pip install pymysql", "MySQLdb": "pip install mysqlclient"}


def check_storage_url(url: str) -> None:
    """Refuse what is not a database URL SQLAlchemy can use, before anything is made.

    :raises TuningError: naming ``--storage``
    """
    from sqlalchemy.engine import make_url
    from sqlalchemy.exc import ArgumentError, NoSuchModuleError

    try:
        parsed = make_url(url)
    except (ArgumentError, ValueError):
        raise TuningError(f"--storage {shown_url(url)}: not a database URL (expected e.g. sqlite:///study.db or "
                          "postgresql://user:password@host:5432/db)") from None
    try:
        dialect = parsed.get_dialect()
    except NoSuchModuleError:
        backend = parsed.get_backend_name()
        if importlib.util.find_spec(f"sqlalchemy.dialects.{backend}") is not None:
            # A database SQLAlchemy knows whose driver is missing: SQLAlchemy 2.1 imports the default driver (psycopg
            # for postgresql://) when it loads the dialect, and reports a missing one as an unknown plugin.
            name = parsed.drivername.partition("+")[2] or _DEFAULT_DRIVERS.get(backend, backend)
            hint = _DRIVER_HINTS.get(name, f"pip install {name}")
            raise TuningError(f"--storage {shown_url(url)}: the database driver {name} is not installed ({hint})") from None
        raise TuningError(f"--storage {shown_url(url)}: unknown database {parsed.drivername!r} (expected sqlite, "
                          "postgresql, mysql, ... as SQLAlchemy names them)") from None
    try:  # the driver (psycopg2 for postgresql://, pymysql for mysql+pymysql://), before anything is made
        dialect.import_dbapi()
    except ImportError as e:
        name = getattr(e, "name", None) or str(e)
        hint = _DRIVER_HINTS.get(str(name), f"pip install {name}")
        raise TuningError(f"--storage {shown_url(url)}: the database driver {name} is not installed ({hint})") from None
    if parsed.get_backend_name() == "sqlite":
        _check_sqlite_file(url, parsed.database)


def _has_credentials(url: str) -> bool:
    """Whether ``url`` names a user, a password or a host."""
    from sqlalchemy.engine import make_url

    parsed = make_url(url)
    return bool(parsed.username or parsed.password or parsed.host)


_SQLITE_HEADER = b"SQLite format 3\x00"  # the first 16 bytes of every SQLite database file


def _check_sqlite_file(url: str, database: str | None) -> None:
    """An SQLite ``--storage`` must be a file that is a database, or none yet (an empty file becomes one).

    :param url: the ``--storage`` URL, for the messages
    :param database: its database part (None, ``""`` or ``:memory:`` for an in-memory database)
    :raises TuningError: an in-memory database (lost when the worker exits, and no other worker can join it: the
        heartbeat thread's own connection would not even see its tables), a missing folder, or a file that is not an
        SQLite database (an HDF5 dataset, say), before anything is made
    """
    if _has_credentials(url):
        raise TuningError(f"--storage {shown_url(url)}: an SQLite URL takes no user, password or host (SQLite has "
                          "none); give sqlite:///relative/path.db or sqlite:////absolute/path.db")
    if database in (None, "", ":memory:") or str(database).startswith("file::memory:"):
        raise TuningError(f"--storage {shown_url(url)}: an in-memory database is lost when this worker exits and no other "
                          "worker can join it; give a file, e.g. sqlite:///study.db")
    folder = os.path.dirname(os.path.abspath(database))
    if not os.path.isdir(folder):
        raise TuningError(f"--storage {shown_url(url)}: folder {folder} does not exist")
    if os.path.isdir(database):
        raise TuningError(f"--storage {shown_url(url)}: {database} is a folder; give a database file, e.g. sqlite:///"
                          f"{os.path.join(database, STUDY_FILE)}")
    try:
        with open(database, "rb") as f:
            head = f.read(len(_SQLITE_HEADER))
    except FileNotFoundError:
        return  # made by the first worker
    except OSError as e:
        raise TuningError(f"--storage {shown_url(url)}: cannot read {database} ({e.strerror or e})") from None
    if head and head != _SQLITE_HEADER:
        raise TuningError(f"--storage {shown_url(url)}: {database} is not an SQLite database (it is left as it is); "
                          "give a new file or a study database")


def _detail(error: Exception, url: str) -> str:
    """The first line of a database error's driver message (SQLAlchemy's own adds the statement and a link), without
    the storage's password (a driver may echo its connection arguments)."""
    orig = getattr(error, "orig", None)
    text = str(orig if orig is not None else error).strip()
    return without_password(text.splitlines()[0], url) if text else type(error).__name__


#: seconds a database server (any ``--storage`` but SQLite) may take to accept a worker's connection; one that accepts
#: the TCP connection and never answers would otherwise block the worker for ever
CONNECT_TIMEOUT_S = 10
#: seconds the opening of such a storage may take once connected (Optuna creates or checks its tables)
OPEN_TIMEOUT_S = 60
# the connect-timeout argument of each SQLAlchemy driver (``make_url(url).get_dialect().driver``) that has one: the
# driver then ends its own attempt, and a reconnect later in the run (the heartbeat's, after a server restart) is
# bounded too
_CONNECT_TIMEOUT_ARGUMENTS = {
    "psycopg": "connect_timeout", "psycopg2": "connect_timeout", "pg8000": "timeout",  # PostgreSQL
    "pymysql": "connect_timeout", "mysqldb": "connect_timeout", "mysqlconnector": "connection_timeout",  # MySQL
    "mariadbconnector": "connect_timeout",
    "pyodbc": "timeout", "pymssql": "login_timeout",  # SQL Server
    "oracledb": "tcp_connect_timeout", "cx_oracle": "tcp_connect_timeout",  # Oracle
}
# another driver of these databases: libpq's and MySQL's own name of the setting, which their drivers pass on
_CONNECT_TIMEOUT_BY_DATABASE = {"postgresql": "connect_timeout", "mysql": "connect_timeout", "mariadb": "connect_timeout"}


def storage_engine_kwargs(url: str) -> dict[str, Any]:
    """The SQLAlchemy engine arguments of a storage: SQLite waits up to 60 s for a lock (two processes write one
    file); a database server gets :data:`CONNECT_TIMEOUT_S` through its driver's connect-timeout argument.

    :param url: a URL :func:`check_storage_url` accepted
    """
    from sqlalchemy.engine import make_url

    parsed = make_url(url)
    if parsed.get_backend_name() == "sqlite":
        return {"connect_args": {"timeout": 60}}
    argument = (_CONNECT_TIMEOUT_ARGUMENTS.get(parsed.get_dialect().driver)
                or _CONNECT_TIMEOUT_BY_DATABASE.get(parsed.get_backend_name()))
    return {"connect_args": {argument: CONNECT_TIMEOUT_S}} if argument else {}


def run_within(seconds: float, task: Callable[[], Any], url: str, what: str) -> Any:
    """``task()``, given up after ``seconds`` with a :class:`TuningError` naming ``--storage``: it runs in a daemon
    thread, which a server that never answers leaves blocked until the process exits (a driver's own timeout, where
    it has one, ends it sooner).

    :param what: what the server did not do in time, for the message ("accept the connection")
    """
    import threading

    outcome: dict[str, Any] = {}

    def run() -> None:
        try:
            outcome["value"] = task()
        except BaseException as e:  # noqa: BLE001 - handed to the caller's thread
            outcome["error"] = e

    thread = threading.Thread(target=run, name="storage", daemon=True)
    thread.start()
    thread.join(seconds)
    if thread.is_alive():
        raise TuningError(f"--storage {shown_url(url)}: the database did not {what} within {seconds:g} s")
    if "error" in outcome:
        raise outcome["error"]
    return outcome["value"]


def _connect_once(url: str, engine_kwargs: dict[str, Any]) -> None:
    """Open and close one connection to ``url``: whether the server answers at all (any dialect, any driver)."""
    from sqlalchemy import create_engine

    engine = create_engine(url, **engine_kwargs)
    try:
        with engine.connect():
            pass
    finally:
        engine.dispose()


def _rdb_storage(url: str, kwargs: dict[str, Any]) -> optuna.storages.RDBStorage:
    with warnings.catch_warnings():  # the heartbeat is "experimental" in Optuna 4 and 5
        warnings.simplefilter("ignore", optuna.exceptions.ExperimentalWarning)
        return optuna.storages.RDBStorage(url, **kwargs)


def open_storage(url: str, kwargs: dict[str, Any]) -> optuna.storages.RDBStorage:
    """``RDBStorage(url, **kwargs)``; for a database server, only once it has accepted a connection within
    :data:`CONNECT_TIMEOUT_S` (whatever its driver's own timeouts: PyMySQL's bounds the TCP connect, not the server's
    greeting), and given up after :data:`OPEN_TIMEOUT_S` more.

    :raises TuningError: the server did not answer in time
    """
    from sqlalchemy.engine import make_url

    if make_url(url).get_backend_name() == "sqlite":
        return _rdb_storage(url, kwargs)
    run_within(CONNECT_TIMEOUT_S + 1, lambda: _connect_once(url, kwargs.get("engine_kwargs", {})), url,
               "accept the connection")
    return run_within(OPEN_TIMEOUT_S, lambda: _rdb_storage(url, kwargs), url, "open the study's tables")


def make_storage(url: str, retries: int = 5) -> optuna.storages.RDBStorage:
    """An Optuna RDB storage on ``url``; a missing driver or a database that cannot be reached is a
    :class:`TuningError` naming ``--storage``. Workers starting together may race to create the tables: an
    integrity error (the other's tables appeared), or with SQLite an operational error (locked), is retried a few times.

    A database server must accept the connection within :data:`CONNECT_TIMEOUT_S` seconds (:func:`open_storage`) and
    the storage must be open within :data:`OPEN_TIMEOUT_S` more; SQLite waits
    up to 60 s for a lock (two processes write one file). Every storage gets a heartbeat, so that a trial of a worker
    that died (killed, a machine lost) is marked failed by the next worker's next trial instead of staying "running"
    for ever.
    """
    from sqlalchemy.engine import make_url
    from sqlalchemy.exc import ArgumentError, DatabaseError, IntegrityError, OperationalError

    check_storage_url(url)
    sqlite = make_url(url).get_backend_name() == "sqlite"
    kwargs: dict[str, Any] = {"heartbeat_interval": 60, "grace_period": 180, "engine_kwargs": storage_engine_kwargs(url)}
    for attempt in range(retries):
        try:
            return open_storage(url, kwargs)
        except IntegrityError:  # two workers creating the tables at once: one wins, the other retries and finds them
            if attempt == retries - 1:
                raise
            time.sleep(0.5 + attempt)
        except OperationalError as e:
            if attempt == retries - 1 or not sqlite:
                raise TuningError(f"--storage {shown_url(url)}: cannot open the database ({_detail(e, url)})") from None
            time.sleep(0.5 + attempt)
        except DatabaseError as e:  # not a database of Optuna's (a file of another kind): never retried
            raise TuningError(f"--storage {shown_url(url)}: cannot use the database ({_detail(e, url)})") from None
        except ArgumentError as e:  # a URL its dialect refuses (SQLAlchemy's message masks the password)
            raise TuningError(f"--storage {shown_url(url)}: {without_password(str(e).splitlines()[0], url)}") from None
    raise AssertionError("unreachable")


# ------------------------------------------------------------------------------------------- a trial
class StopRequest:
    """Set by the command's signal handler (Ctrl-C, SIGTERM): every running trial stops at its next gradient step and is
    marked failed, with the signal in its ``stopped`` user attribute. The signal's ``KeyboardInterrupt`` reaches only
    the main thread; the trials that ``--n-jobs`` runs in other threads would otherwise train to the end while the
    worker waits for them."""

    def __init__(self) -> None:
        self._event = threading.Event()
        self.signal_name: str | None = None

    def set(self, signum: int) -> None:
        """Ask every trial to stop. :param signum: the signal received"""
        import signal

        try:
            self.signal_name = signal.Signals(signum).name
        except ValueError:
            self.signal_name = f"signal {signum}"
        self._event.set()

    def is_set(self) -> bool:
        return self._event.is_set()


@dataclass
class TuningConfig:
    """What every trial of one worker shares.

    :param algo: ``cbear``, ``bear`` or ``hybrid``
    :param algo_cls: its class
    :param env_id: the evaluation env
    :param dataset: the loaded dataset (shared by the trials, read only)
    :param make_env: ``make_env(env_id, seed)`` -> a monitored env
    :param base_hyperparams: the env file's hyperparameters with ``-params`` applied; the sampled values replace them
    :param search_space: from :func:`load_search_space`
    :param search_space_path: the file it came from, for the messages
    :param n_timesteps: gradient steps per trial
    :param eval_freq: evaluate (and report to the pruner) every K gradient steps; 0: only at the end
    :param eval_episodes: episodes per evaluation
    :param seed: seed of every trial's model (the trials differ in their hyperparameters only) and of its env
    :param model_kwargs: constructor settings that are not hyperparameters (device)
    :param stop: set when the worker is told to stop (see :class:`StopRequest`)
    """

    algo: str
    algo_cls: type
    env_id: str
    dataset: Any
    make_env: Callable[[str, int], Any]
    base_hyperparams: dict[str, Any]
    search_space: dict[str, dict[str, Any]]
    search_space_path: str
    n_timesteps: int
    eval_freq: int
    eval_episodes: int
    seed: int = 0
    model_kwargs: dict[str, Any] = field(default_factory=dict)
    stop: StopRequest = field(default_factory=StopRequest)


class TrialEvalCallback(BaseCallback):
    """Evaluate every ``eval_freq`` gradient steps, report the mean return to the trial and stop training when
    the pruner says so (rl-zoo's ``TrialEvalCallback``, with the package's offline evaluation)."""

    def __init__(self, trial: optuna.Trial, eval_env: Any, eval_freq: int, n_eval_episodes: int,
                 stop: StopRequest | None = None):
        super().__init__()
        self.stop = stop
        self.trial = trial
        self.eval_env = eval_env
        self.eval_freq = eval_freq
        self.n_eval_episodes = n_eval_episodes
        self.evaluations: list[tuple[int, float]] = []
        self.is_pruned = False

    def evaluate(self) -> float:
        """Evaluate the model now, report the mean return at the current gradient step and return it."""
        from sb3_cbear.common.evaluation import evaluate_policy

        mean, _ = evaluate_policy(self.model, self.eval_env, n_eval_episodes=self.n_eval_episodes, deterministic=True)
        step = int(self.model.num_timesteps)
        self.evaluations.append((step, float(mean)))
        self.trial.report(float(mean), step)
        return float(mean)

    def _on_step(self) -> bool:
        if self.stop is not None and self.stop.is_set():  # a trial of another thread than the signal's
            raise KeyboardInterrupt
        if self.eval_freq > 0 and self.n_calls % self.eval_freq == 0:
            self.evaluate()
            if self.trial.should_prune():
                self.is_pruned = True
                return False  # stops learn()
        return True


def _sampled_error(config: TuningConfig, sampled: dict[str, Any], exc: Exception) -> TuningError | None:
    """A constructor's refusal of a sampled value, as a user error naming the search-space key (else None)."""
    import re

    message = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
    key = next((k for k in sampled if re.search(rf"\b{re.escape(k)}\b", message)), None)
    if key is None:
        return None
    return TuningError(f"{config.search_space_path}: key {config.algo}.{key}: sampled {short_repr(sampled[key])}: {message}")


def objective(trial: optuna.Trial, config: TuningConfig) -> float:
    """Train one trial and return its mean evaluation return at the end.

    :raises optuna.TrialPruned: the pruner stopped it, or its training diverged
    :raises TuningError: the constructor refused a sampled value (the search space is wrong)
    :raises KeyboardInterrupt: the worker was told to stop (:class:`StopRequest`); the trial's ``stopped`` attribute
        names the signal
    """
    try:
        return _run_trial(trial, config)
    except KeyboardInterrupt:  # Optuna marks the trial failed; say why
        trial.set_user_attr("stopped", config.stop.signal_name or "SIGINT")
        raise


def _run_trial(trial: optuna.Trial, config: TuningConfig) -> float:
    """:func:`objective`'s work: sample, build, train, evaluate."""
    from sb3_cbear.common.offline_algorithm import DivergenceError

    if config.stop.is_set():  # started as the worker was told to stop
        raise KeyboardInterrupt
    sampled = suggest(trial, config.search_space, config.n_timesteps)
    hyperparams = {**config.base_hyperparams, **sampled}
    trial.set_user_attr("hyperparams", plain(hyperparams))
    trial.set_user_attr("worker", f"{socket.gethostname()}:{os.getpid()}")
    env = config.make_env(config.env_id, config.seed)
    eval_env = config.make_env(config.env_id, config.seed + 1000)
    try:
        try:
            kwargs = {**hyperparams, "verbose": 0, **config.model_kwargs}
            model = config.algo_cls("MlpPolicy", env, dataset=config.dataset, seed=config.seed, **kwargs)
        except (TypeError, ValueError) as e:
            error = _sampled_error(config, sampled, e)
            if error is not None:
                raise error from e
            raise
        model.set_logger(Logger(folder=None, output_formats=[]))  # no log folder per trial
        callback = TrialEvalCallback(trial, eval_env, config.eval_freq, config.eval_episodes, config.stop)
        try:
            model.learn(total_timesteps=config.n_timesteps, callback=callback, progress_bar=False)
        except DivergenceError as e:
            trial.set_user_attr("diverged", str(e).splitlines()[0] if str(e) else "diverged")
            raise optuna.TrialPruned(f"training diverged: {e}") from e
        trial.set_user_attr("evaluations", callback.evaluations)
        if callback.is_pruned:
            raise optuna.TrialPruned()
        if not callback.evaluations or callback.evaluations[-1][0] != int(model.num_timesteps):
            callback.evaluate()
            trial.set_user_attr("evaluations", callback.evaluations)
        return callback.evaluations[-1][1]
    finally:
        env.close()
        eval_env.close()


def plain(value: Any) -> Any:
    """A JSON/YAML-safe copy (tuples as lists, numpy scalars as Python numbers)."""
    if isinstance(value, dict):
        return {str(k): plain(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [plain(v) for v in value]
    if hasattr(value, "item") and callable(value.item):
        try:
            return value.item()
        except (TypeError, ValueError):
            return value
    return value


# ------------------------------------------------------------------------------------------- a study
class _InterruptWithoutTraceback(logging.Filter):
    """Optuna logs a trial stopped by Ctrl-C (or SIGTERM) as failed, with the KeyboardInterrupt's traceback, and so a
    trial that ended the study on the user's error (a :class:`TuningError`, which the CLI reports as one line): keep
    the line, drop the traceback (neither is an error of the package)."""

    def filter(self, record: logging.LogRecord) -> bool:
        if record.exc_info and record.exc_info[0] is not None and issubclass(record.exc_info[0],
                                                                             (KeyboardInterrupt, TuningError)):
            record.exc_info, record.exc_text = None, None
        return True


def quiet_interrupts() -> None:
    """Install :class:`_InterruptWithoutTraceback` on Optuna's handlers (once)."""
    for handler in logging.getLogger("optuna").handlers:
        if not any(isinstance(f, _InterruptWithoutTraceback) for f in handler.filters):
            handler.addFilter(_InterruptWithoutTraceback())


#: the study attributes a worker must share with the study it joins, with the option that sets each (for messages)
STUDY_SETTINGS = {
    "algo": "--algo",
    "env_id": "--env",
    "n_timesteps": "-n",
    "eval_episodes": "--eval-episodes",
    "dataset_sha256": "--dataset",
    "hyperparams": "the hyperparameters (file and -params)",
}


def dataset_fingerprint(dataset: Any) -> str:
    """A SHA-256 of a dataset's arrays (shapes, dtypes and bytes), so that workers on machines where the file has
    another path still compare as the same data, and a study refuses a worker given other data.

    :param dataset: an :class:`~sb3_cbear.data.OfflineDataset`
    """
    import hashlib

    import numpy as np

    digest = hashlib.sha256()
    for key, array in sorted(dataset.arrays().items()):
        array = np.ascontiguousarray(array)
        digest.update(f"{key}:{array.shape}:{array.dtype};".encode())
        digest.update(memoryview(array).cast("B"))
    return digest.hexdigest()


def _setting_difference(key: str, recorded: Any, value: Any) -> str:
    """How the study's setting ``key`` and this worker's differ, naming the option (and, for the hyperparameters,
    the first key that differs)."""
    option = STUDY_SETTINGS.get(key, key)
    if key == "hyperparams" and isinstance(recorded, dict) and isinstance(value, dict):
        name = next(k for k in sorted({*recorded, *value}) if recorded.get(k, "unset") != value.get(k, "unset"))
        return (f"{option}: {shorten(name)} is {short_repr(recorded.get(name, 'unset'))} in the study, "
                f"{short_repr(value.get(name, 'unset'))} in this run")
    if key == "dataset_sha256":
        return f"{option}: the study's trials ran on other data (SHA-256 {str(recorded)[:12]}..., this run's {value[:12]}...)"
    return f"{key} ({option}) {short_repr(recorded)} in the study, {short_repr(value)} in this run"


def open_study(storage: optuna.storages.RDBStorage, study_name: str, sampler: optuna.samplers.BaseSampler,
               pruner: optuna.pruners.BasePruner, attrs: dict[str, Any], notes: dict[str, Any] | None = None
               ) -> optuna.Study:
    """Create the study, or load it when another worker made it already. ``attrs`` (algorithm, env, budget,
    evaluation episodes, the dataset's fingerprint, the hyperparameters under the search space: the settings of
    :data:`STUDY_SETTINGS`) are recorded on a new study and compared with those of a loaded one: a worker cannot add
    its trials to a study whose trials ran with other settings (their returns do not compare). ``notes`` (the
    dataset's path: it differs from machine to machine) are recorded by the first worker and not compared.

    :raises TuningError: naming ``--study-name`` and the setting that differs
    """
    study = optuna.create_study(storage=storage, study_name=study_name, sampler=sampler, pruner=pruner,
                                direction="maximize", load_if_exists=True)
    recorded = study.user_attrs
    for key, value in attrs.items():
        # a study made before a setting was recorded gets it from its first worker that records it
        if key in recorded and recorded[key] != value:
            raise TuningError(f"--study-name {study_name}: the study in this storage has "
                              f"{_setting_difference(key, recorded[key], value)}; use another --study-name")
    for key, value in {**(notes or {}), **attrs}.items():
        if key not in recorded:
            study.set_user_attr(key, value)
    return study


def best_trial(study: optuna.Study) -> optuna.trial.FrozenTrial | None:
    """The best completed trial, or None when none has completed."""
    done = [t for t in study.get_trials(deepcopy=False, states=(optuna.trial.TrialState.COMPLETE,))]
    return max(done, key=lambda t: t.value) if done else None


def best_hyperparams_text(study: optuna.Study, trial: optuna.trial.FrozenTrial, algo: str, storage_url: str,
                          n_timesteps: int) -> str:
    """The best trial's full hyperparameters as a YAML file that ``sb3-cbear train --hyperparams FILE`` reads
    (one key, ``algo``: the base hyperparameters with the sampled values), with a comment saying where it came
    from."""
    hyperparams = trial.user_attrs.get("hyperparams") or dict(trial.params)
    header = (
        f"# best trial of Optuna study {study.study_name!r} ({shown_url(storage_url)}): trial {trial.number}, "
        f"mean evaluation return {trial.value:.6g} after {n_timesteps} gradient steps\n"
        f"# sampled: {', '.join(f'{k}={v:.6g}' if isinstance(v, float) else f'{k}={v}' for k, v in trial.params.items())}\n"
        f"# train with it: sb3-cbear train --algo {algo} --env {study.user_attrs.get('env_id', 'ENV')} --dataset "
        f"{study.user_attrs.get('dataset', 'DATASET')} -n {n_timesteps} --hyperparams {BEST_FILE}\n"
    )
    return header + yaml.safe_dump({algo: plain(hyperparams)}, sort_keys=False, default_flow_style=False)


def write_atomic(path: str, text: str) -> None:
    """Write ``text`` to ``path`` through a temporary file and a rename (:func:`sb3_cbear.fileio.atomic_write_text`):
    workers sharing a folder, a crash or a second Ctrl-C never leave a half-written file."""
    atomic_write_text(path, text)


def write_trials_csv(study: optuna.Study, path: str) -> None:
    """The study's trials as a CSV table (Optuna's ``trials_dataframe``), written atomically."""
    frame = study.trials_dataframe(attrs=("number", "value", "state", "params", "user_attrs", "datetime_start",
                                          "datetime_complete"))
    write_atomic(path, frame.to_csv(index=False))
