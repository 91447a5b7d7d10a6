#!/usr/bin/env bash
# Runs the whole test suite in a project virtual environment, creating it on first use.
# Torch is pinned to the CPU build (2.13.0); the project itself declares a range.
set -euo pipefail
cd "$(dirname "$0")/.."
VENV="${MODIFF_VENV:-.venv}"
if [ ! -x "$VENV/bin/python" ]; then
    python3 -m venv "$VENV"
fi
PY="$VENV/bin/python"
if ! "$PY" -c "import modiff, torch, onnxruntime, grpc_tools, schemathesis, websockets, playwright, PIL" 2>/dev/null; then
    "$PY" -m pip install -q --upgrade pip
    "$PY" -m pip install -q torch==2.13.0
    "$PY" -m pip install -q -e ".[train,dev]"
fi
exec "$PY" -m pytest "$@"
