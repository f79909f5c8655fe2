#!/usr/bin/env bash
# Set up mps-opt in a virtual environment .venv at the repository root (idempotent).
# Installs the package with every extra (torch CPU, ray, tests) on numpy 2, and the
# official WOSAC oracle (TensorFlow, numpy 1.x) in its own environment .venv/oracle,
# which mps_opt.official calls by subprocess.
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
.venv/bin/python -c "import mps_opt, numpy, cvxpy, osqp, clarabel, piqp, casadi, torch, ray; assert int(numpy.__version__.split('.')[0]) >= 2, numpy.__version__" \
  || { echo "setup.sh: installing the dependencies failed" >&2; exit 1; }
# The official WOSAC package pins ancient versions of everything: install without deps.
# Its protos (protobuf only, no TensorFlow or numpy) go into .venv for the core readers
# and writers; 1.6.7 (the 2025 metrics) goes into the oracle environment with TensorFlow;
# 1.6.4 (the 2024 leaderboard code) beside it, put first on the oracle's path when asked.
WOD=waymo-open-dataset-tf-2-12-0
if ! .venv/bin/python -c "import waymo_open_dataset.protos.scenario_pb2" 2>/dev/null; then
  "${PIP[@]}" install --no-deps "$WOD==1.6.7" 2>&1 | grep -v "^WARNING: Location" || true
fi
ORACLE=.venv/oracle
if [ ! -x "$ORACLE/bin/python" ]; then
  "$PY" -m venv "$ORACLE"
fi
OPIP=("$ORACLE/bin/python" -m pip --disable-pip-version-check -q)
ORACLE_CHECK="import tensorflow, tensorflow_probability, waymo_open_dataset.wdl_limited.sim_agents_metrics.metrics"
if ! "$ORACLE/bin/python" -c "$ORACLE_CHECK" 2>/dev/null; then
  "${OPIP[@]}" install -r mps_opt/official/oracle-requirements.txt 2>&1 | grep -v "^WARNING: Location" || true
  "${OPIP[@]}" install --no-deps "$WOD==1.6.7" 2>&1 | grep -v "^WARNING: Location" || true
fi
if [ ! -d .venv/wod-1.6.4/waymo_open_dataset ]; then
  "${PIP[@]}" install --no-deps --target .venv/wod-1.6.4 "$WOD==1.6.4" 2>&1 | grep -v "^WARNING: Location" || true
fi
.venv/bin/python -c "import waymo_open_dataset.protos.scenario_pb2" \
  || { echo "setup.sh: the Waymo protos did not install" >&2; exit 1; }
# TensorFlow logs to stderr on import even when all is well: show it only on failure.
check_log=$(TF_CPP_MIN_LOG_LEVEL=3 "$ORACLE/bin/python" -c "$ORACLE_CHECK" 2>&1) \
  || { echo "$check_log" | tail -3 >&2
       echo "setup.sh: the official oracle environment ($ORACLE) did not install" >&2; exit 1; }
echo "setup.sh: ready (.venv, oracle in $ORACLE)"
