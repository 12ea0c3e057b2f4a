"""Packaging: every third-party module the package imports is declared in pyproject.

A plain ``pip install .`` gets only ``[project] dependencies``; the test extras hid an
undeclared ``tqdm`` (issue 16). This test parses every module of the ``vinejax`` package
with ``ast`` (imports inside functions included), maps each top-level third-party module to
the distributions that provide it, and fails on any the dependencies do not name. An import
inside ``try: ... except ImportError`` (or ``ModuleNotFoundError``) is optional and excepted.
"""

from __future__ import annotations

import ast
import functools
import re
import sys
import tomllib
from importlib import metadata
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PACKAGE = ROOT / "vinejax"
PYPROJECT = ROOT / "pyproject.toml"

#: import names whose distribution has another name, for when that distribution is not
#: installed here (``packages_distributions`` only knows installed ones)
ALIASES = {"serial": "pyserial", "yaml": "pyyaml", "sklearn": "scikit-learn", "PIL": "pillow"}

_OPTIONAL_HANDLERS = {"ImportError", "ModuleNotFoundError"}


def norm(name: str) -> str:
    """PEP 503 normalised distribution name."""
    return re.sub(r"[-_.]+", "-", name).lower()


def requirement_name(req: str) -> str:
    return norm(re.split(r"[\s<>=!~;\[(@]", req.strip(), maxsplit=1)[0])


def _handler_names(handler: ast.ExceptHandler) -> set[str]:
    t = handler.type
    elts = t.elts if isinstance(t, ast.Tuple) else [t]
    return {e.id for e in elts if isinstance(e, ast.Name)} | {
        e.attr for e in elts if isinstance(e, ast.Attribute)
    }


def optional_import_nodes(tree: ast.AST) -> set[int]:
    """ids of import nodes inside a ``try`` body whose handlers catch ImportError."""
    guarded: set[int] = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Try | ast.TryStar):
            caught = set().union(*(_handler_names(h) for h in node.handlers))
            if caught & _OPTIONAL_HANDLERS:
                for stmt in node.body:
                    for sub in ast.walk(stmt):
                        if isinstance(sub, ast.Import | ast.ImportFrom):
                            guarded.add(id(sub))
    return guarded


def third_party_imports(source: str, filename: str, own: str = "vinejax") -> dict[str, int]:
    """Top-level third-party module -> first line importing it (optional imports excepted)."""
    tree = ast.parse(source, filename)
    guarded = optional_import_nodes(tree)
    found: dict[str, int] = {}
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            mods = [a.name for a in node.names]
        elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
            mods = [node.module]
        else:  # relative imports are the package's own
            continue
        if id(node) in guarded:
            continue
        for mod in mods:
            top = mod.split(".")[0]
            if top == own or top == "__future__" or top in sys.stdlib_module_names:
                continue
            found.setdefault(top, node.lineno)
    return found


def package_imports(package: Path = PACKAGE) -> dict[str, str]:
    """Top-level third-party module -> 'file:line' of its first import in the package."""
    found: dict[str, str] = {}
    for path in sorted(package.rglob("*.py")):
        for top, line in third_party_imports(path.read_text(), str(path), package.name).items():
            found.setdefault(top, f"{path.relative_to(package.parent)}:{line}")
    return found


@functools.cache
def _distributions() -> dict[str, list[str]]:
    return metadata.packages_distributions()  # scans every installed distribution: once


def undeclared(imports: dict[str, str], dependencies: list[str]) -> list[str]:
    """The imports no listed requirement provides, as readable lines."""
    declared = {requirement_name(r) for r in dependencies}
    dists = _distributions()
    bad = []
    for top, where in sorted(imports.items()):
        providers = {norm(d) for d in dists.get(top, [ALIASES.get(top, top)])}
        if not providers & declared:
            bad.append(f"{top} (imported at {where}; provided by {sorted(providers)})")
    return bad


def project_table() -> dict:
    return tomllib.loads(PYPROJECT.read_text())["project"]


def test_every_runtime_import_is_declared():
    bad = undeclared(package_imports(), project_table()["dependencies"])
    assert not bad, (
        "third-party modules imported by vinejax but missing from [project] dependencies "
        "(a plain `pip install .` lacks them; declare them, or guard an optional import "
        "with try/except ImportError):\n  " + "\n  ".join(bad)
    )


def test_the_check_finds_a_missing_dependency():
    """Without tqdm in the dependencies (the issue's bug) the check reports it."""
    deps = [d for d in project_table()["dependencies"] if requirement_name(d) != "tqdm"]
    bad = undeclared(package_imports(), deps)
    assert any(line.startswith("tqdm ") for line in bad), bad


@pytest.mark.parametrize(
    "source, expected",
    [
        ("import numpy as np\n", {"numpy"}),
        ("from scipy.io import wavfile\n", {"scipy"}),
        ("def f():\n    import tqdm\n", {"tqdm"}),  # imports inside functions count
        ("import os, json\nfrom . import x\nfrom vinejax import srp\n", set()),
        ("from __future__ import annotations\n", set()),
        ("try:\n    import foo\nexcept ImportError:\n    foo = None\n", set()),
        ("try:\n    import foo\nexcept (OSError, ModuleNotFoundError):\n    pass\n", set()),
        ("try:\n    import foo\nexcept OSError:\n    pass\n", {"foo"}),  # not optional
        ("try:\n    pass\nexcept ImportError:\n    import bar\n", {"bar"}),  # the fallback
    ],
)
def test_import_scanner(source, expected):
    assert set(third_party_imports(source, "<test>")) == expected


def test_reverberant_room_extra_is_declared_and_documented():
    """The README's `--room ... --rt60` example names the extra that provides it."""
    extras = project_table()["optional-dependencies"]
    assert "pyroomacoustics" in {requirement_name(r) for r in extras["room"]}
    readme = (ROOT / "README.md").read_text()
    assert '".[room]"' in readme


def test_readme_quick_start_and_exit_codes():
    readme = (ROOT / "README.md").read_text()
    assert 'python3 -m pip install . && vinejax demo\npython3 -m pip install ".[test]" && ' in (
        readme
    )
    assert "## Exit codes" in readme
    assert re.search(r"traceback.*bug", readme, re.IGNORECASE | re.DOTALL)


def test_ci_runs_the_readme_test_command_then_the_plain_install_smoke():
    """CI runs the README's test command as written, then the no-extras smoke step."""
    readme = (ROOT / "README.md").read_text()
    test_cmd = 'python3 -m pip install ".[test]"'
    line = next(ln for ln in readme.splitlines() if ln.startswith(test_cmd))
    ci = (ROOT / ".ci" / "run").read_text().splitlines()
    assert line in ci
    assert ci.index(line) < ci.index("bash .ci/smoke")
    smoke = (ROOT / ".ci" / "smoke").read_text()
    assert 'pip install --no-cache-dir "$work/src"' in smoke  # no extras
    assert "python3 -m venv" in smoke
