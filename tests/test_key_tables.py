"""The docs' key tables are the schema's: each generated block (tools/key_tables.py) equals what
mde.config.keys renders from its config classes, and the renderer writes defaults and notes as
the docs do."""

from __future__ import annotations

import dataclasses
import sys
from pathlib import Path
from typing import Annotated

import pytest
from pydantic import Field
from pydantic.dataclasses import dataclass

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "tools"))

import key_tables  # noqa: E402

from mde.config.keys import BEGIN, END, format_default, key_table, replace_block  # noqa: E402
from mde.config.types import Workers  # noqa: E402
from mde.cpus import default_workers  # noqa: E402


@pytest.mark.parametrize("doc", sorted({table[0] for table in key_tables.TABLES}))
def test_doc_tables_match_the_schema(doc):
    text = (ROOT / doc).read_text(encoding="utf-8")
    assert key_tables.rendered(doc) == text, f"{doc}: stale key table; run `python tools/key_tables.py`"


def test_check_mode_reports_a_stale_table(tmp_path, monkeypatch, capsys):
    doc = tmp_path / "docs" / "x.md"
    doc.parent.mkdir()
    doc.write_text(f"intro\n{BEGIN.format(name='toy')}\n| old |\n{END.format(name='toy')}\nend\n")
    monkeypatch.setattr(key_tables, "ROOT", tmp_path)
    monkeypatch.setattr(key_tables, "TABLES", [("docs/x.md", "toy", lambda: {"toy": Toy}, False)])
    assert key_tables.main(["--check"]) == 1
    assert "docs/x.md: key table stale" in capsys.readouterr().out
    assert key_tables.main([]) == 0
    assert key_tables.main(["--check"]) == 0
    text = doc.read_text()
    assert text.startswith("intro\n") and text.endswith(f"{END.format(name='toy')}\nend\n")
    assert "| `toy` | `path` required, `rate` 1e-4 (per step), `sizes` [64, 128], `mode` auto |" in text


@dataclass(frozen=True)
class Toy:
    path: str
    rate: Annotated[float, Field(description="per step")] = 1e-4
    sizes: list[int] = dataclasses.field(default_factory=lambda: [64, 128])
    mode: str = "auto"


def test_key_table_rows():
    assert key_table({"toy": Toy}).splitlines() == [
        "| section | keys (defaults) |", "|---|---|",
        "| `toy` | `path` required, `rate` 1e-4 (per step), `sizes` [64, 128], `mode` auto |"]
    assert key_table({"toy": Toy}, per_key=True).splitlines() == [
        "| key | default | note |", "|---|---|---|", "| `toy.path` | required | |", "| `toy.rate` | 1e-4 | per step |",
        "| `toy.sizes` | [64, 128] | |", "| `toy.mode` | auto | |"]


@pytest.mark.parametrize("value, text", [
    (None, "null"), (True, "true"), (False, "false"), (80.0, "80"), (0.85, "0.85"), (1e-4, "1e-4"),
    (1e-8, "1e-8"), (2.5e-5, "2.5e-5"), (0, "0"), ("auto", "auto"), ([0.9, 0.999], "[0.9, 0.999]"),
    (["garg", "eigen"], "[garg, eigen]"), ([], "[]"), ({}, "{}"), ((1, 2), "[1, 2]"),
])
def test_format_default(value, text):
    assert format_default(value) == text


def test_replace_block_needs_its_markers():
    with pytest.raises(LookupError, match="no generated block 'toy'"):
        replace_block("no markers here\n", "toy", "| x |\n")


@dataclass(frozen=True)
class Resolved:
    # a default resolved at construction (mde.config.types.Workers): the table shows the null it starts from
    workers: Workers = Field(default=None, validate_default=True, description="null = the cores")


def test_a_validated_default_renders_as_given():
    assert Resolved().workers == default_workers()
    assert key_table({"r": Resolved}, per_key=True).splitlines()[2] == "| `r.workers` | null | null = the cores |"
