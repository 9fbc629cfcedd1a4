"""The rows already in ``benchmarks/results/returns.csv``: their variants, in the short keys of their time, read in
today's terms. Used for those rows only, never to launch a cell (a new cell's variant is constructor keywords:
``returns_variants.py``).

Each of those rows ran at its snapshot commit, which fixes its meaning; its variant string was written in the benchmark's
former vocabulary (``lambda``, ``clone``, ``q_critic``, ``pairs_in_batch=on``, ...) relative to the constructor's
defaults as they were before CBEAR's decomposition into backbone x objective x pairing (``OLD_CBEAR_DEFAULTS``). Three
steps read such a row:

1. :func:`legacy_label`: cells of a former default or a former packaged YAML are relabeled in that vocabulary
   (``FORMER_*``, ``BEFORE_PACKAGED_YAML``: the CSV is left as written);
2. :func:`legacy_variant_kwargs`: the label as the keyword arguments of the constructor of that time;
3. :func:`legacy_in_todays_arguments`: those as today's constructor arguments where they translate exactly, or None
   where they use an option that no longer exists (``pair_values``, ``filter_weight="binary"``, ``bc_weight``, a Q
   term without the normalization today's objective applies, a backbone mixed from SAC's and TD3's parts, ...).

The aggregate keeps the labels of step 1 (README's and CLAIMS.md's tables name them); step 3 says which historical cell
a new cell repeats (``returns_variants.finished_keys``) and which is today's packaged YAML.
"""

from __future__ import annotations

import functools
from typing import Any

# ------------------------------------------------------------------------------------------------------------------
# 1. Relabeling: the former defaults and packaged YAMLs, by snapshot commit
# ------------------------------------------------------------------------------------------------------------------
# What CBEAR's "default" ran in the snapshots of sb3_cbear taken before today's default, in the legacy variant terms.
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

# BEAR's test-time action became the authors' argmax of Q over 10 policy samples in 93a4623; the BEAR cells of the
# snapshots before it executed tanh of the mean.
FORMER_BEAR_DEFAULTS = {commit: "test_action=mean" for commit in PRE_ISSUE13_SNAPSHOTS}
FORMER_DEFAULTS = {"cbear": FORMER_CBEAR_DEFAULTS, "bear": FORMER_BEAR_DEFAULTS}

# Today's packaged CBEAR YAML (returns_variants.PACKAGED_CBEAR_YAML) in the legacy vocabulary: the label the
# historical cells that ran it carry, and README's tables print (benchmarks/tests/test_benchmarks_returns.py checks that it
# translates into today's YAML).
LEGACY_PACKAGED_CBEAR_YAML = {
    "halfcheetah": "clone=mse,q_weight=2.5,q_normalization=mean_abs,actor_wd=0,policy_delay=2,actor_clip=none,"
                   "pairs_in_batch=on,q_critic=first,target=smoothed,target_actor=on,fit_sigma=off,beta=0,"
                   "critic_clip=none,filter_norm=batch_mean,lr=0.001"}
# The snapshots that ran before a CBEAR YAML was packaged (their "default" cells ran the constructor's defaults).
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


def merge_variant(base: str, variant: str) -> str:
    """``variant``'s keys laid over ``base``'s (both "k=v,k=v"; "default" is empty), in base's key order first."""
    merged: dict[str, str] = {}
    for part in [*base.split(","), *([] if variant == "default" else variant.split(","))]:
        if part and part != "default":
            key, _, value = part.partition("=")
            merged[key] = value
    return ",".join(f"{k}={v}" for k, v in merged.items()) or "default"


def legacy_label(row: dict[str, Any]) -> str:
    """A historical row's variant in the legacy vocabulary, relative to the constructor's defaults before the
    decomposition: the cells of a former default are relabeled, a "default" CBEAR cell of a snapshot before the
    packaged YAML is ``YAML_OFF`` and one of a snapshot with an earlier YAML that YAML (the CSV is left as written)."""
    variant = str(row["variant"])
    algo, commit, ds = str(row.get("algo")), str(row.get("snapshot_commit", "")), str(row.get("dataset"))
    former = FORMER_DEFAULTS.get(algo, {}).get(commit)
    variant = variant if former is None else merge_variant(former, variant)
    if algo == "cbear" and ds in LEGACY_PACKAGED_CBEAR_YAML and variant == "default":
        if commit in BEFORE_PACKAGED_YAML[ds]:
            return YAML_OFF
        return FORMER_PACKAGED_YAML.get(ds, {}).get(commit, variant)
    return variant


# ------------------------------------------------------------------------------------------------------------------
# 2. The legacy short keys -> the constructor keywords of their time
# ------------------------------------------------------------------------------------------------------------------
def _float_or_none(value: str) -> float | None:
    """A value that may switch a setting off: "none" -> None, else a float."""
    return None if value == "none" else float(value)


def _on_off(value: str) -> bool:
    """A switch: "on" -> True, "off" -> False (anything else is an error, not a silent False)."""
    if value not in ("on", "off"):
        raise ValueError(f"expected 'on' or 'off', got {value!r}")
    return value == "on"


# legacy key -> (the constructor keyword of its time, its type) ("lambda" is λ, Table A3's name)
LEGACY_VARIANT_KEYS: dict[str, tuple[str, Any]] = {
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
    "yaml": ("", str),  # "yaml=off": no keyword; names the constructor's defaults (see LEGACY_PACKAGED_CBEAR_YAML)
}
LEGACY_POLICY_KEYS = {"test_action"}
# The keys a BEAR cell took (the rest were CBEAR's; HybridBEAR, then a CBEAR, took them all).
LEGACY_BEAR_KEYS = frozenset({"test_action", "batch", "actor_clip", "critic_clip"})
# Cost-neutral legacy keys (a learning rate changes no operation of the step): see returns_variants.COST_NEUTRAL_KEYS.
LEGACY_COST_NEUTRAL_KEYS = frozenset({"lr"})


def legacy_variant_kwargs(algo: str, variant: str) -> dict[str, Any]:
    """A legacy label as the constructor keywords of its time: ``"objective=eq7,q_weight=1"`` ->
    ``{"actor_objective": "eq7", "q_weight": 1.0}``; ``"default"`` and ``YAML_OFF`` -> ``{}``."""
    if variant == "default":
        return {}
    kwargs: dict[str, Any] = {}
    for part in variant.split(","):
        key, sep, value = part.partition("=")
        if not sep or key not in LEGACY_VARIANT_KEYS:
            raise ValueError(f"unknown legacy variant {variant!r}: expected 'default' or KEY=VALUE[,KEY=VALUE...] with "
                             f"KEY in {sorted(LEGACY_VARIANT_KEYS)}")
        if algo == "bear" and key not in LEGACY_BEAR_KEYS:
            raise ValueError(f"unknown legacy variant {variant!r} for bear: its keys were {sorted(LEGACY_BEAR_KEYS)}")
        name, cast = LEGACY_VARIANT_KEYS[key]
        if key == "yaml":
            if value != "off":
                raise ValueError(f"unknown legacy variant {variant!r}: 'yaml' takes only 'off'")
            continue
        if key in LEGACY_POLICY_KEYS:
            kwargs.setdefault("policy_kwargs", {})[name] = cast(value)
        else:
            kwargs[name] = cast(value)
    return kwargs


# ------------------------------------------------------------------------------------------------------------------
# 3. The constructor keywords of their time -> today's constructor arguments (where exact)
# ------------------------------------------------------------------------------------------------------------------
# CBEAR's defaults before the decomposition (commit 5d9867b), the frame every legacy label is relative to (the
# relabeling above has already moved older cells into it). actor_weight_decay None meant 1.0 for "filtered_bc", else 0.
OLD_CBEAR_DEFAULTS: dict[str, Any] = {
    "actor_objective": "filtered_bc", "quality_weight": 1.0, "entropy_weight": 0.01, "filter_weight": "exp",
    "max_filter_weight": 20.0, "filter_normalization": "none", "actor_weight_decay": None, "clone_loss": "log_prob",
    "q_weight": 0.0, "q_normalization": "none", "q_term_critic": "min", "bc_weight": 0.0, "pairing": "knn",
    "neighbor_epsilon": 0.01, "max_neighbors": 10, "pair_values": "td", "policy_delay": 1, "partners_in_batch": False,
    "target_action": "sample", "target_noise": 0.2, "target_noise_clip": 0.5, "target_actor": False,
    "fit_log_std": True,
}
# The removed options that made up each of today's backbones (the brief of the decomposition: backbone="td3" is TD3's
# target, Q1 term, delay 2, squared-error cloning, no σ and no entropy term; "sac" Algorithm 1's).
OLD_BACKBONE_FORMS: dict[str, dict[str, Any]] = {
    "td3": {"clone_loss": "mse", "target_action": "smoothed", "target_noise": 0.2, "target_noise_clip": 0.5,
            "target_actor": True, "q_term_critic": "first", "policy_delay": 2, "fit_log_std": False,
            "entropy_weight": 0.0},
    "sac": {"clone_loss": "log_prob", "target_action": "sample", "target_actor": False, "q_term_critic": "min",
            "policy_delay": 1, "fit_log_std": True},
}
# The arguments every algorithm shares (OfflineAlgorithm's), the same then and now
_SHARED = ("learning_rate", "batch_size", "actor_max_grad_norm", "critic_max_grad_norm")


def _old_cbear_in_todays_terms(given: dict[str, Any]) -> dict[str, Any] | None:
    """The old CBEAR keywords ``given`` (besides the shared ones) as today's part settings, all of them resolved, or
    None where no choice of today's parts computes the same step."""
    old = {**OLD_CBEAR_DEFAULTS, **given}
    objective, q = old["actor_objective"], old["q_weight"]
    if old["actor_weight_decay"] is None:
        old["actor_weight_decay"] = 1.0 if objective == "filtered_bc" else 0.0
    if old["filter_weight"] != "exp" or old["pair_values"] != "td" or old["bc_weight"] != 0:
        return None  # binary filter weights, critic / advantage pair values, Eq. 7's cloning term: removed
    backbone = next((name for name, form in OLD_BACKBONE_FORMS.items()
                     if all(old[k] == v for k, v in form.items())), None)
    if backbone is None:
        return None  # a mix of SAC's and TD3's parts (e.g. TD3's cloning with SAC's target)
    if objective == "filtered_bc":
        # today's Q term is TD3+BC's: −α·Q / mean|Q|, the cloning weights at batch mean 1; without a Q term, neither
        if q != 0 and (old["q_normalization"] != "mean_abs" or old["filter_normalization"] != "batch_mean"):
            return None
        if q == 0 and old["filter_normalization"] != "none":
            return None
    elif backbone == "td3" or old["filter_normalization"] != "none" or (q != 0 and old["q_normalization"] != "none"):
        return None  # Eq. 7's Q term is the plain ensemble minimum, on the stochastic actor
    pairing = old["pairing"]
    if old["partners_in_batch"] and pairing != "knn":
        return None
    settings = {"backbone": backbone, "actor_objective": objective, "quality_weight": old["quality_weight"],
                "q_weight": q, "actor_weight_decay": old["actor_weight_decay"], "pairing": pairing}
    if backbone == "sac":
        settings["entropy_weight"] = old["entropy_weight"]
    if objective == "filtered_bc":
        settings["max_filter_weight"] = old["max_filter_weight"]
    if pairing == "neighbor":
        settings["neighbor_epsilon"] = old["neighbor_epsilon"]
    if pairing in ("knn", "neighbor"):
        settings["max_neighbors"] = old["max_neighbors"]
    if pairing == "knn":
        settings["partners_in_batch"] = old["partners_in_batch"]
    return settings


@functools.lru_cache(maxsize=None)
def _todays_defaults(parts: tuple[tuple[str, str], ...] = ()) -> dict[str, Any]:
    """Today's CBEAR with these parts (none: the constructor's own), built without networks and read back: every
    argument's value at its default."""
    from sb3_cbear import CBEAR

    model = CBEAR("MlpPolicy", None, None, _init_setup_model=False, **dict(parts))
    return {name: getattr(model, name, None) for name in CBEAR.argument_checks()}


def legacy_in_todays_arguments(algo: str, variant: str) -> dict[str, Any] | None:
    """A legacy label (after :func:`legacy_label`) as today's constructor arguments beyond today's defaults (what a
    variant cell would pass today), or None where it does not translate exactly (or is no legacy label at all).

    ``YAML_OFF`` and ``"default"`` translate to ``{}``.
    """
    try:
        old = legacy_variant_kwargs(algo, variant)
    except ValueError:
        return None
    today: dict[str, Any] = {k: old.pop(k) for k in _SHARED if k in old}
    policy_kwargs = old.pop("policy_kwargs", None)
    if old:
        if algo != "cbear":
            return None  # HybridBEAR is no longer a CBEAR: its legacy CBEAR keys do not carry over
        settings = _old_cbear_in_todays_terms(old)
        if settings is None:
            return None
        parts = ("backbone", "actor_objective", "pairing")
        defaults = {**_todays_defaults(tuple((k, settings[k]) for k in parts)),
                    **{k: _todays_defaults()[k] for k in parts}}  # the parts' settings, and the parts themselves
        today = {**{k: v for k, v in settings.items() if defaults.get(k) != v}, **today}
    if policy_kwargs:
        today["policy_kwargs"] = policy_kwargs
    return today
