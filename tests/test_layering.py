"""Dependencies point one way: frontends <- graph <- server, clients beside server, bench on top
(STYLE rule 1). Every room is a subpackage of ``cairn``; the rules name the rooms."""
from __future__ import annotations

import ast
import sys
from pathlib import Path

import pytest

REPO_ROOT = Path(__file__).resolve().parents[1]
STDLIB = set(sys.stdlib_module_names) | {"__future__"}
ROOMS = {"server", "graph", "frontends", "clients", "bench"}


def modules(room: str) -> list[Path]:
    files = sorted((REPO_ROOT / "cairn" / room).rglob("*.py"))
    assert files, f"no modules under cairn/{room}/"
    return files


def _absolute(node: ast.ImportFrom, path: Path, root: Path) -> str:
    if node.level == 0:
        return node.module or ""
    parts = list(path.relative_to(root).with_suffix("").parts)
    base = parts[: len(parts) - node.level]
    return ".".join(base + ([node.module] if node.module else []))


def _name(module: str) -> str:
    """A room for ``cairn.<room>...``, else the top-level package."""
    parts = module.split(".")
    return parts[1] if parts[0] == "cairn" and len(parts) > 1 and parts[1] in ROOMS else parts[0]


def imported(path: Path, top_level_only: bool = False, root: Path = REPO_ROOT) -> set[str]:
    """Rooms and top-level packages ``path`` imports; with ``top_level_only``, not inside functions."""
    tree = ast.parse(path.read_text(), filename=str(path))
    if top_level_only:
        nodes, stack = [], list(tree.body)
        while stack:   # module body, including if/try blocks, but no function or class-method bodies
            node = stack.pop()
            if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef, ast.Lambda)):
                continue
            nodes.append(node)
            stack.extend(ast.iter_child_nodes(node))
    else:
        nodes = list(ast.walk(tree))
    names = set()
    for node in nodes:
        if isinstance(node, ast.Import):
            names.update(_name(alias.name) for alias in node.names)
        elif isinstance(node, ast.ImportFrom):
            module = _absolute(node, path, root)
            if module == "cairn":       # from cairn import graph
                names.update(_name(f"cairn.{alias.name}") for alias in node.names)
            else:
                names.add(_name(module))
    return names


def rel(path: Path) -> str:
    return str(path.relative_to(REPO_ROOT))


@pytest.mark.parametrize("path", modules("frontends"), ids=rel)
def test_frontends_import_only_numpy_scipy_numba_and_themselves(path):
    foreign = imported(path) - STDLIB - {"numpy", "scipy", "numba", "frontends"}
    assert not foreign, f"{rel(path)} imports {sorted(foreign)}"


@pytest.mark.parametrize("path", modules("graph"), ids=rel)
def test_graph_never_imports_the_web_layer_clients_or_benchmarks(path):
    forbidden = imported(path) & {"fastapi", "uvicorn", "starlette", "server", "clients", "bench", "httpx"}
    assert not forbidden, f"{rel(path)} imports {sorted(forbidden)}"


@pytest.mark.parametrize("path", modules("clients"), ids=rel)
def test_clients_import_neither_the_server_nor_the_benchmarks_at_import_time(path):
    forbidden = imported(path, top_level_only=True) & {"server", "bench", "fastapi", "uvicorn", "gtsam"}
    assert not forbidden, f"{rel(path)} imports {sorted(forbidden)} at module level"


@pytest.mark.parametrize("path", [p for p in modules("clients") if p.name != "cli.py"], ids=rel)
def test_only_the_cli_reaches_the_benchmarks(path):
    assert "bench" not in imported(path), f"{rel(path)} imports bench"


@pytest.mark.parametrize("path", modules("server"), ids=rel)
def test_server_never_imports_clients_or_benchmarks(path):
    forbidden = imported(path) & {"clients", "bench"}
    assert not forbidden, f"{rel(path)} imports {sorted(forbidden)}"


def test_the_checker_sees_lazy_relative_and_package_imports(tmp_path):
    # guard against a checker that cannot fail: it must see what the rules forbid
    pkg = tmp_path / "cairn" / "frontends"
    pkg.mkdir(parents=True)
    src = pkg / "m.py"
    src.write_text("import numpy\nfrom . import scan\ndef f():\n    import gtsam\n"
                   "    from cairn import server\n"
                   "try:\n    import fastapi\nexcept ImportError:\n    pass\nfrom ..graph import pipeline\n")
    assert imported(src, root=tmp_path) == {"numpy", "frontends", "gtsam", "server", "fastapi", "graph"}
    assert imported(src, top_level_only=True, root=tmp_path) == {"numpy", "frontends", "fastapi", "graph"}
