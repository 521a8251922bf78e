"""Plots (matplotlib Agg canvas; never touches pyplot's global state).

* :func:`plot_training_curves` — training loss per epoch, one line per generation (thesis
  Fig. 4.5).
* :func:`plot_metrics_per_generation` — each table metric across the rows of a result table
  (teacher → students).

Training history formats accepted by :func:`load_training_history` (the first that applies):

1. a dict ``{label: [loss per epoch, ...]}`` or ``{label: {"epoch": [...], "loss": [...]}}``;
2. a list of records ``{"generation": g, "epoch": e, "loss": x}`` (``name`` optional,
   ``train_loss`` accepted for ``loss``);
3. a ``.json`` file holding 1 or 2, or a ``.jsonl`` file of records (2);
4. a run directory: ``history.json``/``history.jsonl``/``metrics.jsonl`` at its top, else one
   such file per sub-directory (one generation each, labelled by the sub-directory name unless
   the records carry ``name``/``generation``).

Labels default to Teacher / Student-g from the generation.
"""

from __future__ import annotations

import json
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from mde.errors import DependencyError, InputError
from mde.scoring.metrics import LOWER_IS_BETTER, TABLE_METRICS

__all__ = [
    "new_figure",
    "save_figure",
    "load_training_history",
    "plot_training_curves",
    "plot_metrics_per_generation",
]

HISTORY_FILES = ("history.json", "history.jsonl", "metrics.jsonl")


def new_figure(figsize: tuple[float, float]) -> Any:
    try:
        from matplotlib.backends.backend_agg import FigureCanvasAgg
        from matplotlib.figure import Figure
    except ImportError as exc:
        raise DependencyError(f"plotting needs matplotlib ({exc})") from exc

    fig = Figure(figsize=figsize)
    FigureCanvasAgg(fig)
    return fig


def save_figure(fig: Any, out_png: str | Path, dpi: int = 100) -> Path:
    out = Path(out_png)
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=dpi)
    return out


def _records_to_curves(records: Sequence[Mapping[str, Any]], where: str,
                       default_label: str | None = None) -> dict[str, tuple[list[float], list[float]]]:
    from mde.predictor import default_name

    curves: dict[str, list[tuple[float, float]]] = {}
    for i, r in enumerate(records):
        loss = r.get("loss", r.get("train_loss"))
        if loss is None or "epoch" not in r:
            continue  # other record kinds (validation, lr, ...) may share the log
        if r.get("name"):
            label = str(r["name"])
        elif r.get("generation") is not None:
            label = default_name(int(r["generation"]))
        else:
            label = default_label or "model"
        try:
            curves.setdefault(label, []).append((float(r["epoch"]), float(loss)))
        except (TypeError, ValueError) as exc:
            raise InputError(f"{where}: record {i} has a non-numeric epoch/loss") from exc
    out = {}
    for label, pts in curves.items():
        pts.sort()
        out[label] = ([p[0] for p in pts], [p[1] for p in pts])
    return out


def _read_history_file(path: Path, default_label: str | None = None) -> dict[str, tuple[list[float], list[float]]]:
    try:
        text = path.read_text()
        if path.suffix == ".jsonl":
            data: Any = [json.loads(line) for line in text.splitlines() if line.strip()]
        else:
            data = json.loads(text)
    except (OSError, ValueError, RecursionError) as exc:
        raise InputError(f"{path}: unreadable training history ({type(exc).__name__}: {str(exc)[:200]})") from None
    return _history_from_obj(data, str(path), default_label)


def _history_from_obj(data: Any, where: str, default_label: str | None = None) -> dict[str, tuple[list[float], list[float]]]:
    if isinstance(data, Mapping):
        out = {}
        for label, v in data.items():
            if isinstance(v, Mapping):
                losses = [float(x) for x in v.get("loss", v.get("train_loss", []))]
                epochs = [float(e) for e in v.get("epoch", range(len(losses)))]
            else:
                losses = [float(x) for x in v]
                epochs = [float(e) for e in range(len(losses))]
            if len(epochs) != len(losses):
                raise InputError(f"{where}: {label!r} has {len(epochs)} epochs, {len(losses)} losses")
            out[str(label)] = (epochs, losses)
        return out
    if isinstance(data, Sequence) and not isinstance(data, (str, bytes)):
        return _records_to_curves(data, where, default_label)
    raise InputError(f"{where}: training history must be a dict or a list of records")


def load_training_history(run: Any) -> dict[str, tuple[list[float], list[float]]]:
    """``{label: (epochs, losses)}`` from any of the formats in the module docstring."""
    if isinstance(run, (str, Path)):
        p = Path(run)
        if p.is_file():
            return _read_history_file(p)
        if p.is_dir():
            for name in HISTORY_FILES:
                if (p / name).is_file():
                    return _read_history_file(p / name)
            out: dict[str, tuple[list[float], list[float]]] = {}
            for sub in sorted(d for d in p.iterdir() if d.is_dir()):
                for name in HISTORY_FILES:
                    if (sub / name).is_file():
                        out.update(_read_history_file(sub / name, default_label=sub.name))
                        break
            if not out:
                raise InputError(f"{p}: no {'/'.join(HISTORY_FILES)} found in it or its sub-directories")
            return out
        raise InputError(f"{p}: no such run directory or history file")
    return _history_from_obj(run, "training history")


def plot_training_curves(run_dir_or_dict: Any, out_png: str | Path, *, title: str | None = None,
                         log_y: bool = False) -> Path:
    """Training loss vs. epoch, one line per generation; returns the PNG path."""
    curves = load_training_history(run_dir_or_dict)
    if not curves:
        raise InputError("training history holds no (epoch, loss) values")
    fig = new_figure((6.4, 4.0))
    ax = fig.add_subplot(1, 1, 1)
    for label, (epochs, losses) in curves.items():
        ax.plot(epochs, losses, marker="o" if len(losses) < 30 else None, markersize=3, label=label)
    ax.set_xlabel("epoch")
    ax.set_ylabel("training loss")
    if log_y:
        ax.set_yscale("log")
    ax.set_title(title or "Epoch number vs. training loss")
    ax.grid(True, alpha=0.3)
    ax.legend()
    fig.tight_layout()
    return save_figure(fig, out_png)


def _table_rows(table: Any) -> tuple[list[str], list[dict[str, float]], str]:
    if hasattr(table, "rows") and hasattr(table, "caption"):
        return ([r.model for r in table.rows], [r.metrics for r in table.rows], table.caption())
    if isinstance(table, Mapping) and "rows" in table:
        return ([r["model"] for r in table["rows"]], [r["metrics"] for r in table["rows"]],
                str(table.get("caption", "")))
    raise InputError("expected a MetricsTable or its JSON dict (one entry of the JSON 'tables')")


def plot_metrics_per_generation(table: Any, out_png: str | Path,
                                metrics: Sequence[str] = TABLE_METRICS) -> Path:
    """One small panel per metric, x = the table's rows in order (e.g. Teacher, Student-1, …)."""
    from mde.eval.tables import HEADERS

    names, rows, caption = _table_rows(table)
    if not rows:
        raise InputError("table has no rows")
    n = len(metrics)
    cols = min(4, n)
    nrows = int(np.ceil(n / cols))
    fig = new_figure((3.0 * cols, 2.6 * nrows + 0.6))
    x = np.arange(len(names))
    for i, m in enumerate(metrics):
        ax = fig.add_subplot(nrows, cols, i + 1)
        ax.plot(x, [r[m] for r in rows], marker="o")
        ax.set_title(HEADERS.get(m, m) + (" ↓" if LOWER_IS_BETTER.get(m, True) else " ↑"))
        ax.set_xticks(x)
        ax.set_xticklabels(names, rotation=30, ha="right", fontsize=8)
        ax.grid(True, alpha=0.3)
    if caption:
        import textwrap

        fig.suptitle("\n".join(textwrap.wrap(caption, 110)), fontsize=7)
    fig.tight_layout()
    return save_figure(fig, out_png)
