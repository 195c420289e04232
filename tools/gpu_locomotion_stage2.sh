#!/usr/bin/env bash
# Issue 3's locomotion run on the GPU machine (after `source tools/gpu_env.sh`): train (a second
# stage from a saved train state, or from scratch), pick the best eval snapshot by
# bench.turn_probe, then that snapshot's quality rows:
#   bash tools/gpu_locomotion_stage2.sh OUT
# env (defaults in brackets): STATE [bench/results/raw/session27/locomotion_scratch/stage1/
# train_state.npz; "none": from scratch], STEPS [25000000], EVALS [5], TRAIN_S [290] (timeout of
# the training), SYMMETRY [sagittal], NAV_WEIGHTS [1,2,2], TRAIN_ARGS [] (more train_locomotion
# flags), PROBE_ENVS [64], PROBE_S [6], Q_ENVS [1024], Q_SECONDS [20], Q_HOUSES [8], Q_S [190]
# (timeout of the quality rows), CONDITIONS [flat,randomized,furnished], RUN [/tmp/stage2],
# PHASE [all]: "train" stops after the training, "pick" runs only the probe and the quality rows
# of an earlier "train" call's RUN (the GPU machine keeps /tmp while warm), so a from-scratch run
# whose training and quality rows do not fit one 600 s call takes two calls sent back to back.
# Writes under OUT: train.log (with /usr/bin/time's wall clock), log.jsonl, reward.png,
# policy.config.json, train_state.npz, snapshots/, probe.log / probe.json, best_policy.npz,
# quality.log and the quality JSON.
# PIPELINE=1: the whole run (PHASE as set) goes on between calls as one tools/gpu_pipeline.sh
# pipeline on the warm machine (WORK [/tmp/loco_work]/pipeline), writing under WORK/out; each call
# watches it for WAIT_S [540] seconds and copies what WORK/out holds so far to OUT. So a training
# longer than one call (issue 3's from-scratch run may take its whole 15 min) is not cut at a
# call boundary. Call again at once while it says "still running". The knobs above that are set
# go into the chain's command line, which names the run (gpu_pipeline.sh: another one starts
# anew only after it finished). Test: tests/test_gpu_locomotion_script.py.
set -u
OUT=${1:?usage: gpu_locomotion_stage2.sh OUT}
STATE=${STATE:-bench/results/raw/session27/locomotion_scratch/stage1/train_state.npz}
RUN=${RUN:-/tmp/stage2}
PHASE=${PHASE:-all}
case "$PHASE" in all|train|pick) ;; *) echo "PHASE=$PHASE: must be all, train or pick"; exit 2;; esac
mkdir -p "$OUT"
if [ -n "${PIPELINE:-}" ]; then
  WORK=${WORK:-/tmp/loco_work}
  mkdir -p "$WORK/out"
  knobs=()
  for v in STATE STEPS EVALS TRAIN_S SYMMETRY NAV_WEIGHTS TRAIN_ARGS PROBE_ENVS PROBE_S Q_ENVS \
           Q_SECONDS Q_HOUSES Q_S CONDITIONS RUN PHASE; do
    [ -n "${!v+x}" ] && knobs+=("$v=${!v}")
  done
  o=$(printf '%q' "$WORK/out")  # emptied when the chain starts: no file of an earlier run in it
  chain="rm -rf $o && mkdir -p $o && env $(printf '%q ' "${knobs[@]}")PIPELINE= bash"
  chain+=" tools/gpu_locomotion_stage2.sh $o > $o/stage2.log 2>&1"
  bash tools/gpu_pipeline.sh "$WORK/pipeline" "${WAIT_S:-540}" "$chain" "$WORK/out"
  rc=$?
  cp -r "$WORK/out/." "$OUT/"
  echo "locomotion pipeline rc=$rc"
  tail -12 "$WORK/out/stage2.log" 2>/dev/null
  exit "$rc"
fi
if [ "$PHASE" != pick ]; then
  RESUME=()
  if [ "$STATE" != none ]; then
    [ -f "$STATE" ] || { echo "no train state at $STATE (STATE=none trains from scratch)"; exit 2; }
    RESUME=(--resume-from "$STATE")
  fi
  rm -rf "$RUN/snapshots"  # the pick below chooses among this training's snapshots only
  TIME=""
  command -v /usr/bin/time >/dev/null && TIME="/usr/bin/time -v"
  # shellcheck disable=SC2086
  $TIME timeout "${TRAIN_S:-290}" python -m experiments.train_locomotion --out "$RUN" --preset paper \
    --no-progress "${RESUME[@]}" --ppo.num_timesteps "${STEPS:-25000000}" \
    --ppo.num_evals "${EVALS:-5}" --ppo.policy_symmetry "${SYMMETRY:-sagittal}" \
    --env.command.nav_weights "${NAV_WEIGHTS:-1,2,2}" ${TRAIN_ARGS:-} > "$OUT/train.log" 2>&1
  echo "train rc $?"
  grep -E "^(policy|last eval):|Elapsed" "$OUT/train.log" | cut -c1-300
  for f in log.jsonl reward.png policy.config.json train_state.npz; do
    [ -f "$RUN/$f" ] && cp "$RUN/$f" "$OUT/"
  done
  [ "$PHASE" = train ] && exit 0
fi
[ -d "$RUN/snapshots" ] || { echo "no snapshots in $RUN"; exit 3; }
cp -r "$RUN/snapshots" "$OUT/"
python -m bench.turn_probe "$RUN"/snapshots/*.npz --seconds "${PROBE_S:-6}" --envs "${PROBE_ENVS:-64}" \
  --json "$OUT/probe.json" > "$OUT/probe.log" 2>&1
echo "probe rc $?"
BEST=$(grep '^best: ' "$OUT/probe.log" | cut -d' ' -f2)
[ -n "$BEST" ] || BEST=$(ls "$RUN"/snapshots/*.npz | tail -1)  # one snapshot: no 'best' line
echo "best: $BEST"
grep -E "worst tracking|npz:" "$OUT/probe.log"
cp "$BEST" "$OUT/best_policy.npz"
timeout "${Q_S:-190}" python -m experiments.benchmark locomotion --part quality --policy "$BEST" \
  --envs "${Q_ENVS:-1024}" --seconds "${Q_SECONDS:-20}" --houses "${Q_HOUSES:-8}" \
  --conditions "${CONDITIONS:-flat,randomized,furnished}" --out "$OUT" > "$OUT/quality.log" 2>&1
echo "quality rc $?"
grep -A30 "== locomotion quality" "$OUT/quality.log" | cut -c1-140
