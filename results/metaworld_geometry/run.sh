#!/usr/bin/env bash
# Meta-World geometry comparison, pre-registered in RESULTS.md ("Meta-World: does depth pay where geometry
# matters?"). One cell = one task x layout x training seed:
#   ./run.sh TASK sawam|rgb_only SEED
# run in one scratch folder (cells share data/TASK and cache_TASK_LAYOUT/, built once under a lock by whichever
# cell comes first). It trains with the weight average on and both weights exported, evaluates RUN/policy_raw
# (the primary, raw weights) and RUN/policy (the average) on the same 50 episodes, and copies the records into
# this folder's TASK/LAYOUT-sSEED/ (from seed 1 on with dataset.json, the fingerprint of the demonstrations). REPO defaults to this script's repository. ./run.sh queue N lists the cells
# in the pre-registered order (seed 0 of every task and layout first), for xargs -P 2 -L 1 ./run.sh.
# SAWAM (default REPO/.venv/bin/sawam) and HERE (where records go, default this folder) may be set, to run a
# frozen checkout of the code while the working tree changes. Every cell so far ran commit 505b8e4 (cost.json); to go on
# with the same code in a new session, from the main checkout:
#   git worktree add /work/exp 505b8e4 && ln -s "$PWD/.venv" /work/exp/.venv
#   mkdir -p /work/runs/mwgeo && cp results/metaworld_geometry/run.sh /work/runs/mwgeo/ && cd /work/runs/mwgeo
#   export REPO=/work/exp HERE=/work/main/results/metaworld_geometry SAWAM=/work/exp/.venv/bin/sawam PYTHONPATH=/work/exp/src
#   ./run.sh queue 3 | xargs -P 2 -L 1 ./run.sh      # skips the cells already in HERE
# (this copy of run.sh, not 505b8e4's: that one looked for the statistics under an old name)
set -euo pipefail
REPO=${REPO:-$(cd "$(dirname "$0")/../.." && pwd)}
HERE=${HERE:-$REPO/results/metaworld_geometry}
TASKS=(pick-place push coffee-push stick-push button-press-topdown handle-press)
if [ "${1:-}" = queue ]; then
  for seed in $(seq 0 $((${2:-3} - 1))); do for t in "${TASKS[@]}"; do for l in sawam rgb_only; do
    echo "$t $l $seed"; done; done; done; exit 0
fi
T=${1:?usage: run.sh TASK sawam\|rgb_only SEED}; LAYOUT=${2:?}; SEED=${3:?}
export OMP_NUM_THREADS=1 HF_HUB_OFFLINE=1
S="${SAWAM:-$REPO/.venv/bin/sawam} --threads 1"
SETS=(--set policy.action_dim=4 --set policy.proprio_dim=4 --set tokenizer.weights="$REPO/src/sawam/assets/tiny_wan_vae")
case $LAYOUT in sawam) ;; rgb_only) SETS+=(--set policy.with_depth=false) ;; *) echo "unknown layout $LAYOUT" >&2; exit 2 ;; esac
OUT="$HERE/$T/$LAYOUT-s$SEED"
if [ -f "$OUT/eval_ema/eval_$T.json" ]; then echo "done: $OUT"; exit 0; fi
mkdir -p locks logs
exec > >(tee -a "logs/$T-$LAYOUT-s$SEED.log") 2>&1
t0=$(date +%s)
(
  flock 9
  if [ ! -f "data/$T/meta/sawam_stats.json" ]; then
    [ -f "data/$T/collect_progress.json" ] && R=--resume || R=
    $S collect --sim metaworld --task "$T" --episodes 40 --out "data/$T" --quiet $R
    $S stats "data/$T" > /dev/null
  fi
) 9> "locks/data-$T"
(
  flock 9
  [ -f "cache_${T}_$LAYOUT/manifest.json" ] || $S cache --preset tiny "${SETS[@]}" --data "data/$T" \
      --out "cache_${T}_$LAYOUT" --draws 2 --storage-dtype float32 --quiet
) 9> "locks/cache-$T-$LAYOUT"
t1=$(date +%s)
RUN="run_${T}_${LAYOUT}_s$SEED"
if [ -d "$RUN/checkpoints" ]; then $S train --resume "$RUN" --data "data/$T" --latent-cache "cache_${T}_$LAYOUT" --quiet
else $S train --preset tiny --data "data/$T" --latent-cache "cache_${T}_$LAYOUT" -o "$RUN" "${SETS[@]}" --max-steps 1000 \
    --set seed="$SEED" --set train.ema_decay=0.999 --set train.export_raw=true \
    --set train.checkpoint_every=250 --set train.val_every=500 --quiet; fi
t2=$(date +%s)
declare -A EVAL_S
for w in raw ema; do
  [ $w = raw ] && P="$RUN/policy_raw" || P="$RUN/policy"
  e0=$(date +%s)
  $S eval --sim metaworld --policy "$P" --task "$T" --episodes 25 --seeds 100,101 --out "eval_${RUN}_$w" --quiet
  EVAL_S[$w]=$(( $(date +%s) - e0 ))
done
mkdir -p "$OUT"
cp "$RUN/config.json" "$RUN/metrics.jsonl" "$RUN/dataset.json" "$OUT/"
for w in raw ema; do mkdir -p "$OUT/tmp_$w"; cp "eval_${RUN}_$w/eval_$T.json" "$OUT/tmp_$w/"; done
printf '{"task": "%s", "layout": "%s", "seed": %s, "data_and_cache_s": %s, "train_s": %s, "eval_raw_s": %s, "eval_ema_s": %s, "commit": "%s", "cpu": "%s"}\n' \
  "$T" "$LAYOUT" "$SEED" $((t1 - t0)) $((t2 - t1)) "${EVAL_S[raw]}" "${EVAL_S[ema]}" "$(git -C "$REPO" rev-parse HEAD)" \
  "$(grep -m1 'model name' /proc/cpuinfo | cut -d: -f2 | xargs)" > "$OUT/cost.json"
mv "$OUT/tmp_raw" "$OUT/eval_raw"; mv "$OUT/tmp_ema" "$OUT/eval_ema"
echo "cell done: $OUT"
