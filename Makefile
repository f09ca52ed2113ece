# The README's two commands: `make app` and `make test`.
VENV ?= .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.installed
export MUJOCO_GL ?= egl

.PHONY: app test install lint lerobot-compat

$(PY):
	python3 -m venv $(VENV)

# Reinstall only when pyproject.toml changes. torch==2.13.0 comes first: a bare
# torch requirement would otherwise pull a CUDA build of several GB.
$(STAMP): pyproject.toml | $(PY)
	$(PY) -m pip install --quiet --upgrade pip
	$(PY) -m pip install --quiet torch==2.13.0
	$(PY) -m pip install --quiet -e ".[dev]"
	touch $(STAMP)

install: $(STAMP)

app: $(STAMP)
	$(VENV)/bin/streamlit run workbench/app.py --server.address localhost --server.headless true

lint: $(STAMP)
	$(VENV)/bin/ruff check .

# ruff, the layer contract (lint-imports: a new import cycle or upward import fails), then
# pytest; -rs prints every skipped test with its reason. The real-browser test runs in a
# pytest process of its own: it drives a Streamlit server and Chromium for about a minute, and
# after the rest of the suite in one process it stalled here.
# BROWSER_ENV sets variables for the browser test alone (CI runs it as another machine would).
# TEST_WORKERS pytest-xdist processes share the rest (whole files each: module fixtures once).
BROWSER_ENV ?=
TEST_WORKERS ?= 2
test: $(STAMP)
	$(VENV)/bin/ruff check .
	$(VENV)/bin/lint-imports
	$(VENV)/bin/python -m pytest -q -rs --durations=10 -n $(TEST_WORKERS) --dist loadfile \
		--ignore=tests/pages/test_browser.py
	$(BROWSER_ENV) $(VENV)/bin/python -m pytest -q -rs --timeout=600 tests/pages/test_browser.py

# A Python 3.12 venv with lerobot==0.6.1 outside the repository (LeRobot cannot share this
# project's venv); with it, `make test` checks that LeRobot reads our exports and we read its.
lerobot-compat:
	bash scripts/lerobot_compat.sh --build-only
