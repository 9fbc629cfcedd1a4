"""Issue 11: ``sb3-cbear export`` writes the deterministic actor as TorchScript, normalization and action scaling
baked in; ``predict(obs, deterministic=True)`` and the exported module agree."""

from __future__ import annotations

import importlib.util

import numpy as np
import pytest
import torch as th

from tests.algo_fixtures import make_model, pendulum_dataset
from tests.cli_helpers import one_line, run_main


def _saved(algo_cls, tmp_path, env_id="Pendulum-v1", **kwargs) -> str:
    import gymnasium as gym

    model = make_model(algo_cls, env=gym.make(env_id), dataset=pendulum_dataset(), **kwargs)
    model.learn(4)
    # observation statistics far from (0, 1), so that a missing normalization shows
    model.policy.set_observation_statistics(np.array([0.3, -0.2, 1.5]), np.array([0.5, 2.0, 3.0]))
    path = str(tmp_path / f"{algo_cls.__name__}.zip")
    model.save(path)
    return path


def _observations(n=16) -> np.ndarray:
    rng = np.random.default_rng(1)
    return (rng.standard_normal((n, 3)) * np.array([1.0, 1.0, 6.0])).astype(np.float32)


@pytest.mark.parametrize("algo_name", ["CBEAR", "HybridBEAR"])
def test_torchscript_export_matches_predict(algo_name, tmp_path, capsys):
    import sb3_cbear

    algo_cls = getattr(sb3_cbear, algo_name)
    path = _saved(algo_cls, tmp_path)
    out = tmp_path / "actor.pt"
    code, stdout, err = run_main(["export", path, "--format", "torchscript", "--out", out], capsys)
    assert code == 0, err
    assert str(out) in stdout
    actor = th.jit.load(str(out))
    obs = _observations()
    with th.no_grad():
        actions = actor(th.as_tensor(obs)).numpy()
    expected = algo_cls.load(path).predict(obs, deterministic=True)[0]
    assert actions.shape == expected.shape == (16, 1)
    np.testing.assert_allclose(actions, expected, atol=1e-5)
    assert np.abs(actions).max() > 0  # in the env's units: Pendulum's torque lies in [-2, 2]
    assert np.all(np.abs(actions) <= 2.0)


def test_export_scales_to_asymmetric_action_bounds(tmp_path):
    """Bounds other than [-1, 1] (and other than symmetric) go through SB3's unscale_action in predict."""
    import gymnasium as gym

    from sb3_cbear import CBEAR
    from sb3_cbear.export import export_actor

    class Shifted(gym.ActionWrapper):
        def __init__(self, env):
            super().__init__(env)
            self.action_space = gym.spaces.Box(low=np.float32(-1.0), high=np.float32(3.0), shape=(1,))

        def action(self, act):
            return act - 1.0

    dataset = pendulum_dataset(env_id=False)
    dataset.actions[:] = dataset.actions + 1.0  # torque [-2, 2] -> [-1, 3]
    model = make_model(CBEAR, env=Shifted(gym.make("Pendulum-v1")), dataset=dataset)
    model.learn(3)
    out = str(tmp_path / "actor.pt")
    export_actor(model, out)
    obs = _observations()
    with th.no_grad():
        actions = th.jit.load(out)(th.as_tensor(obs)).numpy()
    np.testing.assert_allclose(actions, model.predict(obs, deterministic=True)[0], atol=1e-5)


def test_bear_argmax_q_refused_unless_mean_action(tmp_path, capsys):
    from sb3_cbear import BEAR

    path = _saved(BEAR, tmp_path)
    out = tmp_path / "bear.pt"
    code, _, err = run_main(["export", path, "--out", out], capsys)
    assert code == 2
    line = one_line(err)
    assert "argmax_q" in line and "--mean-action" in line
    assert not out.exists()
    code, stdout, err = run_main(["export", path, "--out", out, "--mean-action"], capsys)
    assert code == 0, err
    assert "not BEAR's argmax_q" in stdout
    model = BEAR.load(path)
    obs = _observations()
    with th.no_grad():
        actions = th.jit.load(str(out))(th.as_tensor(obs)).numpy()
        squashed = model.policy.actor.action(model.policy.normalize_observation(th.as_tensor(obs)))
    np.testing.assert_allclose(actions, 2.0 * squashed.numpy(), atol=1e-5)


@pytest.mark.parametrize("algo_name", ["CBEAR", "HybridBEAR"])
def test_onnx_export_matches_predict(algo_name, tmp_path, capsys):
    """The ONNX file itself (read back by onnx's reference evaluator, not the module it was made of) gives predict's
    actions, with a batch size other than the one it was traced with; the exporter's progress lines stay quiet."""
    pytest.importorskip("onnx")
    pytest.importorskip("onnxscript")
    import sb3_cbear
    from sb3_cbear.export import run_onnx

    algo_cls = getattr(sb3_cbear, algo_name)
    path = _saved(algo_cls, tmp_path)
    out = tmp_path / "actor.onnx"
    code, stdout, err = run_main(["export", path, "--format", "onnx", "--out", out], capsys)
    assert code == 0, err
    assert str(out) in stdout and "[torch.onnx]" not in stdout
    obs = _observations()
    actions = run_onnx(str(out), obs)
    expected = algo_cls.load(path).predict(obs, deterministic=True)[0]
    assert actions.shape == expected.shape == (16, 1)
    np.testing.assert_allclose(actions, expected, atol=1e-5)
    assert np.abs(actions).max() > 0


def test_onnx_without_the_package_isone_line(tmp_path, capsys, monkeypatch):
    from sb3_cbear import CBEAR

    path = _saved(CBEAR, tmp_path)
    real_find_spec = importlib.util.find_spec
    # onnx absent, as on an install without the [onnx] extra (whether or not this machine has it)
    monkeypatch.setattr(importlib.util, "find_spec", lambda name, *a: None if name == "onnx" else real_find_spec(name, *a))
    code, _, err = run_main(["export", path, "--format", "onnx", "--out", tmp_path / "a.onnx"], capsys)
    assert code == 2
    assert "onnx" in one_line(err) and "not installed" in err


def test_export_bad_model_file(tmp_path, capsys):
    code, _, err = run_main(["export", tmp_path / "missing.zip"], capsys)
    assert code == 2 and "not found" in one_line(err)
    bad = tmp_path / "bad.zip"
    bad.write_text("not a zip")
    code, _, err = run_main(["export", bad], capsys)
    assert code == 2 and "not a saved model" in one_line(err)


def test_export_out_in_a_missing_folder(tmp_path, capsys):
    from sb3_cbear import CBEAR

    path = _saved(CBEAR, tmp_path)
    code, _, err = run_main(["export", path, "--out", tmp_path / "no" / "actor.pt"], capsys)
    assert code == 2 and "does not exist" in one_line(err)
