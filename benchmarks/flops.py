"""FLOPs of one train step and its distance to this machine's sgemm floor.

Only torch is needed, so this module is imported both by ``benchmarks/speed.py``
(main env) and by the d3rlpy peer script (``benchmarks/peers/d3rlpy_step.py``,
peer venv, same torch 2.13 CPU wheel).

    from benchmarks.flops import count_flops, floor_seconds, profile_step, sgemm_rate

    flops = count_flops(step)                  # FLOPs one call of step() executes
    prof = profile_step(step)                  # FLOPs + every GEMM shape step() ran
    rate = sgemm_rate(prof.shapes, threads=1)  # FLOP/s of torch.mm at those shapes
    floor = prof.flops / rate                  # seconds; or floor_seconds(step)
    x_floor = measured_seconds_per_step / floor

Definitions
-----------
* FLOPs: ``torch.utils.flop_counter.FlopCounterMode`` around one call, i.e. the
  matmul-type FLOPs actually executed (forward and backward; 2*m*n*k per GEMM).
  Elementwise ops, optimizer updates and python overhead count 0 FLOPs.
* Floor rate: a ``TorchDispatchMode`` records the (m, k, n) and operand layout of
  every aten.mm / addmm / bmm / baddbmm the step executes; each distinct GEMM is
  then timed alone with torch.mm / torch.bmm (median over ``repeats``, operands
  hot in cache) with ``threads`` torch threads, and
  ``rate = sum(flops) / sum(time)`` weighted by how often each shape occurs.
  ``floor_seconds = FLOPs / rate`` is thus about the time the step's GEMMs take
  back to back with nothing else; "x floor" = measured time / floor.

Self-check (prints the floor ratio of a plain 3-layer MLP training step)::

    python -m benchmarks.flops [--threads 1] [--batch-size 256]
"""

from __future__ import annotations

import argparse
import statistics
import time
from collections import Counter
from dataclasses import dataclass, field
from typing import Callable, Iterable

import torch
from torch.utils._python_dispatch import TorchDispatchMode
from torch.utils.flop_counter import FlopCounterMode

aten = torch.ops.aten

# (kind, batch, m, k, n, a_transposed, b_transposed); kind in {"mm", "bmm"}
GemmKey = tuple


def _is_t(x: torch.Tensor) -> bool:
    """True when the last two dims are stored transposed (column-major)."""
    if x.dim() < 2:
        return False
    s = x.stride()
    return s[-2] == 1 and s[-1] != 1 and x.shape[-1] > 1


class GemmShapeRecorder(TorchDispatchMode):
    """Logs the shape and layout of every GEMM executed inside the mode."""

    def __init__(self) -> None:
        super().__init__()
        self.gemms: Counter = Counter()
        self.unhandled: Counter = Counter()

    def __torch_dispatch__(self, func, types, args=(), kwargs=None):
        kwargs = kwargs or {}
        packet = func.overloadpacket
        try:
            if packet in (aten.mm, aten.addmm):
                a, b = (args[0], args[1]) if packet is aten.mm else (args[1], args[2])
                m, k = a.shape
                n = b.shape[1]
                self.gemms[("mm", 1, m, k, n, _is_t(a), _is_t(b))] += 1
            elif packet in (aten.bmm, aten.baddbmm):
                a, b = (args[0], args[1]) if packet is aten.bmm else (args[1], args[2])
                bs, m, k = a.shape
                n = b.shape[2]
                self.gemms[("bmm", bs, m, k, n, _is_t(a), _is_t(b))] += 1
            elif packet in (aten.mv, aten.dot, aten.convolution, aten._scaled_dot_product_flash_attention):
                self.unhandled[str(packet)] += 1
        except Exception:  # never break the step being profiled
            self.unhandled[str(packet)] += 1
        return func(*args, **kwargs)


def gemm_flops(key: GemmKey) -> int:
    _, bs, m, k, n, _, _ = key
    return 2 * bs * m * k * n


@dataclass
class StepProfile:
    flops: int  # FlopCounterMode total for one call
    shapes: Counter = field(default_factory=Counter)  # GemmKey -> count
    unhandled: Counter = field(default_factory=Counter)

    @property
    def gemm_flops(self) -> int:
        return sum(gemm_flops(k) * c for k, c in self.shapes.items())


def count_flops(fn: Callable[[], object]) -> int:
    """FLOPs executed by one call of ``fn`` (FlopCounterMode, forward + backward)."""
    with FlopCounterMode(display=False) as fc:
        fn()
    return int(fc.get_total_flops())


def record_gemm_shapes(fn: Callable[[], object]) -> Counter:
    """Counter of the GEMMs (GemmKey -> count) one call of ``fn`` executes."""
    rec = GemmShapeRecorder()
    with rec:
        fn()
    return rec.gemms


def profile_step(fn: Callable[[], object]) -> StepProfile:
    """FLOPs and GEMM shapes of ONE call of ``fn`` (both modes active at once)."""
    rec = GemmShapeRecorder()
    with FlopCounterMode(display=False) as fc:
        with rec:
            fn()
    return StepProfile(int(fc.get_total_flops()), rec.gemms, rec.unhandled)


def _operand(bs: int, rows: int, cols: int, transposed: bool, batched: bool, device: str = "cpu") -> torch.Tensor:
    if transposed:
        t = torch.randn(bs, cols, rows, device=device) if batched else torch.randn(cols, rows, device=device)
        return t.transpose(-1, -2)
    return torch.randn(bs, rows, cols, device=device) if batched else torch.randn(rows, cols, device=device)


def synchronizer(device: str | torch.device) -> Callable[[], None]:
    """What waits for the device's queued kernels before a clock is read: nothing on CPU, cuda.synchronize on GPU."""
    if torch.device(device).type == "cuda":
        return lambda: torch.cuda.synchronize(device)
    return lambda: None


def time_gemm(key: GemmKey, repeats: int = 7, min_block_s: float = 2e-3, device: str = "cpu") -> float:
    """Median seconds of one GEMM of the given shape/layout (current thread count; on ``device``)."""
    kind, bs, m, k, n, ta, tb = key
    batched = kind == "bmm"
    a = _operand(bs, m, k, ta, batched, device)
    b = _operand(bs, k, n, tb, batched, device)
    out = torch.empty(bs, m, n, device=device) if batched else torch.empty(m, n, device=device)
    op = torch.bmm if batched else torch.mm
    sync = synchronizer(device)

    def run(iters: int) -> float:
        sync()
        t0 = time.perf_counter()
        for _ in range(iters):
            op(a, b, out=out)
        sync()
        return time.perf_counter() - t0

    run(3)  # warm caches, allocator, and pick the kernel
    iters, el = 1, run(1)
    while el < min_block_s and iters < 1 << 20:  # calibrate block length
        iters *= 2
        el = run(iters)
    return statistics.median(run(iters) / iters for _ in range(repeats))


class _Threads:
    def __init__(self, n: int | None):
        self.n = n

    def __enter__(self):
        self.old = torch.get_num_threads()
        if self.n:
            torch.set_num_threads(self.n)

    def __exit__(self, *exc):
        torch.set_num_threads(self.old)


def sgemm_rate(
    shapes: Counter | Iterable[GemmKey],
    threads: int | None = 1,
    repeats: int = 7,
    min_block_s: float = 2e-3,
    device: str = "cpu",
) -> float:
    """Measured sgemm throughput (FLOP/s) over the given GEMMs, weighted by count (on ``device``).

    ``shapes`` is a Counter from :func:`record_gemm_shapes` (or any iterable of
    GemmKey, each counted once). ``threads=None`` keeps torch's current setting.
    """
    counts = shapes if isinstance(shapes, Counter) else Counter(shapes)
    if not counts:
        raise ValueError("no GEMM shapes given")
    total_flops = 0.0
    total_time = 0.0
    with _Threads(threads), torch.no_grad():
        for key, c in counts.items():
            total_flops += gemm_flops(key) * c
            total_time += time_gemm(key, repeats, min_block_s, device) * c
    return total_flops / total_time


def floor_seconds(
    fn: Callable[[], object],
    threads: int | None = 1,
    repeats: int = 7,
    profile: StepProfile | None = None,
) -> float:
    """FLOPs of one call of ``fn`` / the sgemm rate at its own GEMM shapes (seconds).

    Calls ``fn`` once (unless ``profile`` from :func:`profile_step` is given).
    """
    prof = profile or profile_step(fn)
    return prof.flops / sgemm_rate(prof.shapes, threads=threads, repeats=repeats)


def x_floor(measured_seconds: float, floor_s: float) -> float:
    """The "x floor" ratio: measured time per step / floor time per step."""
    return measured_seconds / floor_s


def _selfcheck(threads: int, batch: int, in_dim: int = 17, hidden: int = 256, out_dim: int = 6) -> None:
    torch.manual_seed(0)
    torch.set_num_threads(threads)
    net = torch.nn.Sequential(
        torch.nn.Linear(in_dim, hidden), torch.nn.ReLU(),
        torch.nn.Linear(hidden, hidden), torch.nn.ReLU(),
        torch.nn.Linear(hidden, out_dim),
    )
    opt = torch.optim.Adam(net.parameters(), lr=1e-3)
    x, y = torch.randn(batch, in_dim), torch.randn(batch, out_dim)

    def step():
        opt.zero_grad(set_to_none=True)
        loss = torch.nn.functional.mse_loss(net(x), y)
        loss.backward()
        opt.step()

    for _ in range(20):
        step()
    prof = profile_step(step)
    rate = sgemm_rate(prof.shapes, threads=threads)
    floor = prof.flops / rate
    n = 200
    blocks = []
    for _ in range(5):
        t0 = time.perf_counter()
        for _ in range(n):
            step()
        blocks.append((time.perf_counter() - t0) / n)
    med = statistics.median(blocks)
    analytic = 3 * 2 * batch * (in_dim * hidden + hidden * hidden + hidden * out_dim)
    print(f"3-layer MLP {in_dim}-{hidden}-{hidden}-{out_dim}, batch {batch}, Adam, {threads} thread(s)")
    print(f"  FLOPs/step  counted {prof.flops:,}  (GEMMs recorded {prof.gemm_flops:,}; "
          f"analytic 3x fwd {analytic:,}; first layer's input grad is skipped)")
    print(f"  GEMMs/step  {sum(prof.shapes.values())} in {len(prof.shapes)} distinct shapes")
    print(f"  sgemm rate  {rate / 1e9:.1f} GFLOP/s at those shapes")
    print(f"  floor       {floor * 1e3:.3f} ms   measured {med * 1e3:.3f} ms/step   "
          f"-> {x_floor(med, floor):.2f} x floor")


if __name__ == "__main__":
    ap = argparse.ArgumentParser(description="self-check: floor ratio of a 3-layer MLP train step")
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--batch-size", type=int, default=256)
    a = ap.parse_args()
    _selfcheck(a.threads, a.batch_size)
