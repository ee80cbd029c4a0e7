"""The import graph of torchpref/ and envs/ (installed as torchpref.envs) has no circles.

The graph is built from the source with ``ast``, not by importing, so a circle that only closes
when some function runs (an import inside a function, a lazy ``__getattr__``) is found too.

The rules, so that the test means something:

- Nodes are modules: ``torchpref/x.py`` is ``torchpref.x``, ``envs/x.py`` is ``torchpref.envs.x``,
  a package's ``__init__.py`` is the package itself.
- Every ``import`` / ``from ... import`` statement counts, at any depth (inside functions,
  methods, ``try`` blocks), except under ``if TYPE_CHECKING:``, which never runs.
- ``import a.b`` depends on ``a.b``. ``from a import b`` depends on ``a.b`` when that is a module
  of the graph, otherwise on ``a`` (the name comes from ``a``'s ``__init__``). Relative imports are
  resolved against the importing module's package.
- Importing ``a.b`` is not counted as depending on ``a``'s ``__init__``, though Python runs it
  first. So a package ``__init__`` may import its own submodules; a submodule that takes a name
  from its package's ``__init__`` (``from torchpref.selectors import register_selector``) adds
  the edge back and is a circle.
- A circle is any cycle between modules (a strongly connected component with more than one
  module, or a module importing itself). Imports of modules outside the graph are ignored.
"""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = {ROOT / "torchpref": "torchpref", ROOT / "envs": "torchpref.envs"}


def module_files(packages: dict[Path, str]) -> dict[str, tuple[Path, bool]]:
    """``module name -> (file, is_package)`` for every ``.py`` file under the package folders."""
    modules = {}
    for folder, name in packages.items():
        for path in sorted(folder.rglob("*.py")):
            parts = list(path.relative_to(folder).with_suffix("").parts)
            is_package = parts[-1] == "__init__"
            if is_package:
                parts = parts[:-1]
            if any(part.startswith(".") or "-" in part for part in parts):
                continue
            modules[".".join([name, *parts])] = (path, is_package)
    return modules


def _is_type_checking(test: ast.expr) -> bool:
    return (isinstance(test, ast.Name) and test.id == "TYPE_CHECKING") or (
        isinstance(test, ast.Attribute) and test.attr == "TYPE_CHECKING"
    )


def _imports(tree: ast.AST):
    """Every import node of ``tree`` at any depth, skipping ``if TYPE_CHECKING:`` bodies."""
    stack = [tree]
    while stack:
        node = stack.pop()
        if isinstance(node, (ast.Import, ast.ImportFrom)):
            yield node
        children = list(ast.iter_child_nodes(node))
        if isinstance(node, ast.If) and _is_type_checking(node.test):
            children = [*node.orelse, node.test]
        stack.extend(children)


def _resolve(module: str, is_package: bool, node: ast.ImportFrom) -> str:
    """The absolute module ``from <level dots><node.module>`` names, seen from ``module``."""
    if node.level == 0:
        return node.module or ""
    base = module.split(".") if is_package else module.split(".")[:-1]
    if node.level > 1:
        base = base[: -(node.level - 1)]
    return ".".join([*base, *([node.module] if node.module else [])])


def import_graph(packages: dict[Path, str]) -> dict[str, set[str]]:
    """``module -> the modules of the graph it imports`` (see the module docstring for the rules)."""
    modules = module_files(packages)
    graph: dict[str, set[str]] = {name: set() for name in modules}
    for name, (path, is_package) in modules.items():
        tree = ast.parse(path.read_text(), filename=str(path))
        for node in _imports(tree):
            if isinstance(node, ast.Import):
                targets = [alias.name for alias in node.names]
            else:
                source = _resolve(name, is_package, node)
                targets = [
                    f"{source}.{alias.name}" if f"{source}.{alias.name}" in modules else source
                    for alias in node.names
                ]
            graph[name].update(t for t in targets if t in modules)
    return graph


def circles(graph: dict[str, set[str]]) -> list[list[str]]:
    """The strongly connected components that are circles, each sorted, smallest module first."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on_stack: set[str] = set()
    found = []

    def visit(v: str) -> None:  # Tarjan's algorithm; the graph is small, recursion is fine
        index[v] = low[v] = len(index)
        stack.append(v)
        on_stack.add(v)
        for w in sorted(graph[v]):
            if w not in index:
                visit(w)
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
            if len(component) > 1 or v in graph[v]:
                found.append(sorted(component))

    for v in sorted(graph):
        if v not in index:
            visit(v)
    return sorted(found)


def _describe(graph: dict[str, set[str]], component: list[str]) -> str:
    edges = [f"{a} -> {b}" for a in component for b in sorted(graph[a]) if b in component]
    return f"{{{', '.join(component)}}}: " + "; ".join(edges)


def test_the_package_has_no_import_circles():
    graph = import_graph(PACKAGES)
    found = circles(graph)
    assert not found, "import circles:\n" + "\n".join(_describe(graph, c) for c in found)


def test_the_graph_covers_both_folders_and_resolves_relative_imports():
    graph = import_graph(PACKAGES)
    assert "torchpref.envs.render" in graph and "torchpref.cli.run" in graph
    assert "torchpref.envs.render" in graph["torchpref.envs.driver"]  # from .render import ...
    assert "torchpref.errors" in graph["torchpref.envs.driver"]  # from torchpref.errors import ...
    assert "torchpref.optim" in graph["torchpref.behaviour"]  # from .optim import ...
    assert "torchpref.cli.optimize" in graph["torchpref.cli"]  # from . import optimize


def _write(root: Path, files: dict[str, str]) -> Path:
    for rel, text in files.items():
        path = root / rel
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(text)
    return root


@pytest.mark.parametrize(
    "files,circle",
    [
        # two modules importing each other at the top
        ({"a.py": "from . import b\n", "b.py": "from .a import x\n"}, ["fake.a", "fake.b"]),
        # the back edge hides inside a function (a lazy import is still a circle)
        (
            {"a.py": "import fake.b\n", "b.py": "def f():\n    from fake import a\n    return a\n"},
            ["fake.a", "fake.b"],
        ),
        # a longer circle through a subpackage, with a two-dot relative import
        (
            {
                "a.py": "from .sub import c\n",
                "sub/__init__.py": "",
                "sub/c.py": "from ..b import y\n",
                "b.py": "from fake.a import z\n",
            },
            ["fake.a", "fake.b", "fake.sub.c"],
        ),
        # a submodule taking a name from its package's __init__, which imports it
        (
            {"__init__.py": "from .reg import R\n", "reg.py": "from fake import helper\n"},
            ["fake", "fake.reg"],
        ),
    ],
)
def test_a_deliberate_circle_in_a_fake_package_is_found(tmp_path, files, circle):
    root = _write(tmp_path / "fake", {"__init__.py": "", **files})
    assert circles(import_graph({root: "fake"})) == [circle]


def test_allowed_shapes_in_a_fake_package_are_not_circles(tmp_path):
    root = _write(
        tmp_path / "fake",
        {
            # the package __init__ imports its submodules; they import only lower modules
            "__init__.py": "from . import low, high\nfrom .high import H\n",
            "low.py": "import os\nimport torch\n",
            "high.py": "from .low import L\nfrom typing import TYPE_CHECKING\n"
            "if TYPE_CHECKING:\n    from fake.top import T\n",
            # depends on high; high refers back only for type checking, which never runs
            "top.py": "from fake.high import H\n",
        },
    )
    graph = import_graph({root: "fake"})
    assert graph["fake.high"] == {"fake.low"} and graph["fake"] == {"fake.low", "fake.high"}
    assert circles(graph) == []
