"""common/utils.FusedAdam: th.optim.Adam(fused=True)'s update bit for bit, its step without the general path."""

from __future__ import annotations

import pytest
import torch as th

from sb3_cbear import CBEAR
from sb3_cbear.common.utils import FusedAdam
from tests.algo_fixtures import pendulum_dataset, small_kwargs


def _params(seed: int = 0) -> list[th.nn.Parameter]:
    g = th.Generator().manual_seed(seed)
    return [th.nn.Parameter(th.randn(8, 5, generator=g)), th.nn.Parameter(th.randn(5, generator=g))]


def _run(cls, steps: int = 6, **kwargs) -> tuple[list[th.Tensor], dict]:
    params = _params()
    opt = cls(params, lr=1e-2, **kwargs)
    g = th.Generator().manual_seed(1)
    for _ in range(steps):
        for p in params:
            p.grad = th.randn(p.shape, generator=g)
        opt.step()
    return [p.detach().clone() for p in params], opt.state_dict()


@pytest.mark.parametrize("kwargs", [dict(), dict(weight_decay=0.1), dict(weight_decay=1.0, decoupled_weight_decay=True),
                                    dict(betas=(0.5, 0.9), eps=1e-6)])
def test_the_same_update_and_state_as_torch_s_fused_adam(kwargs):
    ours, ours_state = _run(FusedAdam, fused=True, **kwargs)
    torch_s, torch_state = _run(th.optim.Adam, fused=True, **kwargs)
    assert all(th.equal(a, b) for a, b in zip(ours, torch_s, strict=True))
    assert ours_state["param_groups"] == torch_state["param_groups"]
    for i, state in torch_state["state"].items():
        assert ours_state["state"][i].keys() == state.keys()
        assert all(th.equal(ours_state["state"][i][k], v) and ours_state["state"][i][k].dtype == v.dtype
                   for k, v in state.items())


def _count_general_steps(monkeypatch) -> list[int]:
    calls = [0]
    general = th.optim.Adam.step

    def counted(self, closure=None):
        calls[0] += 1
        return general(self, closure)

    monkeypatch.setattr(th.optim.Adam, "step", counted)
    return calls


def test_only_the_first_step_takes_the_general_path(monkeypatch):
    calls = _count_general_steps(monkeypatch)
    _run(FusedAdam, steps=6, fused=True)
    assert calls[0] == 1  # the first step makes the state the torch way; the next five call the kernel directly


@pytest.mark.parametrize("kwargs", [dict(fused=True, amsgrad=True), dict(fused=True, maximize=True), dict()])
def test_settings_it_does_not_handle_take_the_general_path(monkeypatch, kwargs):
    calls = _count_general_steps(monkeypatch)
    ours, _ = _run(FusedAdam, steps=4, **kwargs)
    assert calls[0] == 4
    assert all(th.equal(a, b) for a, b in zip(ours, _run(th.optim.Adam, steps=4, **kwargs)[0], strict=True))


def test_a_torch_adam_state_continues_bit_for_bit():
    params, reference = _params(), _params()
    first = th.optim.Adam(params, lr=1e-2, fused=True)
    g = th.Generator().manual_seed(2)
    grads = [[th.randn(p.shape, generator=g) for p in params] for _ in range(5)]
    for step in grads[:2]:
        for p, grad in zip(params, step, strict=True):
            p.grad = grad.clone()
        first.step()
    ours = FusedAdam(params, lr=1e-2, fused=True)
    ours.load_state_dict(first.state_dict())
    alone = th.optim.Adam(reference, lr=1e-2, fused=True)
    for i, step in enumerate(grads):
        if i < 2:
            for p, grad in zip(reference, step, strict=True):
                p.grad = grad.clone()
            alone.step()
            continue
        for p, q, grad in zip(params, reference, step, strict=True):
            p.grad, q.grad = grad.clone(), grad.clone()
        ours.step()
        alone.step()
    assert all(th.equal(a, b) for a, b in zip(params, reference, strict=True))


def test_the_policies_use_it_for_their_default_adam_only():
    data = pendulum_dataset()
    model = CBEAR("MlpPolicy", dataset=data, **small_kwargs())
    assert {type(o) for o in model.policy.optimizers().values()} == {FusedAdam}
    plain = CBEAR("MlpPolicy", dataset=data, **small_kwargs(policy_kwargs=dict(optimizer_kwargs=dict(fused=False))))
    assert {type(o) for o in plain.policy.optimizers().values()} == {th.optim.Adam}
