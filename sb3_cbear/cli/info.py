"""``sb3-cbear info``: a dataset's summary and the distribution of its episode returns."""

from __future__ import annotations

import argparse
import copy
from typing import Sequence

from sb3_cbear.cli.arguments import Command
from sb3_cbear.cli.shared import dataset_metadata, load_cli_dataset, reference_problem

RETURN_BINS = 10  # equal-width bins from the lowest episode return to the highest
BAR_WIDTH = 40  # characters of the fullest bin's bar


def return_distribution(returns: Sequence[float], refs: tuple[float, float] | None = None) -> list[str]:
    """Lines describing the spread of the episode returns: quantiles, then a text histogram of ``RETURN_BINS``
    equal-width bins from the lowest return to the highest, so that a mixed dataset (medium-expert: two behaviors)
    shows its modes, which a mean hides.

    :param returns: every episode's undiscounted return
    :param refs: ``(random_return, expert_return)`` to give each bin's normalized range, or None for none
    """
    import numpy as np

    values = np.asarray(returns, dtype=np.float64)
    if values.size == 0:
        return []
    quantiles = np.quantile(values, [0.0, 0.1, 0.5, 0.9, 1.0])
    lines = ["  return quantiles:  " + ", ".join(
        f"{label} {q:.4g}" for label, q in zip(("min", "10%", "50%", "90%", "max"), quantiles, strict=True))]
    low, high = float(quantiles[0]), float(quantiles[-1])
    if high == low:  # one value: a single bin
        counts, edges = np.array([values.size]), np.array([low, high])
    else:
        counts, edges = np.histogram(values, bins=RETURN_BINS, range=(low, high))
    ranges = [f"[{a:.4g}, {b:.4g}{']' if i == len(counts) - 1 else ')'}"
              for i, (a, b) in enumerate(zip(edges[:-1], edges[1:], strict=True))]
    normalized = [""] * len(counts)
    if refs is not None:
        span = refs[1] - refs[0]
        normalized = [f"normalized {100 * (a - refs[0]) / span:.0f}..{100 * (b - refs[0]) / span:.0f}"
                      for a, b in zip(edges[:-1], edges[1:], strict=True)]
    range_width, normalized_width = max(map(len, ranges)), max(map(len, normalized))
    count_width = len(str(int(counts.max())))
    lines.append(f"  return histogram:  episodes in {len(counts)} equal bins from min to max" if len(counts) > 1
                 else "  return histogram:  every episode has the same return")
    for span_text, norm_text, count in zip(ranges, normalized, counts, strict=True):
        bar = "#" * max(int(count > 0), int(round(BAR_WIDTH * count / counts.max())))  # a bin with episodes shows
        columns = [f"{span_text:<{range_width}}"] + ([f"{norm_text:<{normalized_width}}"] if normalized_width else [])
        lines.append(f"    {'  '.join(columns)}  {int(count):>{count_width}} {bar}".rstrip())
    return lines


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
    for line in return_distribution(dataset.episode_returns(), refs if problem is None else None):
        print(line)
    return 0


def _add_arguments(p: argparse.ArgumentParser) -> None:
    """The options of ``sb3-cbear info``."""
    p.add_argument("dataset", help="dataset file, Minari id, or 'embedded'")


COMMAND = Command(
    "info",
    help="print a dataset's summary",
    description="Load a dataset (HDF5, npz, Minari id, or 'embedded') and print its summary, then the "
    "distribution of its episode returns (quantiles and a histogram: a mixed-quality dataset shows its modes).",
    add_arguments=_add_arguments,
    run=cmd_info,
)
add_parser = COMMAND.add_parser
