"""The package's declared shape: no import cycles, argparse only in tap_core.cli, one copy of
the shared helpers. The layer contract itself is checked by `lint-imports` in `make test`."""

from __future__ import annotations

import ast
from pathlib import Path

import grimp

PACKAGE = Path(__file__).resolve().parents[1] / "tap_core"


def _cycles(graph: grimp.ImportGraph) -> list[list[str]]:
    """Strongly connected components with more than one module (Tarjan)."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on_stack: set[str] = set()
    found: list[list[str]] = []

    def visit(v: str) -> None:
        index[v] = low[v] = len(index)
        stack.append(v)
        on_stack.add(v)
        for w in graph.find_modules_directly_imported_by(v):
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
            if len(component) > 1:
                found.append(sorted(component))

    for module in sorted(graph.modules):
        if module not in index:
            visit(module)
    return found


def test_no_import_cycles_in_tap_core():
    graph = grimp.build_graph("tap_core", include_external_packages=False,
                              exclude_type_checking_imports=True)  # annotations only
    # a package's __init__ re-exporting its modules is not a cycle of its own
    for module in list(graph.modules):
        for child in graph.find_children(module):
            if graph.direct_import_exists(importer=module, imported=child):
                graph.remove_import(importer=module, imported=child)
    assert _cycles(graph) == []


def _imports(path: Path) -> set[str]:
    names: set[str] = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            names |= {a.name.split(".")[0] for a in node.names}
        elif isinstance(node, ast.ImportFrom) and node.module:
            names.add(node.module.split(".")[0])
    return names


def test_argparse_only_in_the_cli_package():
    offenders = [str(p.relative_to(PACKAGE)) for p in PACKAGE.rglob("*.py")
                 if "argparse" in _imports(p) and p.parent.name != "cli"]
    assert offenders == []


def _defined(name: str) -> list[str]:
    hits = []
    for path in PACKAGE.rglob("*.py"):
        tree = ast.parse(path.read_text())
        if any(isinstance(n, ast.FunctionDef) and n.name == name for n in tree.body):
            hits.append(str(path.relative_to(PACKAGE)))
    return hits


def test_one_copy_of_the_shared_helpers():
    assert _defined("figure_bytes") == ["plotting.py"]
    assert _defined("record_episode") == ["data/record.py"]


def test_benchmark_code_only_in_the_bench_package():
    offenders = []
    for path in PACKAGE.rglob("*.py"):
        if path.parent.name == "bench":
            continue
        tree = ast.parse(path.read_text())
        offenders += [f"{path.relative_to(PACKAGE)}:{n.name}" for n in tree.body
                      if isinstance(n, ast.FunctionDef) and n.name.startswith("bench")]
    assert offenders == []


def test_policy_references_are_parsed_only_by_policy_ref():
    """`PolicyRef` (tap_core/policies/spec.py) is the one parser of `KIND:PATH[?k=v]`: no other
    module splits a reference by hand or adds the checkpoint suffix itself."""
    root = PACKAGE.parent
    signs = ('partition(":")', 'partition("?")', 'with_suffix(".safetensors")', r'[\w-]+:"')
    allowed = {PACKAGE / "policies" / "spec.py",
               PACKAGE / "policies" / "user.py"}  # splits its own module:function target
    found = []
    for folder in (PACKAGE, root / "pages", root / "workbench"):
        for path in folder.rglob("*.py"):
            text = path.read_text()
            found += [f"{path.relative_to(root)}: {sign}" for sign in signs
                      if sign in text and path not in allowed]
    assert found == []
