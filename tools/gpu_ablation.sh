#!/usr/bin/env bash
# Issue 7's table on the GPU machine (after `source tools/gpu_env.sh`), R2R task, with the
# committed r869 datasets (data/repro/r869/*.tgz) as its train / eval sets and the teacher-forced
# rows trained elsewhere (the CPU) taken through `--adopt` (NOTES.md, session 32):
#   bash tools/gpu_ablation.sh OUT ROWS [TIMEOUT_S]
# e.g. ROWS=baseline,short_long,topological (evaluation only), then dagger / combined (DAgger +
# evaluation) in later calls. env: ADOPT [abl_rows/adopt.json if it exists] (carry [".whl", "abl_rows"];
# "" trains every row here), WORK [/tmp/abl/work], RUN [/tmp/abl/out] (the ablation's --out),
# EVAL_EPISODES [1000], EVAL_BATCH [1024], DRY [""; "1": print the steps only], RESUME [see
# below], EXTRA [more ablation flags, word-split, e.g. "--dagger-rollout-batch 256
# --dagger-train-steps 24"], TASKS [r2r;
# "long_horizon" or "r2r,long_horizon": the long-horizon sets are generated here (seeds 0 / 1, as
# the r2r ones were) and come back as OUT/lh_data.tgz, to commit as $LH_SETS/<set>.tgz], LH_SETS
# [data/repro/lh869g: the sets drawn with task.goal_gap = 3 m, session 46; data/repro/lh869, the
# sets of sessions 35-45 drawn without it, is in git at e5d5409].
# The table, eval reports, step markers and logs stay in RUN (a later call on the warm machine
# resumes there) and are tarred to OUT/abl.tgz after the timeout, so a cut run still returns what
# it finished ($OUT returns only a few files; the tarball is one).
# A step still running at TIMEOUT_S gets SIGTERM (training and DAgger checkpoint and stop; an
# evaluation cannot stop inside its compiled rollout), and SIGKILL KILL_S [60] s later, so the
# tarball is always written: keep TIMEOUT_S + KILL_S + ~40 s (install, tar) under the call's
# limit (TIMEOUT_S <= 500 in a 600-s call). Session 34 lost a call's results to a plain `timeout`
# waiting on an evaluation; in session 35 a DAgger step stopping on SIGTERM (finish the phase,
# ~25 s, then write a checkpoint with its 2.5 GiB buffer) was killed at KILL_S = 20 before its
# checkpoint landed, so KILL_S is 60 and the ablation checkpoints DAgger every 3 iterations.
# The long-horizon sets, once committed as $LH_SETS/train_869.tgz and eval_1000.tgz, are unpacked
# into WORK (their gen steps then find them complete).
# The carry is capped at 64 MiB: move .whl/mujoco_studio-*.whl and .whl/pyopengl-*.whl aside for
# the call (nothing run here imports them; NOTES.md, session 33) and carry at most two abl_rows
# rows (4.3 MB each; tracked files 39.3 MB + wheels 18.9 MB in session 36).
# PIPELINE=1: the ablation instead runs as one tools/gpu_pipeline.sh pipeline (WORK/pipeline)
# that goes on between calls on the warm machine, no step stopped at a call boundary; each call
# watches it for TIMEOUT_S seconds (540 by default: room for the install and the tarball in a
# 600-s call), then packs as below. Call again at once while it says "still running".
set -u
OUT=${1:?usage: gpu_ablation.sh OUT ROWS [TIMEOUT_S]}
ROWS=${2:?usage: gpu_ablation.sh OUT ROWS [TIMEOUT_S]}
TIMEOUT_S=${3:-540}
# ADOPT unset: abl_rows/adopt.json when it is here; a fresh checkout has no abl_rows (ignored by
# git; session 38's checkout lost it), and then every row trains on this machine
if [ -z "${ADOPT+x}" ]; then
  ADOPT=abl_rows/adopt.json
  [ -f "$ADOPT" ] || { echo "no $ADOPT here: nothing adopted, every teacher-forced row trains here"; ADOPT=; }
fi
WORK=${WORK:-/tmp/abl/work}
RUN=${RUN:-/tmp/abl/out}
mkdir -p "$WORK" "$OUT" "$RUN"
# RESUME=DIR (carried, e.g. abl_rows/resume): an earlier call's tarball unpacked, whose machine was
# lost: DIR/<RUN's name> (its RUN, "out" for the default, "lh" for RUN=/tmp/abl/lh: step markers,
# logs) goes into RUN and DIR/<name>.dagger (its dagger_copy:
# params-only checkpoints/best, enough for the eval step, not to resume DAgger) into WORK, so a
# finished DAgger step is not run again on a fresh machine (session 36: the machine was taken back
# between the combined row's DAgger call and its evaluation call)
if [ -n "${RESUME:-}" ]; then
  prev=$RESUME/$(basename "$RUN")  # the tarball holds RUN under its own name
  [ -d "$prev/steps" ] || { echo "RESUME=$RESUME: no $prev/steps (an unpacked abl.tgz of a call with this RUN)"; exit 2; }
  cp -rn "$prev/." "$RUN/"
  for d in "$RESUME"/*.dagger; do [ -d "$d" ] && [ ! -e "$WORK/$(basename "$d")" ] && cp -r "$d" "$WORK/"; done
fi
TASKS=${TASKS:-r2r}
# the committed sets are tarballs (data/repro/<r869|lh869>/<set>.tgz holding <set>/; compressed,
# as the carry's 64 MiB cap counts the tree's bytes), unpacked into WORK under the ablation's
# names: r869 train_869 -> r2r_train, unseen_1000 -> r2r_eval; lh869 train_869 ->
# long_horizon_train, eval_1000 -> long_horizon_eval (a set not committed is generated here)
unpack_set() {  # unpack_set DIR SET DEST
  [ -d "$WORK/$3" ] || [ ! -f "$1/$2.tgz" ] && return 0
  rm -rf "$WORK/.unpack" && mkdir -p "$WORK/.unpack" && tar xzf "$1/$2.tgz" -C "$WORK/.unpack" \
    && mv "$WORK/.unpack/$2" "$WORK/$3" && rm -rf "$WORK/.unpack"
}
case ",$TASKS," in *,r2r,*)
  unpack_set data/repro/r869 train_869 r2r_train
  unpack_set data/repro/r869 unseen_1000 r2r_eval ;;
esac
LH_SETS=${LH_SETS:-data/repro/lh869g}
case ",$TASKS," in *,long_horizon,*)
  unpack_set "$LH_SETS" train_869 long_horizon_train
  unpack_set "$LH_SETS" eval_1000 long_horizon_eval ;;
esac
abl=(python -m experiments.ablation --out "$RUN" --work "$WORK" --tasks "$TASKS"
  --rows "$ROWS" --preset small --world paper --train-episodes 869
  --eval-episodes "${EVAL_EPISODES:-1000}" --train-houses 64 --eval-houses 16
  --eval-batch "${EVAL_BATCH:-1024}" --matmul-precision tensorfloat32 --t-buckets 3
  ${ADOPT:+--adopt "$ADOPT"} ${DRY:+--dry-run} ${EXTRA:-})
if [ -n "${PIPELINE:-}" ]; then  # the ablation runs on between calls; TIMEOUT_S is the watch
  bash tools/gpu_pipeline.sh "$WORK/pipeline" "$TIMEOUT_S" \
    "$(printf '%q ' "${abl[@]}") >> $(printf '%q' "$RUN/ablation.log") 2>&1" "$RUN/logs"
  echo "ablation pipeline rc=$?"
else
  timeout -k "${KILL_S:-60}" "$TIMEOUT_S" "${abl[@]}" > "$RUN/ablation.log" 2>&1
  echo "ablation rc=$?"
fi
# DAgger runs live in WORK, and their checkpoints hold the 2.5 GiB buffer: their logs and a
# params-only copy of the newest checkpoint as checkpoints/best (manifest, params, config: enough
# for `evaluate --checkpoint dagger_copy/<run>`, not to resume; checkpoint.verify(opt_state=False);
# FROM names the step folder) come back too, under dagger_copy/<run>/
copy_run() {  # copy_run RUN_DIR DEST [CKPT_DIR]: the run's logs, and CKPT_DIR as a params-only DEST/checkpoints/best
  mkdir -p "$2"
  cp "$1"/{log.jsonl,config.json,loss.png,actions.png,confusion.json,vocab.txt} "$2/" 2>/dev/null
  [ -n "${3:-}" ] || return 0
  mkdir -p "$2/checkpoints/best" && cp "$3"/{manifest.json,params.safetensors,config.json} "$2/checkpoints/best/"
}
DAG=$RUN/../dagger_copy
rm -rf "$DAG"
for d in "$WORK"/*.dagger; do
  [ -d "$d" ] || continue
  c=$(ls -d "$d"/checkpoints/ckpt_[0-9]* 2>/dev/null | sort | tail -1)
  copy_run "$d" "$DAG/$(basename "$d")" "$c"
  [ -n "$c" ] && echo "$(basename "$c")" > "$DAG/$(basename "$d")/checkpoints/best/FROM"
done
# Teacher-forced runs trained here (finished, not adopted) come back the same way, as
# tf_copy/<task>.<row>.tf/ (logs, config, vocab, params-only checkpoints/best): a later session
# puts them in abl_rows and adopts them (adopt.json "seconds": the step marker's, "where": this
# GPU), so a run trained in one session's call is not trained again in the next.
TFC=$RUN/../tf_copy
rm -rf "$TFC"
for m in "$RUN"/steps/*.train.json; do
  [ -f "$m" ] && ! grep -q '"adopted"' "$m" || continue
  n=$(basename "$m" .train.json); d=$WORK/$n.tf
  [ -f "$d/checkpoints/best/params.safetensors" ] || continue
  copy_run "$d" "$TFC/$n.tf" "$d/checkpoints/best" && cp "$m" "$TFC/$n.tf/step_marker.json"
done
tar czf "$OUT/abl.tgz" -C "$(dirname "$RUN")" "$(basename "$RUN")" \
  $( [ -d "$DAG" ] && echo "-C $(dirname "$DAG") $(basename "$DAG")") \
  $( [ -d "$TFC" ] && echo "-C $(dirname "$TFC") $(basename "$TFC")")
# the generated long-horizon sets not committed yet (train_869 / eval_1000 in $LH_SETS)
LH=$( [ -f "$LH_SETS/train_869.tgz" ] || echo long_horizon_train; [ -f "$LH_SETS/eval_1000.tgz" ] || echo long_horizon_eval)
[ -n "$LH" ] && LH=$(cd "$WORK" && for d in $LH; do [ -d "$d" ] && [ ! -L "$d" ] && echo "$d"; done)  # (linked: SETS of gpu_ablation_rows.sh)
[ -n "$LH" ] && tar czf "$OUT/lh_data.tgz" -C "$WORK" $LH && ls -la "$OUT/lh_data.tgz"
tail -30 "$RUN/ablation.log"
