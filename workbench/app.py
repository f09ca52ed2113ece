"""TAP Workbench entry point: builds the navigation only; each page is a script in pages/."""

from pathlib import Path

import streamlit as st

PAGES_DIR = Path(__file__).resolve().parents[1] / "pages"

# (script, title, icon); the first is the default page
PAGES = [
    ("home.py", "Workspace", ":material/home:"),
    ("failures.py", "Failure labelling", ":material/label:"),
    ("attention.py", "Attention (Grad-CAM)", ":material/visibility:"),
    ("perturbation.py", "Perturbation testing", ":material/tune:"),
    ("scaling.py", "Scaling analysis", ":material/grid_on:"),
]

st.set_page_config(page_title="TAP Workbench", layout="wide")
navigation = st.navigation(
    [st.Page(PAGES_DIR / script, title=title, icon=icon) for script, title, icon in PAGES]
)
navigation.run()
