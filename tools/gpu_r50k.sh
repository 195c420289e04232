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
# The pipeline runs from a snapshot of this tree, of the installed wheels (/tmp/site) and of the
# compilation cache (/tmp/jaxcache), all under WORK/pipeline, because every later call copies the
# tree again, reinstalls the wheels and re-seeds the cache under it. A pipeline found dead without
# an exit status (killed) is started again; gpu_reproduce.sh's .done markers and resumable steps
# (generation by shard, training by checkpoint) go on where it stopped. A fresh machine starts
# over: the 50k shards (~240 MB) cannot travel.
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
# RUN [/tmp/r50k], EDGES [40,72,160], TMAX [160] (3200 control steps / 20), E [1000] (the committed set is unpacked only for 1000), SITE [/tmp/site],
# CACHE [/tmp/jaxcache], POLL_S [10]; NAV / WORLD / BS / EVAL_HOUSES / GEN_ARGS / TRAIN_ARGS pass
# through to gpu_reproduce.sh (a small CPU check of the chain); R50K_PIPELINE replaces the chain
# by another command (tests/test_gpu_r50k_script.py).
out=${1:?usage: gpu_r50k.sh OUT [WAIT_S]}
WAIT_S=${2:-540}
N=${N:-50000} ITERS=${ITERS:-300} E=${E:-1000} GEN_B=${GEN_B:-4096}
W=${WORK:-/tmp/r50k_work} R=${RUN:-/tmp/r50k}
EDGES=${EDGES:-40,72,160} TMAX=${TMAX:-160}
SITE=${SITE:-/tmp/site} CACHE=${CACHE:-/tmp/jaxcache} POLL_S=${POLL_S:-10}
P=$W/pipeline
root=$(cd "$(dirname "$0")/.." && pwd)
t0=$(date +%s)
for v in WAIT_S N ITERS E GEN_B POLL_S TMAX; do
  [[ ${!v} =~ ^[0-9]+$ ]] || { echo "gpu_r50k: $v=${!v}: must be a whole number"; exit 2; }
done
[[ $EDGES =~ ^[0-9]+(,[0-9]+)*$ ]] || { echo "gpu_r50k: EDGES=$EDGES: must be comma-separated whole numbers"; exit 2; }
TBUCKETS=$(( $(tr -cd , <<< "$EDGES" | wc -c) + 1 ))
mkdir -p "$W" "$out" "$R"

alive() { [ -f "$P/pid" ] && kill -0 "$(cat "$P/pid")" 2>/dev/null; }

pack() {  # what exists now -> OUT (r50k.tgz, autotune_<gpu>.tgz)
  cp "$P/log" "$R/pipeline.log" 2>/dev/null
  tar czf "$out/r50k.tgz" --exclude=datasets -C "$(dirname "$R")" "$(basename "$R")"
  if [ -d "$P/jaxcache/xla_gpu_per_fusion_autotune_cache_dir" ]; then
    tar czf "$out/autotune_${VLN_GPU:-gpu}.tgz" -C "$P/jaxcache" xla_gpu_per_fusion_autotune_cache_dir
  fi
}

start() {  # snapshot the tree, the wheels and the cache; start the chain in its own session
  [ -f "$P/log" ] && mv "$P/log" "$W/pipeline.prev.log"
  rm -rf "$P" && mkdir -p "$P/src" "$P/jaxcache"
  tar cf - -C "$root" --exclude=./.whl --exclude=./.git --exclude=./.venv . | tar xf - -C "$P/src" || return 1
  local pypath=$P/src
  if [ -d "$SITE" ]; then cp -a "$SITE" "$P/site" && pypath=$P/site:$P/src; fi
  [ -d "$CACHE" ] && cp -a "$CACHE/." "$P/jaxcache/"
  if [ "$E" = 1000 ] && [ ! -e "$W/.done_gen_unseen" ]; then
    tar xzf "$root/data/repro/r869/unseen_1000.tgz" -C "$W" && touch "$W/.done_gen_unseen" || return 1
  fi
  local chain="bash tools/gpu_r50k_chain.sh '$R' '$N' '$ITERS'"
  [ -n "${R50K_PIPELINE:-}" ] && chain=$R50K_PIPELINE
  PYTHONPATH=$pypath JAX_COMPILATION_CACHE_DIR=$P/jaxcache E=$E GEN_B=$GEN_B \
    GEN_ARGS="--chunk $((2 * GEN_B)) ${GEN_ARGS:-}" TBUCKETS=$TBUCKETS AGENTS= WORK=$W RUN=$R \
    TRAIN_ARGS="--val-fraction 0.02 --val-every $ITERS --t-bucket-edges $EDGES --t-max $TMAX --frames rerender ${TRAIN_ARGS:-}" \
    P=$P CHAIN=$chain \
    setsid bash -c 'echo $$ > "$P/pid"; cd "$P/src" && (eval "$CHAIN"); echo $? > "$P/rc.tmp"; mv "$P/rc.tmp" "$P/rc"' \
    > "$P/log" 2>&1 < /dev/null &
  for _ in $(seq 50); do [ -s "$P/pid" ] && return 0; sleep 0.1; done
  echo "gpu_r50k: the pipeline did not start (no pid in $P)"; return 1
}

echo "gpu_r50k: N=$N ITERS=$ITERS GEN_B=$GEN_B (card ${VLN_GPU:-unknown}) WAIT_S=$WAIT_S WORK=$W RUN=$R"
# the device machine ends a call's leftover processes unless they started a new session, and
# ends every process of the user when that user is not root (its README, "A fresh machine")
[ "$(id -u)" = 0 ] || echo "gpu_r50k: warning: running as $(id -un), not root: the pipeline may not outlive this call"
if [ -f "$P/rc" ]; then
  echo "gpu_r50k: the pipeline finished in an earlier call (rc=$(cat "$P/rc"))"
elif alive; then
  echo "gpu_r50k: the pipeline is running (pid $(cat "$P/pid")): watching it"
else
  [ -d "$P" ] && echo "gpu_r50k: the pipeline in $P stopped without an exit status: starting it again (finished steps are skipped)"
  start || exit 1
  echo "gpu_r50k: pipeline started (pid $(cat "$P/pid")), log $P/log"
fi

last=""  # the newest step log's last line, printed when it changes (at most one per POLL_S)
while [ ! -f "$P/rc" ] && alive && [ $(( $(date +%s) - t0 )) -lt "$WAIT_S" ]; do
  sleep "$POLL_S"
  f=$(ls -t "$R"/*.log 2>/dev/null | head -1)
  line=$( [ -n "$f" ] && tail -1 "$f" | cut -c1-200)
  [ -n "$line" ] && [ "$line" != "$last" ] && echo "[$(( $(date +%s) - t0 )) s] $(basename "$f"): $line"
  last=$line
done
[ -f "$P/rc" ] || alive || sleep 1  # the status file may land just after the process ends
echo "--- pipeline log (tail) ---"
tail -25 "$P/log"
pack
if [ -f "$P/rc" ]; then
  rc=$(cat "$P/rc")
  echo "gpu_r50k: finished rc=$rc; OUT/r50k.tgz holds the run folder"
  exit "$rc"
elif alive; then
  echo "gpu_r50k: still running after $(( $(date +%s) - t0 )) s: call again at once (the machine goes back after 30 s idle)"
  exit 0
fi
echo "gpu_r50k: the pipeline stopped without an exit status (killed?); a new call starts it again"
exit 1
