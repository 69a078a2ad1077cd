#!/usr/bin/env bash
# Meta-World pilot (README.md): ./run.sh sawam, then ./run.sh rgb_only, in one scratch folder (they write data/,
# cache_LAYOUT/, run_LAYOUT/, eval_LAYOUT/ there and share data/). REPO defaults to this script's repository.
set -euo pipefail
LAYOUT=${1:?usage: run.sh sawam|rgb_only}
REPO=${REPO:-$(cd "$(dirname "$0")/../.." && pwd)}
export OMP_NUM_THREADS=1 HF_HUB_OFFLINE=1
S="$REPO/.venv/bin/sawam --threads 1"
T=button-press-topdown
SETS=(--set policy.action_dim=4 --set policy.proprio_dim=4 --set tokenizer.weights="$REPO/src/sawam/assets/tiny_wan_vae")
case $LAYOUT in sawam) ;; rgb_only) SETS+=(--set policy.with_depth=false) ;; *) echo "unknown layout $LAYOUT" >&2; exit 2 ;; esac
[ -f data/$T/collect_progress.json ] && R=--resume || R=
$S collect --sim metaworld --task $T --episodes 40 --out data/$T --quiet $R
$S stats data/$T > /dev/null
[ -f cache_$LAYOUT/manifest.json ] || $S cache --preset tiny "${SETS[@]}" --data data/$T --out cache_$LAYOUT --draws 2 \
    --storage-dtype float32 --quiet
if [ -d run_$LAYOUT/checkpoints ]; then $S train --resume run_$LAYOUT --data data/$T --latent-cache cache_$LAYOUT --quiet
else $S train --preset tiny --data data/$T --latent-cache cache_$LAYOUT -o run_$LAYOUT "${SETS[@]}" --max-steps 1000 \
    --set train.checkpoint_every=250 --set train.val_every=500 --quiet; fi
$S eval --sim metaworld --policy run_$LAYOUT/policy --task $T --episodes 25 --seeds 100,101 --videos 1 \
    --out eval_$LAYOUT --quiet
