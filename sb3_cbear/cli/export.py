"""``sb3-cbear export``: a saved model's deterministic actor as TorchScript or ONNX (the logic is
:func:`sb3_cbear.export.export_actor`), checked against ``predict``.
"""

from __future__ import annotations

import argparse
import importlib.util
import os
from typing import Any

from sb3_cbear.cli.arguments import ALGO_NAMES, AUTO, CLIError, Command
from sb3_cbear.cli.files import OVERWRITE_HELP, check_output_file
from sb3_cbear.cli.models import check_model_file, load_cli_model
from sb3_cbear.fileio import replacing


def cmd_export(args: argparse.Namespace) -> int:
    from sb3_cbear.export import ONNX_PACKAGES, ExportError, export_actor

    check_model_file(args.model)
    missing = [name for name in ONNX_PACKAGES if importlib.util.find_spec(name) is None]
    if args.format == "onnx" and missing:  # before loading anything
        raise CLIError(f"--format onnx needs the {' and '.join(missing)} package(s), which are not installed "
                       "(pip install 'sb3-cbear[onnx]')")
    default_name = "actor.pt" if args.format == "torchscript" else "actor.onnx"
    out = args.out
    if out == AUTO:
        out = os.path.join(os.path.dirname(os.path.abspath(args.model)), default_name)
    # a TorchScript file is a zip too: written over the model, it would leave a zip the package refuses
    check_output_file(out, args.overwrite, {"the model": args.model}, default_name)
    parent = os.path.dirname(os.path.abspath(out))
    if not os.path.isdir(parent):  # torch's writer would raise a RuntimeError, not an OSError
        raise FileNotFoundError(f"--out {out}: folder {parent} does not exist")
    model, _ = load_cli_model(args.model, args.algo, None, "cpu")
    # written next to --out and checked there: a refused or failed export leaves --out as it was
    with replacing(out) as written:
        try:
            export_actor(model, written, format=args.format, mean_action=args.mean_action)
        except ExportError as e:
            raise CLIError(str(e)) from e
        error, actions, compared = _check_against_predict(model, written, args.format)
    obs_dim = model.observation_space.shape[0]
    print(f"wrote {out} ({args.format}): raw observations float32 (batch, {obs_dim}) -> actions "
          f"(batch, {actions.shape[1]}) in the env's units; max |difference| from {compared} on 16 observations: "
          f"{error:.2g}")
    return 0


def _check_against_predict(model: Any, path: str, format: str) -> tuple[float, Any, str]:
    """Run the exported file on 16 observations around the dataset's mean and compare it with the model's
    deterministic action.

    :param model: the loaded model
    :param path: the exported file
    :param format: ``torchscript`` or ``onnx``
    :return: the largest absolute difference, the file's actions and what they were compared with
    :raises RuntimeError: the difference exceeds 1e-4
    """
    import numpy as np
    import torch

    from sb3_cbear.export import run_onnx

    policy = model.policy
    rng = np.random.default_rng(0)
    mean, std = policy.obs_mean.cpu().numpy(), policy.obs_std.cpu().numpy()
    obs = (mean + std * rng.standard_normal((16, mean.shape[0]))).astype(np.float32)
    if format == "torchscript":
        with torch.no_grad():
            actions = torch.jit.load(path)(torch.as_tensor(obs)).numpy()
    else:  # the file itself, read back by onnx's reference evaluator
        actions = run_onnx(path, obs)
    if policy.test_action == "mean":
        reference = model.predict(obs, deterministic=True)[0]
        compared = "model.predict(obs, deterministic=True)"
    else:  # --mean-action on BEAR's argmax_q: compare with the actor's tanh(mean), rescaled
        with torch.no_grad():
            squashed = policy.actor.action(policy.normalize_observation(torch.as_tensor(obs)), deterministic=True)
        reference = policy.unscale_action(squashed.numpy())
        compared = "tanh(mean) of the actor (not BEAR's argmax_q predict)"
    error = float(np.max(np.abs(actions - reference)))
    if not error <= 1e-4:
        raise RuntimeError(f"the exported actor differs from {compared} by {error:.3g}")
    return error, actions, compared


def _add_arguments(p: argparse.ArgumentParser) -> None:
    """The options of ``sb3-cbear export``."""
    p.add_argument("model", help="saved model (.zip)")
    p.add_argument("--format", choices=("torchscript", "onnx"), default="torchscript",
                   help="torchscript (torch.jit.script) or onnx (needs the onnx package)")
    p.add_argument("--out", default=AUTO,
                   help="output file (a folder is refused: name the file in it); auto = actor.pt (actor.onnx) next to "
                   "the model. An existing file is kept unless --overwrite; the model itself is never written over")
    p.add_argument("--overwrite", action="store_true", help=OVERWRITE_HELP)
    p.add_argument("--algo", choices=ALGO_NAMES + (AUTO,), default=AUTO, help="algorithm of the model; auto = detect")
    p.add_argument("--mean-action", action="store_true",
                   help="export tanh(mean) for a model whose deterministic action is BEAR's argmax-Q rule")


COMMAND = Command(
    "export",
    help="export a saved model's deterministic actor (TorchScript or ONNX)",
    description="""
    Write the deterministic actor of a saved model as a standalone module: input a batch of raw observations (float32,
    shape (batch, obs_dim)), output the actions in the env's units, with the dataset's observation normalization and
    the rescaling to the action bounds baked in. For CBEAR and HybridBEAR it equals model.predict(obs,
    deterministic=True). BEAR's deterministic action is its argmax-Q rule (10 sampled actions ranked by the critics),
    which is not exported: BEAR models are refused unless --mean-action exports tanh(mean) instead. Load a TorchScript
    file with torch.jit.load.
    """,
    add_arguments=_add_arguments,
    run=cmd_export,
)
add_parser = COMMAND.add_parser
