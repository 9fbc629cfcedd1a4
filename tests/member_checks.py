"""What "member k equals its single-seed run" means in the tests (issue 14): one comparison, shared by the tests of
the member-batched engine (``test_members.py``) and of ``train_seeds`` (``test_seeds.py``)."""

from __future__ import annotations

import torch as th

# Members and single runs differ by float32 rounding only (batched GEMMs sum in another order): every tensor within
# this fraction of its largest magnitude. Measured after 6 steps of the small test models: at most 1.3e-4.
RELATIVE_TOLERANCE = 1e-3


def saved_state(model) -> dict[str, object]:
    """Every saved tensor and number of a model, flattened by name: all networks and observation statistics, every
    optimizer's state (Adam's moments and step counts), the algorithm's own tensors (BEAR's log α)."""
    flat: dict[str, object] = {}

    def walk(prefix: str, value: object) -> None:
        if isinstance(value, dict):
            for k, v in value.items():
                walk(f"{prefix}.{k}", v)
        elif isinstance(value, (list, tuple)):
            for i, v in enumerate(value):
                walk(f"{prefix}.{i}", v)
        else:
            flat[prefix] = value.detach().clone() if isinstance(value, th.Tensor) else value

    walk("params", model.get_parameters())
    for name in model._get_torch_save_params()[1]:
        walk(name, getattr(model, name))
    return flat


def flat_tensors(model) -> dict[str, th.Tensor]:
    """The tensors of :func:`saved_state`, in float64 for comparing."""
    return {name: value.double() for name, value in saved_state(model).items() if isinstance(value, th.Tensor)}


def _rounding_driven(model) -> set[str]:
    """The classifier's last score-layer bias and its Adam moments. C = σ(f(s, a1, a2) − f(s, a2, a1)) cancels that
    bias, so its gradient is 0 in exact arithmetic and only rounding moves it (Adam turns a 1e-9 gradient into a
    step of up to lr): it is compared against lr instead."""
    if not hasattr(model.policy, "classifier"):
        return set()
    names = [name for name, _ in model.policy.classifier.named_parameters()]
    last = len(names) - 1
    return {f"params.policy.classifier.{names[last]}",
            *(f"params.policy.classifier.optimizer.state.{last}.{key}" for key in ("exp_avg", "exp_avg_sq"))}


def assert_member_close(member, single, relative_tolerance: float = RELATIVE_TOLERANCE) -> None:
    """``member`` (trained stacked) is ``single`` (trained alone): the same random stream and counters exactly, every
    tensor within float32 rounding."""
    assert member.num_timesteps == single.num_timesteps and member._n_updates == single._n_updates
    assert th.equal(member.torch_rng_state(), single.torch_rng_state()), "the random streams differ"
    a, b = flat_tensors(member), flat_tensors(single)
    assert a.keys() == b.keys(), sorted(set(a) ^ set(b))[:5]
    noise_only = _rounding_driven(single)
    lr_bound = 2 * 3e-4 * max(single.num_timesteps, 1)  # two runs, each at most lr per Adam step
    failures = []
    for name, expected in b.items():
        difference = (a[name] - expected).abs().max().item() if expected.numel() else 0.0
        if name in noise_only:
            allowed = lr_bound if name.startswith("params.policy.") else 1e-5
        else:
            allowed = relative_tolerance * expected.abs().max().item() + 1e-7 if expected.numel() else 0.0
        if difference > allowed:
            failures.append(f"{name}: {difference:.3g} > {allowed:.3g}")
    assert not failures, f"{len(failures)} of {len(b)} tensors differ: {failures[:3]}"
