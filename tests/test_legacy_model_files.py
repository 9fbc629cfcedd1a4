"""Model files of the version before CBEAR was built from parts: read in today's terms, or refused by name."""

from __future__ import annotations

import json
import zipfile

import numpy as np
import pytest

from sb3_cbear import CBEAR, HybridBEAR
from tests.algo_fixtures import make_model

# What the flat form saved for each of today's configurations (the switches beside the kept settings).
FLAT_SAC = dict(target_action="sample", target_actor=False, q_term_critic="min", policy_delay=1, fit_log_std=True,
                target_noise=0.2, target_noise_clip=0.5, filter_weight="exp", pair_values="td", bc_weight=0.0,
                q_normalization="none", filter_normalization="none")
FLAT_TD3 = dict(FLAT_SAC, target_action="smoothed", target_actor=True, q_term_critic="first", policy_delay=2,
                fit_log_std=False, clone_loss="mse", entropy_weight=0.0, q_normalization="mean_abs",
                filter_normalization="batch_mean")


def _rewrite_data(path, edit) -> None:
    """Replace the zip's ``data`` entry by ``edit(data)``: a file as an earlier version wrote it."""
    with zipfile.ZipFile(path) as archive:
        entries = {name: archive.read(name) for name in archive.namelist()}
    data = json.loads(entries["data"])
    edit(data)
    entries["data"] = json.dumps(data).encode()
    with zipfile.ZipFile(path, "w") as archive:
        for name, raw in entries.items():
            archive.writestr(name, raw)


def _as_flat_cbear(flat: dict):
    def edit(data: dict) -> None:
        data.pop("backbone")
        for name in ("entropy_weight", "max_filter_weight", "neighbor_epsilon", "max_neighbors", "partners_in_batch"):
            if data.get(name) is None:
                data[name] = {"entropy_weight": 0.0, "max_filter_weight": 20.0, "neighbor_epsilon": 0.01,
                              "max_neighbors": 10, "partners_in_batch": False}[name]
        data.setdefault("clone_loss", "log_prob")
        data.update(flat)
    return edit


@pytest.mark.parametrize("kwargs, flat", [({}, FLAT_SAC), (dict(backbone="td3", partners_in_batch=True), FLAT_TD3),
                                          (dict(actor_objective="eq7", pairing="neighbor"), FLAT_SAC)],
                         ids=["default", "halfcheetah-yaml", "paper-eq7"])
def test_a_flat_form_cbear_loads_as_todays_parts_with_its_weights(tmp_path, kwargs, flat):
    model = make_model(CBEAR, seed=1, **kwargs)
    model.learn(3)
    path = tmp_path / "m.zip"
    model.save(path)
    obs = np.zeros((4, 3), np.float32)
    expected = model.predict(obs, deterministic=True)[0]
    _rewrite_data(path, _as_flat_cbear(flat))
    loaded = CBEAR.load(path)
    np.testing.assert_array_equal(loaded.predict(obs, deterministic=True)[0], expected)
    for name in ("backbone", "actor_objective", "pairing", "entropy_weight", "max_filter_weight", "q_weight",
                 "neighbor_epsilon", "max_neighbors", "partners_in_batch"):
        assert getattr(loaded, name) == getattr(model, name), name


@pytest.mark.parametrize("retired", [dict(pair_values="advantage"), dict(filter_weight="binary"), dict(bc_weight=1.0),
                                     dict(clone_loss="mse"), dict(policy_delay=2)])
def test_a_flat_form_cbear_with_a_retired_setting_is_refused_by_name(tmp_path, retired):
    model = make_model(CBEAR, seed=1)
    path = tmp_path / "m.zip"
    model.save(path)
    _rewrite_data(path, _as_flat_cbear({**FLAT_SAC, **retired}))
    name, value = next(iter(retired.items()))
    with pytest.raises(ValueError, match=f"earlier version with {name}={value!r}"):
        CBEAR.load(path)


def test_a_hybrid_saved_as_a_cbear_subclass_loads(tmp_path):
    model = make_model(HybridBEAR, seed=2)
    model.learn(2)
    path = tmp_path / "h.zip"
    model.save(path)

    def edit(data: dict) -> None:
        data.update(FLAT_SAC, actor_objective="eq7", q_weight=1.0, clone_loss="log_prob", max_filter_weight=20.0,
                    actor_weight_decay=0.0, partners_in_batch=False)

    _rewrite_data(path, edit)
    loaded = HybridBEAR.load(path)
    obs = np.zeros((4, 3), np.float32)
    np.testing.assert_array_equal(loaded.predict(obs, deterministic=True)[0], model.predict(obs, deterministic=True)[0])
    assert loaded.pairing == "neighbor" and loaded.partners_in_batch is None
