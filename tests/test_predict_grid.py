"""mde predict's grid shows its row labels whole (issue 12: "Noisy-Teacher" was cut to "-Teacher")."""

from __future__ import annotations

import numpy as np
import pytest

pytest.importorskip("matplotlib")


@pytest.mark.parametrize("n_cols", [1, 3])
def test_grid_row_labels_fit_inside_the_figure(n_cols):
    from mde.eval.predict import grid_figure

    rng = np.random.default_rng(0)
    rgbs = [rng.integers(0, 255, (64, 208, 3), dtype=np.uint8) for _ in range(n_cols)]
    gts = [np.where(rng.random((64, 208)) > 0.9, rng.uniform(2, 60, (64, 208)), 0).astype(np.float32)
           for _ in range(n_cols)]
    names = ["Noisy-Teacher", "Student-1", "Noisy-Teacher (equal budget)"]
    preds = [[rng.uniform(2, 60, (64, 208)).astype(np.float32) for _ in range(n_cols)] for _ in names]
    fig = grid_figure(rgbs, gts, names, preds)
    fig.canvas.draw()
    renderer = fig.canvas.get_renderer()
    width = fig.get_figwidth() * fig.dpi
    labels = [ax.yaxis.label for ax in fig.axes if ax.yaxis.label.get_text()]
    assert [lab.get_text() for lab in labels] == ["input", "GT", *names]
    for lab in labels:
        box = lab.get_window_extent(renderer)
        assert box.x0 >= 0 and box.x1 <= width, f"{lab.get_text()!r} leaves the figure: {box}"
