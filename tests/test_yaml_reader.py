"""The one YAML reader (``sb3_cbear/yaml_reader.py``) of hyperparameter files, search-space files and ``-params``.

What a hostile user found in ``yaml.safe_load`` and what each test holds: a repeated key is refused (not the last
one kept); an alias bomb is refused before anything expands it, at once and in little memory; a file over 1 MiB and
a ``-params`` value over 10000 characters are refused; scalars follow YAML 1.2's core schema (``1e-5`` a float in a
file, ``1:30`` and ``yes`` strings on the command line); an error message shows at most 200 characters of a value.
On the command line each refusal is one line on stderr, exit code 2, and no run folder.
"""

from __future__ import annotations

import glob
import os
import subprocess
import sys
import time
import tracemalloc

import pytest

from sb3_cbear.cli.arguments import CLIError
from sb3_cbear.cli.params import parse_params
from sb3_cbear.hyperparams import HYPERPARAMS_DIR, read_hyperparams_file
from tests.cli_helpers import one_line, run_main, write_tiny_pendulum

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
TINY = ["--steps", "4", "--eval-freq", "0", "--eval-episodes", "1", "--no-progress-bar", "--verbose", "0"]
SHOWN = 200  # the most characters of a value a message shows


@pytest.fixture(scope="module")
def data_file(tmp_path_factory) -> str:
    return write_tiny_pendulum(tmp_path_factory.mktemp("yaml") / "pendulum.hdf5")


def _bomb(levels: int = 9, width: int = 9) -> str:
    """A one-line billion-laughs value: ``width ** levels`` strings from 8 * 9 = 72 aliases (under the alias cap,
    so the expanded-size cap is what refuses it)."""
    parts = ["&l0 [" + ", ".join(["lol"] * width) + "]"]
    parts += [f"&l{i} [" + ", ".join([f"*l{i - 1}"] * width) + "]" for i in range(1, levels)]
    return "[" + ", ".join(parts) + "]"


def _bomb_file(path, algo: str = "cbear", key: str = "batch_size") -> str:
    """A YAML file whose ``algo.key`` is a billion-laughs list (the anchors at the top level)."""
    lines = ["l0: &l0 [" + ", ".join(["lol"] * 9) + "]"]
    lines += [f"l{i}: &l{i} [" + ", ".join([f"*l{i - 1}"] * 9) + "]" for i in range(1, 9)]
    path.write_text("\n".join(lines) + f"\n{algo}:\n  {key}: *l8\n")
    return str(path)


def _train(data_file: str, out, *extra: str) -> list[str]:
    return ["train", "--dataset", data_file, "--out", str(out), *TINY, *extra]


def _optimize(data_file: str, out, *extra: str) -> list[str]:
    return ["train", "--optimize", "--dataset", data_file, "-n", "4", "--eval-freq", "0", "--eval-episodes", "1",
            "--verbose", "0", "--no-progress-bar", "--out", str(out), *extra]


# ------------------------------------------------------------------------------ every packaged file
def test_every_packaged_yaml_reads_strictly():
    """A packaged file must pass the strict reader (halfcheetah.yml once held two ``bear:`` blocks, one shadowed),
    and through it each reader of the package: the env files as hyperparameters, search_spaces.yml as search spaces."""
    from sb3_cbear import ALGORITHMS, tuning
    from sb3_cbear.hyperparams import NOT_ENV_FILES
    from sb3_cbear.yaml_reader import read_yaml_file

    paths = sorted(glob.glob(os.path.join(HYPERPARAMS_DIR, "*.yml")))
    assert len(paths) >= 6, paths
    for path in paths:
        assert isinstance(read_yaml_file(path), dict), path
    env_files = [p for p in paths if os.path.basename(p) not in NOT_ENV_FILES]
    blocks = [block for path in env_files for block in read_hyperparams_file(path).values()]
    learning_rates = [block["learning_rate"] for block in blocks if "learning_rate" in block]
    assert learning_rates and all(isinstance(v, float) for v in learning_rates)  # 1.0e-3 stays a float
    for algo in ALGORITHMS:
        assert tuning.load_search_space(algo)


# ------------------------------------------------------------------------------ repeated keys
REPEATED = {
    "top": ("bear:\n  batch_size: 16\ncbear:\n  batch_size: 16\nbear:\n  batch_size: 32\n", "'bear'", 5, 1),
    "nested": ("cbear:\n  batch_size: 16\n  tau: 0.5\n  batch_size: 32\n", "'batch_size'", 4, 2),
    "in a flow mapping": ("cbear:\n  policy_kwargs: {net_arch: [16], net_arch: [32]}\n", "'net_arch'", 2, 2),
}


@pytest.mark.parametrize("case", sorted(REPEATED))
def test_repeated_key_names_key_file_and_lines(case, tmp_path):
    text, key, line, first = REPEATED[case]
    path = tmp_path / "hp.yml"
    path.write_text(text)
    with pytest.raises(ValueError) as info:
        read_hyperparams_file(str(path))
    message = str(info.value)
    assert message.startswith(f"{path}: line {line}, ") and "\n" not in message, message
    assert f"key {key} is given twice (first at line {first})" in message, message


def test_merge_key_override_is_not_a_repeat(tmp_path):
    """``<<: *defaults`` then the same key beside it is YAML's override (rl-zoo files use it), not a repeat; a key
    repeated beside the merge still is one."""
    path = tmp_path / "hp.yml"
    path.write_text("defaults: &d {batch_size: 16, tau: 0.5}\nbear: {<<: *d, batch_size: 32}\n")
    from sb3_cbear.yaml_reader import read_yaml_file

    assert read_yaml_file(str(path))["bear"] == {"batch_size": 32, "tau": 0.5}
    path.write_text("defaults: &d {batch_size: 16}\nbear: {<<: *d, tau: 0.5, tau: 0.6}\n")
    with pytest.raises(ValueError, match="key 'tau' is given twice"):
        read_yaml_file(str(path))


@pytest.mark.parametrize("case", sorted(REPEATED))
def test_repeated_key_in_hyperparams_file_exit_2(case, data_file, tmp_path, capsys):
    text, key, line, _ = REPEATED[case]
    path, out = tmp_path / "hp.yml", tmp_path / "run"
    path.write_text(text)
    code, _, err = run_main(_train(data_file, out, "--hyperparams", path), capsys)
    assert code == 2, err
    message = one_line(err)
    assert str(path) in message and f"line {line}" in message and key in message, message
    assert not out.exists()


def test_repeated_key_in_search_space_exit_2(data_file, tmp_path, capsys):
    path, out = tmp_path / "space.yml", tmp_path / "run"
    path.write_text("cbear:\n  tau: {type: float, low: 0.1, high: 0.9}\n  tau: {type: float, low: 0.5, high: 0.6}\n")
    code, _, err = run_main(_optimize(data_file, out, "--search-space", path), capsys)
    assert code == 2, err
    assert f"{path}: line 3, column 3: key 'tau' is given twice (first at line 2)" in one_line(err)
    assert not out.exists()


def test_repeated_key_in_params_value_exit_2(data_file, tmp_path, capsys):
    out = tmp_path / "run"
    code, _, err = run_main(_train(data_file, out, "-params", "policy_kwargs:{net_arch: [16], net_arch: [32]}"),
                            capsys)
    assert code == 2, err
    assert "-params: key policy_kwargs: line 1" in one_line(err) and "'net_arch' is given twice" in err
    assert not out.exists()


# ------------------------------------------------------------------------------ scalars: YAML 1.2 core schema
def test_file_scalars_by_yaml_1_2(tmp_path):
    path = tmp_path / "hp.yml"
    path.write_text("cbear:\n  learning_rate: 1e-5\n  actor_learning_rate: .5e-3\n  tau: 1.0e-3\n  gamma: .99\n"
                    "  batch_size: 012\n  n_critics: 0x2\n  normalize_observations: yes\n  tb_log_name: 1:30\n"
                    "  clip_dataset_actions: TRUE\n  tensorboard_log: ~\n")
    block = read_hyperparams_file(str(path))["cbear"]
    assert block == {"learning_rate": 1e-5, "actor_learning_rate": 5e-4, "tau": 1e-3, "gamma": 0.99, "batch_size": 12,
                     "n_critics": 2, "normalize_observations": "yes", "tb_log_name": "1:30",
                     "clip_dataset_actions": True, "tensorboard_log": None}
    assert all(isinstance(block[k], float) for k in ("learning_rate", "actor_learning_rate", "tau", "gamma"))


def test_params_scalars_by_yaml_1_2():
    """The same rules as a file's: YAML 1.1 read 1:30 as 90, yes / on / No as booleans, 012 as 10, 1_000 as 1000."""
    expected = {"1:30": "1:30", "yes": "yes", "on": "on", "No": "No", "012": 12, "0o17": 15, "0x1F": 31,
                "1_000": "1_000", "2024-01-01": "2024-01-01", "1e-5": 1e-5, ".5": 0.5, "-1.0e3": -1000.0,
                "True": True, "FALSE": False, "null": None, "~": None, "": None, "[1e-3, yes]": [1e-3, "yes"]}
    items = [f"k{i}:{text}" for i, text in enumerate(expected)]
    assert parse_params(items) == {f"k{i}": value for i, value in enumerate(expected.values())}


def test_params_yes_is_not_a_bool_on_the_command_line(data_file, tmp_path, capsys):
    out = tmp_path / "run"
    code, _, err = run_main(_train(data_file, out, "-params", "normalize_observations:yes"), capsys)
    assert code == 2, err
    assert "normalize_observations must be True or False, got 'yes'" in one_line(err)
    assert not out.exists()


# ------------------------------------------------------------------------------ alias bombs and other shapes
@pytest.mark.parametrize(
    ("text", "said"),
    [(_bomb(), "more than 10000 values (aliases expanded)"),
     ("[&a x, " + ", ".join(["*a"] * 101) + "]", "more than 100 aliases"),
     ("&a [*a]", "recursive"),
     ("[" * 9000, "more than 64 levels of nesting"),  # PyYAML alone: about a minute (its look-ahead is quadratic)
     ("[" * 65 + "]" * 65, "more than 64 levels of nesting")],
)
def test_alias_bombs_and_deep_nesting_refused_at_once_in_little_memory(text, said):
    tracemalloc.start()
    start = time.perf_counter()
    try:
        with pytest.raises(CLIError) as info:
            parse_params([f"policy_kwargs:{text}"])
        seconds = time.perf_counter() - start
        peak = tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()
    assert said in str(info.value) and str(info.value).startswith("-params: key policy_kwargs: line 1")
    assert seconds < 2.0 and peak < 20 * 2**20, (seconds, peak)


def _run_bounded(args: list[str], cwd, memory: int = 3 << 29, timeout: float = 120.0):
    """``python -m sb3_cbear ARGS`` in a child with at most ``memory`` bytes of address space (1.5 GiB: the imports
    take about 0.7), so that a value that expands cannot take the machine. Returns (exit code, stderr, seconds)."""
    import resource

    def limit_memory() -> None:
        resource.setrlimit(resource.RLIMIT_AS, (memory, memory))

    env = dict(os.environ, PYTHONPATH=REPO + os.pathsep + os.environ.get("PYTHONPATH", ""), OMP_NUM_THREADS="1")
    start = time.perf_counter()
    proc = subprocess.run([sys.executable, "-m", "sb3_cbear", *args], capture_output=True, text=True, env=env,
                          cwd=str(cwd), timeout=timeout, preexec_fn=limit_memory)
    return proc.returncode, proc.stderr, time.perf_counter() - start


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="RLIMIT_AS bounds the child's memory on Linux")
@pytest.mark.parametrize("where", ["-params", "--search-space"])
def test_alias_bomb_on_the_command_line_exit_2_in_bounded_memory(where, data_file, tmp_path):
    out = tmp_path / "run"
    if where == "-params":
        args = _train(data_file, out, "-params", f"batch_size:{_bomb()}")
    else:
        args = _optimize(data_file, out, "--search-space", _bomb_file(tmp_path / "space.yml"))
    code, err, seconds = _run_bounded(args, tmp_path)
    assert code == 2, err[-2000:]
    message = one_line(err)
    assert "aliases expanded" in message and len(message) < 400, message
    assert not out.exists()
    assert seconds < 60, seconds  # the imports and the dataset; the refusal itself is the test above


# ------------------------------------------------------------------------------ sizes
@pytest.mark.parametrize("flag", ["--hyperparams", "--search-space"])
def test_file_over_1_mib_exit_2(flag, data_file, tmp_path, capsys):
    """A comment of 1.2 MB (which safe_load read, slowly) before a valid block: refused by its size alone."""
    path, out = tmp_path / "big.yml", tmp_path / "run"
    body = "cbear:\n  batch_size: 16\n" if flag == "--hyperparams" else \
        "cbear:\n  tau: {type: float, low: 0.1, high: 0.9}\n"
    path.write_text("#" + "x" * 1_200_000 + "\n" + body)
    args = _train(data_file, out, flag, path) if flag == "--hyperparams" else _optimize(data_file, out, flag, path)
    start = time.perf_counter()
    code, _, err = run_main(args, capsys)
    assert code == 2, err
    message = one_line(err)
    size = os.path.getsize(path)
    assert f"{path}: {size} bytes" in message and "1048576 bytes (1 MiB)" in message, message
    assert not out.exists()
    assert time.perf_counter() - start < 30


def test_params_value_over_the_length_cap():
    with pytest.raises(CLIError, match=r"-params: key policy_kwargs: the value is 20000 characters long; at most 10000"):
        parse_params(["policy_kwargs:" + "x" * 20000])
    assert parse_params(["tb_log_name:" + "x" * 9000]) == {"tb_log_name": "x" * 9000}


# ------------------------------------------------------------------------------ messages show a bounded value
def test_short_repr_is_bounded_and_reads_as_repr():
    from sb3_cbear.common.messages import short_repr

    huge: list = ["lol"] * 9
    for _ in range(12):  # 9 ** 13 items, shared: repr would never end
        huge = [huge] * 9
    start = time.perf_counter()
    shown = short_repr(huge)
    assert len(shown) <= SHOWN and time.perf_counter() - start < 0.5, shown
    assert short_repr("x" * 10_000).endswith("'") and len(short_repr("x" * 10_000)) <= SHOWN
    assert short_repr(16 ** 5000) == "<an integer of 20001 bits>"  # repr raises beyond 4300 digits
    for value in (0, -2.5, "abc", [16, 16], {"net_arch": [64]}, None, True, (1,)):
        assert short_repr(value) == repr(value)


def test_argument_check_message_shows_200_characters_of_the_value():
    from sb3_cbear.common.validation import integer, real

    for check in (integer(1), real(0.0, 1.0)):
        with pytest.raises(TypeError) as info:
            check("CBEAR", "batch_size", "x" * 100_000)
        assert len(str(info.value)) < 300 and "..." in str(info.value), str(info.value)[:400]


@pytest.mark.parametrize(
    "value",
    ["'" + "x" * 9000 + "'", "[" + ", ".join(["1"] * 3000) + "]", "0x" + "f" * 5000],
    ids=["string", "list", "huge integer"],
)
def test_params_error_shows_a_bounded_value(value, data_file, tmp_path, capsys):
    """tau (a number in (0, 1]) refuses each; a 20000-bit integer is described: repr cannot print it, nor float hold it."""
    out = tmp_path / "run"
    code, _, err = run_main(_train(data_file, out, "-params", f"tau:{value}"), capsys)
    assert code == 2, err[:2000]
    message = one_line(err)
    assert "-params: key tau" in message and len(message) < 400, message[:1000]
    assert not out.exists()


def test_search_space_error_shows_a_bounded_value(tmp_path):
    from sb3_cbear import tuning

    path = tmp_path / "space.yml"
    for entry in ("{type: " + "x" * 5000 + "}", "[" + ", ".join(["1"] * 3000) + "]",
                  "{type: float, low: " + "y" * 5000 + ", high: 1}"):
        path.write_text(f"cbear:\n  tau: {entry}\n")
        with pytest.raises(tuning.TuningError) as info:
            tuning.load_search_space("cbear", str(path))
        assert "key cbear.tau" in str(info.value) and len(str(info.value)) < 300 + len(str(path)), str(info.value)[:400]


def test_unknown_top_level_keys_of_mixed_types(tmp_path):
    path = tmp_path / "hp.yml"
    path.write_text("1: {}\nsac: {}\ncbear: {}\n")
    with pytest.raises(ValueError, match=r"unknown top-level key\(s\) \[1, 'sac'\]"):
        read_hyperparams_file(str(path))
