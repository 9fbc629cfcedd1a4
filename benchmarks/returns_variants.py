"""returns.py's variants: "key=value,..." -> constructor keywords, and the relabeling of older cells in today's terms.

Constants another change may touch (a packaged YAML, a former default) are all here: ``FORMER_*``, ``EQ7_EXACT``,
``PACKAGED_CBEAR_YAML``, ``BEFORE_PACKAGED_YAML``, ``YAML_OFF``. benchmarks/returns.py re-exports every name.
"""

from __future__ import annotations

from typing import Any

# What CBEAR's "default" ran in the snapshots of sb3_cbear taken before today's default, in today's variant terms.
# Before issue 13: Appendix A.4's −Q − λ·C − β·H (actor_objective="eq7", q_weight=1). Then, during issue 13's
# screening: classifier-filtered cloning with the paper's ε-neighbor pairs (16 kept; on MuJoCo all policy pairs).
LEGACY_CBEAR_DEFAULT = "pairing=neighbor,max_neighbors=16,objective=eq7,q_weight=1"
PRE_ISSUE13_SNAPSHOTS = {"ed39634", "f8c22cd", "86511a3"}
FORMER_CBEAR_DEFAULTS = {
    **{commit: LEGACY_CBEAR_DEFAULT for commit in PRE_ISSUE13_SNAPSHOTS},
    **{commit: "pairing=neighbor,max_neighbors=16" for commit in ("f7b8fc8", "2ca0fe5", "4b7e1d3", "36f5b1d")},
    # Issue 13's first default (filtered_bc, knn pairs) had no actor weight decay.
    **{commit: "actor_wd=0" for commit in ("1d667df", "4bf1b38", "6dbde58", "2318ade", "0fa7f87")},
}


# The paper's Eq. 7 exactly (no Q term, the paper's ε-neighbor pairs): the screening cells ran it as
# "objective=eq7,q_weight=0" on a snapshot whose pairing default was the paper's.
EQ7_EXACT = "pairing=neighbor,max_neighbors=16,objective=eq7,q_weight=0"


def merge_variant(base: str, variant: str) -> str:
    """``variant``'s keys laid over ``base``'s (both "k=v,k=v"; "default" is empty), in base's key order first."""
    merged: dict[str, str] = {}
    for part in [*base.split(","), *([] if variant == "default" else variant.split(","))]:
        if part and part != "default":
            key, _, value = part.partition("=")
            merged[key] = value
    return ",".join(f"{k}={v}" for k, v in merged.items()) or "default"


# BEAR's test-time action became the authors' argmax of Q over 10 policy samples in 93a4623; the BEAR cells of the
# snapshots before it executed tanh of the mean.
FORMER_BEAR_DEFAULTS = {commit: "test_action=mean" for commit in PRE_ISSUE13_SNAPSHOTS}
FORMER_DEFAULTS = {"cbear": FORMER_CBEAR_DEFAULTS, "bear": FORMER_BEAR_DEFAULTS}


# CBEAR's packaged per-env YAML where it is not empty, as a variant (benchmarks/tests/test_benchmarks_returns.py checks it
# against sb3_cbear/hyperparams), and the snapshots that ran before it (when the YAML was empty). A CBEAR *variant* cell is the
# constructor's defaults plus the variant, never the YAML (so a variant means the same on every dataset and in every
# snapshot); the "default" cell is what a user gets: the constructor plus the packaged YAML. Hence, on such a dataset,
# a variant cell whose settings are the YAML's is a "default" cell, and a "default" cell of an older snapshot ran the
# constructor's defaults, "yaml=off" in today's terms.
PACKAGED_CBEAR_YAML = {
    "halfcheetah": "clone=mse,q_weight=2.5,q_normalization=mean_abs,actor_wd=0,policy_delay=2,actor_clip=none,"
                   "pairs_in_batch=on,q_critic=first,target=smoothed,target_actor=on,fit_sigma=off,beta=0,"
                   "critic_clip=none,filter_norm=batch_mean,lr=0.001"}
BEFORE_PACKAGED_YAML = {"halfcheetah": frozenset({
    "0fa7f87", "15bde1f", "1d667df", "2ca0fe5", "2f8da2e", "3db1dec", "4b7e1d3", "4bf1b38", "86511a3", "8845240",
    "8dbb4eb", "b08d285", "ed39634", "ed90367", "f51358d", "f8c22cd", "f18291d"})}
YAML_OFF = "yaml=off"  # the constructor's defaults on a dataset whose packaged YAML sets CBEAR values

# Earlier packaged YAMLs and the snapshots that shipped each: a "default" cell of such a snapshot ran that YAML, a
# variant in today's terms. (No default cell ran on the first three: their cells were launched as explicit variant
# strings. Default cells of two snapshots ran the fourth, the YAML at the constructor's learning rate.)
_FIRST_HALFCHEETAH_YAML = "clone=mse,q_weight=2.5,q_normalization=mean_abs,actor_wd=0,policy_delay=2"
_SECOND_HALFCHEETAH_YAML = _FIRST_HALFCHEETAH_YAML + ",actor_clip=none"
_THIRD_HALFCHEETAH_YAML = _SECOND_HALFCHEETAH_YAML + ",pairs_in_batch=on,q_critic=first"
_FOURTH_HALFCHEETAH_YAML = (_THIRD_HALFCHEETAH_YAML + ",target=smoothed,target_actor=on,fit_sigma=off,beta=0,critic_clip=none,"
                            "filter_norm=batch_mean")  # at the constructor's learning rate, 3e-4
FORMER_PACKAGED_YAML = {"halfcheetah": {
    **dict.fromkeys(("64b959a", "2d2bcf2", "0de4ee8", "998d9a6", "07c4485", "dd1cdc4", "6a39fee", "c6e273a",
                     "1db7d34", "17a969c", "a827a3d", "d865341"), _FIRST_HALFCHEETAH_YAML),
    **dict.fromkeys(("1ea0cf2", "b6218b7", "846dcbc", "4d836c8", "d77d96a", "d9f3622", "2db3b8b", "f39a2ac",
                     "eff3709", "a236b96", "586b19a", "b58f5ee", "982aaca", "eed4290", "7d95b7c", "fda9d1e"),
                    _SECOND_HALFCHEETAH_YAML),
    **dict.fromkeys(("9b7836a", "ed0e664", "373c239", "6243f0e", "2e58020", "ffe4803", "0c1e277", "4e49047",
                     "bc785d9", "7f422e7", "11c170d", "bff3faa", "337d239", "ddf83b6", "0df2f70", "e802cf6",
                     "2c85044"), _THIRD_HALFCHEETAH_YAML),
    **dict.fromkeys(("444fb79", "545fcab"), _FOURTH_HALFCHEETAH_YAML)}}


def row_variant(row: dict[str, Any]) -> str:
    """A row's variant in today's terms: cells of a former default are relabeled (the CSV is left as written), and
    CBEAR cells are named after today's packaged YAML (``PACKAGED_CBEAR_YAML``)."""
    variant = str(row["variant"])
    algo, commit, ds = str(row.get("algo")), str(row.get("snapshot_commit", "")), str(row.get("dataset"))
    former = FORMER_DEFAULTS.get(algo, {}).get(commit)
    variant = variant if former is None else merge_variant(former, variant)
    if algo == "cbear" and ds in PACKAGED_CBEAR_YAML:
        if variant == "default" and commit in BEFORE_PACKAGED_YAML[ds]:
            return YAML_OFF
        if variant == "default" and commit in FORMER_PACKAGED_YAML.get(ds, {}):
            variant = FORMER_PACKAGED_YAML[ds][commit]
        if variant not in ("default", YAML_OFF) and variant_kwargs(algo, variant) == variant_kwargs(
                algo, PACKAGED_CBEAR_YAML[ds]):
            return "default"
    return variant


# Variant keys that change no operation of a train step, only its numbers (a learning rate): no step cost of their own.
COST_NEUTRAL_KEYS = frozenset({"lr"})


def calibration_variant(algo: str, variant: str, dataset: str) -> str:
    """The variant whose calibration entry a cell uses: the packaged YAML's settings for a "default" CBEAR cell,
    without the keys that cost nothing (``COST_NEUTRAL_KEYS``: the step with them is the step without them)."""
    if algo == "cbear" and variant == "default" and dataset in PACKAGED_CBEAR_YAML:
        variant = PACKAGED_CBEAR_YAML[dataset]
    if variant == "default":
        return variant
    kept = [part for part in variant.split(",") if part.partition("=")[0] not in COST_NEUTRAL_KEYS]
    return ",".join(kept) or "default"


def cell_key(row: dict[str, Any]) -> tuple[str, str, str, int, float]:
    return (str(row["dataset"]), str(row["algo"]), row_variant(row), int(row["seed"]), round(float(row["budget_s"]), 3))


def _float_or_none(value: str) -> float | None:
    """A variant value that may switch a setting off: "none" -> None, else a float."""
    return None if value == "none" else float(value)


def _on_off(value: str) -> bool:
    """A switch: "on" -> True, "off" -> False (anything else is an error, not a silent False)."""
    if value not in ("on", "off"):
        raise ValueError(f"expected 'on' or 'off', got {value!r}")
    return value == "on"


# variant "key=value[,key=value...]" of a cell -> constructor keywords and their types ("lambda" is λ, Table A3's name)
VARIANT_KEYS: dict[str, tuple[str, Any]] = {
    "lambda": ("quality_weight", float),
    "beta": ("entropy_weight", float),  # β of Eq. 7
    "objective": ("actor_objective", str),
    "filter": ("filter_weight", str),
    "filter_norm": ("filter_normalization", str),  # "batch_mean": cloning weights divided by their batch mean
    "clone": ("clone_loss", str),
    "pair_values": ("pair_values", str),
    "q_weight": ("q_weight", float),
    "q_normalization": ("q_normalization", str),
    "q_critic": ("q_term_critic", str),
    "bc_weight": ("bc_weight", float),
    "pairing": ("pairing", str),
    "neighbor_epsilon": ("neighbor_epsilon", float),
    "max_neighbors": ("max_neighbors", int),
    "actor_wd": ("actor_weight_decay", float),
    "policy_delay": ("policy_delay", int),
    "pairs_in_batch": ("partners_in_batch", _on_off),  # "on": the minibatch's second half is the first's partners
    "target": ("target_action", str),  # "smoothed": TD3's target policy smoothing
    "target_actor": ("target_actor", _on_off),  # "on": a Polyak-averaged actor for the TD target
    "fit_sigma": ("fit_log_std", _on_off),  # "off": no likelihood fit of σ beside the mean's squared error
    "test_action": ("test_action", str),  # a policy keyword: goes into policy_kwargs
    "actor_clip": ("actor_max_grad_norm", _float_or_none),  # "none": no clipping
    "critic_clip": ("critic_max_grad_norm", _float_or_none),
    "batch": ("batch_size", int),  # minibatch rows; with pairs_in_batch=on, half of them are the other half's partners
    "lr": ("learning_rate", float),  # every network's rate (the actor's follows it: actor_learning_rate=None)
    "yaml": ("", str),  # "yaml=off": no keyword; names the constructor's defaults (see PACKAGED_CBEAR_YAML)
}

POLICY_VARIANT_KEYS = {"test_action"}
# The keys a BEAR cell takes (the rest are CBEAR's; HybridBEAR, a CBEAR, takes them all). "lr" is not among them:
# BEAR's actor has its own rate (actor_learning_rate), so one "every network's rate" would mean something else there.
BEAR_VARIANT_KEYS = frozenset({"test_action", "batch", "actor_clip", "critic_clip"})


def variant_kwargs(algo: str, variant: str) -> dict[str, Any]:
    """``"objective=eq7,q_weight=1"`` -> ``{"actor_objective": "eq7", "q_weight": 1.0}``; ``"default"`` -> ``{}``."""
    if variant == "default":
        return {}
    kwargs: dict[str, Any] = {}
    for part in variant.split(","):
        key, sep, value = part.partition("=")
        if not sep or key not in VARIANT_KEYS:
            raise ValueError(f"unknown variant {variant!r}: expected 'default' or KEY=VALUE[,KEY=VALUE...] with KEY in "
                             f"{sorted(VARIANT_KEYS)}")
        if algo == "bear" and key not in BEAR_VARIANT_KEYS:
            raise ValueError(f"unknown variant {variant!r} for bear: its keys are {sorted(BEAR_VARIANT_KEYS)}")
        name, cast = VARIANT_KEYS[key]
        if key == "yaml":
            if value != "off":
                raise ValueError(f"unknown variant {variant!r}: 'yaml' takes only 'off' (the constructor's defaults)")
            continue
        if key in POLICY_VARIANT_KEYS:
            kwargs.setdefault("policy_kwargs", {})[name] = cast(value)
        else:
            kwargs[name] = cast(value)
    return kwargs


def variant_key(algo: str, variant: str, dataset: str) -> str:
    """The calibration entry of a variant cell: ``cbear[policy_delay=2]/halfcheetah``."""
    return f"{algo}[{variant}]/{dataset}"
