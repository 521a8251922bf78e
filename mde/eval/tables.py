"""Result tables: markdown (thesis Table 4.12 layout), CSV and JSON.

A :class:`MetricsTable` is one GT variant × one protocol × one averaging across one or more
models; its caption states everything that defines the figures: protocol and crop order, GT variant
(with its description and split), number of images, averaging, depth cap, median scaling and flip. Rows follow Table 4.12:
``model | train data | AbsRel SqRel RMSE RMSElog δ1 δ2 δ3``.
"""

from __future__ import annotations

import csv
import io
import json
from collections.abc import Iterable, Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

from mde.eval.evaluate import EvalResult
from mde.scoring.metrics import METRIC_NAMES, TABLE_METRICS
from mde.scoring.testset import gt_description

__all__ = [
    "TableRow",
    "MetricsTable",
    "build_tables",
    "format_markdown",
    "format_csv",
    "tables_to_json",
    "write_outputs",
    "HEADERS",
    "EXTRA_METRIC_NAMES",
]

HEADERS = {
    "abs_rel": "AbsRel", "sq_rel": "SqRel", "rmse": "RMSE", "rmse_log": "RMSElog",
    "a1": "δ1", "a2": "δ2", "a3": "δ3", "silog": "SILog", "log10": "log10",
    "d1_all": "D1-all %",
}
# Metrics some protocols add (ProtocolResult.extra_metrics): KITTI 2015's D1-all, in percent.
EXTRA_METRIC_NAMES = ("d1_all",)
MISSING = "–"  # a figure a row does not have (e.g. a quoted row without D1-all)


@dataclass
class TableRow:
    model: str
    train_data: str
    n_images: int
    metrics: dict[str, float]
    quoted: bool = False  # copied from a publication, not measured here


@dataclass
class MetricsTable:
    protocol: str
    crop: str
    gt_variant: str
    averaging: str
    min_depth: float
    cap: float
    median_scaling: bool
    flip: bool
    rows: list[TableRow] = field(default_factory=list)
    valid_rule: str | None = None  # replaces "valid min < d* < cap m" in the caption
    extra_metrics: list[str] = field(default_factory=list)  # columns after the seven
    notes: list[str] = field(default_factory=list)  # further caption facts
    split: str = ""  # the split the GT came from (``test``, ``test-annotated``, …); "" = unknown

    @property
    def n_images(self) -> int | None:
        ns = {r.n_images for r in self.rows}
        return ns.pop() if len(ns) == 1 else None

    def caption(self) -> str:
        n = self.n_images
        n_text = f"{n} image{'s' if n != 1 else ''}" if n is not None else "images: " + ", ".join(
            f"{r.model} {r.n_images}" for r in self.rows)
        gt = gt_description(self.gt_variant)
        where = f" in `{self.split}`" if self.split else ""
        avg = "mean over images" if self.averaging == "macro" else "pooled over pixels"
        valid = self.valid_rule or f"valid {self.min_depth:g} < d* < {self.cap:g} m"
        notes = "".join(f" · {n}" for n in self.notes)
        quoted = (" · rows marked *quoted* are copied from the publication, not measured here"
                  if any(r.quoted for r in self.rows) else "")
        return (
            f"protocol `{self.protocol}` ({self.crop}) · GT `{self.gt_variant}` ({gt}){where} · {n_text} · "
            f"{self.averaging} average ({avg}) · "
            f"{valid}, predictions clamped to "
            f"[{self.min_depth:g}, {self.cap:g}]{notes} · median scaling {'on' if self.median_scaling else 'off'} · "
            f"flip {'on' if self.flip else 'off'}{quoted}"
        )

    def to_dict(self) -> dict[str, Any]:
        d = asdict(self)
        d["n_images"] = self.n_images
        d["caption"] = self.caption()
        return d


def build_tables(
    results: Sequence[EvalResult], averaging: Iterable[str] = ("macro",)
) -> list[MetricsTable]:
    """One table per (GT variant, protocol, averaging), models side by side in the given order.

    A GT variant is a result's (``gt_variant``, ``split``): scoring the same models on
    ``test-annotated`` and ``test`` gives one set of tables for each, in the order first seen."""
    averaging = tuple(averaging)
    for avg in averaging:
        if avg not in ("macro", "micro"):
            raise ValueError(f"averaging must be macro or micro, got {avg!r}")
    tables: list[MetricsTable] = []
    variants: list[tuple[str, str]] = []
    protocols: dict[tuple[str, str], list[str]] = {}
    for r in results:
        v = (r.gt_variant, r.split)
        if v not in variants:
            variants.append(v)
            protocols[v] = []
        for p in r.protocols:
            if p not in protocols[v]:
                protocols[v].append(p)
    for v in variants:
        for p in protocols[v]:
            for avg in averaging:
                table = _table(v, p, avg, [r for r in results if (r.gt_variant, r.split) == v])
                if table is not None:
                    tables.append(table)
    return tables


def _table(variant: tuple[str, str], p: str, avg: str, results: Sequence[EvalResult]) -> MetricsTable | None:
    """Protocol ``p`` of every result that has it (all of one GT variant), or None."""
    table: MetricsTable | None = None
    for r in results:
        pr = r.protocols.get(p)
        if pr is None:
            continue
        if table is None:
            table = MetricsTable(
                protocol=p, crop=pr.crop, gt_variant=pr.gt_variant, averaging=avg,
                min_depth=pr.min_depth, cap=pr.cap, median_scaling=pr.median_scaling,
                flip=pr.flip, valid_rule=pr.valid_rule, extra_metrics=list(pr.extra_metrics),
                notes=list(pr.notes), split=variant[1],
            )
        table.flip = table.flip or pr.flip
        table.rows.append(TableRow(
            model=r.model, train_data=r.train_data, n_images=pr.n_images,
            metrics=dict(pr.metrics if avg == "macro" else pr.micro),
        ))
    return table


def _md_escape(s: str) -> str:
    return s.replace("|", "\\|")


def format_markdown(
    tables: Sequence[MetricsTable], metrics: Sequence[str] = TABLE_METRICS, digits: int = 3
) -> str:
    """Markdown: per table a caption line, then ``model | train data | <metrics>`` plus the
    table's ``extra_metrics`` columns; a figure a row lacks prints as ``–``, a quoted row's
    model as ``<model> (quoted)``."""
    out = []
    for t in tables:
        cols_m = list(metrics) + [m for m in t.extra_metrics if m not in metrics]
        cols = ["model", "train data"] + [HEADERS.get(m, m) for m in cols_m]
        lines = [f"**{_md_escape(t.caption())}**", "", "| " + " | ".join(cols) + " |",
                 "|" + "|".join(["---"] * 2 + ["---:"] * len(cols_m)) + "|"]
        for r in t.rows:
            vals = [_fmt(r.metrics.get(m), digits) for m in cols_m]
            model = f"{r.model} (quoted)" if r.quoted else r.model
            lines.append("| " + " | ".join([_md_escape(model), _md_escape(r.train_data)] + vals) + " |")
        out.append("\n".join(lines))
    return "\n\n".join(out) + "\n"


def _fmt(v: float | None, digits: int) -> str:
    return MISSING if v is None or v != v else f"{v:.{digits}f}"


CSV_FIELDS = ("protocol", "gt_variant", "averaging", "n_images", "min_depth", "cap",
              "median_scaling", "flip", "split", "model", "train_data") + METRIC_NAMES + EXTRA_METRIC_NAMES + ("quoted",)


def format_csv(tables: Sequence[MetricsTable]) -> str:
    """One CSV row per (table, model), every metric at full precision (empty where a row lacks
    it: depth tables have no ``d1_all``, quoted rows only the seven table figures)."""
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(CSV_FIELDS)
    for t in tables:
        for r in t.rows:
            w.writerow([t.protocol, t.gt_variant, t.averaging, r.n_images, t.min_depth, t.cap,
                        int(t.median_scaling), int(t.flip), t.split, r.model, r.train_data]
                       + [repr(float(r.metrics[m])) if m in r.metrics else ""
                          for m in METRIC_NAMES + EXTRA_METRIC_NAMES]
                       + [int(r.quoted)])
    return buf.getvalue()


def tables_to_json(
    tables: Sequence[MetricsTable], results: Sequence[EvalResult] = (), extra: dict | None = None
) -> dict[str, Any]:
    """JSON document: every table's figures plus each model's full result (exclusions etc.)."""
    doc: dict[str, Any] = {
        "format_version": 1,
        "tables": [t.to_dict() for t in tables],
        "results": [r.to_dict() for r in results],
    }
    if extra:
        doc.update(extra)
    return doc


def write_outputs(
    tables: Sequence[MetricsTable],
    results: Sequence[EvalResult] = (),
    *,
    markdown: str | Path | None = None,
    csv_path: str | Path | None = None,
    json_path: str | Path | None = None,
    extra: dict | None = None,
) -> None:
    """Write whichever of the three outputs were asked for (parents are created)."""
    for path, text in (
        (markdown, lambda: format_markdown(tables)),
        (csv_path, lambda: format_csv(tables)),
        (json_path, lambda: json.dumps(tables_to_json(tables, results, extra), indent=2,
                                       allow_nan=True) + "\n"),
    ):
        if path is not None:
            p = Path(path)
            p.parent.mkdir(parents=True, exist_ok=True)
            p.write_text(text())
