"""Timing on a noisy shared machine: interleaved blocks and paired ratios (``speed.py``, ``returns.py``'s calibration).

A *runner* is a callable ``runner(n) -> ms per step`` that runs ``n`` steps of one algorithm (one of our models in
this process, or a d3rlpy peer in its worker process, ``peers/protocol.py``). :func:`interleaved_blocks` times every
runner in rounds: each round runs one block of every runner, in an order rotated each round, so all runners are
sampled over the same stretches of time and a change of machine load hits them alike. A ratio of two runners is then
:func:`paired_ratio`: the median over rounds of the ratio of their two blocks of the same round.

Standard library only (numpy is imported where a function needs it), so the peer venv can import it too.
"""

from __future__ import annotations

import statistics
import time
from collections.abc import Callable, Mapping
from typing import Any

Runner = Callable[[int], float]


def train_ms_per_step(model: Any, n: int, batch_size: int | None = None,
                      sync: Callable[[], None] | None = None) -> float:
    """Wall ms per step of ``n`` consecutive ``model.train`` gradient steps (batch: the model's own by default).

    :param sync: waits for the device's queued work before each clock read (``flops.synchronizer``: a GPU step is
        queued, not done, when ``train`` returns); None on CPU.
    """
    if sync is not None:
        sync()
    t0 = time.perf_counter()
    model.train(gradient_steps=n, batch_size=model.batch_size if batch_size is None else batch_size)
    if sync is not None:
        sync()
    return (time.perf_counter() - t0) * 1e3 / n


def steps_for(ms_per_step: float, block_seconds: float, min_steps: int = 2, max_steps: int | None = None) -> int:
    """Steps that fill about ``block_seconds`` at ``ms_per_step``, at least ``min_steps`` (at most ``max_steps``)."""
    steps = max(min_steps, int(round(block_seconds * 1e3 / max(ms_per_step, 1e-3))))
    return steps if max_steps is None else min(max_steps, steps)


def warm_up(runner: Runner, seconds: float, min_steps: int = 3) -> tuple[int, float]:
    """Untimed steps until ``seconds`` have passed (at least ``min_steps``). :return: (steps, last ms/step)"""
    t0 = time.perf_counter()
    ms, done = runner(min_steps), min_steps
    while time.perf_counter() - t0 < seconds:
        ms = runner(1)
        done += 1
    return done, ms


def interleaved_blocks(
    runners: Mapping[Any, Runner],
    seconds_each: float = 0.0,
    block_seconds: float | None = None,
    min_rounds: int = 5,
    *,
    block_steps: Mapping[Any, int] | None = None,
    rounds: int | None = None,
    max_steps: int = 200,
    first_steps: int = 3,
) -> tuple[dict[Any, list[float]], int]:
    """ms/step blocks of every runner, in interleaved rounds (one block of each per round, order rotated each round).

    Block sizes: ``block_steps[k]`` steps in every block of runner ``k`` when given; otherwise ``first_steps`` in the
    first block, then each block sized to about ``block_seconds`` from the runner's running median (2 to
    ``max_steps`` steps). Rounds: exactly ``rounds`` when given; otherwise until about ``seconds_each`` per runner has
    passed, at least ``min_rounds``. Every runner gets the same number of rounds.

    :return: (blocks, number of rounds)
    """
    if block_steps is None and block_seconds is None:
        raise ValueError("interleaved_blocks: give block_steps (fixed sizes) or block_seconds (sizes from the median)")
    keys = list(runners)
    blocks: dict[Any, list[float]] = {k: [] for k in keys}
    size = dict(block_steps) if block_steps is not None else dict.fromkeys(keys, first_steps)
    t0, n_rounds = time.time(), 0

    def more() -> bool:
        if rounds is not None:
            return n_rounds < rounds
        return time.time() - t0 < seconds_each * len(keys) or n_rounds < min_rounds

    while more():
        shift = n_rounds % len(keys)
        for k in keys[shift:] + keys[:shift]:
            blocks[k].append(float(runners[k](size[k])))
            if block_steps is None:
                size[k] = steps_for(statistics.median(blocks[k]), block_seconds, 2, max_steps)
        n_rounds += 1
    return blocks, n_rounds


def paired_ratio(numerator_blocks: list[float], denominator_blocks: list[float]) -> float | None:
    """Median over rounds of numerator / denominator measured in the same round (None without a usable pair)."""
    pairs = [a / b for a, b in zip(numerator_blocks, denominator_blocks, strict=False) if b > 0]
    return statistics.median(pairs) if pairs else None


def quantiles(values: list[float]) -> tuple[float, float, float]:
    """(median, 25th, 75th percentile) of ``values`` (numpy's linear interpolation)."""
    import numpy as np

    q25, q50, q75 = np.percentile(np.asarray(values, dtype=float), [25, 50, 75])
    return float(q50), float(q25), float(q75)
