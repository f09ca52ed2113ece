"""TAP Workbench core: model, trainer, simulator, data, analysis (no Streamlit imports)."""

import os

# Headless by default: MuJoCo renders through EGL (Mesa's software EGL without a GPU).
os.environ.setdefault("MUJOCO_GL", "egl")
