"""The layering rules of DESIGN.md, checked on the source (``ast``, nothing imported).

* No underscore name of a vinejax module is used from another module: not imported
  (``from vinejax.x import _y``) and not read as an attribute of an imported
  vinejax module (``srp._y``), in the library, the tests or the benchmarks.
  Kernels that other modules need are public names of the module that owns them.
* No import circle between vinejax modules, counting imports inside functions
  (a deferred import that closes a circle is still a circle).
* The SRP engine's kernels live once: PHAT, the TDOA model, the lag-window GCC and
  the lag lookup (value + forward difference) are defined only in ``vinejax/srp/``.
"""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PACKAGE = ROOT / "vinejax"


def _module_name(path: Path) -> str:
    rel = path.relative_to(ROOT).with_suffix("")
    parts = list(rel.parts)
    if parts[-1] == "__init__":
        parts = parts[:-1]
    return ".".join(parts)


def _library_modules() -> dict[str, Path]:
    return {_module_name(p): p for p in sorted(PACKAGE.rglob("*.py"))}


LIBRARY = _library_modules()


def _resolve(node: ast.ImportFrom, here: str, is_pkg: bool) -> str:
    """Absolute module of a ``from ... import`` (relative imports resolved)."""
    if not node.level:
        return node.module or ""
    base = here.split(".") if is_pkg else here.split(".")[:-1]
    base = base[: len(base) - (node.level - 1)]
    return ".".join(base + ([node.module] if node.module else []))


def _imports(path: Path) -> tuple[set[str], list[str]]:
    """(vinejax modules imported anywhere in the file, private-name violations)."""
    here = _module_name(path) if path.is_relative_to(PACKAGE) else path.stem
    is_pkg = path.name == "__init__.py"
    tree = ast.parse(path.read_text(encoding="utf-8"), filename=str(path))
    deps: set[str] = set()
    aliases: dict[str, str] = {}  # local name -> vinejax module
    bad: list[str] = []
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            for a in node.names:
                if a.name.split(".")[0] == "vinejax":
                    deps.add(a.name)
                    if a.asname:
                        aliases[a.asname] = a.name
        elif isinstance(node, ast.ImportFrom):
            mod = _resolve(node, here, is_pkg)
            if mod.split(".")[0] != "vinejax":
                continue
            for a in node.names:
                sub = f"{mod}.{a.name}"
                if sub in LIBRARY:  # `from vinejax import srp`: the module itself
                    deps.add(sub)
                    aliases[a.asname or a.name] = sub
                else:
                    deps.add(mod)
                    if a.name.startswith("_") and not a.name.startswith("__"):
                        bad.append(f"{path.relative_to(ROOT)}:{node.lineno} imports {mod}.{a.name}")
    for node in ast.walk(tree):
        if (
            isinstance(node, ast.Attribute)
            and isinstance(node.value, ast.Name)
            and node.value.id in aliases
            and node.attr.startswith("_")
            and not node.attr.startswith("__")
        ):
            mod = aliases[node.value.id]
            if mod != here:
                bad.append(f"{path.relative_to(ROOT)}:{node.lineno} reads {mod}.{node.attr}")
    return deps, bad


FILES = sorted(
    [*PACKAGE.rglob("*.py"), *(ROOT / "tests").glob("*.py"), *(ROOT / "benchmarks").glob("*.py")]
)


def test_no_private_name_crosses_a_module():
    bad = [v for f in FILES for v in _imports(f)[1]]
    assert not bad, "private names used across modules:\n" + "\n".join(bad)


def _graph() -> dict[str, set[str]]:
    graph = {}
    for name, path in LIBRARY.items():
        deps = set()
        for d in _imports(path)[0]:
            # the deepest library module named (``vinejax.srp.core.tdoa`` -> vinejax.srp.core)
            while d and d not in LIBRARY:
                d = d.rpartition(".")[0]
            # a module's own package __init__ is always run first: not an edge of its own
            if d and d != name and not name.startswith(d + ".") and d != "vinejax":
                deps.add(d)
        graph[name] = deps
    return graph


def _cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """Strongly connected components with more than one module (Tarjan)."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on: set[str] = set()
    out: list[list[str]] = []

    def visit(v: str) -> None:
        index[v] = low[v] = len(index)
        stack.append(v)
        on.add(v)
        for w in sorted(graph.get(v, ())):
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

    for v in sorted(graph):
        if v not in index:
            visit(v)
    return out


def test_no_import_circle():
    assert _cycles(_graph()) == []


def test_cycle_finder_finds_a_circle():
    assert _cycles({"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}}) == [["a", "b", "c"]]
    assert _cycles({"a": {"b"}, "b": set()}) == []


@pytest.mark.parametrize("kernel", ["phat", "tdoa", "gcc_window", "pair_lookup", "value_slope"])
def test_each_srp_kernel_is_defined_once(kernel):
    where = [
        f"{p.relative_to(ROOT)}"
        for p in PACKAGE.rglob("*.py")
        for node in ast.walk(ast.parse(p.read_text(encoding="utf-8")))
        if isinstance(node, ast.FunctionDef) and node.name.lstrip("_") == kernel
    ]
    assert len(where) == 1 and where[0].startswith("vinejax/srp/"), where
