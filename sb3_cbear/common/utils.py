"""Small helpers of the train steps."""

from __future__ import annotations

import ctypes
import os
import sys

import torch as th

from sb3_cbear.common.members import SINGLE, Members

_ALLOCATOR_CONFIGURED = False


def configure_cpu_allocator() -> bool:
    """Keep freed activation memory in the process heap instead of returning it to the OS (glibc only).

    Why: a train step allocates and frees the same few hundred-KB activation buffers every step. glibc serves blocks
    above its mmap threshold (128 KB at first) with fresh ``mmap`` pages and trims the heap top on free, so each
    step page-faults its activations in again; measured here on HalfCheetah shapes, batch 256, one thread, this cost
    CBEAR about 30% of its step time (28.1 → 19.5 ms, interleaved blocks in one process). Raising both thresholds to
    1 GiB keeps those pages mapped; the price is that the heap does not shrink below its peak.
    Process-wide and once; set ``SB3_CBEAR_NO_MALLOPT=1`` to leave the allocator alone.

    :return: whether the thresholds were changed
    """
    global _ALLOCATOR_CONFIGURED
    if _ALLOCATOR_CONFIGURED or os.environ.get("SB3_CBEAR_NO_MALLOPT") == "1" or not sys.platform.startswith("linux"):
        return _ALLOCATOR_CONFIGURED
    try:
        libc = ctypes.CDLL("libc.so.6")
    except OSError:  # musl or another libc: nothing to tune
        return False
    m_trim_threshold, m_mmap_threshold = -1, -3  # from glibc's malloc.h
    one_gib = 1 << 30
    _ALLOCATOR_CONFIGURED = bool(libc.mallopt(m_mmap_threshold, one_gib)) and bool(libc.mallopt(m_trim_threshold, one_gib))
    return _ALLOCATOR_CONFIGURED


def optimizer_step(
    optimizer: th.optim.Optimizer,
    loss: th.Tensor,
    params: list[th.nn.Parameter],
    max_grad_norm: float | None = None,
    members: Members = SINGLE,
) -> None:
    """Zero, backpropagate into ``params`` only, clip, step.

    ``backward(inputs=params)`` is why this exists: the actor's loss flows through the critic and the classifier,
    and restricting autograd to the actor's parameters skips their weight gradients entirely (less work than
    computing and then discarding them), and leaves their ``.grad`` untouched.

    With K stacked ``members`` the loss holds one value per member (each the mean over its own rows): their sum's
    gradient on member k's weights is member k's own; clipping is per member (``common/members.py``).
    """
    optimizer.zero_grad(set_to_none=True)
    members.total(loss).backward(inputs=params)
    if max_grad_norm is not None:
        members.clip_grad_norm_(params, max_grad_norm)
    optimizer.step()


@th.no_grad()
def soft_update(target_params: list[th.Tensor], source_params: list[th.Tensor], tau: float) -> None:
    """Polyak averaging θ′ ← τ·θ + (1 − τ)·θ′ (Algorithm 1, SoftUpdate), as two fused foreach ops."""
    th._foreach_mul_(target_params, 1.0 - tau)
    th._foreach_add_(target_params, source_params, alpha=tau)
