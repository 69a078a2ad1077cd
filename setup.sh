#!/usr/bin/env bash
# Creates .venv/ at the repo root and installs sawam with its extras.
# torch goes first and alone: torch==2.13.0 is the CPU wheel on the reference machine; letting a
# dependency resolve torch on its own would download a multi-GB CUDA build.
set -euo pipefail
cd "$(dirname "$0")"
PY=${PYTHON:-python3}
[ -x .venv/bin/python ] || "$PY" -m venv .venv
.venv/bin/python -m pip install --quiet --upgrade pip
.venv/bin/python -m pip install --quiet "torch==2.13.0"
.venv/bin/python -m pip install --quiet -e ".[all,dev]"
.venv/bin/python -c "import sawam, torch, diffusers; print('sawam', sawam.__version__, '| torch', torch.__version__, '| diffusers', diffusers.__version__)"
