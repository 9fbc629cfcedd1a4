"""Issue 10: every constructor and ``learn`` argument is checked at the door, and bad data shapes are refused.

Covered by construction, not one by one:

- every parameter of CBEAR / BEAR / HybridBEAR's constructors (their whole ``__init__`` chain) must have a check in
  the tables of ``sb3_cbear.common.validation`` and the algorithm modules, so a new argument without one fails here;
- each checked argument is fuzzed with hostile values (negative, zero, NaN, ±inf, 1e400, a string, a bool, a list,
  a non-integral float): every one ends in success or in a ``ValueError`` / ``TypeError`` naming the argument, and
  each argument refuses at least one of them; likewise ``learn``'s arguments.

Then the cases the issue lists by name (``learn(0)``, ``batch_size=0``, ``gamma=1.5``, Dict / Discrete spaces,
``device="tpu"``, zero-width data, a 5000-character path, an HDF5 link between keys, arrays edited after loading).
"""

from __future__ import annotations

import inspect
import re
import warnings

import gymnasium as gym
import h5py
import numpy as np
import pytest
import torch as th

from sb3_cbear import BEAR, CBEAR, HybridBEAR
from sb3_cbear.bear.bear import BEAR_CHECKS
from sb3_cbear.cbear.cbear import CBEAR_CHECKS
from sb3_cbear.cbear.classifier import CLASSIFIER_CHECKS
from sb3_cbear.common.offline_algorithm import OfflineAlgorithm
from sb3_cbear.common.validation import LEARN_CHECKS, OFFLINE_CHECKS
from sb3_cbear.data import DatasetNotFoundError, OfflineDataset, ShapeError, UnsafeFileError, load_dataset
from sb3_cbear.hybrid.hybrid_bear import HYBRID_CHECKS
from tests.algo_fixtures import ALGOS, make_model
from tests.data_fixtures import pendulum_arrays

# Parameters that are not values to range-check: the policy, the env, the dataset (validated by the data layer) and
# SB3's private set-up switch.
NOT_CHECKED = {"self", "policy", "env", "dataset", "_init_setup_model", "kwargs"}
CHECKS = {CBEAR: {**OFFLINE_CHECKS, **CLASSIFIER_CHECKS, **CBEAR_CHECKS}, BEAR: {**OFFLINE_CHECKS, **BEAR_CHECKS},
          HybridBEAR: {**OFFLINE_CHECKS, **CLASSIFIER_CHECKS, **HYBRID_CHECKS}}
HOSTILE = [-1, 0, -1e-9, float("nan"), float("inf"), -float("inf"), 1e400, "abc", True, [], 2.5, 10**12]


def _constructor_parameters(algo) -> set[str]:
    names: set[str] = set()
    for klass in algo.__mro__:
        if issubclass(klass, OfflineAlgorithm) and "__init__" in vars(klass):
            names |= set(inspect.signature(klass.__init__).parameters)
    return names - NOT_CHECKED


@pytest.mark.parametrize("algo", ALGOS, ids=lambda a: a.__name__)
def test_every_constructor_argument_has_a_check(algo):
    missing = _constructor_parameters(algo) - set(CHECKS[algo])
    assert not missing, f"{algo.__name__} arguments without a check in sb3_cbear.common.validation tables: {missing}"


@pytest.mark.parametrize("algo", [CBEAR, HybridBEAR], ids=lambda a: a.__name__)
def test_an_algorithm_built_from_parts_has_at_most_14_arguments_of_its_own(algo):
    # Its own: those of every class between it and OfflineAlgorithm (the classifier layer's counted), not the shared.
    shared = set(inspect.signature(OfflineAlgorithm.__init__).parameters)
    assert len(_constructor_parameters(algo) - shared) <= 14, sorted(_constructor_parameters(algo) - shared)


@pytest.mark.parametrize("algo", ALGOS, ids=lambda a: a.__name__)
def test_the_algorithms_table_of_rules_is_its_constructors(algo):
    # One table: what the constructor checks is what load's arguments and a saved model's values are checked against.
    assert algo.argument_checks() == CHECKS[algo]


@pytest.mark.parametrize("algo", ALGOS, ids=lambda a: a.__name__)
def test_constructor_fuzz_refuses_with_the_argument_named(algo):
    # _init_setup_model=False: the checks run first thing in __init__, before any network is built, so an accepted
    # value costs nothing; a refused one must come out as ValueError / TypeError naming the argument.
    for name in sorted(_constructor_parameters(algo)):
        refused = 0
        for value in HOSTILE:
            try:
                with warnings.catch_warnings():
                    warnings.simplefilter("ignore")
                    algo("MlpPolicy", None, _init_setup_model=False, **{name: value})
            except (ValueError, TypeError) as exc:
                refused += 1
                assert name in str(exc), f"{algo.__name__}({name}={value!r}): message does not name it: {exc}"
                assert algo.__name__ in str(exc), f"{algo.__name__}({name}={value!r}): message does not name the algorithm"
        assert refused, f"{algo.__name__}: {name} accepted every hostile value {HOSTILE}"


@pytest.fixture(scope="module")
def tiny_cbear():
    return make_model(CBEAR, gym.make("Pendulum-v1"), pairing="policy")


@pytest.mark.parametrize("value", [0, -5, 2.7, float("inf"), float("nan"), 1e400, "10", None, True])
def test_learn_refuses_bad_total_timesteps(tiny_cbear, value):
    before = tiny_cbear.num_timesteps
    with pytest.raises((ValueError, TypeError), match="total_timesteps"):
        tiny_cbear.learn(value)
    assert tiny_cbear.num_timesteps == before


def test_learn_accepts_an_integral_float(tiny_cbear):
    assert tiny_cbear.learn(2.0).num_timesteps == 2  # 1e5-style counts are common in SB3 scripts


@pytest.mark.parametrize("name", sorted(LEARN_CHECKS))
def test_learn_argument_fuzz(tiny_cbear, name):
    refused = 0
    for value in HOSTILE + [None]:
        try:
            tiny_cbear.learn(1, **{name: value})
        except (ValueError, TypeError) as exc:
            refused += 1
            assert name in str(exc), f"learn({name}={value!r}): message does not name it: {exc}"
    assert refused, f"learn: {name} accepted every hostile value"


@pytest.mark.parametrize(
    "kwargs, message",
    [
        (dict(batch_size=0), "batch_size must be an integer >= 1, got 0"),
        (dict(batch_size=-1), "batch_size must be an integer >= 1, got -1"),
        (dict(gamma=1.5), "gamma must be a finite number >= 0 and <= 1, got 1.5"),
        (dict(tau=2), "tau must be a finite number > 0 and <= 1, got 2"),
        (dict(learning_rate=-3e-4), "learning_rate must be"),
        (dict(device="tpu"), "device must be"),
        (dict(seed=-1), "seed must be an integer >= 0"),
    ],
)
def test_named_constructor_cases(kwargs, message):
    with pytest.raises(ValueError, match=re.escape(message)):
        CBEAR("MlpPolicy", "Pendulum-v1", **kwargs)


class _DictObsEnv(gym.Env):
    observation_space = gym.spaces.Dict({"position": gym.spaces.Box(-1, 1, (2,))})
    action_space = gym.spaces.Box(-1, 1, (1,))


class _DiscreteEnv(gym.Env):
    observation_space = gym.spaces.Box(-1, 1, (2,))
    action_space = gym.spaces.Discrete(3)


class _MultiBinaryEnv(_DiscreteEnv):
    action_space = gym.spaces.MultiBinary(2)


@pytest.mark.parametrize("algo", ALGOS, ids=lambda a: a.__name__)
@pytest.mark.parametrize("env, kind", [(_DictObsEnv, "Dict observation"), (_DiscreteEnv, "Discrete action"),
                                       (_MultiBinaryEnv, "MultiBinary action")])
def test_unsupported_spaces_say_what_is_supported(algo, env, kind):
    # Not SB3's "use MultiInputPolicy" (no such policy here) and not a bare assert (gone under python -O).
    with pytest.raises(ValueError, match=f"{kind} space.*supports continuous Box") as info:
        algo("MlpPolicy", env())
    assert "MultiInputPolicy or discrete-action policy" in str(info.value)


@pytest.mark.skipif(th.cuda.is_available(), reason="the warning is for machines without CUDA")
def test_cuda_without_cuda_warns():
    with pytest.warns(UserWarning, match="device='cuda' was requested but CUDA is not available"):
        CBEAR("MlpPolicy", "Pendulum-v1", device="cuda")


@pytest.mark.parametrize("key, shape", [("observations", (10, 0)), ("actions", (10, 0))])
def test_zero_width_data_is_refused(key, shape):
    arrays = {"observations": np.zeros((10, 3)), "actions": np.zeros((10, 1)), "rewards": np.zeros(10)}
    arrays[key] = np.zeros(shape)
    terminals = np.zeros(10, bool)
    terminals[-1] = True
    with pytest.raises(ShapeError, match=re.escape(f"key '{key}': shape {shape}: no columns")):
        OfflineDataset.from_arrays(arrays["observations"], arrays["actions"], arrays["rewards"], terminals)


def test_long_path_is_a_dataset_error_naming_it():
    path = "d" * 5000 + ".hdf5"
    with pytest.raises(DatasetNotFoundError, match=r"d{200}\.\.\. \(5005 characters\): cannot be accessed"):
        load_dataset(path)


def test_hdf5_key_linked_to_another_is_refused(tmp_path):
    arrays = pendulum_arrays()
    path = tmp_path / "linked.hdf5"
    with h5py.File(path, "w") as f:
        for key in ("actions", "rewards", "terminals", "timeouts", "next_observations"):
            f[key] = arrays[key]
        f["observations"] = h5py.SoftLink("/next_observations")  # every transition would go nowhere
    with pytest.raises(UnsafeFileError, match="key 'next_observations' is the same stored array as key 'observations'"):
        load_dataset(path)


def test_arrays_edited_after_validation_do_not_reach_the_dataset():
    arrays = {k: v.astype(np.float32) if v.dtype.kind == "f" else v for k, v in pendulum_arrays().items()}
    dataset = OfflineDataset.from_arrays(
        arrays["observations"], arrays["actions"], arrays["rewards"], arrays["terminals"],
        timeouts=arrays["timeouts"], next_observations=arrays["next_observations"],
    )
    for key in ("observations", "actions", "rewards", "next_observations"):
        arrays[key][0] = np.nan
    for key in ("observations", "actions", "rewards", "next_observations"):
        assert np.isfinite(getattr(dataset, key)).all(), f"{key}: the caller's edit reached the validated dataset"
