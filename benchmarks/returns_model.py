"""returns.py's model construction (inside worker / calibration processes: imports sb3_cbear from the snapshot)."""

from __future__ import annotations

from typing import Any

from .returns_config import dataset_path
from .returns_variants import constructor_kwargs, variant_kwargs

__all__ = ["build_model", "constructor_kwargs"]


class _CaptureWriter:
    """SB3 logger output that keeps the last dumped key/values (``name_to_value`` is cleared by dump)."""

    def __init__(self) -> None:
        self.last: dict[str, Any] = {}

    def write(self, key_values: dict[str, Any], key_excluded: dict[str, Any], step: int = 0) -> None:
        self.last = dict(key_values)

    def close(self) -> None:
        pass


def build_model(algo: str, dataset: str, seed: int, variant: str = "default", steps: int = 10_000):
    import gymnasium as gym
    from stable_baselines3.common.logger import KVWriter, Logger

    from sb3_cbear import algorithm_class, load_dataset
    from sb3_cbear.hyperparams import load_hyperparams

    data = load_dataset(dataset_path(dataset))
    env_id = str(data.env_id)
    # A CBEAR variant is the constructor's defaults plus the variant; the default is the packaged YAML (see
    # PACKAGED_CBEAR_YAML). The other algorithms have no variant cells, only their YAML.
    kwargs = {} if algo == "cbear" and variant != "default" else load_hyperparams(env_id, algo)
    given = variant_kwargs(algo, variant)
    if "policy_kwargs" in given:  # a variant's policy keywords go beside the YAML's, not instead of them
        given["policy_kwargs"] = {**(kwargs.get("policy_kwargs") or {}), **given["policy_kwargs"]}
    kwargs.update(given)
    if algo == "bear":
        kwargs["warmup_steps"] = int(round(0.2 * steps))
    cls = algorithm_class(algo)
    env = gym.make(env_id)
    model = cls("MlpPolicy", env, dataset=data, seed=seed, verbose=0, device="cpu", **kwargs)
    writer = type("CaptureWriter", (_CaptureWriter, KVWriter), {})()
    model.set_logger(Logger(folder=None, output_formats=[writer]))
    return model, data, env_id, kwargs, writer

