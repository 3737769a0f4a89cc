"""The package's layers, read from the source: no import circles, and who may import whom.

The import graph is built from every module's AST (no module is imported), over the whole
``robocal`` package as pyproject.toml's package-dir maps it (``server/`` is
``robocal.server``, and so on). Imports inside functions count, since a lazy import still
needs the module installed. Imports under ``if TYPE_CHECKING:`` count for circles (two
modules that need each other's types are one design, whatever runs first) and not for the
layer rules (they are never executed, so they install nothing).

Rules (issue 10, "layers you can see"):

- no circle among robocal's modules;
- ``robocal.wire`` imports nothing of robocal's but ``robocal.errors``, and besides the
  standard library only numpy, msgpack, pydantic, the codec libraries and numba;
- ``robocal.geometry`` imports only numpy, the standard library and itself;
- ``robocal.client_sim`` never imports ``robocal.server``, not even through another module;
- inference (``robocal.model`` pointops, votenet, detector, checkpoint) never reaches
  ``robocal.model.train``.
"""

from __future__ import annotations

import ast
import sys
import tomllib
from functools import cache
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]

WIRE_THIRD_PARTY = {"numpy", "msgpack", "pydantic", "pydantic_core", "zstandard", "lz4",
                    "png", "PIL", "numba"}
INFERENCE = ("robocal.model.pointops", "robocal.model.votenet", "robocal.model.detector",
             "robocal.model.checkpoint")


@cache
def modules() -> dict[str, Path]:
    """Every module of the package: dotted name -> file, as package-dir maps folders."""
    cfg = tomllib.loads((ROOT / "pyproject.toml").read_text())["tool"]["setuptools"]
    dirs = cfg.get("package-dir", {})
    out: dict[str, Path] = {}
    for pkg in cfg["packages"]:
        # A package's folder: its own mapping, else its parent's folder + its last part.
        parts = pkg.split(".")
        for i in range(len(parts), 0, -1):
            base = ".".join(parts[:i])
            if base in dirs:
                folder = ROOT / dirs[base] / Path(*parts[i:])
                break
        else:
            folder = ROOT / Path(*parts)
        for f in folder.glob("*.py"):
            out[pkg if f.stem == "__init__" else f"{pkg}.{f.stem}"] = f
    return out


def _is_type_checking(node: ast.If) -> bool:
    t = node.test
    return (isinstance(t, ast.Name) and t.id == "TYPE_CHECKING") or (
        isinstance(t, ast.Attribute) and t.attr == "TYPE_CHECKING")


def _imported_names(tree: ast.AST, module: str, is_package: bool,
                    typing_too: bool = False) -> set[str]:
    """Absolute dotted names a module imports (``from a import b`` gives a.b and a); those
    under ``if TYPE_CHECKING:`` only with ``typing_too``."""
    names: set[str] = set()
    package = module if is_package else module.rpartition(".")[0]

    def visit(node: ast.AST) -> None:
        if isinstance(node, ast.If) and _is_type_checking(node) and not typing_too:
            for child in node.orelse:
                visit(child)
            return
        if isinstance(node, ast.Import):
            names.update(a.name for a in node.names)
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base_parts = package.split(".")[: len(package.split(".")) - node.level + 1]
                base = ".".join(base_parts + ([node.module] if node.module else []))
            else:
                base = node.module or ""
            names.add(base)
            names.update(f"{base}.{a.name}" for a in node.names)
        for child in ast.iter_child_nodes(node):
            visit(child)

    visit(tree)
    return names


@cache
def imports(typing_too: bool = False) -> dict[str, frozenset[str]]:
    """module -> every dotted name it imports (robocal's and others')."""
    out = {}
    for name, path in modules().items():
        tree = ast.parse(path.read_text(), str(path))
        out[name] = frozenset(_imported_names(tree, name, path.stem == "__init__",
                                              typing_too))
    return out


@cache
def graph(typing_too: bool = False) -> dict[str, frozenset[str]]:
    """module -> the robocal modules it imports (``from pkg import mod`` is an edge to mod;
    ``from mod import name`` to mod)."""
    known = modules()
    return {m: frozenset(n for n in names if n in known and n != m)
            for m, names in imports(typing_too).items()}


def reachable(start: str) -> set[str]:
    seen, todo = set(), [start]
    while todo:
        for n in graph()[todo.pop()]:
            if n not in seen:
                seen.add(n)
                todo.append(n)
    return seen


def third_party(module: str) -> set[str]:
    """The top-level names of what a module imports from outside robocal and the stdlib."""
    tops = {n.split(".")[0] for n in imports()[module]}
    return {t for t in tops if t and t != "robocal" and t not in sys.stdlib_module_names
            and t != "__future__"}


def find_cycle(g: dict[str, frozenset[str]]) -> list[str] | None:
    """One circle of graph ``g`` (a list of modules, the first repeated last), or None."""
    state: dict[str, int] = {}  # 1: on the path, 2: done
    path: list[str] = []

    def dfs(m: str) -> list[str] | None:
        state[m] = 1
        path.append(m)
        for n in sorted(g[m]):
            if state.get(n) == 1:
                return path[path.index(n):] + [n]
            if n not in state and (c := dfs(n)) is not None:
                return c
        state[m] = 2
        path.pop()
        return None

    for m in sorted(g):
        if m not in state and (c := dfs(m)) is not None:
            return c
    return None


# -- the graph itself ---------------------------------------------------------------------------


def test_graph_sees_the_package() -> None:
    found = modules()
    for m in ("robocal", "robocal.cli", "robocal.wire.protocol", "robocal.geometry.upright",
              "robocal.server.app", "robocal.model.detector", "robocal.client_sim"):
        assert m in found, m
    # Edges resolve, including relative and from-package imports.
    assert "robocal.server.runtime" in graph()["robocal.server.app"]
    assert "robocal.wire.protocol" in graph()["robocal.server.app"] | reachable(
        "robocal.server.app")


def test_relative_and_type_checking_imports() -> None:
    tree = ast.parse("from . import b\nfrom .c import x\nif TYPE_CHECKING:\n    import d\n"
                     "def f():\n    import e\n")
    assert _imported_names(tree, "p.a", False) == {"p", "p.b", "p.c", "p.c.x", "e"}
    assert "d" in _imported_names(tree, "p.a", False, typing_too=True)


def test_cycle_finder_finds_one() -> None:
    g = {"a": frozenset({"b"}), "b": frozenset({"c"}), "c": frozenset({"a"}),
         "d": frozenset({"a"})}
    assert find_cycle(g) == ["a", "b", "c", "a"]
    assert find_cycle({"a": frozenset({"b"}), "b": frozenset()}) is None


# -- the rules ----------------------------------------------------------------------------------


def test_no_import_circles() -> None:
    cycle = find_cycle(graph(typing_too=True))
    assert cycle is None, " -> ".join(cycle)


def test_wire_stands_alone() -> None:
    for m in (m for m in modules() if m.startswith("robocal.wire")):
        ours = graph()[m] - {"robocal.errors"}
        assert all(n.startswith("robocal.wire") for n in ours), (m, sorted(ours))
        assert third_party(m) <= WIRE_THIRD_PARTY, (m, sorted(third_party(m)))


def test_geometry_is_below_everything() -> None:
    for m in (m for m in modules() if m.startswith("robocal.geometry")):
        assert all(n.startswith("robocal.geometry") for n in graph()[m]), (m, graph()[m])
        assert third_party(m) <= {"numpy"}, (m, sorted(third_party(m)))


def test_client_sim_never_imports_the_server() -> None:
    for m in (m for m in modules() if m.startswith("robocal.client_sim")):
        bad = sorted(n for n in reachable(m) | graph()[m] if n.startswith("robocal.server"))
        assert not bad, (m, bad)


def test_inference_never_imports_training() -> None:
    for m in INFERENCE:
        if m not in modules():
            pytest.fail(f"{m} is missing")
        assert "robocal.model.train" not in reachable(m), m


def test_server_layers() -> None:
    """Inside the server: the model service knows nothing of sessions, routes or HTTP."""
    for low in ("robocal.server.service", "robocal.server.sessions", "robocal.server.worker",
                "robocal.server.results", "robocal.server.prep"):
        seen = reachable(low)
        for high in ("robocal.server.app", "robocal.server.stream", "robocal.server.predict",
                     "robocal.server.health", "robocal.server.runtime"):
            assert high not in seen, (low, high)
    assert not {"fastapi", "starlette", "uvicorn"} & third_party("robocal.server.service")


def test_one_import_root_from_outside_the_checkout(tmp_path) -> None:
    """Installed, robocal is the only top-level package: another project's `model` or
    `server` cannot collide with ours."""
    import subprocess
    import sys

    code = ("import importlib.util as u, robocal.server, robocal.wire, robocal.model.refine;"
            "print([m for m in ('server', 'model', 'client_sim', 'labeler', 'wire', 'geometry')"
            " if u.find_spec(m) is not None])")
    out = subprocess.run([sys.executable, "-c", code], cwd=tmp_path, capture_output=True,
                         text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == "[]"
