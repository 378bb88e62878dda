#!/usr/bin/env bash
# Create .venv and install treegen with its test extra. torch is installed first
# and pinned here only (the package keeps a range): on the project's machines the
# pin takes the CPU build on disk, and an installed torch 2.13.0 is kept as it is.
set -euo pipefail
cd "$(dirname "$0")/.."
PYTHON=${PYTHON:-python3}
say() { echo "setup: $*" >&2; }
if [ ! -x .venv/bin/python ]; then
  say "creating .venv with $("$PYTHON" --version 2>&1)"
  "$PYTHON" -m venv .venv
fi
say "upgrading pip"
.venv/bin/python -m pip install --quiet --upgrade pip
say "installing torch 2.13.0 (the CPU build; about a minute the first time)"
.venv/bin/python -m pip install --quiet torch==2.13.0
say "installing treegen and its test extra (numpy, scipy, trimesh, pyrender, tensorboard, pytest, hypothesis, dask)"
# (setuptools says, for every editable install of a flat layout, that a folder named like the package may shadow
# it: that folder is this checkout, on purpose)
PYTHONWARNINGS="ignore:Editable installation" .venv/bin/python -m pip install --quiet -e ".[test]"
say "done: $(.venv/bin/python -c 'import torch, treegen; print("treegen", treegen.__version__, "with torch", torch.__version__)')"
