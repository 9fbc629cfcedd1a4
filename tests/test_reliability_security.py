"""Row 15 of reliability-tests.md, issue 3 §3: a pickle that would run code is never executed unless the user opts in.

The payload is an object whose ``__reduce__`` makes the unpickler call ``open(sentinel, "w")``: if any loader
unpickles it, the sentinel file appears. The opt-in cases (``trust_pickle=True``, SB3's own ``load``) show that the
file does appear when the payload runs, so the negative checks can fail.
"""

from __future__ import annotations

import base64
import io
import json
import pickle
import zipfile
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest
import torch as th
from stable_baselines3.common.base_class import BaseAlgorithm

from sb3_cbear import BEAR, CBEAR, HybridBEAR
from sb3_cbear.common.serialization import (
    CorruptModelFileError,
    UnsafeModelFileError,
    is_allowed_global,
    restricted_loads,
)
from sb3_cbear.data import DatasetError, UnsafeFileError
from tests.algo_fixtures import make_model


class Payload:
    """Unpickling this creates ``path`` (a stand-in for arbitrary code)."""

    def __init__(self, path: Path) -> None:
        self.path = str(path)

    def __reduce__(self):
        return (open, (self.path, "w"))


def _payload_b64(sentinel: Path) -> str:
    return base64.b64encode(pickle.dumps(Payload(sentinel))).decode()


def _rewrite_zip(src: Path, dst: Path, replace: dict[str, bytes]) -> None:
    with zipfile.ZipFile(src) as archive:
        members = {name: archive.read(name) for name in archive.namelist()}
    members.update(replace)
    with zipfile.ZipFile(dst, "w") as archive:
        for name, content in members.items():
            archive.writestr(name, content)


def _inject(src: Path, dst: Path, key: str, sentinel: Path) -> None:
    """Put the payload into the ``data`` entry under ``key`` (an existing or a new one)."""
    with zipfile.ZipFile(src) as archive:
        data = json.loads(archive.read("data"))
    data[key] = {":type:": "<class 'Payload'>", ":serialized:": _payload_b64(sentinel)}
    _rewrite_zip(src, dst, {"data": json.dumps(data).encode()})


@pytest.fixture(scope="module")
def saved(tmp_path_factory: pytest.TempPathFactory) -> Path:
    path = tmp_path_factory.mktemp("security") / "model.zip"
    model = make_model(CBEAR, gym.make("Pendulum-v1"))
    model.learn(2)
    model.save(path)
    return path


@pytest.mark.parametrize("key", ["observation_space", "policy_class", "learning_rate"])
def test_payload_in_a_needed_data_entry_is_refused(saved: Path, tmp_path: Path, key: str) -> None:
    sentinel = tmp_path / "pwned"
    bad = tmp_path / "bad.zip"
    _inject(saved, bad, key, sentinel)
    with pytest.raises(UnsafeModelFileError) as info:
        CBEAR.load(bad)
    message = str(info.value)
    assert str(bad) in message and f"key '{key}'" in message and "io.open" in message, message
    assert "trust_pickle=True" in message
    assert not sentinel.exists()


def test_payload_under_a_key_the_algorithm_never_saves_is_refused_unread(saved: Path, tmp_path: Path) -> None:
    sentinel = tmp_path / "pwned"
    bad = tmp_path / "bad.zip"
    _inject(saved, bad, "evil_new_entry", sentinel)
    with pytest.raises(CorruptModelFileError, match=r"bad\.zip: entry 'data', key 'evil_new_entry' \(a pickled value, "
                       r"refused unread\): not an attribute CBEAR saves"):
        CBEAR.load(bad)
    assert not sentinel.exists()


@pytest.mark.parametrize("key", ["ep_info_buffer", "lr_schedule", "_last_obs"])
def test_payload_in_an_unneeded_entry_is_dropped_unread(saved: Path, tmp_path: Path, key: str) -> None:
    sentinel = tmp_path / "pwned"
    bad = tmp_path / "bad.zip"
    _inject(saved, bad, key, sentinel)
    model = CBEAR.load(bad, env=gym.make("Pendulum-v1"))
    assert not sentinel.exists()
    model.predict(np.zeros(3, np.float32))


def test_custom_objects_replace_an_entry_without_reading_it(saved: Path, tmp_path: Path) -> None:
    sentinel = tmp_path / "pwned"
    bad = tmp_path / "bad.zip"
    _inject(saved, bad, "observation_space", sentinel)
    env = gym.make("Pendulum-v1")
    model = CBEAR.load(bad, env=env, custom_objects={"observation_space": env.observation_space})
    assert not sentinel.exists()
    assert model.observation_space == env.observation_space


def test_trust_pickle_and_sb3_load_do_run_the_payload(saved: Path, tmp_path: Path) -> None:
    """The control: the payload is live, so the refusals above are real."""
    bad = tmp_path / "bad.zip"
    sentinel = tmp_path / "pwned_trusted"
    _inject(saved, bad, "observation_space", sentinel)
    with pytest.raises(CorruptModelFileError, match="key 'observation_space': expected Space"):
        CBEAR.load(bad, trust_pickle=True)  # the payload ran, and what it returned is no space
    assert sentinel.exists()
    sentinel_sb3 = tmp_path / "pwned_sb3"
    _inject(saved, bad, "evil_new_entry", sentinel_sb3)
    BaseAlgorithm.load.__func__(CBEAR, bad)  # SB3's own load unpickles every entry
    assert sentinel_sb3.exists()


def test_parameters_load_with_weights_only(saved: Path, tmp_path: Path) -> None:
    """A .pth entry holding a pickled object: torch.load(weights_only=True) refuses it, in load and in
    set_parameters alike."""
    sentinel = tmp_path / "pwned"
    buffer = io.BytesIO()
    th.save({"weight": th.zeros(1), "x": Payload(sentinel)}, buffer)
    bad = tmp_path / "bad_pth.zip"
    _rewrite_zip(saved, bad, {"policy.actor.optimizer.pth": buffer.getvalue()})
    with pytest.raises(CorruptModelFileError, match=r"bad_pth\.zip: entry 'policy\.actor\.optimizer\.pth' cannot be"):
        CBEAR.load(bad)
    model = CBEAR.load(saved)
    named = r"bad_pth\.zip: entry 'policy\.actor\.optimizer\.pth'.*[Ww]eights only"
    with pytest.raises(CorruptModelFileError, match=named):
        model.set_parameters(str(bad))  # read with the same checks as load, naming the zip and the entry
    assert not sentinel.exists()


def test_replay_buffer_pickle_refused_unless_trusted(tmp_path: Path) -> None:
    sentinel = tmp_path / "pwned_buffer"
    path = tmp_path / "buffer.pkl"
    path.write_bytes(pickle.dumps(Payload(sentinel)))
    model = make_model(CBEAR)
    with pytest.raises(UnsafeFileError, match=r"buffer\.pkl: refusing to unpickle"):
        model.load_replay_buffer(path)
    assert not sentinel.exists()
    # The control: with trust_pickle=True the pickle runs (and then is rejected for not being a buffer).
    with pytest.raises(DatasetError):
        model.load_replay_buffer(path, trust_pickle=True)
    assert sentinel.exists()


def test_allow_list() -> None:
    assert is_allowed_global("gymnasium.spaces.box", "Box")
    assert is_allowed_global("sb3_cbear.cbear.policies", "CBEARPolicy")
    assert is_allowed_global("torch.optim.adam", "Adam")
    assert is_allowed_global("stable_baselines3.common.utils", "FloatSchedule")
    assert is_allowed_global("collections", "deque")
    for module, name in [
        ("os", "system"),
        ("posix", "system"),
        ("builtins", "eval"),
        ("builtins", "exec"),
        ("builtins", "getattr"),
        ("builtins", "__import__"),
        ("io", "open"),
        ("subprocess", "Popen"),
        ("sb3_cbear.common.serialization", "load_model"),  # our module, but not a policy class
        ("sb3_cbear.common.serialization", "os"),
        ("torch.optim", "Optimizer.__init__"),
        ("cloudpickle.cloudpickle", "_make_function"),
        ("numpy", "load"),
        ("torch", "load"),
    ]:
        assert not is_allowed_global(module, name), (module, name)


def test_restricted_unpickler_round_trips_what_sb3_stores() -> None:
    import cloudpickle
    from stable_baselines3.common.utils import FloatSchedule, LinearSchedule

    env = gym.make("Pendulum-v1")
    env.action_space.seed(0)
    for value in [
        env.observation_space,
        env.action_space,
        FloatSchedule(3e-4),
        LinearSchedule(1.0, 0.1, 0.5),
        {"optimizer_class": th.optim.AdamW, "activation_fn": th.nn.ReLU, "net_arch": [8, 8]},
        np.arange(4, dtype=np.float32),
        np.float64(2.5),
        gym.spaces.Dict({"a": gym.spaces.Discrete(3)}),
    ]:
        out = restricted_loads(cloudpickle.dumps(value), "test", "value")
        assert type(out) is type(value)
    with pytest.raises(UnsafeModelFileError, match="cloudpickle"):
        restricted_loads(cloudpickle.dumps(lambda x: x), "test", "lr")


@pytest.mark.parametrize("algo", [CBEAR, BEAR, HybridBEAR], ids=lambda a: a.__name__)
def test_every_algorithm_loads_without_trusting_pickle(algo, tmp_path: Path) -> None:
    """Our own zips need nothing outside the allow-list (including policy_kwargs with an optimizer class)."""
    model = make_model(
        algo, gym.make("Pendulum-v1"),
        policy_kwargs=dict(net_arch=[16, 16], vae_net_arch=[16, 16], classifier_net_arch=[16, 16, 8],
                           optimizer_class=th.optim.AdamW),
    )
    model.learn(2)
    model.save(tmp_path / "m.zip")
    loaded = algo.load(tmp_path / "m.zip")
    assert loaded.policy_class is model.policy_class
    assert loaded.policy_kwargs["optimizer_class"] is th.optim.AdamW
