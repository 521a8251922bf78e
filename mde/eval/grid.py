"""The generations grid of ``mde predict`` (thesis Figures 4.2–4.4): rows input, GT (if any) and
one per model, columns the images; every model in a column shares one inverse-depth colour range."""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from mde.eval import visualize as vis

__all__ = ["predict_grid_from_arrays", "grid_figure"]


def predict_grid_from_arrays(
    rgbs: Sequence[np.ndarray],
    gts: Sequence[np.ndarray | None],
    model_names: Sequence[str],
    preds: Sequence[Sequence[np.ndarray]],
    out_png: str | Path,
    *,
    cmap: str = "magma",
    dpi: int = 100,
) -> Path:
    """Figure with rows input / GT (if any) / each model, columns = images. Per column, all
    models share one inverse-depth colour range, so rows are comparable."""
    from mde.eval.plots import save_figure

    fig = grid_figure(rgbs, gts, model_names, preds, cmap=cmap)
    return save_figure(fig, out_png, dpi=dpi)


def grid_figure(
    rgbs: Sequence[np.ndarray],
    gts: Sequence[np.ndarray | None],
    model_names: Sequence[str],
    preds: Sequence[Sequence[np.ndarray]],
    *,
    cmap: str = "magma",
) -> Any:
    """The figure of :func:`predict_grid_from_arrays`, unsaved."""
    from mde.eval.plots import new_figure

    has_gt = any(g is not None for g in gts)
    row_names = ["input"] + (["GT"] if has_gt else []) + list(model_names)
    n_rows, n_cols = len(row_names), len(rgbs)
    aspect = rgbs[0].shape[1] / rgbs[0].shape[0]
    # A left margin sized for the longest row label: tight_layout alone let "Noisy-Teacher" run
    # off the figure's edge ("-Teacher").
    margin = 0.25 + 0.085 * max(len(n) for n in row_names)
    width = n_cols * 1.8 * aspect + margin + 0.1
    fig = new_figure(figsize=(width, n_rows * 1.8))
    axes = fig.subplots(n_rows, n_cols, squeeze=False)
    for c in range(n_cols):
        vrange = vis.inverse_depth_range([p[c] for p in preds])
        column = [rgbs[c]]
        if has_gt:
            g = gts[c]
            column.append(vis.colorize_sparse_depth(g, cmap, vrange) if g is not None
                          else np.zeros_like(rgbs[c]))
        column += [vis.colorize_depth(p[c], cmap, vrange) for p in preds]
        for r, img in enumerate(column):
            ax = axes[r][c]
            ax.imshow(img, interpolation="bilinear")
            ax.set_xticks([])
            ax.set_yticks([])
            if c == 0:
                ax.set_ylabel(row_names[r], rotation=0, ha="right", va="center", fontsize=10)
    fig.subplots_adjust(left=margin / width, right=1 - 0.1 / width, bottom=0.02, top=0.98, wspace=0.04, hspace=0.06)
    return fig
