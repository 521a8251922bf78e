"""``mde plot``: training curves or metrics across generations, as a PNG."""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from mde.errors import EXIT_OK, InputError

__all__ = ["PLOT_DESCRIPTION", "add_plot_arguments", "run_plot"]

PLOT_DESCRIPTION = """\
Plots: training loss per epoch per generation (thesis Fig. 4.5) from a run directory or history
file, and the table metrics across generations from an `mde evaluate --json` file.
"""


def add_plot_arguments(parser: argparse.ArgumentParser) -> argparse.ArgumentParser:
    """Add the ``mde plot`` flags to ``parser`` (and return it)."""
    parser.add_argument("--training-curves", type=Path, metavar="RUN",
                        help="run directory or history .json/.jsonl: plot loss per epoch per generation")
    parser.add_argument("--metrics", type=Path, metavar="JSON",
                        help="an `mde evaluate --json` file: plot each metric across the rows of a table")
    parser.add_argument("--table", type=int, default=0, metavar="I",
                        help="which table of --metrics (default: 0, the first)")
    parser.add_argument("--out", type=Path, required=True, metavar="PNG", help="output PNG")
    return parser


def run_plot(args: argparse.Namespace) -> int:
    """Run ``mde plot`` (a missing matplotlib raises DependencyError from the plotting code)."""
    from mde.eval.plots import plot_metrics_per_generation, plot_training_curves

    if (args.training_curves is None) == (args.metrics is None):
        raise InputError("give exactly one of --training-curves or --metrics")
    if args.training_curves is not None:
        plot_training_curves(args.training_curves, args.out)
    else:
        try:
            doc = json.loads(args.metrics.read_text())
            table = doc["tables"][args.table]
        except (OSError, ValueError, KeyError, IndexError, TypeError, RecursionError) as exc:
            raise InputError(f"{args.metrics}: no table {args.table} ({type(exc).__name__}: {str(exc)[:200]})") from None
        plot_metrics_per_generation(table, args.out)
    print(args.out)
    return EXIT_OK
