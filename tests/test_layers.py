"""The package's layers: which of its modules may import which.

Lowest first::

    envs -> core -> algos -> training -> experiments -> analysis -> cli

A module imports only from its own layer or lower ones, the imports form no cycle, and
an import inside a function (one that runs late, hiding a dependency from whoever reads
the module's head) is rare and says why. Every import counts: at module level and inside
functions, absolute and relative. Imports under ``if TYPE_CHECKING:`` never run, so they
close no cycle at run time; they still must not point to a higher layer.

A module's layer is the folder it sits in: ``mira_marl/<layer>/`` for every layer above;
only the package root and its Python API sit outside them (``TOP_LEVEL``), and a new
module anywhere else fails ``test_every_module_has_a_layer``.
"""

from __future__ import annotations

import ast
import re
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import pytest

PACKAGE = "mira_marl"
ROOT = Path(__file__).resolve().parent.parent / PACKAGE

LAYERS = ("envs", "core", "algos", "training", "experiments", "analysis", "cli")

#: Modules outside the layer folders and their layer: the package root and the Python API
#: it re-exports are entry points, as the command line is.
TOP_LEVEL = {"mira_marl": "cli", "mira_marl.api": "cli"}


def layer_of(module: str) -> str | None:
    """A module's layer: the folder it sits in (``mira_marl/<layer>/...``), or
    ``TOP_LEVEL``'s entry; None for a module in neither."""
    parts = module.split(".")
    if len(parts) >= 2 and parts[1] in LAYERS:
        return parts[1]
    return TOP_LEVEL.get(module)


#: Imports that still close a cycle, each with why it is not yet broken. The test fails
#: when one of them is gone, so that this list only shrinks.
CYCLE_EXCEPTIONS: dict[tuple[str, str], str] = {}

#: At most this many imports of the package's own modules inside functions, each marked
#: ``# lazy: <reason>`` on its line or the line above.
LAZY_BUDGET = 10
#: Modules that still hold unmarked function-level imports: at most this many each,
#: outside the budget; a number may only go down.
LAZY_LEGACY: dict[str, int] = {}

LAZY_MARK = re.compile(r"#\s*lazy:\s*\S")


@dataclass(frozen=True)
class Import:
    source: str
    target: str
    line: int
    in_function: bool
    type_checking: bool


def module_name(path: Path) -> str:
    parts = path.relative_to(ROOT.parent).with_suffix("").parts
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def modules_on_disk() -> dict[str, Path]:
    return {module_name(p): p for p in sorted(ROOT.rglob("*.py"))}


def _is_type_checking(test: ast.expr) -> bool:
    return (isinstance(test, ast.Name) and test.id == "TYPE_CHECKING") or (
        isinstance(test, ast.Attribute) and test.attr == "TYPE_CHECKING"
    )


def _targets(node: ast.Import | ast.ImportFrom, source: str, path: Path, known: set[str]):
    """The package's modules ``node`` imports: ``from mira_marl.experiments import sweep`` is the
    module ``mira_marl.experiments.sweep``, ``from mira_marl.envs import make_vec_env`` the package
    ``mira_marl.envs``."""
    if isinstance(node, ast.Import):
        for alias in node.names:
            if alias.name == PACKAGE or alias.name.startswith(PACKAGE + "."):
                yield alias.name
        return
    if node.level:  # relative: from the module's package, one level up per extra dot
        package = source if path.name == "__init__.py" else source.rpartition(".")[0]
        parts = package.split(".")
        base = ".".join(parts[: len(parts) - (node.level - 1)])
        module = f"{base}.{node.module}" if node.module else base
    else:
        module = node.module or ""
    if module != PACKAGE and not module.startswith(PACKAGE + "."):
        return
    for alias in node.names:
        child = f"{module}.{alias.name}"
        yield child if child in known else module


def imports_of(source: str, path: Path, known: set[str]) -> Iterator[Import]:
    tree = ast.parse(path.read_text(), filename=str(path))

    def walk(node: ast.AST, in_function: bool, type_checking: bool) -> Iterator[Import]:
        for child in ast.iter_child_nodes(node):
            if isinstance(child, ast.Import | ast.ImportFrom):
                for target in _targets(child, source, path, known):
                    yield Import(source, target, child.lineno, in_function, type_checking)
            elif isinstance(child, ast.FunctionDef | ast.AsyncFunctionDef | ast.Lambda):
                yield from walk(child, True, type_checking)
            elif isinstance(child, ast.If) and _is_type_checking(child.test):
                for stmt in child.body:
                    yield from walk(ast.Module(body=[stmt], type_ignores=[]), in_function, True)
                for stmt in child.orelse:
                    yield from walk(ast.Module(body=[stmt], type_ignores=[]), in_function, False)
            else:
                yield from walk(child, in_function, type_checking)

    yield from walk(tree, False, False)


@pytest.fixture(scope="module")
def graph() -> list[Import]:
    disk = modules_on_disk()
    known = set(disk)
    return [
        imp
        for name, path in disk.items()
        for imp in imports_of(name, path, known)
        if imp.target != imp.source
    ]


def test_every_module_has_a_layer():
    unplaced = sorted(m for m in modules_on_disk() if layer_of(m) is None)
    assert not unplaced, (
        f"modules outside the layer folders: {unplaced}; move each into mira_marl/<layer>/ "
        f"({', '.join(LAYERS)}), the lowest layer whose modules it needs"
    )
    assert set(TOP_LEVEL) <= set(modules_on_disk()), "TOP_LEVEL names a module that is gone"


def test_no_import_points_to_a_higher_layer(graph):
    rank = {layer: i for i, layer in enumerate(LAYERS)}
    upward = sorted(
        f"{i.source} ({layer_of(i.source)}) -> {i.target} ({layer_of(i.target)}), line {i.line}"
        for i in graph
        if layer_of(i.source) is not None
        and layer_of(i.target) is not None
        and rank[layer_of(i.target)] > rank[layer_of(i.source)]  # type: ignore[index]
    )
    assert not upward, "imports of a higher layer:\n  " + "\n  ".join(upward)


def find_cycle(edges: dict[str, set[str]]) -> list[str] | None:
    """One cycle of the directed graph ``edges`` as its path (first node repeated at the
    end), or None."""
    state: dict[str, int] = {}  # 1: on the current path, 2: done
    path: list[str] = []

    def visit(node: str) -> list[str] | None:
        state[node] = 1
        path.append(node)
        for nxt in sorted(edges.get(node, ())):
            if state.get(nxt) == 1:
                return [*path[path.index(nxt) :], nxt]
            if nxt not in state and (found := visit(nxt)) is not None:
                return found
        path.pop()
        state[node] = 2
        return None

    for start in sorted(edges):
        if start not in state and (found := visit(start)) is not None:
            return found
    return None


def test_find_cycle_reports_the_path():
    assert find_cycle({"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}}) == ["a", "b", "c", "a"]
    assert find_cycle({"a": {"b"}, "b": {"c"}}) is None


def test_no_import_cycle(graph):
    runtime = {(i.source, i.target) for i in graph if not i.type_checking}
    stale = sorted(set(CYCLE_EXCEPTIONS) - runtime)
    assert not stale, f"CYCLE_EXCEPTIONS names imports that are gone: {stale}; remove them"
    edges: dict[str, set[str]] = {}
    for source, target in runtime - set(CYCLE_EXCEPTIONS):
        edges.setdefault(source, set()).add(target)
    cycle = find_cycle(edges)
    assert cycle is None, "import cycle: " + " -> ".join(cycle or [])


def test_function_level_imports_are_few_and_say_why(graph):
    lines = {name: path.read_text().splitlines() for name, path in modules_on_disk().items()}

    def marked(i: Import) -> bool:
        """``# lazy: ...`` ends the import's first line or opens a line of the comment
        right above it."""
        text = lines[i.source]
        if LAZY_MARK.search(text[i.line - 1]):
            return True
        n = i.line - 2
        while n >= 0 and text[n].strip().startswith("#"):
            if LAZY_MARK.match(text[n].strip()):
                return True
            n -= 1
        return False

    # One import statement may name several modules: count statements.
    late = sorted(
        {(i.source, i.line): i for i in graph if i.in_function}.values(),
        key=lambda i: (i.source, i.line),
    )
    legacy = [i for i in late if i.source in LAZY_LEGACY]
    ours = [i for i in late if i.source not in LAZY_LEGACY]
    unmarked = [f"{i.source}:{i.line} -> {i.target}" for i in ours if not marked(i)]
    assert not unmarked, (
        "function-level imports without a '# lazy: <reason>' comment (move them to the "
        "module's head, or say why they must wait):\n  " + "\n  ".join(unmarked)
    )
    assert len(ours) <= LAZY_BUDGET, (
        f"{len(ours)} function-level imports of the package's modules, at most "
        f"{LAZY_BUDGET}:\n  " + "\n  ".join(f"{i.source}:{i.line} -> {i.target}" for i in ours)
    )
    for module, most in LAZY_LEGACY.items():
        found = [i for i in legacy if i.source == module]
        assert len(found) <= most, (
            f"{module} has {len(found)} function-level imports, more than its {most}: "
            + ", ".join(f"line {i.line} -> {i.target}" for i in found)
        )


#: Longest function, in lines from its ``def`` (decorators excluded) to its last line.
MAX_FUNCTION_LINES = 100
#: Functions still longer, by module (or package: its modules too) and qualified name.
#: The test fails when one of them is short enough or gone, so that this list may only
#: shrink.
LONG_FUNCTIONS: set[tuple[str, str]] = set()


def function_spans(path: Path) -> Iterator[tuple[str, int]]:
    """Every function and method in ``path`` (nested ones too) as (qualified name, lines)."""
    tree = ast.parse(path.read_text(), filename=str(path))

    def walk(node: ast.AST, prefix: str) -> Iterator[tuple[str, int]]:
        for child in ast.iter_child_nodes(node):
            if isinstance(child, ast.FunctionDef | ast.AsyncFunctionDef):
                name = prefix + child.name
                yield name, (child.end_lineno or child.lineno) - child.lineno + 1
                yield from walk(child, name + ".")
            elif isinstance(child, ast.ClassDef):
                yield from walk(child, prefix + child.name + ".")
            else:
                yield from walk(child, prefix)

    yield from walk(tree, "")


def test_no_function_is_over_the_line_limit():
    # Every file, not ``modules_on_disk``: while a module moves into a package of the
    # same name, both are on disk under one module name.
    long = [
        (module_name(path), name, lines)
        for path in sorted(ROOT.rglob("*.py"))
        for name, lines in function_spans(path)
        if lines > MAX_FUNCTION_LINES
    ]

    def allowed(module: str, name: str) -> tuple[str, str] | None:
        for where, allowed_name in LONG_FUNCTIONS:
            if name == allowed_name and (module == where or module.startswith(where + ".")):
                return where, allowed_name
        return None

    over = [(module, name, lines) for module, name, lines in long if allowed(module, name) is None]
    assert not over, (
        f"functions over {MAX_FUNCTION_LINES} lines (split them into named steps):\n  "
        + "\n  ".join(f"{module}: {name} ({lines} lines)" for module, name, lines in over)
    )
    stale = sorted(LONG_FUNCTIONS - {allowed(module, name) for module, name, _ in long})
    assert not stale, (
        f"no longer over {MAX_FUNCTION_LINES} lines (or gone); drop them from LONG_FUNCTIONS:\n  "
        + "\n  ".join(f"{module}: {name}" for module, name in stale)
    )


def test_function_spans_count_nested_and_methods(tmp_path):
    source = tmp_path / "m.py"
    source.write_text("class A:\n    def f(self):\n        def g():\n            pass\n")
    assert dict(function_spans(source)) == {"A.f": 3, "A.f.g": 2}
