#!/usr/bin/env bash
# Set up mps-opt in a virtual environment .venv at the repository root (idempotent).
# Installs the package with every extra (torch CPU, ray, the official WOSAC oracle, tests).
set -euo pipefail
cd "$(dirname "$0")"
PY="${PYTHON:-}"
if [ -z "$PY" ]; then
  PY=$(command -v python3.11 || command -v python3)
fi
if [ ! -x .venv/bin/python ]; then
  "$PY" -m venv .venv
fi
PIP=(.venv/bin/python -m pip --disable-pip-version-check -q)
# torch is pinned to the CPU build 2.13.0 (a plain `torch` would pull a CUDA build of GBs).
"${PIP[@]}" install -e '.[all]' 2>&1 | grep -v "^WARNING: Location" || true
.venv/bin/python -c "import mps_opt, numpy, cvxpy, osqp, clarabel, casadi, torch, ray, tensorflow_probability" \
  || { echo "setup.sh: installing the dependencies failed" >&2; exit 1; }
# The official WOSAC package pins ancient versions of everything: install without deps.
# 1.6.7 (protos + 2025 metrics) into the venv; 1.6.4 (the 2024 leaderboard code) beside it.
if ! .venv/bin/python -c "import waymo_open_dataset.protos.scenario_pb2" 2>/dev/null; then
  "${PIP[@]}" install --no-deps waymo-open-dataset-tf-2-12-0==1.6.7 2>&1 | grep -v "^WARNING: Location" || true
fi
if [ ! -d .venv/wod-1.6.4/waymo_open_dataset ]; then
  "${PIP[@]}" install --no-deps --target .venv/wod-1.6.4 waymo-open-dataset-tf-2-12-0==1.6.4 2>&1 | grep -v "^WARNING: Location" || true
fi
.venv/bin/python -c "import waymo_open_dataset.protos.scenario_pb2" \
  || { echo "setup.sh: the Waymo protos did not install" >&2; exit 1; }
echo "setup.sh: ready (.venv)"
