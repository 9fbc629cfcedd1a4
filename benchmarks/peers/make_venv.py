"""Create the peer virtualenv (``benchmarks/.peer-venv``) holding d3rlpy 2.8.1.

d3rlpy 2.8.1 pins ``gymnasium==1.0.0`` and pulls ``gym``, which would clash with
our own environment, so the peers live in a venv of their own and run as
subprocesses (see ``benchmarks/peers/d3rlpy_step.py``).

Run::

    python benchmarks/peers/make_venv.py            # create (idempotent)
    python benchmarks/peers/make_venv.py --force    # rebuild from scratch

or, from Python (e.g. benchmarks/speed.py)::

    from benchmarks.peers.make_venv import ensure_peer_venv, peer_python
    if ensure_peer_venv():
        subprocess.run([str(peer_python()), "benchmarks/peers/d3rlpy_step.py", ...])

``ensure_peer_venv()`` returns True when the venv is ready, and False (after
printing why) when it cannot be made, so the peer rows become optional.
torch is always pinned to the CPU wheel ``torch==2.13.0``: an unpinned torch
would pull a multi-GB CUDA build.
"""

from __future__ import annotations

import argparse
import shutil
import subprocess
import sys
from pathlib import Path

BENCH_DIR = Path(__file__).resolve().parent.parent
VENV_DIR = BENCH_DIR / ".peer-venv"
MARKER = VENV_DIR / ".ready"
TORCH_PIN = "torch==2.13.0"
D3RLPY_PIN = "d3rlpy==2.8.1"
# MuJoCo for the returns runner's evaluations (d3rlpy_returns.py): d3rlpy pins gymnasium==1.0.0 and does not
# pull its mujoco extra; imageio is what gymnasium's MuJoCo envs import at make() time.
MUJOCO_REQUIREMENTS = ["mujoco>=3.0", "imageio>=2.14.1"]
REQUIREMENTS = [TORCH_PIN, D3RLPY_PIN, *MUJOCO_REQUIREMENTS]
# CPU-only wheel index, used only as a fallback when the plain install fails
# (on this machine torch 2.13.0+cpu comes from a local wheel via pip's config).
CPU_INDEX = "https://download.pytorch.org/whl/cpu"


def peer_python(venv_dir: Path = VENV_DIR) -> Path:
    return venv_dir / "bin" / "python"


def _marker_text() -> str:
    return " ".join(REQUIREMENTS)


def is_ready(venv_dir: Path = VENV_DIR) -> bool:
    marker = venv_dir / ".ready"
    if not (marker.exists() and peer_python(venv_dir).exists()):
        return False
    return marker.read_text().strip() == _marker_text()


def _run(cmd: list[str], quiet: bool) -> subprocess.CompletedProcess:
    if not quiet:
        print("+", " ".join(cmd), flush=True)
    return subprocess.run(cmd, capture_output=quiet, text=True)


def _check_import(py: Path) -> str | None:
    """Return d3rlpy's version string when it imports with a CPU torch, else None."""
    code = (
        "import torch, d3rlpy; "
        "assert not torch.version.cuda, 'CUDA torch installed'; "
        "print(d3rlpy.__version__, torch.__version__)"
    )
    r = subprocess.run([str(py), "-c", code], capture_output=True, text=True)
    if r.returncode != 0:
        print(r.stderr.strip()[-2000:], file=sys.stderr)
        return None
    return r.stdout.strip()


def ensure_peer_venv(venv_dir: Path = VENV_DIR, force: bool = False, quiet: bool = False) -> bool:
    """Make sure the peer venv exists and imports d3rlpy; True when ready."""
    marker = venv_dir / ".ready"
    if force and venv_dir.exists():
        shutil.rmtree(venv_dir)
    if not force and is_ready(venv_dir):
        return True
    py = peer_python(venv_dir)
    try:
        if not py.exists():
            r = _run([sys.executable, "-m", "venv", str(venv_dir)], quiet)
            if r.returncode != 0:
                print(f"[peers] cannot create venv at {venv_dir}: {(r.stderr or '').strip()[-1000:]}",
                      file=sys.stderr)
                return False
        pip = [str(py), "-m", "pip", "install", "--disable-pip-version-check"]
        # torch first and alone, pinned, so d3rlpy's resolver never picks another build.
        r = _run(pip + [TORCH_PIN], quiet)
        if r.returncode != 0:
            r = _run(pip + ["--index-url", CPU_INDEX, TORCH_PIN], quiet)
        if r.returncode != 0:
            print(f"[peers] cannot install {TORCH_PIN} in {venv_dir}: {(r.stderr or '').strip()[-1000:]}",
                  file=sys.stderr)
            return False
        r = _run(pip + REQUIREMENTS, quiet)
        if r.returncode != 0:
            print(f"[peers] cannot install {D3RLPY_PIN} in {venv_dir}: {(r.stderr or '').strip()[-1000:]}",
                  file=sys.stderr)
            return False
        version = _check_import(py)
        if version is None:
            print(f"[peers] d3rlpy does not import in {venv_dir}", file=sys.stderr)
            return False
    except OSError as e:  # e.g. no venv module, disk full
        print(f"[peers] cannot make the peer venv: {e}", file=sys.stderr)
        return False
    marker.write_text(_marker_text() + "\n")
    print(f"[peers] peer venv ready at {venv_dir} (d3rlpy, torch: {version})")
    return True


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--force", action="store_true", help="delete and rebuild the venv")
    ap.add_argument("--quiet", action="store_true")
    args = ap.parse_args()
    ok = ensure_peer_venv(force=args.force, quiet=args.quiet)
    if ok and not args.force:
        print(f"[peers] ready: {peer_python()}")
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
