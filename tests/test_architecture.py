"""The layers of docs/architecture.md, held by an AST scan of every module's imports (those inside
functions and ``if TYPE_CHECKING:`` blocks included): an import that goes the wrong way fails,
naming the module and the import.

Layers, bottom up (a layer may import the ones it points to, never one above or beside it):

- ``contract``: ``schemas`` (the wire messages);
- ``kit``: ``cosim.jit``, ``cosim.newmark``, ``cosim.poly``, the pure numerics a model kernel shares
  with the framework (cached njit, the Newmark step, the input polynomial);
- ``model``: ``robot_node/model.py``, ``workpiece_node/{model,cutting,forces,analytic}.py``,
  ``fixture_node/model.py``: the kit,
  their own package, numpy/numba/scipy and a few I/O-free standard modules; never another model;
- ``core``: the rest of ``cosim/`` (participant interface, scenario, algorithms, codec, transport,
  node, observers ...): knows no particular model and no tool;
- ``master``: ``master_node/``: the core (the participants it drives are named in
  ``harness.PARTICIPANTS`` and imported by that name, so no static import reaches a model);
- ``node``: the rest of ``robot_node/``, ``workpiece_node/``, ``fixture_node/`` (a model behind the participant
  interface, its process entry): the core and its own package;
- ``tools``: ``cosim/tools/``: anything.

Two exceptions, each for a reason: ``cosim/cli.py`` is the entry shim that keeps ``python -m
cosim.cli`` and the ``cosim`` console script working (scripts, containers and the master's
observer processes call it by that name): it may import ``cosim.tools.cli`` and nothing else of
the project. A model may name ``cosim.scenario`` inside ``if TYPE_CHECKING:`` (the type of what
its ``from_scenario`` reads; nothing at run time).
"""

from __future__ import annotations

import ast
from dataclasses import dataclass
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("cosim", "master_node", "robot_node", "workpiece_node", "fixture_node", "schemas")
KIT = {"cosim.jit", "cosim.newmark", "cosim.poly"}
MODELS = {"robot_node.model", "workpiece_node.model", "workpiece_node.cutting", "workpiece_node.forces",
          "workpiece_node.analytic", "fixture_node.model"}
ENTRY_SHIM = ("cosim.cli", "cosim.tools.cli")
# What else a model may import: numerics and I/O-free standard modules (no os, sys, pathlib, io,
# logging, socket, zenoh ...).
MODEL_OTHERS = {"__future__", "math", "dataclasses", "typing", "collections", "functools", "enum", "abc",
                "numpy", "numba", "scipy"}
EXTRAS_ONLY_IN_TOOLS = {"rerun", "matplotlib", "pyarrow"}  # pyproject extras: a node image has none
ALLOWED = {
    "contract": {"contract"},
    "kit": {"kit"},
    "model": {"kit"},  # plus its own package, below
    "core": {"contract", "kit", "core"},
    "master": {"contract", "kit", "core", "master"},
    "node": {"contract", "kit", "core"},  # plus its own package, below
    "tools": {"contract", "kit", "model", "core", "master", "node", "tools"},
}


def layer(module: str) -> str:
    top = module.split(".")[0]
    if top == "schemas":
        return "contract"
    if module in KIT:
        return "kit"
    if module in MODELS:
        return "model"
    if module == "cosim.tools" or module.startswith("cosim.tools."):
        return "tools"
    if top == "cosim":
        return "core"
    if top == "master_node":
        return "master"
    return "node"


@dataclass(frozen=True)
class Import:
    target: str  # dotted module (for ``from a import b``: ``a.b`` when a.b is a module, else ``a``)
    line: int
    type_only: bool


def _is_type_checking(test: ast.expr) -> bool:
    return (isinstance(test, ast.Name) and test.id == "TYPE_CHECKING") or \
        (isinstance(test, ast.Attribute) and test.attr == "TYPE_CHECKING")


def imports(source: str, module: str, is_package: bool = False, modules: frozenset[str] = frozenset()) -> list[Import]:
    """Every import in ``source`` (module ``module``), at any depth; relative ones resolved."""
    found: list[Import] = []

    def visit(node: ast.AST, type_only: bool) -> None:
        if isinstance(node, ast.If) and _is_type_checking(node.test):
            for child in node.body:
                visit(child, True)
            for child in node.orelse:
                visit(child, type_only)
            return
        if isinstance(node, ast.Import):
            found.extend(Import(alias.name, node.lineno, type_only) for alias in node.names)
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                parts = module.split(".")
                parent = parts if is_package else parts[:-1]
                parent = parent[:len(parent) - (node.level - 1)]
                base = ".".join(parent + ([base] if base else []))
            for alias in node.names:
                sub = f"{base}.{alias.name}"
                found.append(Import(sub if sub in modules else base, node.lineno, type_only))
        for child in ast.iter_child_nodes(node):
            visit(child, type_only)

    visit(ast.parse(source), False)
    return list(dict.fromkeys(found))  # one per module and line (``from a import b, c``)


def violations(module: str, found: list[Import]) -> list[str]:
    """One line per import of ``module`` that breaks the layers."""
    mine = layer(module)
    own_package = module.split(".")[0]
    bad = []
    for imp in found:
        top = imp.target.split(".")[0]
        why = None
        if top not in PACKAGES:
            if mine == "model" and top not in MODEL_OTHERS:
                why = "a model imports only numerics and I/O-free standard modules"
            elif mine != "tools" and top in EXTRAS_ONLY_IN_TOOLS:
                why = f"{top} is an optional extra: only a tool may import it"
        elif module == ENTRY_SHIM[0]:
            if imp.target != ENTRY_SHIM[1]:
                why = "the entry shim imports cosim.tools.cli only"
        elif mine in ("model", "node") and top == own_package and layer(imp.target) in ("model", "node") and \
                not (mine == "model" and layer(imp.target) == "node"):
            pass  # within its own package (a model never reaches up into its participant)
        elif mine == "model" and imp.type_only and imp.target == "cosim.scenario":
            pass
        elif layer(imp.target) not in ALLOWED[mine]:
            why = f"{mine} may not import {layer(imp.target)}"
        if why:
            bad.append(f"{module} (line {imp.line}) imports {imp.target}: {why}")
    return bad


def project_modules() -> dict[str, Path]:
    found = {}
    for package in PACKAGES:
        for path in sorted((ROOT / package).rglob("*.py")):
            parts = path.relative_to(ROOT).with_suffix("").parts
            name = ".".join(parts[:-1] if parts[-1] == "__init__" else parts)
            found[name] = path
    return found


def test_every_import_goes_the_allowed_way() -> None:
    modules = project_modules()
    assert {"cosim.participant", "cosim.tools.cli", "master_node.process", "robot_node.model"} <= set(modules)
    names = frozenset(modules)
    bad = []
    for module, path in modules.items():
        found = imports(path.read_text(encoding="utf-8"), module, path.name == "__init__.py", names)
        bad += violations(module, found)
    assert not bad, "imports against the layers of docs/architecture.md:\n" + "\n".join(bad)


MODULES = frozenset({"cosim.tools.liveview", "cosim.scenario", "robot_node.model", "master_node.harness"})


@pytest.mark.parametrize(("module", "source", "expected"), [
    # the core reaching up into a tool, inside a function
    ("cosim.node", "def f():\n    from cosim.tools import liveview\n",
     "cosim.node (line 2) imports cosim.tools.liveview: core may not import tools"),
    ("cosim.recording_helper", "import master_node.harness\n",
     "cosim.recording_helper (line 1) imports master_node.harness: core may not import master"),
    ("master_node.process", "from cosim.tools.liveview import SINKS\n",
     "master_node.process (line 1) imports cosim.tools.liveview: master may not import tools"),
    ("workpiece_node.model", "from robot_node.model import eval_poly\n",
     "workpiece_node.model (line 1) imports robot_node.model: model may not import model"),
    ("fixture_node.model", "from workpiece_node.model import coupling_force\n",
     "fixture_node.model (line 1) imports workpiece_node.model: model may not import model"),
    ("workpiece_node.cutting", "from .participant import WorkpieceParticipant\n",
     "workpiece_node.cutting (line 1) imports workpiece_node.participant: model may not import node"),
    ("robot_node.model", "import os\n",
     "robot_node.model (line 1) imports os: a model imports only numerics and I/O-free standard modules"),
    ("robot_node.model", "from cosim.scenario import Scenario\n",
     "robot_node.model (line 1) imports cosim.scenario: model may not import core"),
    ("cosim.observer", "import rerun as rr\n",
     "cosim.observer (line 1) imports rerun: rerun is an optional extra: only a tool may import it"),
    ("cosim.cli", "from cosim.tools import liveview\n",
     "cosim.cli (line 1) imports cosim.tools.liveview: the entry shim imports cosim.tools.cli only"),
    ("robot_node.participant", "from master_node import harness\n",
     "robot_node.participant (line 1) imports master_node.harness: node may not import master"),
])
def test_the_checker_names_a_wrong_way_import(module: str, source: str, expected: str) -> None:
    found = imports(source, module, modules=MODULES | {"master_node.harness", "workpiece_node.participant"})
    assert violations(module, found) == [expected]


def test_the_checker_lets_the_allowed_ways_through() -> None:
    source = ("from __future__ import annotations\nfrom typing import TYPE_CHECKING\nimport numpy as np\n"
              "from cosim.jit import njit\nfrom workpiece_node.cutting import Cutter\n"
              "if TYPE_CHECKING:\n    from cosim.scenario import Scenario\n")
    assert violations("workpiece_node.model", imports(source, "workpiece_node.model", modules=MODULES)) == []
    assert violations("cosim.tools.sweep", imports("import matplotlib\nfrom master_node import harness\n",
                                                   "cosim.tools.sweep", modules=MODULES)) == []
