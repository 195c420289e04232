#!/usr/bin/env bash
# Issue 6's ">= 50,000 episodes" row of the reproduction table, on one GPU machine kept warm for
# a whole session (NOTES.md, sessions 36-37). Each call, on the same machine:
#   source tools/gpu_env.sh <commit> || exit 1; bash tools/gpu_r50k.sh "$OUT" [DEADLINE_S]
# goes on where the call before stopped (gpu_reproduce.sh's .done markers and resumable steps in
# WORK, which survives between calls on a warm machine only: a fresh machine starts over, since
# the 50k shards, ~240 MB, cannot travel). Same 64 training houses (seed 0) as the 869 row and the
# committed 1000-episode unseen set (data/repro/r869/unseen_1000.tgz), so the episode count is the
# only change. Generation batch by card: 4096 on an H200 (297k episodes/hour measured, session
# 37), 2048 elsewhere (237k/hour on an H100, session 36), two attempts per slot (--chunk 2B).
# Training holds out 2% (1000 episodes) for validation, validates every 200 iterations, and uses 3
# length buckets. The navigator alone is evaluated (AGENTS=): the baselines on this unseen set
# are in the 869 row's table. OUT/r50k.tgz holds the run folder without the shards.
# env (defaults in brackets): N [50000], ITERS [400], GEN_B [by card], WORK [/tmp/r50k_work],
# RUN [/tmp/r50k], E [1000] (the committed set is unpacked only for 1000), GRACE_S [90]; NAV /
# WORLD / BS / EVAL_HOUSES etc. pass through to gpu_reproduce.sh (a small CPU check of the chain).
out=${1:?usage: gpu_r50k.sh OUT [DEADLINE_S]}
deadline=${2:-560}
N=${N:-50000} ITERS=${ITERS:-400} E=${E:-1000}
W=${WORK:-/tmp/r50k_work} R=${RUN:-/tmp/r50k}
case "${VLN_GPU:-}" in *H200*) b=4096 ;; *) b=2048 ;; esac
GEN_B=${GEN_B:-$b}
mkdir -p "$W" "$out"
if [ "$E" = 1000 ] && [ ! -d "$W/unseen_1000" ]; then
  tar xzf data/repro/r869/unseen_1000.tgz -C "$W" && touch "$W/.done_gen_unseen" || exit 1
fi
echo "gpu_r50k: N=$N ITERS=$ITERS GEN_B=$GEN_B (card ${VLN_GPU:-unknown}) DEADLINE_S=$deadline WORK=$W"
E=$E GEN_B=$GEN_B GEN_ARGS="--chunk $((2 * GEN_B)) ${GEN_ARGS:-}" TBUCKETS=3 AGENTS= WORK=$W \
  DEADLINE_S=$deadline GRACE_S=${GRACE_S:-90} \
  TRAIN_ARGS="--val-fraction 0.02 --val-every 200 ${TRAIN_ARGS:-}" \
  bash tools/gpu_reproduce.sh "$R" "$N" "$ITERS"
rc=$?
tar czf "$out/r50k.tgz" --exclude=datasets -C "$(dirname "$R")" "$(basename "$R")"
ls "$W"
exit $rc
