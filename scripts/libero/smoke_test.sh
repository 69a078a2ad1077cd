#!/usr/bin/env bash
# LIBERO harness smoke test (a few minutes on 2 CPU cores): RGB-D geometry, the eval protocol with a no-op
# policy and against a live sawam policy server, and demo regeneration into sawam's dataset format.
#
#   bash scripts/libero/setup_env.sh     # once
#   bash scripts/libero/smoke_test.sh
set -euo pipefail
root="$(cd "$(dirname "${BASH_SOURCE[0]}")/../.." && pwd)"
lpy="${SAWAM_LIBERO_PYTHON:-$root/scripts/libero/.venv/bin/python}"
spy="${SAWAM_PYTHON:-$root/.venv/bin/python}"
export MUJOCO_GL="${MUJOCO_GL:-egl}"
tmp="$(mktemp -d)"
trap 'kill $server 2>/dev/null || true; rm -rf "$tmp"' EXIT
cd "$root"

echo "== RGB-D vs ray casts (LIBERO, mujoco $("$lpy" -c 'import mujoco; print(mujoco.__version__)'))"
"$lpy" scripts/libero/check_rgbd.py --suite libero_spatial --task 0

echo "== protocol, no-op policy (1 task, 1 trial, 12 steps)"
"$lpy" scripts/libero/libero_eval.py --suite libero_spatial --tasks 0 --trials 1 --seeds 195 --max-steps 12 \
    --policy-url zero --out "$tmp/zero"

echo "== protocol against a sawam policy server (tiny random policy)"
"$spy" scripts/libero/serve_tiny_policy.py --port 8799 --seconds 300 & server=$!
for _ in $(seq 120); do "$lpy" -c 'import httpx; httpx.get("http://127.0.0.1:8799/health").raise_for_status()' \
    2>/dev/null && break; sleep 1; done
"$lpy" scripts/libero/libero_eval.py --suite libero_spatial --tasks 0 --trials 1 --seeds 195 --max-steps 8 \
    --policy-url http://127.0.0.1:8799 --out "$tmp/served"
kill $server

echo "== regenerate: LIBERO-format demo -> RGB-D HDF5 (LIBERO env) -> LeRobot dataset (sawam env)"
"$lpy" scripts/libero/make_test_demo.py --out "$tmp/demo.hdf5" --steps 15 --demos 2
"$lpy" scripts/libero/regenerate_libero.py --hdf5 "$tmp/demo.hdf5" --out "$tmp/rendered.hdf5" --image-size 64 \
    --keep-failed
"$spy" -m sawam.sim.cli regenerate --source "$tmp/rendered.hdf5" --out "$tmp/dataset" --quiet
"$spy" -c "
from sawam.formats.lerobot import LeRobotDataset
ds = LeRobotDataset('$tmp/dataset'); ep = ds.episode(0)
assert len(ds) == 2 and ep.depth['agentview'].shape[1:] == (64, 64), (len(ds), ep.depth['agentview'].shape)
print('dataset ok:', len(ds), 'episodes, lengths', ds.lengths(), 'cameras', ds.cameras)"
echo "LIBERO harness smoke test passed"
