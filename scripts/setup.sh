#!/usr/bin/env bash
# Set up (or refresh) the project's virtual environment in .venv, on a fresh machine too, from
# the committed locks: the same versions and files everywhere (scripts/refresh-lock.sh makes
# them). In CI (CI=true) a missing Node is a failure, not a skip of the JavaScript client's tests.
set -euo pipefail
cd "$(dirname "$0")/.."

PYTHON=${PYTHON:-python3}
if [ ! -x .venv/bin/python ]; then
  "$PYTHON" -m venv .venv
fi
PY=.venv/bin/python
PIP=("$PY" -m pip install --quiet --disable-pip-version-check)
# Every dependency at the version and hash requirements/lock.txt gives, nothing resolved anew
# (the lock holds every package the project and its dev extra need, so --no-deps).
"${PIP[@]}" --require-hashes --no-deps -r requirements/lock.txt
# PyTorch by its exact version, outside the lock: its build is the machine's, so no one hash
# fits (this machine keeps the CPU build on disk; PyPI gives Linux the CUDA build, which brings
# NVIDIA's libraries). What it requires is locked above, so here it adds only itself (and those
# libraries). The project's own range (torch>=2.1,<3) then adds nothing; elsewhere a plain
# `pip install .` gets your usual torch build.
"${PIP[@]}" torch==2.13.0
"${PIP[@]}" --no-deps -e .
"$PY" -m pip check --disable-pip-version-check >/dev/null || "$PY" -m pip check

# The official JavaScript client, for the cross-language test, as tests/js/package-lock.json has it.
if command -v npm >/dev/null 2>&1; then
  npm ci --prefix tests/js --no-audit --no-fund --silent
elif [ "${CI:-}" = true ]; then
  echo "setup: CI needs Node and npm (the JavaScript client's tests): install Node 20" >&2
  exit 1
else
  echo "setup: no npm here: the JavaScript client's tests will be skipped (install Node 20)"
fi
echo "set up: .venv ($("$PY" -c 'import torch; print("torch", torch.__version__)'))"
