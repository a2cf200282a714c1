"""The package's layering, checked on its source: imports point down (world -> data -> intent ->
risk -> planner -> experiments -> command line), the library never imports the command line,
figures or experiments, and no two modules import each other, directly or through others."""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

PACKAGE = Path(__file__).resolve().parents[1] / "jaxrisk"

LAYERS = {
    "jaxrisk": 0, "jaxrisk.options": 0, "jaxrisk.config": 1, "jaxrisk.world": 2, "jaxrisk.data": 3,
    "jaxrisk.intent": 4, "jaxrisk.risk": 5, "jaxrisk.planner": 6, "jaxrisk.experiments": 7,
    "jaxrisk.compile_cache": 7, "jaxrisk.argtypes": 8, "jaxrisk.cli": 8,
}
LIBRARY = ("jaxrisk.world", "jaxrisk.data", "jaxrisk.intent", "jaxrisk.risk", "jaxrisk.planner")
FORBIDDEN_IN_LIBRARY = ("argparse", "matplotlib", "jaxrisk.argtypes", "jaxrisk.experiments", "jaxrisk.cli",
                        "jaxrisk.compile_cache")


def module_name(path: Path, root: Path) -> str:
    parts = list(path.relative_to(root.parent).with_suffix("").parts)
    if parts[-1] == "__init__":
        parts.pop()
    return ".".join(parts)


def imports_of(source: str, module: str, is_package: bool) -> set[str]:
    """Every module ``module`` imports, at any depth of its code (functions included), with
    relative imports resolved; ``from a import b`` counts as ``a.b`` when b may be a module."""
    base = module.split(".") if is_package else module.split(".")[:-1]
    found = set()
    for node in ast.walk(ast.parse(source)):
        if isinstance(node, ast.Import):
            found.update(a.name for a in node.names)
        elif isinstance(node, ast.ImportFrom):
            prefix = base[: len(base) - node.level + 1] if node.level else []
            target = ".".join(prefix + ([node.module] if node.module else []))
            found.add(target)
            found.update(f"{target}.{a.name}" for a in node.names)
    return found


def layer_of(name: str) -> int | None:
    while name:
        if name in LAYERS:
            return LAYERS[name]
        name = name.rpartition(".")[0]
    return None


def violations(graph: dict[str, set[str]]) -> list[str]:
    """Upward imports, forbidden imports of the library, and import cycles among the modules."""
    out = []
    for mod, deps in sorted(graph.items()):
        for dep in sorted(deps):
            if mod.startswith(LIBRARY) and dep.startswith(FORBIDDEN_IN_LIBRARY):
                out.append(f"{mod} imports {dep} (the library may not)")
            lo, hi = layer_of(mod), layer_of(dep)
            if dep.startswith("jaxrisk") and lo is not None and hi is not None and hi > lo:
                out.append(f"{mod} imports {dep}, a higher layer")
    known = set(graph)
    edges = {m: {d for d in deps if d in known and d != m} for m, deps in graph.items()}
    state: dict[str, int] = {}

    def visit(m, stack):
        state[m] = 1
        for d in sorted(edges[m]):
            if state.get(d) == 1:
                out.append("import cycle: " + " -> ".join(stack[stack.index(d):] + [m, d]))
            elif d not in state:
                visit(d, stack + [m])
        state[m] = 2

    for m in sorted(edges):
        if m not in state:
            visit(m, [])
    return out


def package_graph() -> dict[str, set[str]]:
    graph = {}
    for path in PACKAGE.rglob("*.py"):
        name = module_name(path, PACKAGE)
        graph[name] = imports_of(path.read_text(), name, path.name == "__init__.py")
    # A package's own __init__ imports (e.g. ``from . import x``) are not edges to itself.
    return graph


def test_every_module_has_a_layer():
    missing = [m for m in package_graph() if layer_of(m) is None]
    assert not missing, missing


def test_imports_point_down_and_never_cycle():
    assert violations(package_graph()) == []


@pytest.mark.parametrize("extra, expected", [
    ({"jaxrisk.risk.tables": {"jaxrisk.experiments.loop"}}, "a higher layer"),
    ({"jaxrisk.intent.tubes": {"matplotlib.pyplot"}}, "the library may not"),
    ({"jaxrisk.planner.rao_star": {"jaxrisk.planner.exact"}}, "import cycle"),
])
def test_the_check_catches_what_it_forbids(extra, expected):
    graph = package_graph()
    for mod, deps in extra.items():
        graph[mod] = graph[mod] | deps
    assert any(expected in v for v in violations(graph))


def test_relative_imports_resolve():
    src = "from ..planner import registry\nfrom .figures import plot_trial\nimport numpy\n"
    got = imports_of(src, "jaxrisk.experiments.sweep", False)
    assert {"jaxrisk.planner.registry", "jaxrisk.experiments.figures", "numpy"} <= got
