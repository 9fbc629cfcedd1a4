"""Time one gradient step of d3rlpy 2.8.1's BEAR, CQL, IQL, TD3+BC or BC (peer rows of speed.py).

Runs with the PEER venv's python (d3rlpy pins gymnasium==1.0.0; see make_venv.py)::

    python benchmarks/peers/make_venv.py
    benchmarks/.peer-venv/bin/python benchmarks/peers/d3rlpy_step.py \
        --algo bear --obs-dim 17 --act-dim 6 --batch-size 256 \
        --blocks 5 --block-steps 50 --warmup 20 --threads 1 --flops

and prints ONE JSON line on stdout (d3rlpy's own logging goes to stderr)::

    {"algo", "ms_per_step_blocks", "median_ms", "median_sample_ms", "median_update_ms",
     "peak_rss_mb", "base_rss_mb" (RSS before the networks are built), "torch_threads", "batch_size", "obs_dim", "act_dim",
     "settings",
     "flops_per_step", "floor_ms", "x_floor", "sgemm_gflops", "gemm_shapes"}  # last five with --flops

What is timed: exactly what one iteration of d3rlpy's ``fit`` loop does, i.e.
``dataset.sample_transition_batch(batch_size)`` (d3rlpy's python-side sampler, part
of its cost) followed by ``algo.update(batch)`` (numpy -> torch batch, then the
impl's update). ``median_sample_ms`` / ``median_update_ms`` split it.

How the algorithm is built without fit: ``algo = XConfig(...).create(device="cpu:0")``
then ``algo.build_with_dataset(dataset)`` (which calls ``create_impl``), as ``fit``
does; scalers are None so ``build_scalers_with_transition_picker`` is a no-op.

BEAR phase: d3rlpy's BEAR runs "warm-up" steps (actor trained on the MMD term
only) for ``warmup_steps`` (default 40K) gradient steps; we set
``--bear-warmup-steps 0`` by default so every timed step is a full post-warm-up
step (SAC actor loss + MMD + alpha update), the steady state of training.

FLOPs / floor (--flops): FlopCounterMode and a GEMM-shape recorder around one
``update`` (averaged over ``--flops-steps`` consecutive updates, default 2, so
TD3+BC's actor update every 2nd step is counted at its true rate) —
``benchmarks/flops.py`` imported into this process (same torch 2.13 CPU), and the
sgemm floor rate measured HERE at those GEMM shapes with the same thread count.
The FLOPs are taken after the timed blocks so they do not disturb peak RSS much.

Matched settings (defaults; every one is a flag): hidden [256, 256] for actor,
critic (and IQL's value net), 2 critics, batch 256, Adam. BEAR: d3rlpy's
BEARConfig defaults (4 MMD samples, 10 target samples, laplacian sigma 20,
alpha threshold 0.05, lam 0.75) except the VAE encoder/decoder hidden 750-750
(the authors' size) and warm-up 0. BC: BCConfig's deterministic policy (MSE), Adam at
learning rate 1e-3, hidden [256, 256] (no critics: ``--n-critics`` does not apply).
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import sys
import time
from pathlib import Path


def _ints(s: str) -> list[int]:
    return [int(v) for v in s.split(",") if v.strip()]


def parse_args(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--algo", required=True, choices=["bear", "cql", "iql", "td3bc", "bc"])
    ap.add_argument("--obs-dim", type=int, required=True)
    ap.add_argument("--act-dim", type=int, required=True)
    ap.add_argument("--batch-size", type=int, default=256)
    ap.add_argument("--blocks", type=int, default=5)
    ap.add_argument("--block-steps", type=int, default=50)
    ap.add_argument("--warmup", type=int, default=20, help="untimed steps before the blocks")
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--flops", action="store_true", help="count FLOPs and the sgemm floor")
    ap.add_argument("--flops-steps", type=int, default=2)
    ap.add_argument("--sgemm-repeats", type=int, default=7)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--dataset-size", type=int, default=10_000)
    ap.add_argument("--episode-length", type=int, default=1000)
    # shared network settings
    ap.add_argument("--hidden", type=_ints, default=[256, 256], help="actor/critic/value hidden, e.g. 256,256")
    ap.add_argument("--n-critics", type=int, default=2)
    # BEAR (d3rlpy BEARConfig names in brackets)
    ap.add_argument("--bear-vae-hidden", type=_ints, default=[750, 750], help="[imitator_encoder_factory]")
    ap.add_argument("--bear-n-mmd-samples", type=int, default=4, help="[n_mmd_action_samples]")
    ap.add_argument("--bear-n-target-samples", type=int, default=10, help="[n_target_samples]")
    ap.add_argument("--bear-n-action-samples", type=int, default=100, help="[n_action_samples], test time only")
    ap.add_argument("--bear-mmd-kernel", default="laplacian", choices=["laplacian", "gaussian"])
    ap.add_argument("--bear-mmd-sigma", type=float, default=20.0)
    ap.add_argument("--bear-alpha-threshold", type=float, default=0.05)
    ap.add_argument("--bear-lam", type=float, default=0.75)
    ap.add_argument("--bear-vae-kl-weight", type=float, default=0.5)
    ap.add_argument("--bear-warmup-steps", type=int, default=0, help="[warmup_steps]; 0 = time full steps")
    # CQL
    ap.add_argument("--cql-n-action-samples", type=int, default=10)
    ap.add_argument("--cql-conservative-weight", type=float, default=5.0)
    # TD3+BC
    ap.add_argument("--td3bc-update-actor-interval", type=int, default=2)
    # BC
    ap.add_argument("--bc-learning-rate", type=float, default=1e-3, help="BCConfig's default")
    return ap.parse_args(argv)


def make_dataset(obs_dim: int, act_dim: int, size: int, episode_length: int, seed: int):
    import numpy as np
    from d3rlpy.dataset import MDPDataset

    rng = np.random.default_rng(seed)
    obs = rng.standard_normal((size, obs_dim)).astype(np.float32)
    act = rng.uniform(-1.0, 1.0, (size, act_dim)).astype(np.float32)
    rew = rng.standard_normal((size, 1)).astype(np.float32)
    terminals = np.zeros(size, dtype=np.float32)
    timeouts = np.zeros(size, dtype=np.float32)
    timeouts[episode_length - 1 :: episode_length] = 1.0
    timeouts[-1] = 1.0
    return MDPDataset(observations=obs, actions=act, rewards=rew, terminals=terminals, timeouts=timeouts)


def make_algo(a):
    import d3rlpy
    from d3rlpy.models.encoders import VectorEncoderFactory

    enc = lambda h: VectorEncoderFactory(hidden_units=list(h))  # noqa: E731
    common = dict(
        batch_size=a.batch_size,
        actor_encoder_factory=enc(a.hidden),
        critic_encoder_factory=enc(a.hidden),
    )
    if a.algo == "bear":
        cfg = d3rlpy.algos.BEARConfig(
            **common,
            n_critics=a.n_critics,
            imitator_encoder_factory=enc(a.bear_vae_hidden),
            n_mmd_action_samples=a.bear_n_mmd_samples,
            n_target_samples=a.bear_n_target_samples,
            n_action_samples=a.bear_n_action_samples,
            mmd_kernel=a.bear_mmd_kernel,
            mmd_sigma=a.bear_mmd_sigma,
            alpha_threshold=a.bear_alpha_threshold,
            lam=a.bear_lam,
            vae_kl_weight=a.bear_vae_kl_weight,
            warmup_steps=a.bear_warmup_steps,
        )
    elif a.algo == "cql":
        cfg = d3rlpy.algos.CQLConfig(
            **common,
            n_critics=a.n_critics,
            n_action_samples=a.cql_n_action_samples,
            conservative_weight=a.cql_conservative_weight,
        )
    elif a.algo == "iql":
        cfg = d3rlpy.algos.IQLConfig(**common, n_critics=a.n_critics, value_encoder_factory=enc(a.hidden))
    elif a.algo == "td3bc":
        cfg = d3rlpy.algos.TD3PlusBCConfig(
            **common, n_critics=a.n_critics, update_actor_interval=a.td3bc_update_actor_interval
        )
    elif a.algo == "bc":  # one network, the policy: BCConfig names it encoder_factory
        cfg = d3rlpy.algos.BCConfig(batch_size=a.batch_size, encoder_factory=enc(a.hidden),
                                    learning_rate=a.bc_learning_rate, policy_type="deterministic")
    else:  # pragma: no cover
        raise ValueError(a.algo)
    return cfg, cfg.create(device="cpu:0")


def settings_of(cfg) -> dict:
    out = {}
    for k, v in vars(cfg).items():
        if isinstance(v, (int, float, str, bool)) or v is None:
            out[k] = v
        elif hasattr(v, "hidden_units"):
            out[k] = list(v.hidden_units)
        elif v is not None and hasattr(v, "get_type"):  # scalers, optimizer factories
            out[k] = v.get_type()
    return out


def build(a, rss_mb):
    """Seed, make the synthetic dataset and build the algorithm as ``fit`` does (no training).

    :param rss_mb: callable giving the process's peak RSS in MB, read after the dataset and before any network
    :return: (the d3rlpy module, dataset, config, algorithm, base RSS MB)
    """
    import numpy as np
    import torch

    torch.set_num_threads(a.threads)
    torch.manual_seed(a.seed)
    np.random.seed(a.seed)  # d3rlpy's sampler uses np.random
    import d3rlpy

    d3rlpy.seed(a.seed)
    dataset = make_dataset(a.obs_dim, a.act_dim, a.dataset_size, a.episode_length, a.seed)
    base = rss_mb()  # interpreter + torch + d3rlpy + dataset, before any network exists
    cfg, algo = make_algo(a)
    algo.build_with_dataset(dataset)
    return d3rlpy, dataset, cfg, algo, base


def time_block(algo, dataset, batch_size: int, n: int) -> tuple[float, float, float]:
    """``n`` iterations of d3rlpy's fit loop (``sample_transition_batch`` + ``update``).

    :return: ms per step of the whole block, and of which sampling and updating
    """
    ts = tu = 0.0
    t0 = time.perf_counter()
    for _ in range(n):
        s0 = time.perf_counter()
        batch = dataset.sample_transition_batch(batch_size)
        s1 = time.perf_counter()
        algo.update(batch)
        tu += time.perf_counter() - s1
        ts += s1 - s0
    return (time.perf_counter() - t0) * 1e3 / n, ts * 1e3 / n, tu * 1e3 / n


def flops_of(algo, dataset, batch_size: int, steps: int, threads: int, repeats: int) -> dict:
    """FLOPs per update (``benchmarks/flops.py``'s FlopCounterMode, averaged over ``steps`` consecutive updates, so
    TD3+BC's actor update every 2nd step counts at its true rate) and the sgemm floor at those GEMM shapes.

    :return: flops_per_step, sgemm_gflops, floor_ms, shapes (Counter), unhandled (Counter)
    """
    sys.path.insert(0, str(Path(__file__).resolve().parent.parent))
    from collections import Counter

    import flops as fl

    total, shapes, unhandled = 0, Counter(), Counter()
    for _ in range(steps):
        batch = dataset.sample_transition_batch(batch_size)
        prof = fl.profile_step(lambda batch=batch: algo.update(batch))
        total += prof.flops
        shapes.update(prof.shapes)
        unhandled.update(prof.unhandled)
    rate = fl.sgemm_rate(shapes, threads=threads, repeats=repeats)
    return {"flops_per_step": total / steps, "sgemm_gflops": rate / 1e9, "floor_ms": total / steps / rate * 1e3,
            "shapes": shapes, "unhandled": unhandled}


def main(argv=None) -> int:
    a = parse_args(argv)
    os.environ.setdefault("OMP_NUM_THREADS", str(a.threads))
    import torch

    sys.path.insert(0, str(Path(__file__).resolve().parent))
    from protocol import peak_rss_mb

    rss_mb = lambda: round(peak_rss_mb(), 1)  # noqa: E731

    # keep stdout for the JSON line only: d3rlpy logs through structlog to stdout
    real_stdout = sys.stdout
    sys.stdout = sys.stderr
    try:
        d3rlpy, dataset, cfg, algo, base_rss = build(a, rss_mb)
        bs = cfg.batch_size
        if a.warmup:  # untimed
            time_block(algo, dataset, bs, a.warmup)

        blocks, sample_ms, update_ms = [], [], []
        for _ in range(a.blocks):
            ms, sample, update = time_block(algo, dataset, bs, a.block_steps)
            blocks.append(ms)
            sample_ms.append(sample)
            update_ms.append(update)

        result = {
            "algo": a.algo,
            "impl": "d3rlpy " + d3rlpy.__version__,
            "ms_per_step_blocks": [round(v, 4) for v in blocks],
            "median_ms": round(statistics.median(blocks), 4),
            "median_sample_ms": round(statistics.median(sample_ms), 4),
            "median_update_ms": round(statistics.median(update_ms), 4),
            "peak_rss_mb": None,
            "torch_threads": torch.get_num_threads(),
            "torch_version": torch.__version__,
            "batch_size": bs,
            "obs_dim": a.obs_dim,
            "act_dim": a.act_dim,
            "blocks": a.blocks,
            "block_steps": a.block_steps,
            "warmup": a.warmup,
            "timed_phase": "post-warmup (warmup_steps=%d)" % a.bear_warmup_steps if a.algo == "bear" else "steady",
            "settings": settings_of(cfg),
        }
        # peak RSS of the timed run (before the FLOP counting / sgemm timing)
        result["peak_rss_mb"] = rss_mb()
        result["base_rss_mb"] = base_rss

        if a.flops:
            f = flops_of(algo, dataset, bs, a.flops_steps, a.threads, a.sgemm_repeats)
            import flops as fl  # on the path since flops_of
            shapes = f["shapes"]
            result.update(
                flops_per_step=int(f["flops_per_step"]),
                sgemm_gflops=round(f["sgemm_gflops"], 2),
                floor_ms=round(f["floor_ms"], 4),
                x_floor=round(result["median_ms"] / f["floor_ms"], 3),
                x_floor_update_only=round(result["median_update_ms"] / f["floor_ms"], 3),
                gemms_per_step=sum(shapes.values()) / a.flops_steps,
                # GEMM FLOPs seen by the shape recorder (should equal flops_per_step)
                gemm_flops_recorded=int(sum(fl.gemm_flops(k) * c for k, c in shapes.items()) / a.flops_steps),
                unhandled_flop_ops=dict(f["unhandled"]),
                # [kind, batch, m, k, n, a_transposed, b_transposed, count over flops_steps]:
                # lets speed.py re-time these shapes with flops.sgemm_rate in the main env
                gemm_shapes=[list(k) + [c] for k, c in sorted(shapes.items())],
            )
    finally:
        sys.stdout = real_stdout
    print(json.dumps(result), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
