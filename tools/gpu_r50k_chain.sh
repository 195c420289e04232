#!/usr/bin/env bash
# The chain tools/gpu_r50k.sh starts as its pipeline (from its snapshot of the tree; every
# variable below comes from there): generate the N training episodes while compiling the
# training programs ahead, then train, validate and evaluate (tools/gpu_reproduce.sh).
#   bash tools/gpu_r50k_chain.sh RUN N ITERS
# Compile-ahead (WARM=1): while the GPU generates (it needs ~5 GiB at B = 4096), the host's idle
# cores compile each length bucket's train step and the validation step on the committed 869
# set (the same 64 houses, seed 0) with the run's own flags (`train_navigator --compile-only`,
# into the pipeline's persistent compilation cache). The run then loads them: the steps hold no
# dataset statistic, and the fixed edges / --t-max (TRAIN_ARGS) fix every shape
# (tests/train/test_compile_only.py). Session 39 spent 363 s compiling the three buckets at
# the start of training. The two processes split the card: GEN_MEM_FRACTION [0.30] and
# WARM_MEM_FRACTION [0.55]; training and evaluation start after both ended, with the card to
# themselves. A failed or stopped compile-ahead only costs its time (the run compiles as before).
# The compile-ahead is gpu_reproduce.sh's warm step, which runs the train step's own command
# line with --compile-only. env: WARM [1], WARM_DATA [data/repro/r869/train_869.tgz: a dataset
# folder or a .tgz of one], WARM_TIMEOUT_S [900]; the rest as gpu_reproduce.sh (NAV, BS,
# TBUCKETS, TRAIN_PRECISION, TRAIN_ARGS, WORK, ...).
run=${1:?usage: gpu_r50k_chain.sh RUN N ITERS} n=${2:?N} iters=${3:?ITERS}
W=${WORK:?WORK}
WARM=${WARM:-1} WARM_DATA=${WARM_DATA:-data/repro/r869/train_869.tgz} WARM_TIMEOUT_S=${WARM_TIMEOUT_S:-900}
mkdir -p "$run"

warm_pid=""
if [ "$WARM" = 1 ] && [ ! -e "$W/.done_gen_train" ]; then  # nothing to overlap once generated
  data=$WARM_DATA
  if [[ $WARM_DATA == *.tgz ]]; then  # the committed set: one dataset folder in the tarball
    mkdir -p "$W/warm_data"
    tar xzf "$WARM_DATA" -C "$W/warm_data" && data=$(dirname "$(ls -d "$W"/warm_data/*/manifest.json | head -1)") \
      || data=""
  fi
  if [ -n "$data" ] && [ -f "$data/manifest.json" ]; then
    echo "compile-ahead: $data (log $run/warm.log)"
    # DEADLINE_S: gpu_reproduce.sh's own timeout, which signals the python process itself
    WARM_DATA=$data WARM_MEM_FRACTION=${WARM_MEM_FRACTION:-0.55} STEPS=warm DEADLINE_S=$WARM_TIMEOUT_S \
      bash tools/gpu_reproduce.sh "$run" "$n" "$iters" &
    warm_pid=$!
  else
    echo "compile-ahead: skipped, no dataset at WARM_DATA=$WARM_DATA"
  fi
fi
t0=$(date +%s)
GEN_MEM_FRACTION=${GEN_MEM_FRACTION:-0.30} STEPS=gen bash tools/gpu_reproduce.sh "$run" "$n" "$iters"
rc=$?
if [ -n "$warm_pid" ]; then
  # no training follows a failed generation: stop the compile-ahead (its python, by its flags)
  [ $rc -eq 0 ] || pkill -TERM -f -- "--out $W/warm_run --compile-only"
  wait "$warm_pid"
  echo "compile-ahead rc=$? (waited $(( $(date +%s) - t0 )) s from the generation's start): $(tail -1 "$run/warm.log")"
fi
[ $rc -eq 0 ] || exit $rc
STEPS="train eval" bash tools/gpu_reproduce.sh "$run" "$n" "$iters"
# gpu_reproduce.sh's status is its last line's: the markers say whether training and the
# navigator's evaluation finished
for m in train eval_navigator; do
  [ -e "$W/.done_$m" ] || { echo "gpu_r50k_chain: $m did not finish (no $W/.done_$m)"; exit 1; }
done
