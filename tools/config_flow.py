#!/usr/bin/env python
"""Follow iterate's config call by call, from the CLI to the last evaluation (issue 23's measure).

Runs ``mde iterate`` in process on a tiny synthetic dataset (2 generations, a few steps each)
under ``sys.setprofile`` and keeps every call into an ``mde`` module that is part of the config's
flow: a call that takes the run's :class:`~mde.train.config.Config` (as an argument, as ``self``,
or as a job's ``.config``) or returns one. Calls outside the flow are transparent: a flow call
below them counts as made by the nearest flow call above. Walking that call tree in order gives
the sequence of modules the config visits (a "stop" each time the module changes, on a call or a
return); a *return to a module already left* is a stop at a module that appeared earlier in the
sequence. The last stdout line is JSON: ``stops``, ``returns`` and the sequence.

    PYTHONPATH=. OMP_NUM_THREADS=1 .venv/bin/python tools/config_flow.py [--work DIR]
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
from pathlib import Path
from types import FrameType
from typing import Any

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

SETS = ["data.input_size=null", "train.epochs=1", "train.steps_per_epoch=2", "data.val_limit=2",
        "iterate.student.train.epochs=1", "iterate.student.train.steps_per_epoch=2",
        "pseudo.batch_size=4", "pseudo.shard_rows=8", "iterate.eval_protocols=[garg]"]


def _qualname(frame: FrameType) -> str:
    code = frame.f_code
    return str(getattr(code, "co_qualname", code.co_name))  # co_qualname: Python 3.11+


class Node:
    __slots__ = ("module", "function", "flow", "children")

    def __init__(self, module: str, function: str, flow: bool) -> None:
        self.module = module
        self.function = function
        self.flow = flow
        self.children: list[Node] = []

    def keep(self) -> bool:
        return self.flow or bool(self.children)


class Tracer:
    """The tree of mde calls that are, or lead to, flow calls (the rest is dropped on return)."""

    def __init__(self, config_type: type) -> None:
        self.config_type = config_type
        self.root = Node("mde.cli", "main", True)
        self.stack: list[tuple[FrameType, Node]] = []

    def _holds_config(self, frame: FrameType) -> bool:
        code = frame.f_code
        n = code.co_argcount + code.co_kwonlyargcount
        for name in code.co_varnames[:n]:
            v = frame.f_locals.get(name)
            if isinstance(v, self.config_type) or isinstance(getattr(v, "config", None), self.config_type):
                return True
        return False

    def __call__(self, frame: FrameType, event: str, arg: Any) -> None:
        module = frame.f_globals.get("__name__", "")
        if not module.startswith("mde.") or event not in ("call", "return"):
            return
        if event == "call":
            self.stack.append((frame, Node(module, _qualname(frame), self._holds_config(frame))))
            return
        if not self.stack or self.stack[-1][0] is not frame:
            return  # a generator resumed or a frame entered before tracing began
        _, node = self.stack.pop()
        if "__create_fn__" in node.function:  # a dataclass's generated __init__: a job being built
            node.flow = False
        node.flow = node.flow or isinstance(arg, self.config_type)
        if node.keep():
            parent = self.stack[-1][1] if self.stack else self.root
            parent.children.append(node)

    def sequence(self, once: bool) -> list[tuple[str, str]]:
        """(module, the flow call that brought the config there) at each stop. ``once``: as a
        reader follows the code, each call (caller function → callee function) is followed the
        first time only (the loop over generations is read once, not once per generation)."""
        seq: list[tuple[str, str]] = []
        followed: set[tuple[str, str, str, str]] = set()

        def stop(at: Node) -> None:
            if not seq or seq[-1][0] != at.module:
                seq.append((at.module, at.function))

        def walk(node: Node, here: Node) -> None:
            if node.flow:
                edge = (here.module, here.function, node.module, node.function)
                if once and edge in followed:
                    return
                followed.add(edge)
            at = node if node.flow else here
            stop(at)
            for c in node.children:
                walk(c, at)
                stop(at)

        walk(self.root, self.root)
        return seq


def returns(seq: list[str]) -> int:
    """Stops at a module the sequence visited (and left) before."""
    return sum(1 for i, m in enumerate(seq) if m in seq[:i])


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--work", type=Path, default=None, help="work directory (default: a temporary one)")
    p.add_argument("--set", dest="sets", action="append", default=[], metavar="KEY=VALUE",
                   help="a config key for the run beyond the tiny preset's (repeatable)")
    a = p.parse_args()
    work = a.work or Path(tempfile.mkdtemp(prefix="mde-config-flow-"))

    from mde.cli import main as cli
    from mde.loop.demo import make_dataset
    from mde.train.config import Config

    data = make_dataset(work / "world", drives=6, frames=6, image_size=(32, 64), seed=1)
    run = work / "run"
    argv = ["iterate", "--data", str(data), "--out", str(run), "--config", "tiny", "--generations", "2",
            "--no-progress", *sum((["--set", s] for s in SETS + a.sets), [])]
    tracer = Tracer(Config)
    sys.setprofile(tracer)
    try:
        rc = cli(argv)
    finally:
        sys.setprofile(None)
    read = tracer.sequence(once=True)
    every = [m for m, _ in tracer.sequence(once=False)]
    for m, f in read:
        print(f"{m:<32} {f}")
    mods = [m for m, _ in read]
    print(json.dumps({"rc": rc, "stops": len(mods), "returns": returns(mods), "stops_every_call": len(every),
                      "returns_every_call": returns(every), "sequence": mods, "sequence_every_call": every}))
    return 0 if rc == 0 else 1


if __name__ == "__main__":
    sys.exit(main())
