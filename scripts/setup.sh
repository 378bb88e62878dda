#!/usr/bin/env bash
# Create .venv and install treegen with its test extra. torch is installed first
# and pinned here only (the package keeps a range): on the project's machines the
# pin takes the CPU build on disk, and an installed torch 2.13.0 is kept as it is.
set -euo pipefail
cd "$(dirname "$0")/.."
PYTHON=${PYTHON:-python3}
if [ ! -x .venv/bin/python ]; then
  "$PYTHON" -m venv .venv
fi
.venv/bin/python -m pip install --quiet --upgrade pip
.venv/bin/python -m pip install --quiet torch==2.13.0
.venv/bin/python -m pip install --quiet -e ".[test]"
