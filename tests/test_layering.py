"""The layout is the architecture: imports run downward (navdata -> trainers -> filters / annotators -> sim), and no
two files import each other in a cycle. Read from the source with `ast`, lazy (in-function) imports included."""

from __future__ import annotations

import ast
from pathlib import Path

REPO = Path(__file__).resolve().parent.parent
PACKAGES = ("sim", "annotators", "filters", "trainers", "navdata")
# what each package may import of ours, besides itself
ALLOWED = {
    "sim": set(),
    "annotators": {"sim"},
    "filters": {"sim", "annotators"},
    "trainers": {"sim"},
    "navdata": {"sim", "annotators", "filters", "trainers"},
}


def _module(path: Path) -> str:
    parts = path.relative_to(REPO).with_suffix("").parts
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def _imports(path: Path, top_level_only: bool) -> set[str]:
    tree = ast.parse(path.read_text())
    nodes = tree.body if top_level_only else list(ast.walk(tree))
    found: set[str] = set()
    for node in nodes:
        if isinstance(node, ast.Import):
            found |= {alias.name for alias in node.names}
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            found.add(node.module)
            found |= {f"{node.module}.{alias.name}" for alias in node.names}
    return {name for name in found if name.split(".")[0] in PACKAGES}


def _files() -> dict[str, Path]:
    return {_module(p): p for package in PACKAGES for p in (REPO / package).rglob("*.py")}


def test_imports_run_downward() -> None:
    upward = []
    for module, path in _files().items():
        package = module.split(".")[0]
        for name in _imports(path, top_level_only=False):
            target = name.split(".")[0]
            if target != package and target not in ALLOWED[package]:
                upward.append(f"{module} imports {name}")
    assert upward == []


def test_filters_and_annotators_know_only_small_record_types_of_each_other() -> None:
    for module, path in _files().items():
        if module.startswith("filters"):
            names = {n for n in _imports(path, top_level_only=False) if n.startswith("annotators")}
            assert all(n.startswith(("annotators.records", "annotators.parse")) for n in names), (module, names)


def test_no_import_cycles_between_files() -> None:
    files = _files()
    graph = {m: {n if n in files else n.rpartition(".")[0] for n in _imports(p, top_level_only=True)} & set(files)
             for m, p in files.items()}
    for module in graph:
        graph[module].discard(module)
    state: dict[str, int] = {}
    cycle: list[str] = []

    def visit(node: str, trail: list[str]) -> None:
        state[node] = 1
        for nxt in sorted(graph[node]):
            if state.get(nxt) == 1 and not cycle:
                cycle.extend(trail[trail.index(nxt):] + [nxt] if nxt in trail else [node, nxt])
            elif nxt not in state:
                visit(nxt, [*trail, nxt])
        state[node] = 2

    for module in sorted(graph):
        if module not in state:
            visit(module, [module])
    assert cycle == []
