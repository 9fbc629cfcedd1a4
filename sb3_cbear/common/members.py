"""Members: K independent runs of one algorithm trained by one train step (issue 14).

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
- losses: each network's loss is a mean over rows, so the stacked loss is scaled by K (:attr:`Members.count`): the sum
  of the K members' means, whose gradient on member k's weights is exactly member k's own;
- batch statistics (TD3+BC's mean |Q|, the cloning weights' batch mean): per member (:meth:`Members.batch_mean`);
- gradient clipping: per member, over that member's slice of every parameter (:meth:`Members.clip_grad_norm_`);
- the optimizers are elementwise (Adam), so one optimizer over stacked tensors is K optimizers.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch as th


class Members:
    """How a train step's rows map to runs: one model (no generators) or K stacked ones (one generator each).

    :param generators: member k's random generator, for k = 0..K-1 (None: one model, drawing from torch's global
        generator)
    """

    def __init__(self, generators: Sequence[th.Generator] | None = None) -> None:
        self.generators = None if generators is None else list(generators)
        self.count = 1 if self.generators is None else len(self.generators)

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
        """The mean of each member's rows: (K,); a scalar for one model."""
        if self.generators is None:
            return x.mean()
        return x.reshape(self.count, -1).mean(1)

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
