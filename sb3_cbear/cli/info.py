"""``sb3-cbear info``: a dataset's summary."""

from __future__ import annotations

import argparse
import copy

from sb3_cbear.cli.arguments import Command
from sb3_cbear.cli.shared import dataset_metadata, load_cli_dataset, reference_problem


def cmd_info(args: argparse.Namespace) -> int:
    dataset = load_cli_dataset(args.dataset)
    refs = dataset.reference_returns()
    problem = None if refs is None else reference_problem(refs)
    shown = dataset
    if problem is not None:
        # a file written before collect withheld such pairs: the summary must not score the data with it
        shown = copy.copy(dataset)
        shown.metadata = {k: v for k, v in dataset.metadata.items() if k != "expert_return"}
    print(shown.summary())
    why = problem or dataset_metadata(dataset).get("reference_returns_note")
    if why:
        print(f"  normalized score:  n/a ({why})")
    return 0


def _add_arguments(p: argparse.ArgumentParser) -> None:
    """The options of ``sb3-cbear info``."""
    p.add_argument("dataset", help="dataset file, Minari id, or 'embedded'")


COMMAND = Command(
    "info",
    help="print a dataset's summary",
    description="Load a dataset (HDF5, npz, Minari id, or 'embedded') and print its summary.",
    add_arguments=_add_arguments,
    run=cmd_info,
)
add_parser = COMMAND.add_parser
