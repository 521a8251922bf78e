"""Imports point down the data flow only: pyproject's [tool.importlinter] layers contract is kept
(no upward import, lazy and TYPE_CHECKING ones included), mde's modules import one another without
a cycle, and the same contract fails on a tiny package with one planted upward import (so a kept
contract means something)."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

try:
    import tomllib
except ModuleNotFoundError:  # Python 3.10
    import tomli as tomllib

ROOT = Path(__file__).resolve().parents[1]

# import-linter's own entry (its `lint-imports` script), run in a child: it puts the working
# directory on sys.path and reads the config of its choosing, neither of which belongs in pytest.
_LINT = ("import sys; from importlinter.cli import lint_imports; "
         "sys.exit(lint_imports(config_filename=sys.argv[1], no_cache=True, no_logo=True))")


def _lint(config: Path, root: Path) -> subprocess.CompletedProcess[str]:
    env = {**os.environ, "PYTHONPATH": str(root)}
    return subprocess.run([sys.executable, "-c", _LINT, str(config)], cwd=root, env=env, capture_output=True,
                          text=True, timeout=300)


def _contract() -> dict:
    cfg = tomllib.loads((ROOT / "pyproject.toml").read_text())["tool"]["importlinter"]
    (contract,) = [c for c in cfg["contracts"] if c["id"] == "layers"]
    return contract


def test_layers_contract_is_kept():
    r = _lint(ROOT / "pyproject.toml", ROOT)
    assert r.returncode == 0, r.stdout + r.stderr
    assert "Contracts: 1 kept, 0 broken." in r.stdout and "is not allowed to import" not in r.stdout


def _cycles(graph) -> list[list[str]]:
    """Strongly connected components of more than one module (Tarjan): each holds an import cycle."""
    adj = {m: sorted(graph.find_modules_directly_imported_by(m)) for m in sorted(graph.modules)}
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on_stack: set[str] = set()
    found: list[list[str]] = []

    def visit(v: str) -> None:
        index[v] = low[v] = len(index)
        stack.append(v)
        on_stack.add(v)
        for w in adj[v]:
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on_stack:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            comp = []
            while True:
                w = stack.pop()
                on_stack.discard(w)
                comp.append(w)
                if w == v:
                    break
            if len(comp) > 1:
                found.append(sorted(comp))

    for m in adj:
        if m not in index:
            visit(m)
    return found


def test_no_import_cycles_among_modules():
    import grimp

    graph = grimp.build_graph("mde", include_external_packages=False, cache_dir=None)  # lazy, TYPE_CHECKING too
    assert len(graph.modules) > 100
    assert _cycles(graph) == []


def test_cycle_finder_sees_a_lazy_cycle(tmp_path):
    import grimp

    pkg = tmp_path / "cyc_pkg"
    pkg.mkdir()
    (pkg / "__init__.py").write_text("")
    (pkg / "a.py").write_text("from cyc_pkg import b\n")
    (pkg / "b.py").write_text("def f():\n    from cyc_pkg import a\n    return a\n")
    sys.path.insert(0, str(tmp_path))
    try:
        graph = grimp.build_graph("cyc_pkg", include_external_packages=False, cache_dir=None)
    finally:
        sys.path.remove(str(tmp_path))
    assert _cycles(graph) == [["cyc_pkg.a", "cyc_pkg.b"]]


PLANTS = {
    "none": "",
    "top-level": "from fakemde import train\n",
    "lazy": "def f():\n    from fakemde import train\n    return train\n",
    "type-checking": "from typing import TYPE_CHECKING\n\nif TYPE_CHECKING:\n    from fakemde import train\n",
}


@pytest.mark.parametrize("plant", list(PLANTS))
def test_the_contract_reports_a_planted_upward_import(tmp_path, plant):
    """mde's own contract (its layers, from pyproject) over a package with one module per layer
    name; ``format`` imports ``train``, two layers up, in each way an import can be written."""
    contract = _contract()
    pkg = tmp_path / "fakemde"
    pkg.mkdir()
    (pkg / "__init__.py").write_text("")
    for layer in contract["layers"]:
        for name in layer.replace(":", "|").split("|"):
            (pkg / f"{name.strip()}.py").write_text("")
    (pkg / "format.py").write_text(PLANTS[plant])
    layers = json.dumps(contract["layers"], ensure_ascii=False)  # a JSON list of strings is a TOML array
    (tmp_path / "pyproject.toml").write_text(
        f'[tool.importlinter]\nroot_package = "fakemde"\n\n[[tool.importlinter.contracts]]\nid = "layers"\n'
        f'name = "fake layers"\ntype = "layers"\ncontainers = ["fakemde"]\nexhaustive = true\nlayers = {layers}\n')
    r = _lint(tmp_path / "pyproject.toml", tmp_path)
    if plant == "none":
        assert r.returncode == 0, r.stdout + r.stderr
        assert "Contracts: 1 kept, 0 broken." in r.stdout
        return
    assert r.returncode == 1, r.stdout + r.stderr
    assert "Contracts: 0 kept, 1 broken." in r.stdout
    assert "fakemde.format is not allowed to import fakemde.train" in r.stdout
    assert "- fakemde.format -> fakemde.train (l." in r.stdout
