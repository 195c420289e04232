#!/usr/bin/env bash
# Issue 6's ">= 50,000 episodes" row of the reproduction table, on one GPU machine kept warm for
# a whole session. Each call, on the same machine (NOTES.md, sessions 36-39):
#   source tools/gpu_env.sh <commit> || exit 1; bash tools/gpu_r50k.sh "$OUT" [WAIT_S=540]
# The first call starts the whole chain (tools/gpu_reproduce.sh: generate N episodes, train,
# validate, evaluate closed loop) as ONE pipeline in its own process session (setsid), which the
# device machine lets run on between calls until the machine goes back. Every call, the first
# included, then only watches it for up to WAIT_S seconds, printing progress, and packs what
# exists so far into OUT: r50k.tgz (the run folder without the shards, the pipeline's log) and
# autotune_<gpu>.tgz (XLA's per-fusion autotune results, to commit as data/xla_autotune/<gpu>.tgz
# so a later machine skips re-autotuning the same convs / GEMMs). Call again at once (within the
# machine's 30-s idle release) while it says "still running". WAIT_S 540 leaves a 600-s call
# room for gpu_env.sh's install (~20 s; the pipeline runs on meanwhile) and the pack; in the last
# call of a session, give WAIT_S = the budget left less ~40 s, so the pack lands before the
# machine goes back. Session 39 ran the chain one step
# per call instead and lost ~300 s to restarts at call boundaries (imports, house pools, data
# loads, compiles, a stopped evaluation): bench/results/raw/session39/README.md.
# The pipeline (tools/gpu_pipeline.sh, in WORK/pipeline) runs from snapshots of this tree, the
# installed wheels and the compilation cache. A pipeline found dead without an exit status
# (killed) is started again; gpu_reproduce.sh's .done markers and resumable steps (generation by
# shard, training by checkpoint) go on where it stopped. A fresh machine starts over: the 50k
# shards (~240 MB) cannot travel.
# The chain is tools/gpu_r50k_chain.sh: while generating it compiles the training programs ahead
# on the committed 869 set (--compile-only), so the run loads them from the compile cache; the
# fixed length-bucket edges EDGES and TMAX make the programs' shapes independent of the data.
# Same 64 training houses (seed 0) as the 869 row and the committed 1000-episode unseen set
# (data/repro/r869/unseen_1000.tgz), and 300 iterations at batch 16 as the 869 row trained
# (session 26), so the episode count is the only change. Training holds out 2% (1000 episodes),
# validates once at the end (--val-every ITERS) and uses the 3 length buckets session 39's 50k
# set got ([40, 72, 160], fixed so the compile-ahead knows them). The navigator alone is
# evaluated (AGENTS=): the baselines on this unseen set are in the 869 row's table.
# Device-time estimate on an H100 (session 39's measurements): start ~30 s; generation at B = 4096
# 600-760 s plus ~90 s of import / house pool / compile (B = 4096 is measured on an H200 only:
# 297k episodes/hour; B = 2048 on an H100: 237k); training ~40 s data + ~360 s compile of the
# three buckets (~0 if the compile-ahead's programs load) + 300 x ~0.93 s; validation ~70 s;
# evaluation ~133 s: ~1500-1700 s of 1800 without the compile-ahead, ~1150-1350 s with it.
# env (defaults in brackets): N [50000], ITERS [300], GEN_B [4096], WORK [/tmp/r50k_work],
# RUN [/tmp/r50k], EDGES [40,72,160], TMAX [160] (3200 control steps / 20), E [1000] (the
# committed set is unpacked only for 1000); SITE / CACHE / POLL_S as gpu_pipeline.sh; NAV /
# WORLD / BS / EVAL_HOUSES / GEN_ARGS / TRAIN_ARGS / WARM* pass through to the chain and
# gpu_reproduce.sh (a small CPU check of the chain); R50K_PIPELINE replaces the chain
# by another command (tests/test_gpu_r50k_script.py).
out=${1:?usage: gpu_r50k.sh OUT [WAIT_S]}
WAIT_S=${2:-540}
N=${N:-50000} ITERS=${ITERS:-300} E=${E:-1000} GEN_B=${GEN_B:-4096}
W=${WORK:-/tmp/r50k_work} R=${RUN:-/tmp/r50k}
EDGES=${EDGES:-40,72,160} TMAX=${TMAX:-160}
root=$(cd "$(dirname "$0")/.." && pwd)
for v in WAIT_S N ITERS E GEN_B TMAX; do
  [[ ${!v} =~ ^[0-9]+$ ]] || { echo "gpu_r50k: $v=${!v}: must be a whole number"; exit 2; }
done
[[ $EDGES =~ ^[0-9]+(,[0-9]+)*$ ]] || { echo "gpu_r50k: EDGES=$EDGES: must be comma-separated whole numbers"; exit 2; }
TBUCKETS=$(( $(tr -cd , <<< "$EDGES" | wc -c) + 1 ))
mkdir -p "$W" "$out" "$R"
if [ "$E" = 1000 ] && [ ! -e "$W/.done_gen_unseen" ]; then
  tar xzf "$root/data/repro/r869/unseen_1000.tgz" -C "$W" && touch "$W/.done_gen_unseen" || exit 1
fi
echo "gpu_r50k: N=$N ITERS=$ITERS GEN_B=$GEN_B (card ${VLN_GPU:-unknown}) WAIT_S=$WAIT_S WORK=$W RUN=$R"
export E GEN_B GEN_ARGS="--chunk $((2 * GEN_B)) ${GEN_ARGS:-}" TBUCKETS AGENTS= WORK=$W RUN=$R \
  TRAIN_ARGS="--val-fraction 0.02 --val-every $ITERS --t-bucket-edges $EDGES --t-max $TMAX --frames rerender ${TRAIN_ARGS:-}"
bash "$root/tools/gpu_pipeline.sh" "$W/pipeline" "$WAIT_S" \
  "${R50K_PIPELINE:-bash tools/gpu_r50k_chain.sh '$R' '$N' '$ITERS'}" "$R"
rc=$?
# what exists now -> OUT: the run folder without the shards, the autotune results
cp "$W/pipeline/log" "$R/pipeline.out" 2>/dev/null  # not *.log: the watch tails those
tar czf "$out/r50k.tgz" --exclude=datasets -C "$(dirname "$R")" "$(basename "$R")"
if [ -d "$W/pipeline/jaxcache/xla_gpu_per_fusion_autotune_cache_dir" ]; then
  tar czf "$out/autotune_${VLN_GPU:-gpu}.tgz" -C "$W/pipeline/jaxcache" xla_gpu_per_fusion_autotune_cache_dir
fi
exit $rc
