"""TAP Workbench entry point: builds the navigation only; each page is a script in pages/."""

from pathlib import Path

import streamlit as st

from tap_core.policies.spec import ALLOW_CODE_ENV, code_allowed
from workbench import widget_guard
from workbench.ui import gate, shows_errors

PAGES_DIR = Path(__file__).resolve().parents[1] / "pages"

# (script, title, icon); the first is the default page
PAGES = [
    ("home.py", "Workspace", ":material/home:"),
    ("failures.py", "Failure labelling", ":material/label:"),
    ("attention.py", "Attention (Grad-CAM)", ":material/visibility:"),
    ("perturbation.py", "Perturbation testing", ":material/tune:"),
    ("scaling.py", "Scaling analysis", ":material/grid_on:"),
    ("forecast.py", "Failure forecast", ":material/crisis_alert:"),
    ("features.py", "Features (dictionaries)", ":material/category:"),
]

widget_guard.install()  # a browser value its widget cannot read is refused, not raised
st.set_page_config(page_title="TAP Workbench", layout="wide")
gate()  # a request the deployment does not vouch for gets no page
widget_guard.show_refusals()
if code_allowed():
    st.warning(f"{ALLOW_CODE_ENV}=1: this server runs `callable:` policies typed into its pages "
               "or named by stored episodes. Anyone who can reach it can run code as its user.",
               icon=":material/warning:")
navigation = st.navigation(
    [st.Page(PAGES_DIR / script, title=title, icon=icon) for script, title, icon in PAGES]
)
with shows_errors():  # whatever a page leaves uncaught (a forged widget value) is one named error
    navigation.run()
