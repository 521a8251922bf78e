"""argparse glue for ``mde evaluate``, ``mde predict`` and ``mde plot``, one module each
(``evaluate``, ``predict``, ``plot``; ``stereo_flags`` holds the calibration flags the first two
share).

``mde/cli.py`` mounts them as sub-commands. Each ``run_*`` returns 0 or raises an
:mod:`mde.errors` class, which the CLI maps to its exit code: 2 bad input (the message names the
file), 3 a needed optional dependency is missing (torch, matplotlib, ``mde.model``).
"""

from __future__ import annotations

from mde.eval.cli.evaluate import EVALUATE_DESCRIPTION, add_evaluate_arguments, run_evaluate
from mde.eval.cli.plot import PLOT_DESCRIPTION, add_plot_arguments, run_plot
from mde.eval.cli.predict import PREDICT_DESCRIPTION, add_predict_arguments, run_predict

__all__ = [
    "EVALUATE_DESCRIPTION", "PREDICT_DESCRIPTION", "PLOT_DESCRIPTION",
    "add_evaluate_arguments", "run_evaluate",
    "add_predict_arguments", "run_predict",
    "add_plot_arguments", "run_plot",
]
