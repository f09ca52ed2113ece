#!/usr/bin/env bash
# Build the separate Python 3.12 venv that tests/data/test_lerobot_compat.py uses to check our
# LeRobot v3.0 export / import against the real library (lerobot cannot share the project's
# venv: it needs Python >= 3.12, torch < 2.12, numpy < 2.3, rerun-sdk < 0.34), and that
# tests/policies/test_lerobot_policy.py trains a tiny ACT in (`lerobot-train`: the training
# extra) and serves with scripts/serve_lerobot.py (websockets + msgpack: the openpi wire).
#
#   bash scripts/lerobot_compat.sh            # build (or reuse) the venv, then run the test
#   LEROBOT_VENV=/path bash scripts/lerobot_compat.sh
#   bash scripts/lerobot_compat.sh --build-only
#
# The venv lives OUTSIDE the repository (default $HOME/.cache/tap-workbench/lerobot-venv).
# pip pulls a CUDA build of torch (about 5 GB); the install takes a few minutes.
set -euo pipefail

VENV="${LEROBOT_VENV:-$HOME/.cache/tap-workbench/lerobot-venv}"
LEROBOT_VERSION="${LEROBOT_VERSION:-0.6.1}"
# training (accelerate, wandb) for lerobot-train; websockets + msgpack for serve_lerobot.py
PACKAGES=("lerobot[dataset,training]==$LEROBOT_VERSION" websockets msgpack)
REPO="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"

find_python312() {
    if [[ -n "${PYTHON312:-}" ]]; then echo "$PYTHON312"; return; fi
    for cand in python3.12 "$HOME/.pyenv/versions/3.12.1/bin/python3.12"; do
        if command -v "$cand" >/dev/null 2>&1 && "$cand" -c 'import sys; assert sys.version_info[:2] == (3, 12)' 2>/dev/null; then
            command -v "$cand"; return
        fi
    done
    for cand in "$HOME"/.pyenv/versions/3.12*/bin/python3.12; do
        if [[ -x "$cand" ]]; then echo "$cand"; return; fi
    done
    echo "no Python 3.12 found (set PYTHON312=/path/to/python3.12)" >&2
    exit 1
}

if [[ ! -x "$VENV/bin/python" ]] || ! "$VENV/bin/python" -c "import lerobot.datasets.lerobot_dataset" 2>/dev/null; then
    PY="$(find_python312)"
    echo "building $VENV with $PY (${PACKAGES[*]})"
    mkdir -p "$(dirname "$VENV")"
    "$PY" -m venv "$VENV"
    "$VENV/bin/python" -m pip install --quiet --upgrade pip
    "$VENV/bin/python" -m pip install "${PACKAGES[@]}"
fi
# a venv built before training and serving were checked lacks accelerate / websockets / msgpack
if ! "$VENV/bin/python" -c "import accelerate, websockets.sync.server, msgpack" 2>/dev/null; then
    echo "adding ${PACKAGES[*]} to $VENV"
    "$VENV/bin/python" -m pip install "${PACKAGES[@]}"
fi
"$VENV/bin/python" -c "import lerobot; print('lerobot', lerobot.__version__, 'in', '$VENV')"

if [[ "${1:-}" == "--build-only" ]]; then exit 0; fi
cd "$REPO"
LEROBOT_VENV="$VENV" MUJOCO_GL="${MUJOCO_GL:-egl}" .venv/bin/python -m pytest -q \
    tests/data/test_lerobot_compat.py tests/policies/test_lerobot_policy.py -p no:cacheprovider
