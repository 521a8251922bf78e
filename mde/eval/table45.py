"""Thesis Table 4.5 layout: Modified Monodepth rows measured here plus Monodepth's quoted row.

    >>> from mde.eval.stereo2015 import evaluate_stereo2015
    >>> from mde.eval.table45 import table_4_5, format_table_4_5
    >>> r = evaluate_stereo2015(predictor, "kitti2015/training", protocol="monodepth")
    >>> print(format_table_4_5([r]))

Rows: the quoted ``Monodepth (VGG)`` row first (thesis Table 4.5, row 1, which quotes Monodepth;
SPEC §4), then every measured result in the given order. ``include_thesis=True`` also quotes the
thesis's own two rows, for comparison. Quoted rows carry ``quoted=True``: the markdown marks them
``(quoted)``, the caption says so, the CSV has a ``quoted`` column, and they have no D1-all (``–``).
"""

from __future__ import annotations

from collections.abc import Sequence

from mde.eval.evaluate import EvalResult
from mde.eval.tables import MetricsTable, TableRow, build_tables, format_markdown

__all__ = ["QUOTED_MONODEPTH", "QUOTED_THESIS", "table_4_5", "format_table_4_5"]

_KEYS = ("abs_rel", "sq_rel", "rmse", "rmse_log", "a1", "a2", "a3")
_N_IMAGES = 200  # KITTI 2015 training pairs


def _row(model: str, source: str, values: Sequence[float]) -> TableRow:
    return TableRow(model=model, train_data=source, n_images=_N_IMAGES,
                    metrics=dict(zip(_KEYS, values)), quoted=True)


# SPEC §4, Table 4.5
QUOTED_MONODEPTH = _row("Monodepth (VGG)", "stereo, KITTI (Godard et al. 2017)",
                        (0.124, 1.388, 6.125, 0.217, 0.841, 0.936, 0.975))
QUOTED_THESIS = (
    _row("Mod. Monodepth Eff. (B7)", "stereo, ~1/3 KITTI (thesis)",
         (0.109, 1.355, 5.453, 0.187, 0.885, 0.956, 0.982)),
    _row("Mod. Monodepth Eff.&ASPP (B7)", "stereo, ~1/3 KITTI (thesis)",
         (0.102, 1.095, 5.353, 0.180, 0.888, 0.956, 0.982)),
)


def table_4_5(
    results: Sequence[EvalResult],
    *,
    protocol: str = "monodepth",
    include_thesis: bool = False,
    averaging: str = "macro",
) -> MetricsTable:
    """The Table 4.5 :class:`MetricsTable` for ``results`` scored under ``protocol`` (the result
    key: ``monodepth``, or a crop name for noc/occ results)."""
    measured = [r for r in results if protocol in r.protocols]
    if len(measured) != len(results):
        lacking = [r.model for r in results if protocol not in r.protocols]
        raise ValueError(f"results {lacking} were not scored under protocol {protocol!r}")
    tables = [t for t in build_tables(measured, (averaging,)) if t.protocol == protocol]
    if tables:
        table = tables[0]
    else:  # no measured row yet: the quoted rows under the Table 4.5 protocol's caption
        from mde.eval.stereo2015 import GT_VARIANTS

        table = MetricsTable(protocol="monodepth", crop="full frame, no crop",
                             gt_variant=GT_VARIANTS["noc"], averaging=averaging, min_depth=1e-3,
                             cap=80.0, median_scaling=False, flip=False,
                             valid_rule="every pixel with GT disparity > 0 (no GT depth cap)",
                             extra_metrics=["d1_all"])
    quoted = [QUOTED_MONODEPTH] + (list(QUOTED_THESIS) if include_thesis else [])
    table.rows = quoted + table.rows
    return table


def format_table_4_5(
    results: Sequence[EvalResult], *, protocol: str = "monodepth", include_thesis: bool = False,
    averaging: str = "macro",
) -> str:
    """Markdown of :func:`table_4_5` (caption line, then the rows)."""
    return format_markdown([table_4_5(results, protocol=protocol, include_thesis=include_thesis,
                                      averaging=averaging)])
