"""The package's shape, computed from its code (issue 16): imports only look down the layers,
no import cycle, no module over 450 lines, few ``# fmt: skip``.

The import graph is read from the sources with ``ast``: ``import a.b`` is an edge to the
module ``a.b``; ``from a import b`` to the module ``a.b`` when there is one, else to ``a``.
Imports inside a function count (they run); those under ``if TYPE_CHECKING:`` do not (they
never run). That a submodule's import runs its package's ``__init__`` is Python's doing, not
an edge: ``mpcism_mj/__init__.py`` is lazy (PEP 562) and imports only its version.
"""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

PACKAGE = Path(__file__).resolve().parent.parent / "mpcism_mj"

# Bottom to top. A module's layer is that of its first name below ``mpcism_mj``.
LAYERS = [
    {
        "errors",
        "rates",
        "registry",
        "resources",
        "_mujoco",
        "_version",
        "_json",
        "_memo",
        "_threads",
    },
    {"config"},
    {"plant", "nominal"},
    {"control"},
    {"schemes", "shipped"},  # shipped: the package's own registrations, found by the registry
    {"running"},
    {"api", "compare", "baselines", "reproduce", "realism"},
    {"campaign"},  # its own package, above the api it runs
    {"cli", "__main__", ""},  # "": the package's own (lazy) __init__
]
MAX_LINES = 450
MAX_FMT_SKIP = 10


def _modules() -> dict[str, Path]:
    found = {}
    for path in PACKAGE.rglob("*.py"):
        parts = path.relative_to(PACKAGE.parent).with_suffix("").parts
        if parts[-1] == "__init__":
            parts = parts[:-1]
        found[".".join(parts)] = path
    return found


MODULES = _modules()


def _is_type_checking(node: ast.If) -> bool:
    test = node.test
    return (isinstance(test, ast.Name) and test.id == "TYPE_CHECKING") or (
        isinstance(test, ast.Attribute) and test.attr == "TYPE_CHECKING"
    )


def _imports(name: str, path: Path) -> set[str]:
    """The package's modules ``name`` imports at run time."""
    package = name if path.name == "__init__.py" else name.rpartition(".")[0]
    found: set[str] = set()

    def visit(node: ast.AST) -> None:
        if isinstance(node, ast.If) and _is_type_checking(node):
            for child in node.orelse:
                visit(child)
            return
        if isinstance(node, ast.Import):
            found.update(alias.name for alias in node.names)
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = package.split(".")[: len(package.split(".")) - node.level + 1]
                module = ".".join([*base, *([node.module] if node.module else [])])
            else:
                module = node.module or ""
            for alias in node.names:
                sub = f"{module}.{alias.name}"
                found.add(sub if sub in MODULES else module)
        for child in ast.iter_child_nodes(node):
            visit(child)

    visit(ast.parse(path.read_text(), str(path)))
    return {target for target in found if target in MODULES and target != name}


GRAPH = {name: _imports(name, path) for name, path in MODULES.items()}


def layer(name: str) -> int:
    head = name.split(".")[1] if "." in name else ""
    for level, names in enumerate(LAYERS):
        if head in names:
            return level
    raise AssertionError(f"{name} is in no layer of tests/test_layers.py: give it one")


def test_every_module_has_a_layer():
    for name in MODULES:
        layer(name)


def test_no_import_goes_up_a_layer():
    upward = sorted(
        f"{source} (layer {layer(source)}) imports {target} (layer {layer(target)})"
        for source, targets in GRAPH.items()
        for target in targets
        if layer(target) > layer(source)
    )
    assert upward == []


def _cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """The strongly connected components with more than one module (Tarjan)."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on_stack: set[str] = set()
    found: list[list[str]] = []

    def strong(v: str) -> None:
        index[v] = low[v] = len(index)
        stack.append(v)
        on_stack.add(v)
        for w in sorted(graph[v]):
            if w not in index:
                strong(w)
                low[v] = min(low[v], low[w])
            elif w in on_stack:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            component = []
            while True:
                w = stack.pop()
                on_stack.discard(w)
                component.append(w)
                if w == v:
                    break
            if len(component) > 1:
                found.append(sorted(component))

    for v in sorted(graph):
        if v not in index:
            strong(v)
    return found


def test_the_cycle_finder_sees_a_cycle():
    assert _cycles({"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}}) == [["a", "b", "c"]]
    assert _cycles({"a": {"b"}, "b": set()}) == []


def test_the_import_graph_has_no_cycle():
    assert _cycles(GRAPH) == []


def test_the_graph_reads_what_the_code_imports():
    """The reader itself: known edges of the package are seen, a TYPE_CHECKING one is not."""
    assert "mpcism_mj.errors" in GRAPH["mpcism_mj.registry"]
    assert "mpcism_mj.config" in GRAPH["mpcism_mj.api"]  # from mpcism_mj import config
    assert "mpcism_mj.api" in GRAPH["mpcism_mj.campaign.worker"]  # inside a function
    assert "mpcism_mj.plant.mujoco_plant" not in GRAPH["mpcism_mj.plant.disturbances"]


@pytest.mark.parametrize("name", sorted(MODULES))
def test_no_module_is_over_450_lines(name):
    lines = MODULES[name].read_text().count("\n")
    assert lines <= MAX_LINES, f"{MODULES[name].relative_to(PACKAGE.parent)}: {lines} lines"


def test_fmt_skip_is_rare():
    where = [
        f"{path.relative_to(PACKAGE.parent)}:{k + 1}"
        for path in sorted(PACKAGE.rglob("*.py"))
        for k, line in enumerate(path.read_text().splitlines())
        if "# fmt: skip" in line
    ]
    assert len(where) <= MAX_FMT_SKIP, where
