"""The import structure of the package: which top-level units of ``polarbev`` (a sub-package, or a module
directly under ``polarbev/``; ``kernels/`` installs as ``polarbev.kernels``) import which others, read from
the source with ``ast`` (imports at module level and inside functions alike, ``TYPE_CHECKING`` ones too).

No cycle joins two units; the command modules are imported only by the command line; the benchmarks
never import the demo or the commands; and a unit imports only units of its own layer or below
(:data:`LAYERS`).
"""

from __future__ import annotations

import ast
import itertools
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PACKAGE = "polarbev"
SOURCES = {PACKAGE: ROOT / "polarbev", f"{PACKAGE}.kernels": ROOT / "kernels"}
"""Package name -> its folder in the checkout (the kernels install from kernels/)."""
PACKAGE_INIT = "__init__"
"""The unit of ``polarbev/__init__.py`` (what ``from polarbev import preset`` imports)."""

LAYERS: dict[int, set[str]] = {
    0: {"kernels"},
    1: {"errors", "signals", "atomic", "fields", "filelock", "options", "devices", "runtime", "assets", "sources"},
    2: {"config", "geometry"},
    3: {"reference", "ops"},
    4: {"model", "losses", "metrics", "postprocess", "viz", PACKAGE_INIT},
    5: {"inference", "data", "export"},
    6: {"training"},
    7: {"benchmark", "ablation", "demo"},
    8: {"commands"},
    9: {"cli", "__main__"},
}
"""Layer -> its units: a unit imports units of its own layer or lower ones only.

0: the Triton kernels (they import nothing of the package); 1: the leaf helpers (errors, signals, atomic
files, locks, option types, devices, the runtime switches, the package's source hash) and the shipped files;
2: the configuration and the BEV geometry; 3: the reference and fused ops; 4: the model, its losses and
metrics, what decodes and draws its outputs, and the package's own names; 5: running it (inference engine,
datasets, export); 6: training; 7: what trains or times models for a report (benchmarks, ablations, the demo);
8: the sub-commands; 9: the command line.
"""

COMMANDS_IMPORTERS = {"cli", "__main__"}
"""The only units that import :mod:`polarbev.commands`."""


@dataclass(frozen=True)
class Import:
    """One import statement between two units: ``source`` imports ``target`` at ``where`` (path:line)."""

    source: str
    target: str
    where: str


def module_files() -> Iterator[tuple[str, Path]]:
    """(dotted module name, path) of every source file of the package, the kernels included."""
    for package, folder in SOURCES.items():
        for path in sorted(folder.rglob("*.py")):
            parts = path.relative_to(folder).with_suffix("").parts
            if parts[-1] == "__init__":
                parts = parts[:-1]
            yield ".".join((package, *parts)), path


def unit_of(module: str, units: set[str]) -> str | None:
    """The top-level unit of the dotted ``module`` (None outside the package); ``polarbev`` itself is
    :data:`PACKAGE_INIT`."""
    parts = module.split(".")
    if parts[0] != PACKAGE:
        return None
    if len(parts) == 1:
        return PACKAGE_INIT
    return parts[1] if parts[1] in units else PACKAGE_INIT


def imported_names(tree: ast.AST, module: str, is_package: bool) -> Iterator[tuple[str, int]]:
    """(absolute dotted name, line) of everything ``tree`` (the source of ``module``) imports, anywhere in
    it; ``from X import Y`` yields ``X.Y`` (a submodule or a name of X: :func:`unit_of` tells apart)."""
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            for alias in node.names:
                yield alias.name, node.lineno
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                anchor = module.split(".")
                anchor = anchor if is_package else anchor[:-1]
                base = ".".join(anchor[: len(anchor) - node.level + 1] + ([node.module] if node.module else []))
            else:
                base = node.module or ""
            for alias in node.names:
                yield f"{base}.{alias.name}", node.lineno


def command_modules() -> dict[str, str]:
    """``polarbev.cli.COMMANDS`` as sub-command -> module, read from the source: the command line imports
    these modules by name (``importlib``), which no import statement shows."""
    tree = ast.parse((SOURCES[PACKAGE] / "cli.py").read_text())
    value = next(
        node.value
        for node in tree.body
        if isinstance(node, ast.AnnAssign) and isinstance(node.target, ast.Name) and node.target.id == "COMMANDS"
    )
    return {name: module for name, (module, _) in ast.literal_eval(value).items()}


def import_edges() -> list[Import]:
    """Every import from one unit of the package to another (self-imports left out), the command line's
    imports of its sub-commands (:func:`command_modules`) included."""
    files = list(module_files())
    units = {name.split(".")[1] for name, _ in files if name.count(".") >= 1}
    edges = []
    for module, path in files:
        source = unit_of(module, units)
        tree = ast.parse(path.read_text(), filename=str(path))
        for name, line in imported_names(tree, module, path.name == "__init__.py"):
            target = unit_of(name, units)
            if target is not None and target != source:
                edges.append(Import(source, target, f"{path.relative_to(ROOT)}:{line}"))
    for name, module in command_modules().items():
        edges.append(Import("cli", unit_of(module, units), f"polarbev/cli.py: COMMANDS[{name!r}]"))
    return edges


def graph_of(edges: list[Import]) -> dict[str, set[str]]:
    graph: dict[str, set[str]] = {}
    for edge in edges:
        graph.setdefault(edge.source, set()).add(edge.target)
        graph.setdefault(edge.target, set())
    return graph


def find_cycle(graph: dict[str, set[str]]) -> list[str] | None:
    """A cycle of ``graph`` (node -> the nodes it points to) as its path, first node repeated at the end
    (``["a", "b", "a"]``); None when there is none. Deterministic: nodes are visited in sorted order."""
    state: dict[str, str] = {}  # "open" while on the path, "done" once every path from it was explored
    path: list[str] = []

    def visit(node: str) -> list[str] | None:
        state[node] = "open"
        path.append(node)
        for neighbour in sorted(graph.get(node, ())):
            if state.get(neighbour) == "open":
                return [*path[path.index(neighbour) :], neighbour]
            if neighbour not in state and (cycle := visit(neighbour)) is not None:
                return cycle
        path.pop()
        state[node] = "done"
        return None

    for node in sorted(graph):
        if node not in state and (cycle := visit(node)) is not None:
            return cycle
    return None


def describe(cycle: list[str], edges: list[Import]) -> str:
    """The cycle's path, each step with the first import that makes it."""
    steps = []
    for source, target in itertools.pairwise(cycle):
        where = next(edge.where for edge in edges if (edge.source, edge.target) == (source, target))
        steps.append(f"{source} -> {target} ({where})")
    return "; ".join(steps)


def upward_imports(edges: list[Import], layers: dict[int, set[str]]) -> list[str]:
    """The imports in ``edges`` of a unit of a higher layer than the importer's, described."""
    layer = {unit: number for number, units in layers.items() for unit in units}
    return [
        f"{edge.source} (layer {layer[edge.source]}) -> {edge.target} (layer {layer[edge.target]}) at {edge.where}"
        for edge in edges
        if edge.source in layer and edge.target in layer and layer[edge.target] > layer[edge.source]
    ]


@pytest.fixture(scope="module")
def edges() -> list[Import]:
    return import_edges()


# -- the cycle finder itself ----------------------------------------------------------------------


def test_the_cycle_finder_finds_a_hand_made_cycle_and_its_path() -> None:
    graph = {"cli": {"commands"}, "commands": {"training"}, "training": {"model", "data"}, "data": {"commands"}}
    assert find_cycle(graph) == ["commands", "training", "data", "commands"]
    assert find_cycle({"a": {"a"}}) == ["a", "a"]
    graph["data"] = {"model"}
    assert find_cycle(graph) is None
    assert find_cycle({"a": {"b", "c"}, "b": {"d"}, "c": {"d"}, "d": set()}) is None


def test_the_layer_check_finds_an_import_of_a_higher_layer() -> None:
    layers = {0: {"ops"}, 1: {"model", "viz"}, 2: {"cli"}}
    edges = [Import("model", "ops", "m.py:1"), Import("model", "viz", "m.py:2"), Import("ops", "cli", "o.py:3")]
    assert upward_imports(edges, layers) == ["ops (layer 0) -> cli (layer 2) at o.py:3"]


def test_the_graph_sees_function_level_relative_and_package_imports() -> None:
    source = (
        "import os\nfrom . import sibling\n\ndef f():\n    from polarbev import preset\n    import polarbev.model\n"
    )
    tree = ast.parse(source)
    names = sorted(name for name, _ in imported_names(tree, "polarbev.training.loop", is_package=False))
    assert names == ["os", "polarbev.model", "polarbev.preset", "polarbev.training.sibling"]
    units = {"model", "training", "config"}
    assert [unit_of(name, units) for name in names] == [None, "model", PACKAGE_INIT, "training"]


def test_every_unit_has_a_layer(edges: list[Import]) -> None:
    layered = set().union(*LAYERS.values())
    missing = sorted({unit for edge in edges for unit in (edge.source, edge.target)} - layered)
    assert not missing, f"units without a layer in LAYERS: {missing}"


# -- the package ------------------------------------------------------------------------------------


def test_no_cycle_between_top_level_units(edges: list[Import]) -> None:
    cycle = find_cycle(graph_of(edges))
    assert cycle is None, f"import cycle between units: {describe(cycle, edges)}"


def test_every_sub_command_is_a_module_of_the_commands_package() -> None:
    modules = command_modules()
    outside = sorted(module for module in modules.values() if module.rpartition(".")[0] != f"{PACKAGE}.commands")
    assert not outside, f"sub-commands outside polarbev.commands: {outside}"
    files = {module: SOURCES[PACKAGE] / "commands" / f"{module.rpartition('.')[2]}.py" for module in modules.values()}
    missing = sorted(module for module, path in files.items() if not path.is_file())
    assert not missing, f"COMMANDS names modules that are not there: {missing}"


def test_only_the_command_line_imports_the_commands(edges: list[Import]) -> None:
    wrong = [edge for edge in edges if edge.target == "commands" and edge.source not in COMMANDS_IMPORTERS]
    assert not wrong, "polarbev.commands imported outside the command line: " + ", ".join(
        f"{edge.source} ({edge.where})" for edge in wrong
    )


@pytest.mark.parametrize("forbidden", ["demo", "commands"])
def test_the_benchmarks_import_neither_the_demo_nor_the_commands(edges: list[Import], forbidden: str) -> None:
    wrong = [edge.where for edge in edges if edge.source == "benchmark" and edge.target == forbidden]
    assert not wrong, f"polarbev.benchmark imports polarbev.{forbidden}: {', '.join(wrong)}"


def test_no_unit_imports_a_higher_layer(edges: list[Import]) -> None:
    upward = upward_imports(edges, LAYERS)
    assert not upward, "imports of a higher layer:\n" + "\n".join(upward)
