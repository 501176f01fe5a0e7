"""The package graph of ``mpa`` is layered and acyclic (docs/architecture.md).

The graph is computed with ``ast`` from every import in ``mpa`` and ``mpa_viz`` (module level and
inside functions alike; ``from mpa import x`` imports ``mpa.x``). A package may import only
packages of lower layers; the table below is the one the page documents, and a test keeps the
two equal. The viewer ``mpa_viz`` is one unit, above every package of ``mpa`` but the command
line (``mpa viz`` starts it)."""

from __future__ import annotations

import ast
import re
from collections import defaultdict
from pathlib import Path

import tomllib

from tests.conftest import REPO

MPA = REPO / "mpa"

# low -> high; a package may import only packages of lower layers (never one of its own layer)
LAYERS: tuple[tuple[str, ...], ...] = (
    ("errors", "geometry", "threads", "resources", "progress", "provenance", "_points_kernel"),
    ("config", "checks", "storage", "parallel"),
    ("training", "weights"),
    ("metrics",),
    ("render",),
    ("scene",),
    ("sim",),
    ("records",),
    ("agents",),
    ("policies",),
    ("counterfactual",),
    ("method",),
    ("registry",),
    ("episodes",),
    ("suite",),
    ("evaluation", "bridge"),
    ("mpa_viz",),
    ("cli",),
)
LAYER = {p: i for i, layer in enumerate(LAYERS) for p in layer}
ROOT = "mpa"  # mpa/__init__.py: the version only; importable from anywhere, imports nothing of mpa
VIZ = "mpa_viz"  # the viewer: one unit, above mpa but below the command line


def _units() -> set[str]:
    """The packages (folders with __init__.py) and top-level modules of mpa, and the viewer."""
    pkgs = {p.parent.name for p in MPA.glob("*/__init__.py")}
    mods = {p.stem for p in MPA.glob("*.py") if p.stem != "__init__"}
    return pkgs | mods | {VIZ}


def _unit_of(module: str, units: set[str]) -> str | None:
    """``mpa.x.y`` -> ``x``; ``mpa`` or a name of mpa/__init__.py (``mpa.__version__``) -> ROOT;
    ``mpa_viz...`` -> ``mpa_viz``; anything else (numpy, ...) -> None."""
    parts = module.split(".")
    if parts[0] == VIZ:
        return VIZ
    if parts[0] != "mpa":
        return None
    return parts[1] if len(parts) > 1 and parts[1] in units else ROOT


def _imports(path: Path):
    """(line, imported module) of every import of ``mpa`` / ``mpa_viz`` in a file, relative ones resolved."""
    package = path.relative_to(REPO).with_suffix("").parts[:-1]  # the package a relative import starts from
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if isinstance(node, ast.Import):
            for a in node.names:
                yield node.lineno, a.name
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                up = package[: len(package) - (node.level - 1)]
                base = ".".join([*up, base] if base else up)
            yield node.lineno, base
            for a in node.names:  # ``from mpa import x``: the module mpa.x (or a name of mpa itself)
                yield node.lineno, f"{base}.{a.name}"


def _unit_of_file(path: Path) -> str:
    if path.is_relative_to(REPO / VIZ):
        return VIZ
    rel = path.relative_to(MPA).parts
    return ROOT if rel == ("__init__.py",) else (rel[0][:-3] if len(rel) == 1 else rel[0])


def _graph() -> tuple[dict[str, set[str]], dict[tuple[str, str], list[str]]]:
    """Unit edges and where each edge is made (file:line module)."""
    units = _units()
    edges: dict[str, set[str]] = defaultdict(set)
    where: dict[tuple[str, str], list[str]] = defaultdict(list)
    for path in sorted([*MPA.rglob("*.py"), *(REPO / VIZ).rglob("*.py")]):
        src = _unit_of_file(path)
        for line, mod in _imports(path):
            dst = _unit_of(mod, units)
            if dst is not None and dst != src:
                edges[src].add(dst)
                where[(src, dst)].append(f"{path.relative_to(REPO)}:{line} ({mod})")
    return edges, where


def _cycles(edges: dict[str, set[str]]) -> list[list[str]]:
    """The strongly connected components with more than one package (Tarjan)."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on: set[str] = set()
    out: list[list[str]] = []

    def visit(v: str) -> None:
        index[v] = low[v] = len(index)
        stack.append(v)
        on.add(v)
        for w in sorted(edges.get(v, ())):
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            comp = []
            while True:
                w = stack.pop()
                on.discard(w)
                comp.append(w)
                if w == v:
                    break
            if len(comp) > 1:
                out.append(sorted(comp))

    for v in sorted(set(edges) | {w for ws in edges.values() for w in ws}):
        if v not in index:
            visit(v)
    return out


def test_every_package_has_a_layer():
    units = _units()
    assert not units - set(LAYER), (
        f"packages of mpa missing from LAYERS (and docs/architecture.md): {units - set(LAYER)}"
    )
    assert not set(LAYER) - units, f"LAYERS names packages that do not exist: {set(LAYER) - units}"
    assert sum(map(len, LAYERS)) == len(LAYER), "a package appears in two layers"


def _shortest_cycle(edges: dict[str, set[str]], comp: list[str]) -> list[str]:
    """A shortest cycle inside one strongly connected component: [a, b, ..., a]."""
    best: list[str] = []
    for start in comp:
        prev = {start: ""}
        frontier = [start]
        found = None
        while frontier and found is None:
            nxt = []
            for v in frontier:
                for w in sorted(edges.get(v, ())):
                    if w == start:
                        found = v
                        break
                    if w in comp and w not in prev:
                        prev[w] = v
                        nxt.append(w)
                if found is not None:
                    break
            frontier = nxt
        path = [start]
        v = found
        while v and v != start:
            path.append(v)
            v = prev[v]
        path = [start, *reversed(path[1:]), start]
        if not best or len(path) < len(best):
            best = path
    return best


def test_the_package_graph_has_no_cycle():
    edges, where = _graph()
    detail = []
    for comp in _cycles(edges):
        cycle = _shortest_cycle(edges, comp)
        steps = "\n".join(f"    {a} -> {b} at {where[(a, b)][0]}" for a, b in zip(cycle, cycle[1:]))
        detail.append(f"  {' -> '.join(cycle)} (strongly connected: {', '.join(comp)})\n{steps}")
    assert not detail, "import cycles between packages:\n" + "\n".join(detail)


def test_imports_follow_the_layer_order():
    edges, where = _graph()
    bad = []
    for src, dsts in sorted(edges.items()):
        for dst in sorted(dsts):
            if ROOT in (src, dst):
                continue  # the root holds the version only (checked below)
            if LAYER[dst] >= LAYER[src]:
                bad.append(
                    f"{src} (layer {LAYER[src]}) imports {dst} (layer {LAYER[dst]}) at " + ", ".join(where[(src, dst)])
                )
    assert not bad, "imports against the layer order (a package may import only lower layers):\n" + "\n".join(bad)


def test_the_root_package_imports_nothing_of_mpa():
    edges, where = _graph()
    assert not edges.get(ROOT), f"mpa/__init__.py imports {sorted(edges[ROOT])}: {where}"


def test_only_the_command_line_imports_the_viewer():
    _, where = _graph()
    bad = [loc for (src, dst), locs in where.items() if dst == VIZ and src != "cli" for loc in locs]
    assert not bad, "mpa imports mpa_viz (the viewer sits on top of mpa, below only the CLI):\n" + "\n".join(bad)


def test_no_hidden_imports_of_mpa():
    """Imports by string (importlib, __import__) would hide edges from this test."""
    found = []
    for path in sorted([*MPA.rglob("*.py"), *(REPO / VIZ).rglob("*.py")]):
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, ast.Call):
                f = node.func
                name = f.attr if isinstance(f, ast.Attribute) else getattr(f, "id", "")
                if name in ("import_module", "__import__"):
                    found.append(f"{path.relative_to(REPO)}:{node.lineno}")
    assert not found, "imports by string in mpa / mpa_viz: " + ", ".join(found)


def _documented_layers() -> list[tuple[str, ...]]:
    """The layer block of docs/architecture.md: ``NN  a, b, c`` lines, highest layer first."""
    text = (REPO / "docs" / "architecture.md").read_text()
    block = re.search(r"## Layers\n.*?```text\n(.*?)```", text, re.S)
    assert block, "docs/architecture.md: no ```text block under '## Layers'"
    rows = []
    for line in block.group(1).splitlines():
        m = re.match(r"\s*(\d+)\s+(\S.*?)\s*$", line)
        if m:
            names = tuple(n.strip().removeprefix("mpa.").removesuffix("/").removesuffix(".py") for n in m[2].split(","))
            rows.append((int(m[1]), names))
    numbers = [n for n, _ in rows]
    assert numbers == sorted(numbers, reverse=True), "docs/architecture.md: layers must be listed highest first"
    assert numbers == list(range(len(rows) - 1, -1, -1)), "docs/architecture.md: layers must be numbered 0..N"
    return [names for _, names in reversed(rows)]


def test_the_documented_layers_are_the_tested_ones():
    assert _documented_layers() == [tuple(layer) for layer in LAYERS]


def test_pyproject_lists_every_package():
    listed = tomllib.loads((REPO / "pyproject.toml").read_text())["tool"]["setuptools"]["packages"]
    folders = {
        ".".join(p.parent.relative_to(REPO).parts)
        for top in ("mpa", "mpa_viz")
        for p in (REPO / top).rglob("__init__.py")
        if "__pycache__" not in p.parts
    }
    expected = folders | {"mpa._data.assets", "mpa._data.scenes"}
    assert len(listed) == len(set(listed)), "pyproject.toml lists a package twice"
    assert set(listed) == expected, (
        f"pyproject.toml [tool.setuptools] packages: missing {sorted(expected - set(listed))}, "
        f"extra {sorted(set(listed) - expected)}"
    )


# the stages of `mpa reproduce` in run order (docs/architecture.md): a stage imports earlier ones only
REPRODUCE_STAGES = ("config", "data", "training", "rounds", "selection", "pipeline")


def test_the_reproduce_stages_import_earlier_stages_only():
    folder = MPA / "evaluation" / "reproduce"
    assert {p.stem for p in folder.glob("*.py")} == {"__init__", *REPRODUCE_STAGES}, "a stage missing from the list"
    bad = []
    for i, stage in enumerate(REPRODUCE_STAGES):
        for line, mod in _imports(folder / f"{stage}.py"):
            parts = mod.split(".")
            if parts[:3] != ["mpa", "evaluation", "reproduce"]:
                continue
            other = parts[3] if len(parts) > 3 else "__init__"
            if other not in REPRODUCE_STAGES[:i]:
                bad.append(f"{stage}.py:{line} imports {mod}")
    assert not bad, "a stage of mpa reproduce imports a later one or the package:\n" + "\n".join(bad)
