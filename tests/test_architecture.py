"""The package's declared shape: no import cycles, argparse only in tap_core.cli, one copy of
the shared helpers. The layer contract itself is checked by `lint-imports` in `make test`."""

from __future__ import annotations

import ast
import re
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


def _string_imports(path: Path) -> set[str]:
    """The tap_core modules a file imports by name: `importlib.import_module("tap_core...")`,
    which grimp does not see."""
    found = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if (isinstance(node, ast.Call) and getattr(node.func, "attr", getattr(node.func, "id", ""))
                == "import_module" and node.args and isinstance(node.args[0], ast.Constant)
                and str(node.args[0].value).startswith("tap_core")):
            found.add(node.args[0].value)
    return found


def test_no_import_cycles_in_tap_core():
    """0 cycles, counting the imports by string too (the lazy names of a package's __init__,
    PEP 562, are its re-exports: not a cycle of their own)."""
    graph = grimp.build_graph("tap_core", include_external_packages=False,
                              exclude_type_checking_imports=True)  # annotations only
    for path in PACKAGE.rglob("*.py"):
        if path.name == "__init__.py":
            continue
        module = ".".join(("tap_core", *path.relative_to(PACKAGE).with_suffix("").parts))
        for target in _string_imports(path):
            graph.add_import(importer=module, imported=target)
    # a package's __init__ re-exporting its modules is not a cycle of its own
    for module in list(graph.modules):
        for child in graph.find_children(module):
            if graph.direct_import_exists(importer=module, imported=child):
                graph.remove_import(importer=module, imported=child)
    assert _cycles(graph) == []


def test_the_string_import_scan_sees_a_hidden_circle(tmp_path):
    """The scan the cycle test adds: a by-name import of a tap_core module is an edge."""
    src = tmp_path / "m.py"
    src.write_text('import importlib\nimportlib.import_module("tap_core.policies.base")\n'
                   'importlib.import_module("json")\n')
    assert _string_imports(src) == {"tap_core.policies.base"}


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


def _sources(*folders: str):
    root = PACKAGE.parent
    for folder in folders:
        for path in (root / folder).rglob("*.py"):
            yield path.relative_to(root).as_posix(), path.read_text()


def test_the_attribution_target_and_the_de_normalisation_are_written_once():
    """`attribution.action_scalar` is the one scalar every map explains, and
    `TapPolicy.denormalize` the one way back to env units: a second branch on a target name or
    a second `(a + 1) / 2 * span` fails here."""
    signs = {'== "translation_norm"': ["tap_core/policies/attribution.py"],
             "/ 2.0 * span": ["tap_core/model.py"],
             "action_high - ": ["tap_core/model.py"]}
    for sign, allowed in signs.items():
        found = sorted(p for p, text in _sources("tap_core", "pages", "workbench") if sign in text)
        assert found == allowed, sign


def test_perturbation_dimensions_are_named_only_in_their_table():
    """Sliders, the sweep grammar and the validator read `sim.perturb.DIMENSIONS`: no other
    module spells a dimension's sweep name or control label (so none restates its range)."""
    from tap_core.sim.perturb import DIMENSIONS

    names = {d.dotted for d in DIMENSIONS} | {d.label for d in DIMENSIONS}
    found = [f"{path}:{node.lineno} {node.value!r}"
             for path, text in _sources("tap_core", "pages", "workbench")
             if path != "tap_core/sim/perturb.py"
             for node in ast.walk(ast.parse(text))
             if isinstance(node, ast.Constant) and node.value in names]
    assert found == []


def test_pages_hold_widgets_and_calls_only():
    """Pages and the workbench's panels call tap_core: they show a TapError through
    `workbench.ui.shows_errors` (no `except TapError` of their own in pages/), and neither
    tables (groupby), figures (savefig), rollouts (make_env, record_episode) nor a second
    `figure_bytes` are written there."""
    signs = ("except TapError", ".groupby(", ".savefig(", "make_env(", "record_episode(")
    found = [f"{path}: {sign}" for path, text in _sources("pages", "workbench")
             for sign in signs
             if sign in text and not (path == "workbench/replay_panel.py"
                                      and sign == "except TapError")]  # after ReplayError
    assert found == []
    assert _defined("figure_bytes") == ["plotting.py"]


def test_tap_core_never_imports_the_pages_or_the_workbench():
    offenders = [str(p.relative_to(PACKAGE)) for p in PACKAGE.rglob("*.py")
                 if _imports(p) & {"pages", "workbench", "streamlit"}]
    assert offenders == []


def test_no_module_imports_a_private_name_of_another():
    """A helper shared between modules is public where it is defined (`_name` stays inside)."""
    root = PACKAGE.parent
    found = []
    for folder in ("tap_core", "pages", "workbench", "scripts"):
        for path in (root / folder).rglob("*.py"):
            for node in ast.walk(ast.parse(path.read_text())):
                if isinstance(node, ast.ImportFrom) and (node.module or "").startswith("tap_core"):
                    found += [f"{path.relative_to(root)}: {node.module}.{a.name}"
                              for a in node.names
                              if a.name.startswith("_") and not a.name.startswith("__")]
    assert found == []


# ----------------------------------------------------------------------------- the rooms' sizes
ROOT = PACKAGE.parent
LONG_ALLOWED = {"model.py", "policies/qwen.py", "data/play.py"}  # the paper's order, one idea
MAX_MODULE_LINES, MAX_LOCAL_IMPORTS = 500, 60
# pages: at most 300 lines a page and 1,250 in all (a page's panels live in workbench/)
MAX_PAGE_LINES, MAX_PAGES_LINES = 300, 1250


def _lines(path: Path) -> int:
    return len(path.read_text().splitlines())


def test_no_module_of_tap_core_holds_more_than_one_room():
    """One idea per file: no module above 500 lines but the network, the Qwen adapter and
    Algorithm 1."""
    long = {p.relative_to(PACKAGE).as_posix(): _lines(p) for p in PACKAGE.rglob("*.py")
            if _lines(p) > MAX_MODULE_LINES}
    assert set(long) <= LONG_ALLOWED, long


def test_pages_do_not_grow_back():
    sizes = {p.name: _lines(p) for p in (ROOT / "pages").glob("*.py")}
    assert max(sizes.values()) <= MAX_PAGE_LINES, sizes
    assert sum(sizes.values()) <= MAX_PAGES_LINES, sizes


def local_imports(path: Path) -> list[str]:
    """The imports inside a function body of `path`, as `file:line module`."""
    found, name = [], path.relative_to(ROOT) if path.is_relative_to(ROOT) else path
    for fn in ast.walk(ast.parse(path.read_text())):
        if isinstance(fn, (ast.FunctionDef, ast.AsyncFunctionDef)):
            found += [f"{name}:{n.lineno} "
                      f"{getattr(n, 'module', None) or n.names[0].name}"
                      for n in ast.walk(fn) if isinstance(n, (ast.Import, ast.ImportFrom))]
    return found


def test_imports_are_at_the_top_but_the_heavy_ones():
    """At most 60 function-local imports in tap_core, pages and workbench, each deferred for a
    reason its line names (`# heavy: torch`, ...)."""
    found = [hit for folder in ("tap_core", "pages", "workbench")
             for p in sorted((ROOT / folder).rglob("*.py")) for hit in local_imports(p)]
    assert len(found) <= MAX_LOCAL_IMPORTS, found


def test_the_local_import_count_sees_an_import_in_a_function(tmp_path):
    src = tmp_path / "m.py"
    src.write_text("import os\n\ndef f():\n    import json\n    from a.b import c\n")
    assert [hit.split(" ", 1)[1] for hit in local_imports(src)] == ["json", "a.b"]


ARCHITECTURE = ROOT / "docs" / "architecture.md"


def test_the_architecture_doc_names_what_exists_and_every_module():
    """docs/architecture.md matches the code: every `tap_core/...` path it names exists, and
    every package and module of tap_core is in it (cli and bench: one module per command)."""
    text = ARCHITECTURE.read_text()
    named = set(re.findall(r"`(tap_core/[\w/.]+)`", text))
    assert named and [n for n in named if not (ROOT / n.rstrip("/")).exists()] == []
    missing = []
    for path in sorted(PACKAGE.rglob("*.py")):
        rel = path.relative_to(PACKAGE)
        if path.name in ("__init__.py", "__main__.py") or rel.parts[0] in ("cli", "bench"):
            continue
        if f"`{path.stem}`" not in text and f"{path.stem}.py" not in text:
            missing.append(rel.as_posix())
    packages = {p.parent.relative_to(PACKAGE).parts[0] for p in PACKAGE.rglob("__init__.py")
                if p.parent != PACKAGE}
    missing += [f"{pkg}/" for pkg in sorted(packages)
                if f"tap_core/{pkg}/" not in text and f"tap_core.{pkg}" not in text]
    assert missing == []
