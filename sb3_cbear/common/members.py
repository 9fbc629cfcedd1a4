"""Members: K independent runs of one algorithm trained by one train step.

A train step sees its minibatch as rows. With one model (``SINGLE``) the rows are that model's, every random draw
comes from torch's global generator (the model's own stream, swapped in by ``OfflineAlgorithm._own_rng``) and every
helper below is the plain torch call the step made before members existed, so a single model's arithmetic and
random stream are unchanged. With K members (:class:`Members` with K generators) the rows are K equal, contiguous
blocks, member k's first: every network holds K stacked copies of its weights (:class:`StackedLinear`, or an
ensemble layer K·C wide) and applies member k's to member k's block, so one batched GEMM serves all K runs and the
per-operation overhead that dominates a batch-256 step is paid once for K seeds.

What keeps the members independent runs, each equal to ``algo_class(..., seed=k)`` trained alone:

- randomness: member k draws from its own generator, started from model k's stream, with the shapes the single run
  draws, in the same order (``randn_like``, ``rand``, ``randint`` below);
- losses: each network's loss is one value per member, each a mean over that member's rows (:meth:`Members.
  member_means`), and the optimizer steps on their sum (:meth:`Members.total`), whose gradient on member k's weights
  is exactly member k's own loss's; the logged values are per member too, so each member's log is its own run's;
- batch statistics (TD3+BC's mean |Q|, the cloning weights' batch mean): per member (:meth:`Members.batch_mean`);
- gradient clipping: per member, over that member's slice of every parameter (:meth:`Members.clip_grad_norm_`);
- the optimizers are elementwise (Adam), so one optimizer over stacked tensors is K optimizers.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import torch as th


class Members:
    """How a train step's rows map to runs: one model (no generators) or K stacked ones (one generator each).

    :param generators: member k's random generator, for k = 0..K-1 (None: one model, drawing from torch's global
        generator)
    :param seeds: member k's model's seed (what a message about member k names), K of them or None
    :param loggers: member k's logger, where its own training values are written (None for a member: nowhere), K of
        them or None (no member logs)
    """

    def __init__(self, generators: Sequence[th.Generator] | None = None, seeds: Sequence[int | None] | None = None,
                 loggers: Sequence[Any] | None = None) -> None:
        self.generators = None if generators is None else list(generators)
        self.count = 1 if self.generators is None else len(self.generators)
        for name, given in (("seeds", seeds), ("loggers", loggers)):
            if given is not None and len(given) != self.count:
                raise ValueError(f"Members: {name} must have one entry per member ({self.count}), got {len(given)}")
        self.seeds = list(seeds) if seeds is not None else [None] * self.count
        self.loggers = list(loggers) if loggers is not None else [None] * self.count

    @property
    def stacked(self) -> bool:
        return self.generators is not None

    # --- random draws: per member, with the shapes the single run draws ---
    def _per_member(self, shape: Sequence[int]) -> tuple[int, ...]:
        rows = int(shape[0])
        if rows % self.count:
            raise ValueError(f"{rows} rows do not split into {self.count} equal member blocks")
        return (rows // self.count, *shape[1:])

    def randn_like(self, like: th.Tensor) -> th.Tensor:
        """Standard normal noise of ``like``'s shape."""
        if self.generators is None:
            return th.randn_like(like)
        shape = self._per_member(like.shape)
        return th.cat([th.randn(shape, generator=g, dtype=like.dtype, device=like.device) for g in self.generators])

    def randn(self, shape: Sequence[int], device: th.device, dtype: th.dtype = th.float32) -> th.Tensor:
        """Standard normal noise; ``shape[0]`` counts the rows of all members."""
        if self.generators is None:
            return th.randn(*shape, device=device, dtype=dtype)
        per = self._per_member(shape)
        return th.cat([th.randn(per, generator=g, dtype=dtype, device=device) for g in self.generators])

    def rand(self, shape: Sequence[int], device: th.device, dtype: th.dtype = th.float32) -> th.Tensor:
        """U[0, 1) draws; ``shape[0]`` counts the rows of all members."""
        if self.generators is None:
            return th.rand(tuple(shape), device=device, dtype=dtype)
        per = self._per_member(shape)
        return th.cat([th.rand(per, generator=g, dtype=dtype, device=device) for g in self.generators])

    def randint(self, high: int, rows_per_member: int, device: th.device) -> th.Tensor:
        """``rows_per_member`` uniform integers in [0, high) per member: (K·rows_per_member,)."""
        if self.generators is None:
            return th.randint(high, (rows_per_member,), device=device)
        return th.cat([th.randint(high, (rows_per_member,), generator=g, device=device) for g in self.generators])

    # --- row layout: each member's rows are one contiguous block ---
    def rows_cat(self, tensors: Sequence[th.Tensor]) -> th.Tensor:
        """``th.cat(tensors)`` along rows, member by member: member k's block is its blocks of every tensor."""
        if self.generators is None:
            return th.cat(list(tensors))
        k = self.count
        return th.cat([t.reshape(k, -1, *t.shape[1:]) for t in tensors], 1).flatten(0, 1)

    def rows_chunk(self, x: th.Tensor, chunks: int) -> tuple[th.Tensor, ...]:
        """``x.chunk(chunks)`` along rows, within each member's block (the inverse of :meth:`rows_cat`)."""
        if self.generators is None:
            return x.chunk(chunks)
        blocks = x.reshape(self.count, chunks, -1, *x.shape[1:])
        return tuple(blocks[:, i].flatten(0, 1) for i in range(chunks))

    def batch_mean(self, x: th.Tensor) -> th.Tensor:
        """The mean of each member's rows, broadcastable against ``x`` (a scalar for one model)."""
        if self.generators is None:
            return x.mean()
        means = x.reshape(self.count, -1).mean(1)
        return means.repeat_interleave(x.shape[0] // self.count).view(-1, *([1] * (x.dim() - 1)))

    def member_means(self, x: th.Tensor) -> th.Tensor:
        """The mean of each member's rows (over every other dimension too): (K,); a scalar for one model."""
        if self.generators is None:
            return x.mean()
        return x.reshape(self.count, -1).mean(1)

    def row_means(self, x: th.Tensor, dim: int) -> th.Tensor:
        """``x.mean(dim)`` where ``dim`` holds the rows, per member: the member axis K takes ``dim``'s place (one
        model: ``x.mean(dim)`` itself). The Q-ensemble's (C, K·N) values give (C, K)."""
        if self.generators is None:
            return x.mean(dim)
        return x.unflatten(dim, (self.count, -1)).mean(dim + 1)

    def member_max(self, x: th.Tensor) -> th.Tensor:
        """The largest value of each member's rows: (K,); a scalar for one model."""
        if self.generators is None:
            return x.max()
        return x.reshape(self.count, -1).amax(1)

    def per_member(self, values: th.Tensor) -> th.Tensor:
        """A tensor of one value per member ((1,) for one model, (K,) stacked: BEAR's α) as logged: a scalar for one
        model, (K,) for K."""
        return values.mean() if self.generators is None else values.reshape(self.count)

    def total(self, loss: th.Tensor) -> th.Tensor:
        """What the optimizer minimizes: one model's loss itself; K members' (K,) losses summed (each member's
        gradient is its own loss's, as :meth:`member_means` keeps the rows apart)."""
        if self.generators is None:
            return loss
        if loss.numel() != self.count:
            raise ValueError(f"a loss of {self.count} stacked members must hold one value per member, got shape "
                             f"{tuple(loss.shape)} (a mean over all members' rows mixes their runs)")
        return loss.sum()

    def per_row(self, values: th.Tensor, rows: int) -> th.Tensor:
        """A per-member value (K,) repeated over each member's ``rows // K`` rows (one model: as it is)."""
        if self.generators is None:
            return values
        return values.repeat_interleave(rows // self.count)

    # --- the optimizer step ---
    def clip_grad_norm_(self, params: list[th.Tensor], max_norm: float) -> None:
        """Clip each member's gradient to ``max_norm`` over its own slices of ``params`` (torch's rule per member)."""
        if self.generators is None:
            th.nn.utils.clip_grad_norm_(params, max_norm, foreach=True)
            return
        grads = [p.grad.view(self.count, -1) for p in params if p.grad is not None]
        if not grads:
            return
        total = th.stack([g.pow(2).sum(1) for g in grads]).sum(0).sqrt()  # (K,)
        # torch: clip_coef = max_norm / (total_norm + 1e-6), applied when below 1.
        coef = (max_norm / (total + 1e-6)).clamp(max=1.0).unsqueeze(1)
        for g in grads:
            g.mul_(coef)


SINGLE = Members()
"""One model: the rows are its own, draws come from torch's global generator."""
