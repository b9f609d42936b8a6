"""The layout's rules, checked on the source (``docs/architecture.md``).

Every module of the five packages is parsed with ``ast`` (nothing is imported):

* import arrows run one way, from a higher package to a lower one: densnav_data < sim,
  estimation < synthesis < densnav (sim and estimation do not import each other);
* no circle of module files (an import of a name from a package counts as an arrow to the
  package's ``__init__``, an import of a submodule as an arrow to that file);
* no project import inside a function, a class or any block other than the module's top level
  (an ``if TYPE_CHECKING:`` block included), in the packages and in the tests;
* no module over 500 lines, and no function over 80 lines of code (its docstring not
  counted) whose docstring does not say why (a paragraph starting ``Length:``).
"""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
RANK = {"densnav_data": 0, "sim": 1, "estimation": 1, "synthesis": 2, "densnav": 3}
MAX_MODULE_LINES = 500
MAX_FUNCTION_LINES = 80


def _modules(packages=RANK) -> dict[str, Path]:
    """Dotted module name -> file, for every module of ``packages``."""
    out = {}
    for package in packages:
        for path in sorted((ROOT / package).rglob("*.py")):
            parts = list(path.relative_to(ROOT).with_suffix("").parts)
            if parts[-1] == "__init__":
                parts.pop()
            out[".".join(parts)] = path
    return out


MODULES = _modules()


def _imports(tree: ast.AST) -> list[tuple[ast.stmt, list[str]]]:
    """(statement, project module names it imports) for every import statement of ``tree``."""
    out = []
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            names = [a.name for a in node.names]
        elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
            # ``from pkg import sub`` imports the submodule pkg.sub when there is one
            names = [f"{node.module}.{a.name}" if f"{node.module}.{a.name}" in MODULES
                     else node.module for a in node.names]
        else:
            continue
        names = [n for n in names if n.split(".")[0] in RANK]
        if names:
            out.append((node, names))
    return out


def _top_level(tree: ast.Module) -> set[int]:
    return {id(node) for node in tree.body}


def _parse(path: Path) -> ast.Module:
    return ast.parse(path.read_text(), filename=str(path))


def _graph() -> dict[str, set[str]]:
    graph: dict[str, set[str]] = {}
    for name, path in MODULES.items():
        targets = set()
        for _, names in _imports(_parse(path)):
            for target in names:
                while target not in MODULES and "." in target:
                    target = target.rsplit(".", 1)[0]
                if target in MODULES and target != name:
                    targets.add(target)
        graph[name] = targets
    return graph


def test_imports_point_down_the_layers():
    bad = []
    for name, targets in _graph().items():
        src = name.split(".")[0]
        for target in targets:
            dst = target.split(".")[0]
            if dst != src and RANK[dst] >= RANK[src]:
                bad.append(f"{name} -> {target}")
    assert not bad, "imports against the layer order " + str(RANK) + ":\n" + "\n".join(bad)


def test_no_circle_of_module_files():
    graph = _graph()
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on_stack: set[str] = set()
    circles: list[list[str]] = []

    def visit(v: str) -> None:  # Tarjan's strongly connected components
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
            comp = []
            while True:
                w = stack.pop()
                on_stack.discard(w)
                comp.append(w)
                if w == v:
                    break
            if len(comp) > 1:
                circles.append(sorted(comp))

    for v in sorted(graph):
        if v not in index:
            visit(v)
    assert not circles, f"circles of imports: {circles}"


@pytest.mark.parametrize("where", ["packages", "tests"])
def test_no_project_import_below_the_top_level(where):
    files = list(MODULES.values()) if where == "packages" else sorted(
        (ROOT / "tests").rglob("*.py"))
    bad = []
    for path in files:
        tree = _parse(path)
        top = _top_level(tree)
        for node, names in _imports(tree):
            if id(node) not in top:
                bad.append(f"{path.relative_to(ROOT)}:{node.lineno} imports {', '.join(names)}")
    assert not bad, "project imports inside functions or blocks:\n" + "\n".join(bad)


def test_modules_and_functions_are_short():
    long_modules = [f"{p.relative_to(ROOT)}: {n} lines" for p in MODULES.values()
                    if (n := len(p.read_text().splitlines())) > MAX_MODULE_LINES]
    long_functions = []
    for path in MODULES.values():
        for node in ast.walk(_parse(path)):
            if isinstance(node, ast.FunctionDef | ast.AsyncFunctionDef):
                doc = ast.get_docstring(node) or ""
                body = node.body[1:] if doc and len(node.body) > 1 else node.body
                length = node.end_lineno - (node.lineno if not doc else body[0].lineno) + 1
                reason = any(p.lstrip().startswith("Length:") for p in doc.split("\n\n"))
                if length > MAX_FUNCTION_LINES and not reason:
                    long_functions.append(f"{path.relative_to(ROOT)}:{node.lineno} "
                                          f"{node.name}: {length} lines")
    assert not long_functions, (f"functions over {MAX_FUNCTION_LINES} lines without a "
                                f"'Length:' reason: {long_functions}")
    assert not long_modules, f"modules over {MAX_MODULE_LINES} lines: {long_modules}"
