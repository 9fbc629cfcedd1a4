"""Model files saved before CBEAR was built from parts: their settings, read in today's terms.

Earlier versions saved CBEAR and HybridBEAR with one flat list of switches (``target_action``, ``q_term_critic``,
``clone_loss``, ...). A file whose switches spell one of today's parts is read as that part: the "td3" backbone, or
"sac"; HybridBEAR's fixed actor loss. A file that used a switch this version no longer has (a screened-out option,
e.g. ``pair_values="advantage"``) is refused, naming the switch: its weights were trained by a step this version
cannot run.
"""

from __future__ import annotations

from typing import Any

from sb3_cbear.common.messages import short_repr

# The switches of the flat form, with the value each backbone meant.
_BACKBONE_SWITCHES: dict[str, dict[str, Any]] = {
    "sac": {"target_action": "sample", "target_actor": False, "q_term_critic": "min", "policy_delay": 1,
            "fit_log_std": True},
    "td3": {"target_action": "smoothed", "target_actor": True, "q_term_critic": "first", "policy_delay": 2,
            "fit_log_std": False, "target_noise": 0.2, "target_noise_clip": 0.5, "entropy_weight": 0.0,
            "clone_loss": "mse"},
}
# Switches whose only kept value is this one (the others were measured and not kept).
_KEPT_ONLY = {"filter_weight": "exp", "pair_values": "td", "bc_weight": 0.0}
_RETIRED = ("target_action", "target_actor", "q_term_critic", "policy_delay", "fit_log_std", "target_noise",
            "target_noise_clip", "clone_loss", "filter_weight", "pair_values", "bc_weight", "q_normalization",
            "filter_normalization")


class RetiredSettingError(ValueError):
    """A model file was saved with a setting this version no longer has."""


def _refuse(source: str, owner: str, what: str) -> RetiredSettingError:
    return RetiredSettingError(f"{source}: this {owner} was saved by an earlier version with {what}, which this version "
                               "no longer has (its weights were trained by a step this version cannot run); load it "
                               "with the version that saved it")


def _require(data: dict[str, Any], expected: dict[str, Any], source: str, owner: str) -> None:
    for name, value in expected.items():
        if name in data and data[name] != value:
            raise _refuse(source, owner, f"{name}={short_repr(data[name])}")


def upgrade_cbear(data: dict[str, Any], source: str) -> dict[str, Any]:
    """A flat-form CBEAR's saved attributes in today's terms (a file of today's form is returned as it is)."""
    # (A HybridBEAR's file, told by its MMD weight, is left as it is: loading it as a CBEAR is refused by name later.)
    if "backbone" in data or "mmd_weight" in data or not any(name in data for name in _RETIRED):
        return data
    data = dict(data)
    objective = data.get("actor_objective", "filtered_bc")
    backbone = "td3" if data.get("target_actor") or data.get("target_action") == "smoothed" else "sac"
    switches = dict(_BACKBONE_SWITCHES[backbone])
    if objective == "eq7":
        switches.pop("clone_loss", None)  # Eq. 7 never cloned
    elif backbone == "sac":
        switches["clone_loss"] = "log_prob"
    _require(data, {**switches, **_KEPT_ONLY}, source, "CBEAR")
    q_weight = float(data.get("q_weight", 0.0))
    if q_weight > 0:
        # Today's Q terms: TD3+BC's normalized one with batch-mean weights ("filtered_bc"), Appendix A.4's raw one.
        normalized = objective == "filtered_bc"
        _require(data, {"q_normalization": "mean_abs" if normalized else "none",
                        "filter_normalization": "batch_mean" if normalized else "none"}, source, "CBEAR")
    else:
        _require(data, {"filter_normalization": "none"}, source, "CBEAR")
    for name in _RETIRED:
        data.pop(name, None)
    data["backbone"] = backbone
    pairing = data.get("pairing", "knn")
    # Settings the chosen parts do not read are None today.
    unread = {"entropy_weight": backbone != "sac", "max_filter_weight": objective != "filtered_bc",
              "neighbor_epsilon": pairing != "neighbor", "max_neighbors": pairing == "policy",
              "partners_in_batch": pairing != "knn"}
    for name, is_unread in unread.items():
        if is_unread:
            data[name] = None
    return data


# HybridBEAR's actor loss was CBEAR's with these switches fixed (§4.5): −Q − λ1·C + λ2·MMD − β·H.
_HYBRID_FIXED = {"actor_objective": "eq7", "q_weight": 1.0, "q_term_critic": "min", "q_normalization": "none",
                 "bc_weight": 0.0, "policy_delay": 1, "target_action": "sample", "target_actor": False,
                 "pair_values": "td"}
_HYBRID_UNREAD = ("actor_objective", "q_weight", "max_filter_weight", "actor_weight_decay", "filter_weight",
                  "filter_normalization", "clone_loss", "fit_log_std", "target_noise", "target_noise_clip", *_RETIRED)


def upgrade_hybrid(data: dict[str, Any], source: str) -> dict[str, Any]:
    """A HybridBEAR saved when it was a CBEAR subclass, in today's terms."""
    if "actor_objective" not in data or "mmd_weight" not in data:  # not a HybridBEAR's (a CBEAR's is refused by name)
        return data
    data = dict(data)
    _require(data, _HYBRID_FIXED, source, "HybridBEAR")
    for name in _HYBRID_UNREAD:
        data.pop(name, None)
    pairing = data.get("pairing", "neighbor")
    if pairing != "neighbor":
        data["neighbor_epsilon"] = None
    if pairing == "policy":
        data["max_neighbors"] = None
    if pairing != "knn":
        data["partners_in_batch"] = None
    return data
