"""The floors of the house and a check that imports only go down (docs/ARCHITECTURE.md).

Every module of the packages `isapf`, `agent`, `anchor` and `world` has a floor; a module may
import modules of its own floor or below, never above; no import circle (a circle of
imports inside functions or under TYPE_CHECKING counts too); and the three role packages do
not import one another (what they share sits on a floor below them).
"""

from __future__ import annotations

import ast
from dataclasses import dataclass
from pathlib import Path

PACKAGES = ("isapf", "agent", "anchor", "world")

#: (floor name, its modules; "pkg.*" covers the package's modules not named elsewhere)
FLOORS: list[tuple[str, tuple[str, ...]]] = [
    (
        "ground: maths and wire format",
        (
            "isapf",
            "isapf.params",
            "isapf.options",
            "isapf.cpupolicy",
            "isapf.provenance",
            "isapf.detmath",
            "isapf.rng",
            "isapf.keyed",
            "isapf.tokens",
            "isapf.channel",
            "isapf.fisher",
            "isapf.estimators",
            "isapf.controller",
            "isapf.neighbourhood",
            "isapf.tracking",
            "isapf.observation",
            "isapf.digest",
            "isapf.errors",
            "isapf.protocol",
        ),
    ),
    (
        "description: scenarios, fault plans, measures, the node shell",
        (
            "isapf.fault_parse",
            "isapf.faults",
            "isapf.scenario",
            "isapf.metrics",
            "isapf.zconfig",
            "isapf.node_io",
            "isapf.node_faults",
            "isapf.zsession",
            "isapf.cmdline",
            "isapf.runfind",
        ),
    ),
    (
        "roles: the agent, anchor and world processes' brains and nodes",
        ("agent.*", "anchor.*", "world.*"),
    ),
    (
        "engines: in process, over processes, their records",
        (
            "isapf.mission",
            "isapf.fault_emulation",
            "isapf.engine",
            "isapf.record_consts",
            "isapf.record_schemas",
            "isapf.scene",
            "isapf.record_writer",
            "isapf.record_reader",
            "isapf.record",
            "isapf.record_filter",
            "isapf.summary",
            "isapf.rundir",
            "isapf.recorder",
            "isapf.replay",
            "isapf.router",
            "isapf.netns",
            "isapf.acl",
            "isapf.secrets",
            "isapf.capacity",
            "isapf.spawner",
            "isapf.launch_procs",
            "isapf.launch_spec",
            "isapf.launch_faults",
            "isapf.launch_progress",
            "isapf.launcher",
            "isapf.view_ws",
            "isapf.viewpage",
            "isapf.viewer",
            "isapf.view_cli",
            "isapf.compose",
            "isapf.ls_cli",
        ),
    ),
    (
        "studies: sweeps, reproduction, plots",
        (
            "isapf.plots_base",
            "isapf.plots_run",
            "isapf.plots_fields",
            "isapf.plots",
            "isapf.pool",
            "isapf.stats",
            "isapf.grid",
            "isapf.runsfile",
            "isapf.sweep_plots",
            "isapf.sweep_run",
            "isapf.sweep",
            "isapf.errata_studies",
            "isapf.filter_study",
            "isapf.reproduce",
            "isapf.compare",
            "isapf.info",
            "isapf.testing",
        ),
    ),
    (
        "commands: the CLI and the processes' entry points",
        (
            "isapf.cli",
            "isapf.cli_help",
            "isapf.api",
            "isapf.pytest_plugin",
            "isapf.nodes_cli",
            "isapf.spawn_template",
            "isapf.devtools",
            "isapf.__main__",
            "agent.__main__",
            "anchor.__main__",
            "world.__main__",
        ),
    ),
]

ROLES = ("agent", "anchor", "world")


@dataclass(frozen=True)
class Import:
    src: str  # importing module
    dst: str  # imported module (of ours)
    line: int
    deferred: bool  # inside a function (or under TYPE_CHECKING)


def module_name(root: Path, path: Path) -> str:
    parts = list(path.relative_to(root).with_suffix("").parts)
    if parts[-1] == "__init__":
        parts.pop()
    return ".".join(parts)


def modules(root: Path) -> dict[str, Path]:
    out = {}
    for pkg in PACKAGES:
        for p in sorted((root / pkg).rglob("*.py")):
            out[module_name(root, p)] = p
    return out


def _resolve(name: str, known: dict[str, Path]) -> str | None:
    """The module of ours that `name` (a module or a name in one) is."""
    while name:
        if name in known:
            return name
        name = name.rpartition(".")[0]
    return None


def imports(root: Path) -> list[Import]:
    known = modules(root)
    out: list[Import] = []
    for mod, path in known.items():
        tree = ast.parse(path.read_text(), str(path))
        is_pkg = path.name == "__init__.py"

        def visit(node: ast.AST, deferred: bool, mod: str = mod, is_pkg: bool = is_pkg) -> None:
            for child in ast.iter_child_nodes(node):
                d = deferred or isinstance(child, ast.FunctionDef | ast.AsyncFunctionDef)
                if isinstance(child, ast.If) and "TYPE_CHECKING" in ast.unparse(child.test):
                    d = True
                targets: list[str] = []
                if isinstance(child, ast.Import):
                    targets = [a.name for a in child.names]
                elif isinstance(child, ast.ImportFrom):
                    base = child.module or ""
                    if child.level:
                        pkg = mod if is_pkg else mod.rpartition(".")[0]
                        for _ in range(child.level - 1):
                            pkg = pkg.rpartition(".")[0]
                        base = f"{pkg}.{base}" if base else pkg
                    targets = [f"{base}.{a.name}" for a in child.names]
                for dst in sorted({_resolve(t, known) for t in targets} - {None, mod}):
                    assert dst is not None
                    out.append(Import(mod, dst, child.lineno, d))
                visit(child, d)

        visit(tree, False)
    return out


def floor_of(mod: str) -> int | None:
    wide = None
    for i, (_, mods) in enumerate(FLOORS):
        if mod in mods:
            return i
        pkg = mod.split(".")[0] + ".*"
        if pkg in mods:
            wide = i
    return wide


def circles(edges: list[Import]) -> list[list[str]]:
    """Strongly connected components of more than one module (Tarjan)."""
    graph: dict[str, set[str]] = {}
    for e in edges:
        graph.setdefault(e.src, set()).add(e.dst)
        graph.setdefault(e.dst, set())
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on: set[str] = set()
    out: list[list[str]] = []

    def strong(v: str) -> None:
        index[v] = low[v] = len(index)
        stack.append(v)
        on.add(v)
        for w in sorted(graph[v]):
            if w not in index:
                strong(w)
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

    for v in sorted(graph):
        if v not in index:
            strong(v)
    return out


def problems(root: Path) -> list[str]:
    """Every way the tree at `root` breaks the floors (empty: it keeps them)."""
    out = []
    for mod in modules(root):
        if floor_of(mod) is None:
            out.append(f"{mod}: on no floor (give it one in tests/layers.py FLOORS)")
    edges = imports(root)
    for e in edges:
        fs, fd = floor_of(e.src), floor_of(e.dst)
        if fs is None or fd is None:
            continue
        if fd > fs:
            out.append(
                f"{e.src}:{e.line} imports {e.dst} from a floor above "
                f"({FLOORS[fs][0].split(':')[0]} -> {FLOORS[fd][0].split(':')[0]})"
            )
        rs, rd = e.src.split(".")[0], e.dst.split(".")[0]
        if rs in ROLES and rd in ROLES and rs != rd and fs == fd:
            out.append(f"{e.src}:{e.line} imports {e.dst}: one role package from another")
    for c in circles(edges):
        out.append("import circle: " + " -> ".join(c))
    return out


def counts(root: Path) -> dict[str, int]:
    """What docs/ARCHITECTURE.md quotes: modules, imports, deferred ones, circles."""
    edges = imports(root)
    return {
        "modules": len(modules(root)),
        "imports": len(edges),
        "deferred": sum(e.deferred for e in edges),
        "circles": len(circles(edges)),
    }
