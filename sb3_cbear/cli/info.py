"""``sb3-cbear info``: a dataset's summary."""

from __future__ import annotations

import argparse
import copy
from typing import Callable

from sb3_cbear.cli.shared import _dataset_metadata, _load_dataset, _reference_problem


def cmd_info(args: argparse.Namespace) -> int:
    dataset = _load_dataset(args.dataset)
    refs = dataset.reference_returns()
    problem = None if refs is None else _reference_problem(refs)
    shown = dataset
    if problem is not None:
        # a file written before collect withheld such pairs: the summary must not score the data with it
        shown = copy.copy(dataset)
        shown.metadata = {k: v for k, v in dataset.metadata.items() if k != "expert_return"}
    print(shown.summary())
    why = problem or _dataset_metadata(dataset).get("reference_returns_note")
    if why:
        print(f"  normalized score:  n/a ({why})")
    return 0


def add_parser(add_command: Callable[..., argparse.ArgumentParser]) -> None:
    """Add the ``info`` command (``add_command`` makes its sub-parser, see :func:`sb3_cbear.cli.build_parser`)."""
    p = add_command(
        "info",
        help="print a dataset's summary",
        description="Load a dataset (HDF5, npz, Minari id, or 'embedded') and print its summary.",
    )
    p.add_argument("dataset", help="dataset file, Minari id, or 'embedded'")
    p.set_defaults(func=cmd_info)
