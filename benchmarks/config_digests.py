"""Do the shipped configurations still train as they did? A SHA-256 of each one's weights after a short run.

Each configuration below is built on the embedded Pendulum dataset with seed 0 on the CPU, trained ``--steps``
gradient steps (30 by default), and digested: a SHA-256 over every tensor of the policy's ``state_dict`` (actor,
critic, targets, classifier, VAE; in name order) and of BEAR's log α. A refactoring that claims to keep training
unchanged must leave every digest equal; ``--check FILE`` compares with a file written before it and exits 1 on the
first difference. The configurations are written in the current constructors' vocabulary, so their keyword
arguments follow the library when it renames a setting; the digest does not.

Run::

    python -m benchmarks.config_digests --out benchmarks/results/config_digests.json
    python -m benchmarks.config_digests --check benchmarks/results/config_digests.json

Cost: five short runs, about 20 s on one core.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import sys
from typing import Any

import torch as th

# The shipped configurations: CBEAR's default, the packaged HalfCheetah YAML's CBEAR, the paper's Eq. 7 form,
# BEAR's and HybridBEAR's defaults. (name, algorithm, keyword arguments)
CONFIGURATIONS: list[tuple[str, str, dict[str, Any]]] = [
    ("cbear_default", "cbear", {}),
    ("cbear_halfcheetah_yaml", "cbear", {"yaml": "HalfCheetah-v5"}),
    ("cbear_paper_eq7", "cbear", {"actor_objective": "eq7", "pairing": "neighbor"}),
    ("bear_default", "bear", {"warmup_steps": 10}),
    ("hybrid_default", "hybrid", {}),
]


def digest(model: Any) -> str:
    """SHA-256 of the policy's state_dict tensors (by name) and of any log α the model keeps outside it."""
    sha = hashlib.sha256()
    for name, tensor in sorted(model.policy.state_dict().items()):
        sha.update(name.encode())
        sha.update(tensor.detach().cpu().contiguous().numpy().tobytes())
    if getattr(model, "log_alpha", None) is not None:
        sha.update(model.log_alpha.detach().cpu().numpy().tobytes())
    return sha.hexdigest()


def run(steps: int) -> dict[str, str]:
    from sb3_cbear import algorithm_class
    from sb3_cbear.assets import default_dataset_path
    from sb3_cbear.data import load_dataset
    from sb3_cbear.hyperparams import load_hyperparams

    th.set_num_threads(1)
    data = load_dataset(default_dataset_path())
    digests = {}
    for name, algo, kwargs in CONFIGURATIONS:
        kwargs = dict(kwargs)
        if "yaml" in kwargs:
            kwargs = load_hyperparams(kwargs.pop("yaml"), algo)
        model = algorithm_class(algo)("MlpPolicy", None, dataset=data, seed=0, device="cpu", **kwargs)
        model.learn(steps)
        digests[name] = digest(model)
        print(f"{name:24s} {digests[name]}", flush=True)
    return digests


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--steps", type=int, default=30)
    parser.add_argument("--out", help="write the digests (with provenance) to this JSON file")
    parser.add_argument("--check", help="compare with this JSON file; exit 1 on a difference")
    args = parser.parse_args(argv)
    digests = run(args.steps)
    if args.out:
        from benchmarks import common

        commit, dirty = common.git_commit()
        record = {"command": "python -m benchmarks.config_digests " + " ".join(argv or sys.argv[1:]),
                  "commit": commit + ("-dirty" if dirty else ""), "machine": common.machine(),
                  "torch": th.__version__, "steps": args.steps, "digests": digests}
        with open(args.out, "w", encoding="utf-8") as f:
            json.dump(record, f, indent=2)
            f.write("\n")
    if args.check:
        with open(args.check, encoding="utf-8") as f:
            expected = json.load(f)
        if expected["steps"] != args.steps:
            print(f"{args.check} was written with --steps {expected['steps']}", file=sys.stderr)
            return 1
        differ = [name for name, value in expected["digests"].items() if digests.get(name) != value]
        for name in differ:
            print(f"DIFFERS: {name}", file=sys.stderr)
        return 1 if differ else 0
    return 0


if __name__ == "__main__":
    sys.exit(main())
