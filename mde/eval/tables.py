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

from mde.eval.data import gt_description
from mde.eval.evaluate import EvalResult
from mde.eval.metrics import METRIC_NAMES, TABLE_METRICS

__all__ = [
    "TableRow",
    "MetricsTable",
    "build_tables",
    "format_markdown",
    "format_csv",
    "tables_to_json",
    "write_outputs",
    "HEADERS",
]

HEADERS = {
    "abs_rel": "AbsRel", "sq_rel": "SqRel", "rmse": "RMSE", "rmse_log": "RMSElog",
    "a1": "δ1", "a2": "δ2", "a3": "δ3", "silog": "SILog", "log10": "log10",
}


@dataclass
class TableRow:
    model: str
    train_data: str
    n_images: int
    metrics: dict[str, float]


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
        return (
            f"protocol `{self.protocol}` ({self.crop}) · GT `{self.gt_variant}` ({gt}){where} · {n_text} · "
            f"{self.averaging} average ({avg}) · "
            f"valid {self.min_depth:g} < d* < {self.cap:g} m, predictions clamped to "
            f"[{self.min_depth:g}, {self.cap:g}] · median scaling {'on' if self.median_scaling else 'off'} · "
            f"flip {'on' if self.flip else 'off'}"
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
                flip=pr.flip, split=variant[1],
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
    """Markdown: per table a caption line, then ``model | train data | <metrics>``."""
    out = []
    for t in tables:
        cols = ["model", "train data"] + [HEADERS[m] for m in metrics]
        lines = [f"**{_md_escape(t.caption())}**", "", "| " + " | ".join(cols) + " |",
                 "|" + "|".join(["---"] * 2 + ["---:"] * len(metrics)) + "|"]
        for r in t.rows:
            vals = [f"{r.metrics[m]:.{digits}f}" for m in metrics]
            lines.append("| " + " | ".join([_md_escape(r.model), _md_escape(r.train_data)] + vals) + " |")
        out.append("\n".join(lines))
    return "\n\n".join(out) + "\n"


CSV_FIELDS = ("protocol", "gt_variant", "averaging", "n_images", "min_depth", "cap",
              "median_scaling", "flip", "split", "model", "train_data") + METRIC_NAMES


def format_csv(tables: Sequence[MetricsTable]) -> str:
    """One CSV row per (table, model), every metric at full precision."""
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(CSV_FIELDS)
    for t in tables:
        for r in t.rows:
            w.writerow([t.protocol, t.gt_variant, t.averaging, r.n_images, t.min_depth, t.cap,
                        int(t.median_scaling), int(t.flip), t.split, r.model, r.train_data]
                       + [repr(float(r.metrics[m])) for m in METRIC_NAMES])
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
