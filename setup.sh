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
# The two environments take about 5 GB (2.3 GB .venv, 2.4 GB .venv/oracle); pip's cache
# would add the wheels again, so it is off. A full disk is the usual cause of a failed
# install here: say so before starting and again on failure.
free_kb=$(df -Pk . | awk 'NR == 2 {print $4}')
if [ -n "$free_kb" ] && [ "$free_kb" -lt 6000000 ]; then
  echo "setup.sh: warning: only $((free_kb / 1024)) MB free on $(df -P . | awk 'NR == 2 {print $6}');" \
       "the environments need about 5 GB" >&2
fi
disk_report() { df -h . | tail -1 | awk '{print "setup.sh: disk " $6 ": " $4 " free of " $2}' >&2; }
export PIP_NO_CACHE_DIR=1
PIP=(.venv/bin/python -m pip --disable-pip-version-check -q)
# torch is pinned to the CPU build 2.13.0 (a plain `torch` would pull a CUDA build of GBs).
"${PIP[@]}" install -e '.[all]' 2>&1 | grep -v "^WARNING: Location" || true
.venv/bin/python -c "import mps_opt, numpy, cvxpy, osqp, clarabel, piqp, casadi, torch, ray; assert int(numpy.__version__.split('.')[0]) >= 2, numpy.__version__" \
  || { disk_report; echo "setup.sh: installing the dependencies failed" >&2; exit 1; }
# The official WOSAC package pins ancient versions of everything: install without deps.
# Its protos (protobuf only, no TensorFlow or numpy) go into .venv for the core readers
# and writers; 1.6.7 (the 2025 metrics) goes into the oracle environment with TensorFlow;
# 1.6.4 (the 2024 leaderboard code) beside it, put first on the oracle's path when asked.
WOD=waymo-open-dataset-tf-2-12-0
if ! .venv/bin/python -c "import waymo_open_dataset.protos.scenario_pb2" 2>/dev/null; then
  "${PIP[@]}" install --no-deps "$WOD==1.6.7" 2>&1 | grep -v "^WARNING: Location" || true
fi
ORACLE=.venv/oracle
OPIP=("$ORACLE/bin/python" -m pip --disable-pip-version-check -q)
ORACLE_CHECK="import tensorflow, tensorflow_probability, waymo_open_dataset.wdl_limited.sim_agents_metrics.metrics"
if ! "$ORACLE/bin/python" -c "$ORACLE_CHECK" 2>/dev/null; then
  # An install cut short (a full disk) leaves packages pip counts as installed but that do
  # not import: start the oracle environment again rather than trust it.
  rm -rf "$ORACLE"
  "$PY" -m venv "$ORACLE"
  "${OPIP[@]}" install -r mps_opt/official/oracle-requirements.txt 2>&1 | grep -v "^WARNING: Location" || true
  "${OPIP[@]}" install --no-deps "$WOD==1.6.7" 2>&1 | grep -v "^WARNING: Location" || true
fi
if [ ! -d .venv/wod-1.6.4/waymo_open_dataset ]; then
  "${PIP[@]}" install --no-deps --target .venv/wod-1.6.4 "$WOD==1.6.4" 2>&1 | grep -v "^WARNING: Location" || true
fi
.venv/bin/python -c "import waymo_open_dataset.protos.scenario_pb2" \
  || { disk_report; echo "setup.sh: the Waymo protos did not install" >&2; exit 1; }
# TensorFlow logs to stderr on import even when all is well: show it only on failure.
check_log=$(TF_CPP_MIN_LOG_LEVEL=3 "$ORACLE/bin/python" -c "$ORACLE_CHECK" 2>&1) \
  || { echo "$check_log" | tail -3 >&2
       disk_report
       echo "setup.sh: the official oracle environment ($ORACLE) did not install" >&2; exit 1; }
echo "setup.sh: ready (.venv, oracle in $ORACLE)"
