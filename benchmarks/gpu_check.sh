#!/usr/bin/env bash
# One-GPU check of the paper's RoboCasa layout (2B DiT, random weights, bf16): 5-step chunk and training-step
# timings, peak memory, MFU against the card's peak, a 1-GPU FSDP step with a DCP save and restore; then the
# user path (sawam cache, a 1-process torchrun sawam train and its resume, sawam serve + one /act, sawam plan
# next to the measured peaks). See benchmarks/gpu_check.py and benchmarks/gpu_path.py.
#
#   bash benchmarks/gpu_check.sh [--write]     # on one GPU, meant to take under 8 minutes on an H100
#   bash benchmarks/gpu_check.sh --tiny        # CPU dry run at tiny size (about a minute of CPU)
#
# Needs torch and diffusers (the project's environment: pip install -e .). PYTHON picks the interpreter
# (default: .venv/bin/python when present, else python3); GPU_CHECK_TIMEOUT the limit in seconds (480).
set -euo pipefail
cd "$(dirname "$0")/.."
PY=${PYTHON:-}
if [ -z "$PY" ]; then
    if [ -x .venv/bin/python ]; then PY=.venv/bin/python; else PY=python3; fi
fi
export PYTHONPATH="$PWD/src${PYTHONPATH:+:$PYTHONPATH}" HF_HUB_OFFLINE=1 PYTHONUNBUFFERED=1
exec timeout "${GPU_CHECK_TIMEOUT:-480}" "$PY" benchmarks/gpu_check.py "$@"
