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
import json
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


_PARSED: dict[Path, ast.Module] = {}


def parse(path: Path) -> ast.Module:
    """The module's syntax tree; the package's own files are parsed once for this module's tests
    (they only read the trees), a test's fake package each time."""
    if not any(path.is_relative_to(root) for root in PACKAGES):
        return ast.parse(path.read_text(), filename=str(path))
    if path not in _PARSED:
        _PARSED[path] = ast.parse(path.read_text(), filename=str(path))
    return _PARSED[path]


def import_graph(packages: dict[Path, str]) -> dict[str, set[str]]:
    """``module -> the modules of the graph it imports`` (see the module docstring for the rules)."""
    modules = module_files(packages)
    graph: dict[str, set[str]] = {name: set() for name in modules}
    for name, (path, is_package) in modules.items():
        tree = parse(path)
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


_PACKAGE_GRAPH: dict[str, set[str]] = {}


def package_graph() -> dict[str, set[str]]:
    """``import_graph(PACKAGES)``, parsed once for this module's tests (they only read it)."""
    if not _PACKAGE_GRAPH:
        _PACKAGE_GRAPH.update(import_graph(PACKAGES))
    return _PACKAGE_GRAPH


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
    graph = package_graph()
    found = circles(graph)
    assert not found, "import circles:\n" + "\n".join(_describe(graph, c) for c in found)


def test_the_graph_covers_both_folders_and_resolves_relative_imports():
    graph = package_graph()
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


# ---- layers: the learner below the apps, the command line on top ------------------------------
# The learner package (and the population module kept for imports) runs without the study, the
# command line, the reproduce sweeps or the experiment entry point: nothing they import, at any
# depth, reaches those.
LEARNER_MODULES = ("torchpref.learner", "torchpref.population")
ABOVE_THE_LEARNER = ("torchpref.study", "torchpref.cli", "torchpref.reproduce", "torchpref.experiment")
COMMAND_LINE = "torchpref.cli"
ENTRY_POINTS = ("torchpref.__main__",)  # `python -m torchpref`: the command line's own entry point


def under(module: str, package: str) -> bool:
    """``module`` is ``package`` or one of its submodules."""
    return module == package or module.startswith(package + ".")


def import_path(graph: dict[str, set[str]], start: str, goal) -> list[str] | None:
    """The shortest chain of imports from ``start`` to a module ``goal(m)`` accepts (None if none)."""
    parents, frontier = {start: None}, [start]
    while frontier:
        nxt = []
        for m in frontier:
            for n in sorted(graph[m]):
                if n in parents:
                    continue
                parents[n] = m
                if goal(n):
                    chain = [n]
                    while parents[chain[-1]] is not None:
                        chain.append(parents[chain[-1]])
                    return chain[::-1]
                nxt.append(n)
        frontier = nxt
    return None


def learner_modules(graph: dict[str, set[str]]) -> list[str]:
    return sorted(m for m in graph if any(under(m, p) for p in LEARNER_MODULES))


def test_the_learner_never_imports_the_study_the_command_line_or_reproduce():
    graph = package_graph()
    modules = learner_modules(graph)
    assert {"torchpref.learner.active", "torchpref.learner.neural", "torchpref.population"} <= set(modules)
    bad = []
    for m in modules:
        chain = import_path(graph, m, lambda n: any(under(n, p) for p in ABOVE_THE_LEARNER))
        if chain:
            bad.append(" -> ".join(chain))
    assert not bad, "the learner reaches the apps:\n" + "\n".join(bad)


def test_only_the_command_line_imports_the_command_line():
    graph = package_graph()
    bad = [
        f"{m} -> {n}"
        for m in sorted(graph)
        if not under(m, COMMAND_LINE) and m not in ENTRY_POINTS
        for n in sorted(graph[m])
        if under(n, COMMAND_LINE)
    ]
    assert not bad, "library modules import torchpref.cli:\n" + "\n".join(bad)


EXPERIMENTS_PREFIXES = ("experiments/", "/experiments")


def experiments_paths(tree: ast.AST) -> list[str]:
    """String constants (not docstrings) that name the checkout's ``experiments`` folder."""
    docstrings = {
        id(node.body[0].value)
        for node in ast.walk(tree)
        if isinstance(node, (ast.Module, ast.ClassDef, ast.FunctionDef, ast.AsyncFunctionDef))
        and node.body
        and isinstance(node.body[0], ast.Expr)
        and isinstance(node.body[0].value, ast.Constant)
    }
    return [
        node.value
        for node in ast.walk(tree)
        if isinstance(node, ast.Constant)
        and isinstance(node.value, str)
        and id(node) not in docstrings
        and (node.value.strip("/") == "experiments" or node.value.startswith(EXPERIMENTS_PREFIXES))
    ]


# modules that still read experiments/ (may only shrink), and why
READS_EXPERIMENTS: dict[str, str] = {}


def test_the_library_never_reads_the_experiments_folder():
    found = {
        name: experiments_paths(parse(path))
        for name, (path, _) in module_files(PACKAGES).items()
        if not under(name, COMMAND_LINE)
    }
    found = {k: v for k, v in found.items() if v}
    assert set(found) == set(READS_EXPERIMENTS), (
        f"library modules that name the experiments/ folder: {found}; allowed: {sorted(READS_EXPERIMENTS)}"
    )


def test_the_layer_checks_catch_a_fake_offender(tmp_path):
    root = _write(
        tmp_path / "torchpref",
        {
            "__init__.py": "",
            "learner.py": "from . import helper\n",
            "helper.py": "def f():\n    from torchpref.study import x\n",
            "study.py": "ROOT = 'experiments/configs'\n",
            "cli/__init__.py": "",
            "pool.py": "import torchpref.cli\n",
        },
    )
    graph = import_graph({root: "torchpref"})
    chain = import_path(graph, "torchpref.learner", lambda n: under(n, "torchpref.study"))
    assert chain == ["torchpref.learner", "torchpref.helper", "torchpref.study"]
    assert under("torchpref.cli", COMMAND_LINE) and "torchpref.cli" in graph["torchpref.pool"]
    assert experiments_paths(ast.parse((root / "study.py").read_text())) == ["experiments/configs"]
    assert experiments_paths(ast.parse('"""Reads experiments/ (a docstring)."""\n')) == []


# ---- private names across modules -----------------------------------------------------------
# A module uses another module's private name when it imports one (``from m import _name``) or
# reads an attribute ``obj._name`` that it defines nowhere itself (as a function, class, variable,
# ``self._name`` / ``cls._name``, or argument). Today's cases are listed below with why each
# remains (no public API does it); a new crossing fails, and so does an entry that no longer
# occurs (remove it). The failure prints the list to paste.
PRIVATE = ("_",)

ALLOWED_PRIVATE = {
    "torchpref.cli.common": {
        # argparse has no public way to move an option into a --help section once added
        "group._group_actions": "argparse: a group's options (run --help's sections)",
        "parser._optionals": "argparse: the default options group, emptied into the sections",
        "parser._optionals._group_actions": "argparse: that group's options",
    },
    "torchpref.workers": {
        "os._exit": "the documented way to end a worker process at once (no cleanup handlers)",
        # multiprocessing has no public way for a forked child to use its parent's fork server
        "server._forkserver_address": "multiprocessing's fork server record: its socket, checked in a fork",
        "server._forkserver_alive_fd": "its pipe that keeps the server alive, closed where it has gone",
        "server._forkserver_pid": "its process id (not a fork's to waitpid), checked with signal 0",
        "server._lock": "its lock, new in the child (another thread may have held it at the fork)",
    },
}


def _is_private(name: str) -> bool:
    return name.startswith(PRIVATE) and len(name) > 1 and not name.startswith("__")


def _own_names(tree: ast.AST) -> set[str]:
    """Every name a module defines: functions, classes, variables, self./cls. attributes, arguments."""
    names = set()
    for node in ast.walk(tree):
        if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef, ast.ClassDef)):
            names.add(node.name)
        elif isinstance(node, ast.Name) and isinstance(node.ctx, (ast.Store, ast.Del)):
            names.add(node.id)
        elif isinstance(node, ast.Attribute) and isinstance(node.ctx, (ast.Store, ast.Del)):
            if isinstance(node.value, ast.Name) and node.value.id in ("self", "cls"):
                names.add(node.attr)
        elif isinstance(node, ast.arg):
            names.add(node.arg)
        elif isinstance(node, ast.alias) and node.asname:
            names.add(node.asname)
    return names


def private_crossings(packages: dict[Path, str]) -> dict[str, set[str]]:
    """``module -> {"from m import _x", "obj._x", ...}``: the private names it takes from others."""
    found: dict[str, set[str]] = {}
    roots = {name.split(".")[0] for name in packages.values()}
    for name, (path, is_package) in module_files(packages).items():
        tree = parse(path)
        own = _own_names(tree)
        hits = set()
        for node in ast.walk(tree):
            if isinstance(node, ast.ImportFrom):
                source = _resolve(name, is_package, node)
                if source.split(".")[0] in roots and source != name:
                    hits.update(f"from {source} import {a.name}" for a in node.names if _is_private(a.name))
            elif isinstance(node, ast.Attribute) and _is_private(node.attr) and node.attr not in own:
                hits.add(f"{ast.unparse(node.value)}.{node.attr}")
        if hits:
            found[name] = hits
    return found


def _allowlist_text(found: dict[str, set[str]]) -> str:
    lines = ["ALLOWED_PRIVATE = {"]
    for module in sorted(found):
        lines.append(f"    {module!r}: {{")
        for entry in sorted(found[module]):
            why = ALLOWED_PRIVATE.get(module, {}).get(entry, "WHY IT REMAINS")
            lines.append(f"        {entry!r}: {why!r},")
        lines.append("    },")
    return "\n".join([*lines, "}"])


def test_no_private_name_crosses_modules_beyond_the_allowlist():
    found = private_crossings(PACKAGES)
    allowed = {m: set(entries) for m, entries in ALLOWED_PRIVATE.items()}
    new = {m: sorted(found[m] - allowed.get(m, set())) for m in found if found[m] - allowed.get(m, set())}
    gone = {m: sorted(allowed[m] - found.get(m, set())) for m in allowed if allowed[m] - found.get(m, set())}
    assert not new and not gone, (
        (f"private names newly taken across modules: {new}\n" if new else "")
        + (f"allowed crossings that no longer occur (remove them): {gone}\n" if gone else "")
        + "today's list, to paste if this is on purpose (say why each entry remains):\n"
        + _allowlist_text(found)
    )
    assert all(why.strip() for entries in ALLOWED_PRIVATE.values() for why in entries.values())


def test_the_private_name_check_catches_both_forms(tmp_path):
    root = _write(
        tmp_path / "fake",
        {
            "__init__.py": "",
            "a.py": "_hidden = 1\n\nclass A:\n    def __init__(self):\n        self._state = 0\n"
            "    def same(self, other):\n        return other._state\n",
            "b.py": "from .a import _hidden\nfrom . import a\n\n"
            "def f(obj):\n    return obj._state, a._hidden\n",
            "c.py": "from .a import A\n\ndef g(x):\n    return x.__class__, x._asdict()\n",
        },
    )
    found = private_crossings({root: "fake"})
    assert found["fake.b"] == {"from fake.a import _hidden", "obj._state", "a._hidden"}
    assert "fake.a" not in found  # its own attribute, on another object of its class
    assert found["fake.c"] == {"x._asdict"}  # dunders are not private names


# ---- public names: a snapshot a change updates on purpose -------------------------------------
def test_the_public_names_match_the_snapshot():
    from .golden import public_names

    want = json.loads(public_names.SNAPSHOT.read_text())
    got = public_names.snapshot()
    changes = []
    for module in sorted(set(want) | set(got)):
        added = sorted(set(got.get(module, [])) - set(want.get(module, [])))
        removed = sorted(set(want.get(module, [])) - set(got.get(module, [])))
        if added:
            changes.append(f"{module}: new public names {added}")
        if removed:
            changes.append(f"{module}: public names gone {removed}")
    assert not changes, (
        "\n".join(changes)
        + "\nif this is on purpose, update the snapshot: .venv/bin/python -m tests.golden.public_names"
    )
