"""Small helpers of the train steps."""

from __future__ import annotations

import torch as th


def optimizer_step(
    optimizer: th.optim.Optimizer, loss: th.Tensor, params: list[th.nn.Parameter], max_grad_norm: float | None = None
) -> None:
    """Zero, backpropagate into ``params`` only, clip, step.

    ``backward(inputs=params)`` is why this exists: the actor's loss flows through the critic and the classifier,
    and restricting autograd to the actor's parameters skips their weight gradients entirely (less work than
    computing and then discarding them), and leaves their ``.grad`` untouched.
    """
    optimizer.zero_grad(set_to_none=True)
    loss.backward(inputs=params)
    if max_grad_norm is not None:
        th.nn.utils.clip_grad_norm_(params, max_grad_norm, foreach=True)
    optimizer.step()


@th.no_grad()
def soft_update(target_params: list[th.Tensor], source_params: list[th.Tensor], tau: float) -> None:
    """Polyak averaging θ′ ← τ·θ + (1 − τ)·θ′ (Algorithm 1, SoftUpdate), as two fused foreach ops."""
    th._foreach_mul_(target_params, 1.0 - tau)
    th._foreach_add_(target_params, source_params, alpha=tau)
