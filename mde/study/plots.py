"""The study's plot: each metric per generation, one line per chain, with the seed spread."""

from __future__ import annotations

from pathlib import Path
from typing import Any

from mde.eval.plots import new_figure, save_figure
from mde.study.spec import StudySpec, split_model

__all__ = ["plot_study"]

METRICS = (("abs_rel", "AbsRel ↓"), ("rmse", "RMSE (m) ↓"), ("a1", "δ1 ↑"))


def plot_study(spec: StudySpec, table: dict[str, Any], out_png: Path, title: str = "") -> Path:
    """Mean ± sd over seeds per generation (error bars) and every seed (dots). A chain is a
    variant's generations; a teacher-only variant (a control) is one marker at generation 0."""
    fig = new_figure((4.2 * len(METRICS), 3.6))
    axes = fig.subplots(1, len(METRICS))
    by_variant: dict[str, list[tuple[int, str]]] = {}
    for m in spec.models():
        v, g = split_model(m)
        by_variant.setdefault(v, []).append((g, m))
    for ax, (key, label) in zip(axes, METRICS):
        for i, (v, gens) in enumerate(by_variant.items()):
            xs, means, sds = [], [], []
            for g, m in gens:
                per_seed = table["models"].get(m, {})
                vals = [float(r[key]) for r in per_seed.values() if key in r]
                if not vals:
                    continue
                mean = sum(vals) / len(vals)
                sd = (sum((x - mean) ** 2 for x in vals) / (len(vals) - 1)) ** 0.5 if len(vals) > 1 else 0.0
                off = (i - (len(by_variant) - 1) / 2) * 0.06  # keep overlapping markers apart
                xs.append(g + off)
                means.append(mean)
                sds.append(sd)
                ax.scatter([g + off] * len(vals), vals, s=10, alpha=0.5, color=f"C{i}")
            if xs:
                ax.errorbar(xs, means, yerr=sds, marker="o", capsize=3, color=f"C{i}",
                            label=v, linestyle="-" if len(xs) > 1 else "none")
        ax.set_xlabel("generation (0 = teacher)")
        ax.set_title(label)
        ax.grid(alpha=0.3)
    axes[0].legend(fontsize=8)
    if title:
        fig.suptitle(title, fontsize=10)
    fig.tight_layout()
    return save_figure(fig, out_png)
