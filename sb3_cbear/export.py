"""Export the deterministic actor of a trained model as a standalone TorchScript (or ONNX) module.

The exported module maps a batch of raw observations, float32 of shape ``(batch, obs_dim)``, to actions in the
env's units, shape ``(batch, action_dim)``: the dataset's observation z-scoring, the actor's ``tanh(mean)`` and
the rescaling from [-1, 1] to the action space's bounds are baked in. It equals
``model.predict(obs, deterministic=True)[0]`` for CBEAR and HybridBEAR, whose deterministic action is
``tanh(mean)``.

BEAR's deterministic action is its own test-time rule by default (``test_action="argmax_q"``: sample 10 actions
and keep the one the critic ensemble rates highest). That rule is not exported: :func:`export_actor` refuses such
a model unless ``mean_action=True``, and then exports ``tanh(mean)``, which is what BEAR's actor outputs but not
what its ``predict`` executes.

``sb3-cbear export MODEL.zip --format torchscript --out actor.pt`` calls :func:`export_actor`; load the file with
``torch.jit.load("actor.pt")`` (no sb3_cbear or Stable-Baselines3 needed).
"""

from __future__ import annotations

import contextlib
import copy
import importlib.util
import io
from typing import Any

import numpy as np
import torch as th
from torch import nn

FORMATS = ("torchscript", "onnx")
ONNX_PACKAGES = ("onnx", "onnxscript")  # the file format, and what torch's exporter writes it with


class ExportError(ValueError):
    """A model or format that cannot be exported as asked (the CLI reports it as a user error)."""


class DeterministicActor(nn.Module):
    """Raw observations -> deterministic actions in the env's units (see the module docstring).

    :param policy: a trained :class:`~sb3_cbear.common.policies.OfflinePolicy`
    """

    def __init__(self, policy: Any) -> None:
        super().__init__()
        actor = policy.actor
        self.trunk = copy.deepcopy(actor.trunk).cpu().eval()
        self.head = copy.deepcopy(actor.head).cpu().eval()
        self.action_dim = int(actor.action_dim)
        self.register_buffer("obs_mean", policy.obs_mean.detach().cpu().clone().float())
        self.register_buffer("obs_std", policy.obs_std.detach().cpu().clone().float())
        space = policy.action_space
        self.register_buffer("action_low", th.as_tensor(np.asarray(space.low, dtype=np.float32).reshape(-1)))
        self.register_buffer("action_high", th.as_tensor(np.asarray(space.high, dtype=np.float32).reshape(-1)))
        self.requires_grad_(False)

    def forward(self, obs: th.Tensor) -> th.Tensor:
        x = (obs.float() - self.obs_mean) / self.obs_std
        out = self.head(th.relu(self.trunk(x)))
        squashed = th.tanh(out[..., : self.action_dim])
        # SB3's unscale_action: [-1, 1] -> [low, high]
        return self.action_low + 0.5 * (squashed + 1.0) * (self.action_high - self.action_low)


def export_actor(model: Any, path: str, format: str = "torchscript", mean_action: bool = False) -> nn.Module:
    """Write the deterministic actor of ``model`` to ``path``.

    :param model: a trained CBEAR, BEAR or HybridBEAR
    :param path: the output file
    :param format: "torchscript" (``torch.jit.script``) or "onnx" (needs the ``onnx`` package; dynamic batch axis)
    :param mean_action: export ``tanh(mean)`` even where the model's deterministic action is BEAR's argmax-Q rule
    :return: the exported module (in eager mode)
    :raises ExportError: an unknown format, a missing ``onnx``, or an argmax-Q model without ``mean_action``
    """
    if format not in FORMATS:
        raise ExportError(f"unknown export format {format!r}; expected one of {', '.join(FORMATS)}")
    policy = model.policy
    if getattr(policy, "test_action", "mean") != "mean" and not mean_action:
        raise ExportError(
            f"{type(model).__name__}'s deterministic action is the {policy.test_action} rule (sampled candidates "
            "ranked by the critics), which is not exported; pass --mean-action to export tanh(mean) instead"
        )
    module = DeterministicActor(policy).eval()
    if format == "torchscript":
        th.jit.script(module).save(path)
    else:
        missing = [name for name in ONNX_PACKAGES if importlib.util.find_spec(name) is None]
        if missing:
            raise ExportError(f"--format onnx needs the {' and '.join(missing)} package(s), not installed "
                              "(pip install 'sb3-cbear[onnx]')")
        obs_dim = int(module.obs_mean.shape[0])
        # torch's exporter reports its progress with print(): kept out of the caller's output
        with contextlib.redirect_stdout(io.StringIO()):
            th.onnx.export(module, (th.zeros(1, obs_dim),), path, input_names=["obs"], output_names=["action"],
                           dynamic_axes={"obs": {0: "batch"}, "action": {0: "batch"}})
    return module


def run_onnx(path: str, obs: np.ndarray) -> np.ndarray:
    """Actions of an exported ONNX actor for float32 observations (batch, obs_dim), by onnx's own reference evaluator
    (no runtime package needed): how the CLI and the tests check the file itself, not the module it was made of."""
    import onnx
    from onnx.reference import ReferenceEvaluator

    return ReferenceEvaluator(onnx.load(path)).run(None, {"obs": np.asarray(obs, dtype=np.float32)})[0]
