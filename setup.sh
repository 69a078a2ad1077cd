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
# Meta-World pins mujoco==3.3.0; its scripted experts and envs run on robosuite's mujoco 3.3.7 (tests/sim/test_metaworld.py),
# so it goes in without its own pins (its other needs, gymnasium and scipy, come with the sim extra)
.venv/bin/python -m pip install --quiet --no-deps "metaworld==3.1.1"
.venv/bin/python -c "import sawam, torch, diffusers; print('sawam', sawam.__version__, '| torch', torch.__version__, '| diffusers', diffusers.__version__)"
