"""The d3rlpy peer protocol: one persistent worker process per peer (peer venv), driven block by block.

Both ends of the pipe live here:

- :func:`serve` is the worker (it runs with the PEER venv's python, ``benchmarks/.peer-venv``; this module's top
  level imports only the standard library): ``benchmarks/.peer-venv/bin/python benchmarks/peers/protocol.py SPEC``
  builds the algorithm with ``d3rlpy_step.py``'s own functions and answers one JSON command per stdin line;
- :class:`PeerWorker` is its handle in the main env: start it, ``wait_ready()``, then ``steps(n)`` is a runner for
  ``timing.interleaved_blocks``; :class:`PeerPool` starts, waits for and closes the workers of one timing cell
  (``speed.py``'s cells, ``returns.py``'s peer calibration).

Commands (one JSON line each, one JSON line back): ``{"op": "steps", "n": k}`` -> ``{"ms": ms/step}`` of k steps
of ``sample_transition_batch`` + ``update`` (d3rlpy's fit loop); ``{"op": "rss"}`` -> ``{"peak_rss_mb"}``;
``{"op": "flops", "steps": 2, "repeats": 7}`` -> FLOPs/step and the sgemm floor (as ``d3rlpy_step.py --flops``);
``{"op": "quit"}``. The first line the worker sends, once built: ``{"ready", "impl", "settings", "base_rss_mb",
"torch_threads"}``.
"""

from __future__ import annotations

import json
import os
import resource
import subprocess
import sys
import tempfile
from pathlib import Path

HERE = Path(__file__).resolve().parent
BENCH = HERE.parent
ROOT = BENCH.parent
DATASET_SIZE = 10_000  # rows of the synthetic dataset (d3rlpy_step.py's --dataset-size default)

# label -> (d3rlpy_step.py --algo, extra flags, rough ms/step at batch 256 on the 2-core machine)
PEERS: dict[str, tuple[str, list[str], float]] = {
    "d3rlpy BEAR(m=4)": ("bear", ["--bear-n-mmd-samples", "4", "--bear-warmup-steps", "0"], 63.0),
    "d3rlpy CQL": ("cql", [], 96.0),
    "d3rlpy IQL": ("iql", [], 13.4),
    "d3rlpy TD3+BC": ("td3bc", [], 9.5),
    "d3rlpy BC": ("bc", [], 3.0),
}


def peak_rss_mb() -> float:
    """Peak RSS of this process so far, MB: VmHWM of /proc/self/status (ru_maxrss where there is no /proc).

    Not ``ru_maxrss`` on Linux: exec() carries the parent's RSS at spawn time into the child's ru_maxrss (the
    kernel folds the old address space's high-water mark into it), so a child of a large benchmark process would
    report the parent's ~500 MB as its own baseline. VmHWM is the high-water mark of the child's own address space.
    """
    try:
        for line in Path("/proc/self/status").read_text().splitlines():
            if line.startswith("VmHWM:"):
                return int(line.split()[1]) / 1024.0  # kB
    except OSError:
        pass
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0  # Linux: KiB


def thread_env(threads: int) -> dict[str, str]:
    """This process's environment with OpenMP / MKL limited to ``threads`` (for a worker subprocess)."""
    return {**os.environ, "OMP_NUM_THREADS": str(threads), "MKL_NUM_THREADS": str(threads)}


# ------------------------------------------------------------------------------------------------ the peer side
def serve(spec: dict) -> int:
    """Body of a peer worker: build the algorithm of ``spec["argv"]`` (``d3rlpy_step.py``'s flags), then answer
    commands on stdin until ``quit`` or end of input (see the module docstring)."""
    sys.path.insert(0, str(HERE))
    import d3rlpy_step as peer

    a = peer.parse_args(spec["argv"])
    out = os.fdopen(os.dup(1), "w", buffering=1)
    os.dup2(2, 1)  # d3rlpy's structlog output (and anything else on fd 1) goes to stderr
    sys.stdout = sys.stderr

    def send(obj: dict) -> None:
        out.write(json.dumps(obj) + "\n")
        out.flush()

    d3rlpy, dataset, cfg, algo, base = peer.build(a, peak_rss_mb)
    bs = cfg.batch_size
    import torch

    send({"ready": True, "impl": "d3rlpy " + d3rlpy.__version__, "settings": peer.settings_of(cfg),
          "base_rss_mb": base, "torch_threads": torch.get_num_threads()})
    while True:
        line = sys.stdin.readline()
        if not line:
            return 0
        cmd = json.loads(line)
        if cmd["op"] == "steps":
            send({"ms": peer.time_block(algo, dataset, bs, int(cmd["n"]))[0]})
        elif cmd["op"] == "rss":
            send({"peak_rss_mb": peak_rss_mb()})
        elif cmd["op"] == "flops":
            f = peer.flops_of(algo, dataset, bs, int(cmd.get("steps", 2)), a.threads, int(cmd.get("repeats", 7)))
            send({"flops_per_step": f["flops_per_step"], "sgemm_gflops": f["sgemm_gflops"], "floor_ms": f["floor_ms"]})
        elif cmd["op"] == "quit":
            send({"bye": True})
            return 0


# ------------------------------------------------------------------------------------------------ the main side
class PeerWorker:
    """Main-env handle of one peer worker process (started in the peer venv; see :func:`serve`)."""

    def __init__(self, label: str, obs_dim: int, act_dim: int, batch_size: int, threads: int = 1,
                 dataset_size: int = DATASET_SIZE, timeout: float = 600):
        sys.path.insert(0, str(HERE))
        from make_venv import peer_python

        algo, extra, _ = PEERS[label]
        argv = ["--algo", algo, "--obs-dim", str(obs_dim), "--act-dim", str(act_dim), "--batch-size",
                str(batch_size), "--threads", str(threads), "--dataset-size", str(dataset_size), *extra]
        self.label, self.timeout = label, timeout
        self.log = tempfile.TemporaryFile(mode="w+")
        self.proc = subprocess.Popen([str(peer_python()), str(Path(__file__).resolve()), json.dumps({"argv": argv})],
                                     stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=self.log, text=True,
                                     env=thread_env(threads), cwd=str(ROOT))
        self.info: dict = {}

    def wait_ready(self) -> PeerWorker:
        """Block until the worker has built its algorithm (workers boot in parallel, before anything is timed)."""
        if not self.info:
            self.info = self._read()
        return self

    def _read(self) -> dict:
        line = self.proc.stdout.readline()
        if not line:
            self.proc.wait(timeout=30)
            self.log.seek(0)
            raise RuntimeError(f"peer {self.label} exited ({self.proc.returncode}):\n{self.log.read()[-3000:]}")
        return json.loads(line)

    def ask(self, **cmd) -> dict:
        self.proc.stdin.write(json.dumps(cmd) + "\n")
        self.proc.stdin.flush()
        return self._read()

    def steps(self, n: int) -> float:
        """ms/step of ``n`` steps (a runner for ``timing.interleaved_blocks``)."""
        return self.ask(op="steps", n=n)["ms"]

    def close(self) -> None:
        if self.log.closed:
            return
        try:
            if self.proc.poll() is None and self.info:
                self.ask(op="quit")
                self.proc.wait(timeout=30)
        except Exception:  # noqa: BLE001
            pass
        if self.proc.poll() is None:
            self.proc.kill()
            self.proc.wait(timeout=30)
        self.log.close()



class PeerPool:
    """Peer workers of one timing cell: all started at once (they boot in parallel, while the caller builds its own
    models), :meth:`ready` waits for them, and leaving the ``with`` block closes every one.

    :param labels: labels of :data:`PEERS`, or a mapping ``key -> label`` (the keys then name the workers)
    :param optional: a worker that fails to start or to build is left out, with a line on stderr, instead of raising
    """

    def __init__(self, labels, obs_dim: int, act_dim: int, batch_size: int, threads: int = 1,
                 dataset_size: int = DATASET_SIZE, optional: bool = False):
        self.optional = optional
        self.workers: dict = {}
        named = dict(labels) if isinstance(labels, dict) else {label: label for label in labels}
        try:
            for key, label in named.items():
                try:
                    self.workers[key] = PeerWorker(label, obs_dim, act_dim, batch_size, threads, dataset_size)
                except Exception as e:  # noqa: BLE001 - optional peers are optional rows
                    self._drop(key, e)
        except BaseException:
            self.close()
            raise

    def _drop(self, key, error: Exception) -> None:
        if not self.optional:
            raise error
        print(f"[peers] {key} unavailable: {error}", file=sys.stderr)

    def ready(self) -> dict:
        """``{key: worker}`` of every worker that has built its algorithm (blocks until each has)."""
        for key, worker in list(self.workers.items()):
            try:
                worker.wait_ready()
            except Exception as e:  # noqa: BLE001
                worker.close()
                del self.workers[key]
                self._drop(key, e)
        return dict(self.workers)

    def close(self) -> None:
        for worker in self.workers.values():
            worker.close()

    def __enter__(self) -> PeerPool:
        return self

    def __exit__(self, *exc) -> None:
        self.close()


if __name__ == "__main__":
    if len(sys.argv) != 2:
        sys.exit("usage: benchmarks/.peer-venv/bin/python benchmarks/peers/protocol.py SPEC_JSON (see PeerWorker)")
    sys.exit(serve(json.loads(sys.argv[1])))
