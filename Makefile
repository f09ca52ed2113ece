# The README's two commands: `make app` and `make test`.
VENV ?= .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.installed
export MUJOCO_GL ?= egl

.PHONY: app test install lint lerobot-compat openpi-compat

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

# ruff, the layer contract (lint-imports: a new import cycle or upward import fails), the
# suite, then the real-browser test in a pytest process of its own (it drives a Streamlit server
# and Chromium for about a minute; after the rest of the suite in one process it stalled). Every
# part runs even when one before it fails, and scripts/test_parts.sh prints one line per part.
# BROWSER_ENV sets variables for the browser test alone (CI runs it as another machine would).
# OTHER_ENV, when set, runs the other-machine group under those variables beside the browser test
# (scripts/test_parts.sh names the group; CI sets it).
# TEST_WORKERS pytest-xdist processes share the suite (whole files each: module fixtures once).
BROWSER_ENV ?=
OTHER_ENV ?=
TEST_WORKERS ?= 2
test: $(STAMP)
	bash scripts/test_parts.sh $(VENV) $(TEST_WORKERS) "$(BROWSER_ENV)" "$(OTHER_ENV)"

# A Python 3.12 venv with lerobot[dataset,training]==0.6.1 outside the repository (LeRobot cannot share this
# project's venv); with it, `make test` checks that LeRobot reads our exports and we read its,
# and trains, serves and evaluates a small ACT (tests/policies/test_lerobot_policy.py).
lerobot-compat:
	bash scripts/lerobot_compat.sh --build-only

# A venv with the real openpi-client and openpi-server (they pin numpy < 2) outside the
# repository; with it, `make test` checks `tap serve` and `remote:` against them.
openpi-compat:
	bash scripts/openpi_compat.sh --build-only
