"""Dependencies point one way: frontends <- graph <- server, clients beside server (STYLE rule 1)."""
from __future__ import annotations

import ast
import sys
from pathlib import Path

import pytest

REPO_ROOT = Path(__file__).resolve().parents[1]
STDLIB = set(sys.stdlib_module_names) | {"__future__"}


def modules(package: str) -> list[Path]:
    files = sorted((REPO_ROOT / package).rglob("*.py"))
    assert files, f"no modules under {package}/"
    return files


def _absolute(node: ast.ImportFrom, path: Path, root: Path) -> str:
    if node.level == 0:
        return node.module or ""
    parts = list(path.relative_to(root).with_suffix("").parts)
    base = parts[: len(parts) - node.level]
    return ".".join(base + ([node.module] if node.module else []))


def imported(path: Path, top_level_only: bool = False, root: Path = REPO_ROOT) -> set[str]:
    """Top-level package names ``path`` imports; with ``top_level_only``, not inside functions."""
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
            names.update(alias.name.split(".")[0] for alias in node.names)
        elif isinstance(node, ast.ImportFrom):
            names.add(_absolute(node, path, root).split(".")[0])
    return names


def rel(path: Path) -> str:
    return str(path.relative_to(REPO_ROOT))


@pytest.mark.parametrize("path", modules("frontends"), ids=rel)
def test_frontends_import_only_numpy_scipy_numba_and_themselves(path):
    foreign = imported(path) - STDLIB - {"numpy", "scipy", "numba", "frontends"}
    assert not foreign, f"{rel(path)} imports {sorted(foreign)}"


@pytest.mark.parametrize("path", modules("graph"), ids=rel)
def test_graph_never_imports_the_web_layer_or_clients(path):
    forbidden = imported(path) & {"fastapi", "uvicorn", "starlette", "server", "clients", "httpx"}
    assert not forbidden, f"{rel(path)} imports {sorted(forbidden)}"


@pytest.mark.parametrize("path", modules("clients"), ids=rel)
def test_clients_do_not_import_the_server_at_import_time(path):
    forbidden = imported(path, top_level_only=True) & {"server", "fastapi", "uvicorn"}
    assert not forbidden, f"{rel(path)} imports {sorted(forbidden)} at module level"


@pytest.mark.parametrize("path", modules("server"), ids=rel)
def test_server_never_imports_clients(path):
    assert "clients" not in imported(path), f"{rel(path)} imports clients"


def test_the_checker_sees_lazy_and_relative_imports(tmp_path):
    # guard against a checker that cannot fail: it must see what the rules forbid
    pkg = tmp_path / "frontends"
    pkg.mkdir()
    src = pkg / "m.py"
    src.write_text("import numpy\nfrom . import scan\ndef f():\n    import gtsam\n"
                   "try:\n    import fastapi\nexcept ImportError:\n    pass\n")
    assert imported(src, root=tmp_path) == {"numpy", "frontends", "gtsam", "fastapi"}
    assert imported(src, top_level_only=True, root=tmp_path) == {"numpy", "frontends", "fastapi"}
