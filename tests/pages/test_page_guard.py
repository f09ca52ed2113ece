"""Pages ask and show: what a page computes, reads or locates lives in tap_core. Beside
tests/test_architecture.py's guard (groupby, savefig, rollouts, `except TapError`), this one
refuses in pages/ a reshape (`.pivot`), a path constant into the fixtures or the workspace,
a file's path built from a literal (`root / "comparisons" / "curve.csv"`: tap_core knows where
its files are), and a file read (`open(`, `.read_text(`, `.read_bytes(`, `pd.read_csv` and its
kin)."""

from __future__ import annotations

import ast
from pathlib import Path

REPO = Path(__file__).resolve().parents[2]
PAGES = REPO / "pages"
# a page's panels and what they share, moved out of the page: held to the same rule
PANELS = [*sorted((REPO / "workbench").glob("*_panels.py")),
          *sorted((REPO / "workbench").glob("*_state.py"))]

RESHAPES = {"pivot", "pivot_table"}
READS = {"read_text", "read_bytes", "read_csv", "read_parquet", "read_json", "read_excel",
         "read_table"}
PATH_ROOTS = {"FIXTURES", "REPO_ROOT", "workspace_dir", "workspace_path"}
FILES = (".csv", ".json", ".db", ".safetensors", ".npy", ".mp4", ".parquet")
PATH_WORDS = ("fixtures/", "workspace/", *FILES)


def _names(node: ast.AST) -> set[str]:
    """Every name and attribute a node mentions."""
    return ({n.id for n in ast.walk(node) if isinstance(n, ast.Name)}
            | {n.attr for n in ast.walk(node) if isinstance(n, ast.Attribute)})


def _is_path(value: ast.AST) -> bool:
    """Whether a module-level value is a path: `Path(...)`, `FIXTURES / ...`, or a string
    naming a file or a folder of the fixtures or the workspace."""
    for node in ast.walk(value):
        if isinstance(node, ast.Call) and "Path" in _names(node.func):
            return True
        if isinstance(node, ast.BinOp) and isinstance(node.op, ast.Div) and (
                _names(node) & PATH_ROOTS):
            return True
        if isinstance(node, ast.Constant) and isinstance(node.value, str) and (
                any(w in node.value for w in PATH_WORDS)) and " " not in node.value:
            return True
    return False


def violations(source: str, name: str = "<page>") -> list[str]:
    """What the guard refuses in one page's source, as 'name:line what'."""
    tree = ast.parse(source)
    found = []
    for node in ast.walk(tree):
        func = getattr(node, "func", None)
        if isinstance(func, ast.Name) and func.id == "open":
            found.append((node.lineno, "open("))
        elif isinstance(func, ast.Attribute) and func.attr in RESHAPES | READS:
            found.append((node.lineno, f".{func.attr}("))
        if isinstance(node, ast.BinOp) and isinstance(node.op, ast.Div) and any(
                isinstance(n, ast.Constant) and isinstance(n.value, str) and n.value.endswith(
                    FILES) for n in (node.left, node.right)):
            found.append((node.lineno, "file path"))
    for node in tree.body:  # module level: constants
        if isinstance(node, ast.Assign | ast.AnnAssign) and node.value is not None and _is_path(
                node.value):
            found.append((node.lineno, "path constant"))
    return [f"{name}:{line} {what}" for line, what in sorted(found)]


def test_pages_neither_reshape_nor_read_files_nor_name_paths():
    found = [v for page in [*sorted(PAGES.glob("*.py")), *PANELS]
             for v in violations(page.read_text(), page.name)]
    assert PANELS and found == []


def test_the_guard_refuses_each_rule_and_lets_widgets_and_calls_pass():
    """The guard itself: each refused form is found, on its own line; a page of widgets and
    calls (a download of bytes a call returned, a caption naming a file) passes."""
    bad = '''
from pathlib import Path
import pandas as pd
PAPER = FIXTURES / "paper" / "sweep.csv"
MAIN = Path("fixtures/paper/main.csv")
NAME = "comparisons/azimuth_curve.csv"
table = df.pivot(index="a", columns="b", values="c")
text = open("notes.txt").read()
data = path.read_bytes()
words = path.read_text()
frame = pd.read_csv(MAIN)
def curve_of(root):
    return root / "comparisons" / "azimuth_curve.csv"
'''
    assert violations(bad) == [
        "<page>:4 file path", "<page>:4 path constant", "<page>:5 path constant",
        "<page>:6 path constant", "<page>:7 .pivot(", "<page>:8 open(", "<page>:9 .read_bytes(",
        "<page>:10 .read_text(", "<page>:11 .read_csv(", "<page>:13 file path"]
    good = '''
import streamlit as st
PREVIEW = 384
CUSTOM = "(type one)"
WOOD = "wood (training)"
st.caption("No episodes: collect some with `tap collect` into datasets/.")
st.download_button("CSV", views.export_csv(store), file_name="failure_labels.csv")
'''
    assert violations(good) == []
