"""Fuzzing helpers: corrupt files at seeded random offsets and load them in a subprocess, many per process.

:func:`corrupt` makes one corrupted copy of a file's bytes (bit flips, random bytes, truncation, a zeroed block, an
inserted or deleted run), :func:`run_cases` loads a list of files in one child interpreter running
:data:`LOADER_SCRIPT`, which prints one JSON line per file (flushed) with the outcome and the exception type. A child
that dies on a signal (segfault, abort) or outlives its timeout is reported with the case it was working on: the
first case without a result line.

Used by ``tests/test_reliability_fuzz.py``; also runnable by hand::

    python -m tests.fuzz_helpers hdf5 path/to/file.hdf5 ...
"""

from __future__ import annotations

import io
import json
import subprocess
import sys
import zipfile
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]

#: Corruption modes, drawn uniformly per case.
MODES = ("flip", "bytes", "truncate", "zero_block", "insert", "delete")


def _offset(rng: np.random.Generator, size: int) -> int:
    """An offset biased towards the head and tail of the file, where the headers and directories live."""
    where = rng.random()
    span = min(size, 2048)
    if where < 0.3:
        return int(rng.integers(0, span))
    if where < 0.5:
        return int(rng.integers(size - span, size))
    return int(rng.integers(0, size))


def corrupt(blob: bytes, rng: np.random.Generator) -> tuple[bytes, str]:
    """One corrupted copy of ``blob``.

    :return: the bytes and a description (mode and offsets) for failure messages
    """
    mode = MODES[int(rng.integers(len(MODES)))]
    data = bytearray(blob)
    size = len(data)
    if mode == "flip":
        offsets = [_offset(rng, size) for _ in range(int(rng.integers(1, 9)))]
        for off in offsets:
            data[off] ^= 1 << int(rng.integers(8))
        return bytes(data), f"flip bits at {offsets}"
    if mode == "bytes":
        offsets = [_offset(rng, size) for _ in range(int(rng.integers(1, 33)))]
        for off in offsets:
            data[off] = int(rng.integers(256))
        return bytes(data), f"random bytes at {offsets}"
    if mode == "truncate":
        cut = _offset(rng, size)
        return bytes(data[:cut]), f"truncated to {cut} of {size} bytes"
    if mode == "zero_block":
        off = _offset(rng, size)
        length = int(rng.integers(1, 513))
        data[off : off + length] = bytes(len(data[off : off + length]))
        return bytes(data), f"zeroed {length} bytes at {off}"
    if mode == "insert":
        off = _offset(rng, size)
        extra = rng.integers(0, 256, size=int(rng.integers(1, 65))).astype(np.uint8).tobytes()
        return bytes(data[:off] + extra + data[off:]), f"inserted {len(extra)} bytes at {off}"
    off = _offset(rng, size)
    length = int(rng.integers(1, 65))
    del data[off : off + length]
    return bytes(data), f"deleted {length} bytes at {off}"


def corrupt_zip_member(blob: bytes, rng: np.random.Generator) -> tuple[bytes, str]:
    """Corrupt one member of a zip archive and re-zip it with a correct CRC, so that the damage gets past the zip
    layer into what reads the member (the JSON ``data``, ``torch.load``, numpy's ``.npy`` header parser).

    :return: the new archive's bytes and a description
    """
    with zipfile.ZipFile(io.BytesIO(blob)) as archive:
        members = [(info, archive.read(info.filename)) for info in archive.infolist()]
    k = int(rng.integers(len(members)))
    name = members[k][0].filename
    fuzzed, how = corrupt(members[k][1], rng) if members[k][1] else (b"x", "filled")
    out = io.BytesIO()
    with zipfile.ZipFile(out, "w") as archive:
        for i, (info, content) in enumerate(members):
            archive.writestr(info.filename, fuzzed if i == k else content)
    return out.getvalue(), f"member {name}: {how}"


def make_cases(source: Path, out_dir: Path, n: int, seed: int, member_fraction: float = 0.0) -> list[tuple[Path, str]]:
    """Write ``n`` corrupted copies of ``source`` into ``out_dir`` (same suffix).

    :param member_fraction: for zip-based files (npz, model zips), the share of cases made by
        :func:`corrupt_zip_member` instead of raw byte corruption
    :return: ``(path, description)`` per case
    """
    rng = np.random.default_rng(seed)
    blob = source.read_bytes()
    out_dir.mkdir(parents=True, exist_ok=True)
    cases = []
    for i in range(n):
        if rng.random() < member_fraction:
            fuzzed, how = corrupt_zip_member(blob, rng)
        else:
            fuzzed, how = corrupt(blob, rng)
        path = out_dir / f"{source.stem}_fuzz{seed}_{i:04d}{source.suffix}"
        path.write_bytes(fuzzed)
        cases.append((path, how))
    return cases


#: The child: ``python -c LOADER_SCRIPT kind path...``; one JSON line per path, flushed.
LOADER_SCRIPT = r"""
import json, sys, warnings
warnings.simplefilter("ignore")
import torch
torch.set_num_threads(1)
kind, paths = sys.argv[1], sys.argv[2:]
if kind == "zip":
    import numpy as np
    from sb3_cbear import CBEAR
    def load(path):
        model = CBEAR.load(path, device="cpu", restore_rng_state=False)
        obs = np.zeros(model.observation_space.shape, np.float32)
        model.predict(obs, deterministic=True)  # a loaded model must also be usable
else:
    from sb3_cbear.data import load_dataset
    def load(path):
        ds = load_dataset(path)
        ds.summary()
for path in paths:
    try:
        load(path)
        result = {"path": path, "outcome": "loaded"}
    except Exception as exc:
        result = {"path": path, "outcome": "error", "type": type(exc).__name__,
                  "mro": [c.__name__ for c in type(exc).__mro__], "message": str(exc)[:300]}
    print(json.dumps(result), flush=True)
"""


@dataclass
class BatchResult:
    """Outcome of one child process."""

    results: list[dict] = field(default_factory=list)
    returncode: int | None = None
    timed_out: bool = False
    stderr: str = ""
    stuck_on: str | None = None  # the case in progress when the child crashed or hung

    @property
    def crashed(self) -> bool:
        return self.timed_out or self.returncode != 0


def run_cases(kind: str, paths: list[Path], timeout: float) -> BatchResult:
    """Load every path in one child interpreter (``kind``: "hdf5", "npz" or "zip").

    :param timeout: seconds for the whole batch (a hang anywhere ends it)
    """
    args = [sys.executable, "-c", LOADER_SCRIPT, kind, *map(str, paths)]
    out = BatchResult()
    try:
        proc = subprocess.run(args, capture_output=True, text=True, cwd=ROOT, timeout=timeout)
        stdout, out.stderr, out.returncode = proc.stdout, proc.stderr, proc.returncode
    except subprocess.TimeoutExpired as exc:
        out.timed_out = True
        stdout = exc.stdout.decode() if isinstance(exc.stdout, bytes) else (exc.stdout or "")
        out.stderr = exc.stderr.decode() if isinstance(exc.stderr, bytes) else (exc.stderr or "")
    for line in stdout.splitlines():
        line = line.strip()
        if line.startswith("{"):
            out.results.append(json.loads(line))
    if out.crashed and len(out.results) < len(paths):
        out.stuck_on = str(paths[len(out.results)])
    return out


if __name__ == "__main__":  # pragma: no cover - manual use
    result = run_cases(sys.argv[1], [Path(p) for p in sys.argv[2:]], timeout=600)
    for r in result.results:
        print(r)
    print("returncode", result.returncode, "timed_out", result.timed_out, "stuck_on", result.stuck_on)


# ---------------------------------------------------------------------------------------------- model state
# Shared by the tests/test_reliability_*.py files; the models themselves come from tests.algo_fixtures.make_model.


def state_of(model) -> dict:
    """Every saved tensor of a model (policy state dict and optimizer states), flattened, for equality checks."""
    import torch as th

    flat = {f"policy/{k}": v.detach().clone() for k, v in model.policy.state_dict().items()}
    for name, optimizer in model.policy.optimizers().items():
        for pid, st in optimizer.state_dict()["state"].items():
            for key, value in st.items():
                flat[f"{name}/{pid}/{key}"] = value.detach().clone() if isinstance(value, th.Tensor) else value
    return flat


def assert_same_state(a: dict, b: dict) -> None:
    import torch as th

    assert a.keys() == b.keys()
    for key in a:
        if isinstance(a[key], th.Tensor):
            assert th.equal(a[key], b[key]), key
        else:
            assert a[key] == b[key], key


def optimizer_steps(model) -> dict[str, list[float]]:
    """Adam's per-parameter ``step`` counts of every optimizer of the model."""
    return {
        name: [float(st["step"]) for st in optimizer.state_dict()["state"].values()]
        for name, optimizer in model.policy.optimizers().items()
    }
