#!/usr/bin/env bash
# Build the separate venv that tests/policies/test_openpi_compat.py uses to check `tap serve` and
# `remote:` against the real openpi-client and openpi-server (they pin numpy < 2, which this
# project's venv does not take).
#
#   bash scripts/openpi_compat.sh --build-only     # build (or reuse) the venv
#   OPENPI_VENV=/path bash scripts/openpi_compat.sh
#
# The venv lives OUTSIDE the repository (default $HOME/.cache/tap-workbench/openpi-venv).
set -euo pipefail

VENV="${OPENPI_VENV:-$HOME/.cache/tap-workbench/openpi-venv}"
REPO="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
PINS=(openpi-client==0.1.2 openpi-server==0.1.0 typing_extensions)  # the client imports it undeclared

if [[ ! -x "$VENV/bin/python" ]] || ! "$VENV/bin/python" -c "import openpi_client.websocket_client_policy, openpi_server.websocket_policy_server" 2>/dev/null; then
    echo "building $VENV (${PINS[*]})"
    mkdir -p "$(dirname "$VENV")"
    python3 -m venv "$VENV"
    "$VENV/bin/python" -m pip install --quiet --upgrade pip
    "$VENV/bin/python" -m pip install --quiet "${PINS[@]}"
fi
"$VENV/bin/python" -c "import numpy, openpi_client; print('openpi-client with numpy', numpy.__version__, 'in', '$VENV')"

if [[ "${1:-}" == "--build-only" ]]; then exit 0; fi
cd "$REPO"
OPENPI_VENV="$VENV" MUJOCO_GL="${MUJOCO_GL:-egl}" .venv/bin/python -m pytest -q \
    tests/policies/test_openpi_compat.py -p no:cacheprovider
