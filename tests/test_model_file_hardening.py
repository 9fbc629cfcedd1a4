"""Issue 10, model files: what ``load`` takes from a zip and from its own arguments, and what it refuses.

- arguments given to ``load``: a learning rate reaches every optimizer that follows it (the checkpoint's ``lr`` does
  not win); an argument fixed when the networks are built (``n_critics`` ...) that disagrees with the saved model is
  refused, naming both values; an unknown one is refused instead of becoming an unused attribute;
- a dataset given to ``load`` for a model saved without one is normalized with its own statistics (policy and
  buffer alike), not with the identity statistics in the file;
- sizes: every entry's declared and actual size is capped, so is what a pickled call may allocate, what a tensor file
  may inflate to, and the networks the saved configuration describes;
- the entries: missing, extra, duplicated, or with a folder, ``..`` or an absolute path: refused by name;
- a model of another algorithm (or of Stable-Baselines3 itself) is named as such;
- loading never reseeds the process-wide generators;
- the ``data`` attributes are those the algorithm saves, with their types.

The last test mutates a real saved zip in every structural way (each entry dropped, renamed, duplicated, inflated by
its header or by its content, unknown entries added) and requires the package's error, naming the zip and the entry,
for each one (row 13 of reliability-tests.md, by construction rather than by random bytes).
"""

from __future__ import annotations

import base64
import io
import json
import os
import pickle
import random
import struct
import subprocess
import sys
import warnings
import zipfile
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest
import torch as th

from sb3_cbear import BEAR, CBEAR, HybridBEAR
from sb3_cbear.common import serialization
from sb3_cbear.common.serialization import CorruptModelFileError, UnsafeModelFileError
from tests.algo_fixtures import ALGOS, SMALL_POLICY_KWARGS, make_model, pendulum_dataset
from tests.fuzz_helpers import optimizer_steps, run_cases

PACKAGE_ERRORS = (CorruptModelFileError, UnsafeModelFileError)



@pytest.fixture(scope="module")
def saved(tmp_path_factory: pytest.TempPathFactory) -> dict[type, Path]:
    """One tiny model of each algorithm, trained 2 steps (every optimizer has state) and saved."""
    folder = tmp_path_factory.mktemp("hardening")
    paths = {}
    for algo in ALGOS:
        model = make_model(algo, gym.make("Pendulum-v1"))
        model.learn(2)
        paths[algo] = folder / f"{algo.__name__}.zip"
        model.save(paths[algo])
    return paths


# ---------------------------------------------------------------------------------------------- zip surgery
def read_members(path: Path) -> list[tuple[str, bytes]]:
    """Every entry of a zip, in order, as ``(name, bytes)``."""
    with zipfile.ZipFile(path) as archive:
        return [(info.filename, archive.read(info)) for info in archive.infolist()]


def write_members(path: Path, members: list[tuple[str, bytes]]) -> None:
    """A zip of exactly ``members`` (deflated), duplicate and odd names included, as a file's author can write it."""
    with zipfile.ZipFile(path, "w", compression=zipfile.ZIP_DEFLATED) as archive, warnings.catch_warnings():
        warnings.simplefilter("ignore")  # zipfile warns about duplicate names: they are the point here
        for name, content in members:
            archive.writestr(zipfile.ZipInfo(name), content, compress_type=zipfile.ZIP_DEFLATED)


def edited_data(path: Path, dst: Path, **changes) -> Path:
    """A copy of the zip at ``path`` whose ``data`` JSON has ``changes`` applied."""
    members = read_members(path)
    data = json.loads(dict(members)["data"])
    data.update(changes)
    write_members(dst, [(n, json.dumps(data).encode() if n == "data" else c) for n, c in members])
    return dst


def with_pickle(path: Path, dst: Path, key: str, raw: bytes) -> Path:
    """A copy whose ``data`` entry holds the pickle ``raw`` under ``key``, as SB3 stores a serialized attribute."""
    serialized = {":type:": "<class 'object'>", ":serialized:": base64.b64encode(raw).decode()}
    return edited_data(path, dst, **{key: serialized})


def understate_size(blob: bytes, name: str, declared: int) -> bytes:
    """The zip ``blob`` with the uncompressed size of entry ``name`` in its central directory set to ``declared``: the
    header lies, the content inflates to its real size."""
    end = blob.rindex(b"PK\x05\x06")
    count, _, offset = struct.unpack("<HII", blob[end + 10 : end + 20])
    out = bytearray(blob)
    for _ in range(count):
        name_len, extra_len, comment_len = struct.unpack("<HHH", blob[offset + 28 : offset + 34])
        if blob[offset + 46 : offset + 46 + name_len].decode() == name:
            out[offset + 24 : offset + 28] = struct.pack("<I", declared)
        offset += 46 + name_len + extra_len + comment_len
    return bytes(out)


def assert_named(error: BaseException, path: Path, *names: str) -> None:
    """The package's error, naming the zip and (one of) ``names``."""
    assert isinstance(error, PACKAGE_ERRORS), f"{type(error).__name__}: {error}"
    message = str(error)
    assert str(path) in message, message
    assert any(f"'{name}'" in message for name in names), (names, message)


class Call:
    """Pickles as the call ``func(*args)`` (optionally followed by a BUILD with ``state``): what a file's author can
    put in a pickled ``data`` attribute with only allow-listed globals."""

    def __init__(self, func, *args, state=None) -> None:
        self.func, self.args, self.state = func, args, state

    def __reduce__(self):
        return (self.func, self.args) if self.state is None else (self.func, self.args, self.state)


def _rates(model) -> dict[str, float]:
    rates = {name: optimizer.param_groups[0]["lr"] for name, optimizer in model.policy.optimizers().items()}
    if hasattr(model, "alpha_optimizer"):
        rates["alpha_optimizer"] = model.alpha_optimizer.param_groups[0]["lr"]
    return rates


# ---------------------------------------------------------------------------------------------- 1. arguments of load
@pytest.mark.parametrize("how", ["keyword", "custom_objects"])
@pytest.mark.parametrize("algo", ALGOS, ids=lambda a: a.__name__)
def test_learning_rate_given_at_load_drives_every_optimizer_that_follows_it(saved, algo, how: str) -> None:
    given = {"learning_rate": 1e-2} if how == "keyword" else {"custom_objects": {"learning_rate": 1e-2}}
    model = algo.load(saved[algo], dataset=pendulum_dataset(), **given)
    # The actor follows learning_rate unless the algorithm gives it its own rate (BEAR: actor_learning_rate=1e-4);
    # BEAR's multiplier has alpha_learning_rate (1e-3). The critic, the classifier and the VAE follow learning_rate.
    expected = {name: 1e-2 for name in model.policy.optimizers()}
    if algo is BEAR:
        expected.update({"policy.actor.optimizer": 1e-4, "alpha_optimizer": 1e-3})
    assert _rates(model) == pytest.approx(expected)
    assert all(steps == [2.0] * len(steps) for steps in optimizer_steps(model).values())  # the state is the file's
    model.train(gradient_steps=1, batch_size=16)  # train() applies the schedule: the same rates
    assert _rates(model) == pytest.approx(expected)


def test_actor_and_alpha_settings_given_at_load(saved) -> None:
    model = BEAR.load(saved[BEAR], actor_learning_rate=5e-5, alpha_learning_rate=2e-3)
    rates = _rates(model)
    assert rates["policy.actor.optimizer"] == pytest.approx(5e-5)
    assert rates["alpha_optimizer"] == pytest.approx(2e-3)
    assert rates["policy.critic.optimizer"] == pytest.approx(3e-4)
    # CBEAR's actor_weight_decay is an optimizer setting of the policy (saved in policy_kwargs): the model's wins too.
    model = CBEAR.load(saved[CBEAR], actor_weight_decay=0.25)
    assert model.actor_weight_decay == model.policy.actor_weight_decay == 0.25
    assert model.policy.actor.optimizer.param_groups[0]["weight_decay"] == 0.25


@pytest.mark.parametrize(
    ("algo", "name", "given", "saved_value"),
    [(CBEAR, "n_critics", 5, 2), (CBEAR, "normalize_observations", False, True), (BEAR, "initial_log_alpha", 1.0, 0.0)],
    ids=["n_critics", "normalize_observations", "initial_log_alpha"],
)
def test_build_argument_that_disagrees_with_the_saved_model_is_refused(saved, algo, name, given, saved_value) -> None:
    with pytest.raises(ValueError) as info:
        algo.load(saved[algo], **{name: given})
    message = str(info.value)
    assert str(saved[algo]) in message and f"{name}={given!r}" in message and f"{name}={saved_value!r}" in message
    algo.load(saved[algo], **{name: saved_value})  # the saved value itself is accepted


def test_unknown_argument_of_load_is_refused(saved) -> None:
    with pytest.raises(TypeError, match="learnig_rate"):
        CBEAR.load(saved[CBEAR], learnig_rate=1e-2)


# ---------------------------------------------------------------------------------------------- 2. statistics
def test_dataset_given_at_load_is_normalized_when_the_saved_model_never_saw_one(tmp_path: Path) -> None:
    model = CBEAR("MlpPolicy", gym.make("Pendulum-v1"), batch_size=16, seed=0, device="cpu",
                  policy_kwargs=dict(SMALL_POLICY_KWARGS))
    assert th.all(model.policy.obs_mean == 0) and th.all(model.policy.obs_std == 1)  # no dataset: identity
    model.save(tmp_path / "m.zip")
    data = pendulum_dataset()
    loaded = CBEAR.load(tmp_path / "m.zip", dataset=data)
    mean, std = data.observation_mean_std()
    np.testing.assert_allclose(loaded.policy.obs_mean.numpy(), mean, rtol=1e-6)
    np.testing.assert_allclose(loaded.policy.obs_std.numpy(), std, rtol=1e-6)
    buffer = loaded.ensure_replay_buffer()
    np.testing.assert_array_equal(buffer.obs_mean, loaded.policy.obs_mean.numpy())
    np.testing.assert_array_equal(buffer.obs_std, loaded.policy.obs_std.numpy())
    loaded.save(tmp_path / "again.zip")  # from now on they are the model's, kept by the next save and load
    again = CBEAR.load(tmp_path / "again.zip", dataset=pendulum_dataset(seed=5))
    assert th.equal(again.policy.obs_mean, loaded.policy.obs_mean)


# ---------------------------------------------------------------------------------------------- 3. sizes
def test_data_entry_over_its_cap_is_refused_before_it_is_inflated(saved, tmp_path: Path) -> None:
    members = read_members(saved[CBEAR])
    bad = tmp_path / "big_data.zip"
    write_members(bad, [(n, c + b" " * (20 * 2**20) if n == "data" else c) for n, c in members])  # valid JSON
    assert bad.stat().st_size < 300_000
    with pytest.raises(CorruptModelFileError) as info:
        CBEAR.load(bad)
    assert_named(info.value, bad, "data")
    assert "MAX_DATA_ENTRY_BYTES" in str(info.value)


def test_an_entry_is_read_in_chunks_and_stopped_at_its_cap(saved, monkeypatch: pytest.MonkeyPatch) -> None:
    """Whatever the header declared when the directory was checked, reading stops once the bytes pass the cap."""
    with serialization.ModelArchive.open(saved[CBEAR]) as archive:
        monkeypatch.setattr(serialization, "MAX_DATA_ENTRY_BYTES", 1000)  # data is ~6 KB
        with pytest.raises(CorruptModelFileError) as info:
            archive.read("data")
    assert_named(info.value, saved[CBEAR], "data")
    assert "inflates past MAX_DATA_ENTRY_BYTES = 1000" in str(info.value)


def test_tensor_entry_over_its_cap_is_refused(saved, tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(serialization, "MAX_PARAMETER_ENTRY_BYTES", 10_000)  # policy.pth is ~19 KB
    with pytest.raises(CorruptModelFileError) as info:
        CBEAR.load(saved[CBEAR])
    assert_named(info.value, saved[CBEAR], "policy.pth")
    assert "MAX_PARAMETER_ENTRY_BYTES" in str(info.value)


@pytest.mark.parametrize("how", ["compressed record", "legacy format"])
def test_tensor_entry_that_could_inflate_past_its_size_is_refused(saved, tmp_path: Path, how: str) -> None:
    members = read_members(saved[CBEAR])
    raw = dict(members)["policy.pth"]
    out = io.BytesIO()
    if how == "compressed record":  # torch.save stores every record; a deflated one inflates to what it declares
        with zipfile.ZipFile(io.BytesIO(raw)) as inner, zipfile.ZipFile(out, "w") as rezipped:
            for info in inner.infolist():
                rezipped.writestr(info.filename, inner.read(info), compress_type=zipfile.ZIP_DEFLATED)
    else:  # the pre-1.6 format allocates every storage at the size its pickle declares
        th.save(th.load(io.BytesIO(raw), weights_only=True), out, _use_new_zipfile_serialization=False)
    bad = tmp_path / "bad.zip"
    write_members(bad, [(n, out.getvalue() if n == "policy.pth" else c) for n, c in members])
    with pytest.raises(CorruptModelFileError) as info:
        CBEAR.load(bad)
    assert_named(info.value, bad, "policy.pth")


def test_networks_larger_than_the_saved_weights_are_refused_before_being_built(saved, tmp_path: Path) -> None:
    members = read_members(saved[CBEAR])
    policy_kwargs = json.loads(dict(members)["data"])["policy_kwargs"]
    bad = edited_data(saved[CBEAR], tmp_path / "huge.zip", policy_kwargs={**policy_kwargs, "net_arch": [2000, 2000]})
    with pytest.raises(CorruptModelFileError) as info:
        CBEAR.load(bad)
    assert_named(info.value, bad, "data", "policy.pth")
    assert "policy.pth" in str(info.value) and "bytes" in str(info.value)


def _np_random_pickle():
    from numpy.random import _pickle

    return _pickle


def _reconstruct():
    try:
        from numpy._core.multiarray import _reconstruct
    except ImportError:  # numpy < 2
        from numpy.core.multiarray import _reconstruct
    return _reconstruct


BIG = 100 * 2**20  # over MAX_UNPICKLED_ALLOCATION_BYTES (16 MiB), small enough to survive on the unfixed code
CALLS = {
    "bytearray": (lambda: Call(bytearray, BIG), "builtins.bytearray"),
    "bytes": (lambda: Call(bytes, BIG), "builtins.bytes"),
    "list of a range": (lambda: Call(list, range(BIG // 8)), "builtins.list"),
    "array by shape": (lambda: Call(_reconstruct(), np.ndarray, (BIG // 8,), np.dtype("f8")), "_reconstruct"),
    "space constructor": (lambda: Call(gym.spaces.Box, 0.0, 1.0, (BIG // 8,)), "gymnasium.spaces.box.Box"),
    "activation constructor": (lambda: Call(th.nn.PReLU, BIG // 8), "torch.nn.modules.activation.PReLU"),
    "generator ctor calling another global": (
        lambda: Call(getattr(_np_random_pickle(), "__generator_ctor"), BIG, bytearray), "__generator_ctor"),
    "object dtype": (lambda: Call(np.dtype, "O"), "numpy.dtype"),
}


@pytest.mark.parametrize("case", list(CALLS))
def test_pickled_call_that_could_allocate_or_run_a_constructor_is_refused(saved, tmp_path: Path, case: str) -> None:
    make, global_name = CALLS[case]
    bad = with_pickle(saved[CBEAR], tmp_path / "bad.zip", "learning_rate", pickle.dumps(make(), protocol=4))
    assert bad.stat().st_size < 100_000
    with pytest.raises(UnsafeModelFileError) as info:
        CBEAR.load(bad)
    message = str(info.value)
    assert str(bad) in message and "key 'learning_rate'" in message and global_name in message, message


def test_pickle_that_sets_attributes_of_a_shared_class_is_refused(saved, tmp_path: Path) -> None:
    from stable_baselines3.common.utils import FloatSchedule

    # GLOBAL FloatSchedule, then BUILD with the slot state {"_tampered": 1}: the unpickler would setattr on the class
    # itself, which every model of the process shares (a class without __setstate__; functions are open to it too).
    name = b"_tampered"
    raw = (b"\x80\x02cstable_baselines3.common.utils\nFloatSchedule\nN}X" + struct.pack("<I", len(name)) + name
           + b"K\x01s\x86b.")
    bad = with_pickle(saved[CBEAR], tmp_path / "bad.zip", "learning_rate", raw)
    try:
        with pytest.raises(UnsafeModelFileError) as info:
            CBEAR.load(bad)
        assert not hasattr(FloatSchedule, "_tampered"), "the file changed a class shared by the whole process"
        assert str(bad) in str(info.value) and "FloatSchedule" in str(info.value)
    finally:
        if "_tampered" in FloatSchedule.__dict__:
            del FloatSchedule._tampered


def test_pickles_that_would_crash_numpy_are_refused_in_a_child(saved, tmp_path: Path) -> None:
    """An object array whose state lists fewer items than its shape (numpy segfaults), and a plain dtype whose pickled
    flags claim it holds object pointers: refused before numpy sees them (in a child, so a crash fails cleanly)."""
    object_array = Call(_reconstruct(), np.ndarray, (0,), b"b", state=(1, (10**6,), np.dtype("O"), False, [1, 2]))
    flagged_dtype = Call(np.dtype, "f8", False, True, state=(3, "<", None, None, None, -1, -1, 1))
    paths = [with_pickle(saved[CBEAR], tmp_path / f"{name}.zip", "observation_space", pickle.dumps(payload, protocol=4))
             for name, payload in (("object_array", object_array), ("flagged_dtype", flagged_dtype))]
    batch = run_cases("zip", paths, timeout=240)
    assert not batch.crashed, (batch.returncode, batch.stuck_on, batch.stderr[-2000:])
    for result in batch.results:
        assert result["outcome"] == "error" and "UnsafeModelFileError" in result["mro"], result
        assert Path(result["path"]).name in result["message"], result


# ---------------------------------------------------------------------------------------------- 4. the entries
@pytest.mark.parametrize(
    ("change", "named"),
    [
        ({"drop": "policy.pth"}, "policy.pth"),
        ({"add": "extra.pth"}, "extra.pth"),
        ({"rename": "../../x"}, "../../x"),
        ({"rename": "/tmp/policy.pth"}, "/tmp/policy.pth"),
    ],
    ids=["missing policy.pth", "extra.pth", "../../x", "absolute path"],
)
def test_entries_of_a_model_zip_are_checked_by_name(saved, tmp_path: Path, change: dict, named: str) -> None:
    members = read_members(saved[CBEAR])
    policy = dict(members)["policy.pth"]
    if "drop" in change or "rename" in change:
        members = [(n, c) for n, c in members if n != "policy.pth"]
    if "rename" in change:
        members.append((change["rename"], policy))
    if "add" in change:
        members.append((change["add"], policy))
    bad = tmp_path / "bad.zip"
    write_members(bad, members)
    with pytest.raises(ValueError) as info:
        CBEAR.load(bad)
    assert_named(info.value, bad, named)


# ---------------------------------------------------------------------------------------------- 5. which algorithm
@pytest.mark.parametrize(
    ("saved_by", "loaded_by"), [(a, b) for a in ALGOS for b in ALGOS if a is not b],
    ids=lambda a: a.__name__,
)
def test_a_model_of_another_algorithm_is_named(saved, saved_by, loaded_by) -> None:
    with pytest.raises(CorruptModelFileError) as info:
        loaded_by.load(saved[saved_by])
    message = str(info.value)
    assert str(saved[saved_by]) in message, message
    assert f"{saved_by.__name__} model" in message and f"{saved_by.__name__}.load" in message, message
    assert f"{loaded_by.__name__}.load" in message, message


def test_the_saving_algorithm_is_named_where_only_the_loading_one_was_imported(saved) -> None:
    """The shared base names no algorithm: they register themselves as they are imported, and reading a zip's policy
    class imports the package of the algorithm that saved it. In a fresh process that imported only BEAR, a
    HybridBEAR zip is still named as such, and BEAR's own zip loads."""
    script = (
        "import sys\n"
        "from sb3_cbear.bear import BEAR\n"
        "assert 'sb3_cbear.hybrid' not in sys.modules, 'BEAR imports HybridBEAR: this test shows nothing'\n"
        "BEAR.load(sys.argv[1])\n"
        "try:\n"
        "    BEAR.load(sys.argv[2])\n"
        "except ValueError as exc:\n"
        "    print(type(exc).__name__, exc)\n"
    )
    root = Path(__file__).resolve().parents[1]
    env = {**os.environ, "OMP_NUM_THREADS": "1", "PYTHONPATH": str(root)}
    proc = subprocess.run([sys.executable, "-c", script, str(saved[BEAR]), str(saved[HybridBEAR])],
                          capture_output=True, text=True, cwd=root, env=env, timeout=300)
    assert proc.returncode == 0, proc.stderr
    assert proc.stdout.startswith("WrongAlgorithmError "), proc.stdout
    assert "this is a HybridBEAR model" in proc.stdout and "use HybridBEAR.load, not BEAR.load" in proc.stdout


def test_algorithms_register_themselves_and_a_subclass_takes_no_models_of_its_parent() -> None:
    from sb3_cbear.common.registry import algorithm_of_policy, policy_class_of, registered_algorithms

    assert {CBEAR, BEAR, HybridBEAR} <= set(registered_algorithms())
    for algo in ALGOS:
        assert algorithm_of_policy(policy_class_of(algo)) is algo
    # HybridBEAR's policy derives from CBEAR's: the most specific owner is HybridBEAR
    assert issubclass(policy_class_of(HybridBEAR), policy_class_of(CBEAR))

    class Tweaked(CBEAR):  # no policy of its own: not an algorithm a zip can come from
        pass

    class Redeclared(CBEAR):  # CBEAR's policy declared again: CBEAR's zips stay CBEAR's
        policy_aliases = dict(CBEAR.policy_aliases)

    assert Tweaked not in registered_algorithms() and Redeclared not in registered_algorithms()
    assert algorithm_of_policy(policy_class_of(CBEAR), also=[Redeclared]) is CBEAR


def test_a_stable_baselines3_model_is_named_as_such(tmp_path: Path) -> None:
    import stable_baselines3

    stable_baselines3.SAC("MlpPolicy", "Pendulum-v1", buffer_size=100, policy_kwargs=dict(net_arch=[8]),
                          device="cpu").save(tmp_path / "sac.zip")
    with pytest.raises(CorruptModelFileError) as info:
        CBEAR.load(tmp_path / "sac.zip")
    message = str(info.value)
    assert str(tmp_path / "sac.zip") in message and "not an sb3_cbear model" in message and "SAC" in message, message
    assert "could run code" not in message


# ---------------------------------------------------------------------------------------------- 6. generators
def test_loading_never_reseeds_the_process_generators(saved) -> None:
    random.seed(7)
    np.random.seed(7)
    th.manual_seed(7)
    states = random.getstate(), np.random.get_state(), th.get_rng_state()
    without_load = random.random(), np.random.random(), th.rand(1).item()
    random.setstate(states[0])
    np.random.set_state(states[1])
    th.set_rng_state(states[2])
    for algo in ALGOS:
        algo.load(saved[algo], dataset=pendulum_dataset())
    assert (random.random(), np.random.random(), th.rand(1).item()) == without_load


def test_only_what_the_caller_asks_changes_the_generators(saved) -> None:
    """seed=... seeds them as SB3 does; restore_rng_state=True sets the saved states; not both at once."""
    CBEAR.load(saved[CBEAR], seed=3)
    after_load = th.rand(3)
    th.manual_seed(3)
    assert th.equal(after_load, th.rand(3))
    with zipfile.ZipFile(saved[CBEAR]) as archive:
        saved_torch_state = json.loads(archive.read("rng_state.json"))["torch"]
    CBEAR.load(saved[CBEAR], restore_rng_state=True)
    assert base64.b64encode(th.get_rng_state().numpy().tobytes()).decode() == saved_torch_state
    with pytest.raises(ValueError, match="not both"):
        CBEAR.load(saved[CBEAR], seed=3, restore_rng_state=True)


# ---------------------------------------------------------------------------------------------- 7. attributes
@pytest.mark.parametrize(
    ("key", "value", "expected"),
    [
        ("predict", 1, None),
        ("batch_size", "abc", "int"),
        ("gamma", True, "float"),
        ("pairing", "bogus", "'knn'"),
        ("seed", 1.5, "int"),
        ("_stats_names", {"a": 1}, "list"),
    ],
)
def test_data_attribute_outside_the_allow_list_or_of_the_wrong_type_is_refused(saved, tmp_path, key, value, expected):
    bad = edited_data(saved[CBEAR], tmp_path / "bad.zip", **{key: value})
    with pytest.raises(CorruptModelFileError) as info:
        CBEAR.load(bad)
    assert_named(info.value, bad, key)
    assert repr(value) in str(info.value)
    if expected:
        assert expected in str(info.value)


@pytest.mark.parametrize("algo", ALGOS, ids=lambda a: a.__name__)
def test_the_allow_list_holds_what_save_writes_with_a_definite_type(saved, algo) -> None:
    written = json.loads(dict(read_members(saved[algo]))["data"])
    accepted = serialization.saved_attribute_types(algo)
    assert set(written) <= set(accepted), set(written) - set(accepted)
    vague = [name for name, expected in accepted.items() if expected == serialization.ANY_JSON]
    assert not vague, f"attributes typed only as 'any JSON value' (annotate the constructor): {vague}"


# ---------------------------------------------------------------------------------------------- the structural fuzz
OPTIONAL_ENTRIES = ("_stable_baselines3_version", "system_info.txt", "rng_state.json")
ODD_NAMES = ("../../x", "/etc/evil.pth", "sub/policy.pth", "policy.pth/../data", "C:\\evil.pth", "dir/")


def _structural_cases(members: list[tuple[str, bytes]]) -> list[tuple[str, list[tuple[str, bytes]], tuple[str, ...]]]:
    """``(label, entries, names the error may give)`` for every drop, rename, duplicate and addition."""
    cases = []
    for name, content in members:
        others = [(n, c) for n, c in members if n != name]
        if name not in OPTIONAL_ENTRIES:
            cases.append((f"drop {name}", others, (name,)))
        for new in (*ODD_NAMES, f"{name}.bak"):
            cases.append((f"rename {name} -> {new}", [*others, (new, content)], (new,)))
        cases.append((f"duplicate {name}", [*members, (name, content)], (name,)))
    for new in (*ODD_NAMES, "extra.pth", "notes.txt", "policy.critic_target.pth"):
        cases.append((f"add {new}", [*members, (new, dict(members)["policy.pth"])], (new,)))
    return cases


#: Caps small enough that each real entry can be inflated past its own in a few kilobytes.
SMALL_CAPS = {"MAX_DATA_ENTRY_BYTES": 64_000, "MAX_PARAMETER_ENTRY_BYTES": 200_000,
              "MAX_RNG_STATE_ENTRY_BYTES": 64_000, "MAX_TEXT_ENTRY_BYTES": 4_000}


@pytest.mark.parametrize("algo", [CBEAR, BEAR], ids=lambda a: a.__name__)
def test_every_structural_mutation_of_a_model_zip_is_refused_by_name(saved, tmp_path, monkeypatch, algo) -> None:
    for constant, value in SMALL_CAPS.items():
        monkeypatch.setattr(serialization, constant, value)
    members = read_members(saved[algo])
    assert all(len(c) <= serialization.entry_cap(n)[1] for n, c in members)  # each real entry fits its cap
    algo.load(saved[algo])  # the control: the untouched zip loads under these caps
    cases = _structural_cases(members)
    for name, content in members:
        cap = serialization.entry_cap(name)[1]
        inflated = [(n, content + b"\0" * (cap + 1 - len(content)) if n == name else c) for n, c in members]
        cases.append((f"inflate {name} (declared)", inflated, (name,)))
        blob = tmp_path / "inflated.zip"
        write_members(blob, inflated)
        lying = understate_size(blob.read_bytes(), name, len(content))
        cases.append((f"inflate {name} (actual, header says {len(content)})", lying, (name,)))
    failures = []
    for i, (label, entries, names) in enumerate(cases):
        path = tmp_path / f"case{i:03d}.zip"
        if isinstance(entries, bytes):
            path.write_bytes(entries)
        else:
            write_members(path, entries)
        unread_optional = "(actual" in label and any(o in label for o in OPTIONAL_ENTRIES)
        try:
            algo.load(path)
        except Exception as error:  # noqa: BLE001 - the point is to see what comes out
            try:
                assert_named(error, path, *names)
            except AssertionError as failure:
                failures.append(f"{label}: {type(error).__name__}: {failure}")
        else:
            if not unread_optional:  # an optional entry that load never reads cannot inflate anything
                failures.append(f"{label}: loaded")
    assert not failures, "\n".join(failures)
    assert len(cases) > 80
