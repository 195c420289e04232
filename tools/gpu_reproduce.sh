#!/usr/bin/env bash
# Issue 6, "reproduce the source work's experiment at scale": one training-set size per call.
# Generates N expert episodes (training houses, --seed 0) and E evaluation episodes in unseen
# houses (--seed 1: house seeds never overlap), trains the navigator by teacher forcing, then
# evaluates it and the oracle / forward / random baselines closed loop on the same unseen
# episodes. Usage on the device machine (see NOTES.md, "GPU runs"):
#   source tools/gpu_env.sh <commit> && bash tools/gpu_reproduce.sh "$OUT" [N] [ITERATIONS]
# Environment (defaults in brackets): E [1000] evaluation episodes, BS [16] training batch,
# NAV [paper] navigator preset, WORLD [paper] world preset (houses, 224x224 camera), GEN_B
# [1024] generation batch, EVAL_B [1024] evaluation batch (1000 episodes in one batch: 0.30 s per decision on an H100 vs 0.17 s at 256, so 2x faster per episode), TRAIN_HOUSES [64], EVAL_HOUSES [16],
# TRAIN_PRECISION [tensorfloat32] train_navigator --matmul-precision (gpu_env.sh makes the process
# default "highest" for the physics; at highest the 869 run trained at 14.5 episodes/s on an H100,
# 1.1 s per BS=16 x T=148 step, session 24; the tf32 benchmark step suggests ~1.7x that),
# EVAL_PRECISION [TRAIN_PRECISION] evaluate --matmul-precision for the navigator (its forward in
# the closed-loop rollout only; physics and rendering stay float32),
# TBUCKETS [1] length buckets for training (train_navigator --t-buckets; 3 pads 869 episodes
# to 70 steps on average instead of 157, but compiles the step 3 times: worth it for long runs),
# AGENTS [oracle forward random] (AGENTS= : the navigator alone), GEN_ARGS [] config overrides for both datasets (e.g.
# "task.min_distance=1.0 task.max_distance=2.5" for a quick CPU check), TRAIN_ARGS [] more
# train_navigator flags (e.g. "--lr 1e-4"; for a variant use its own WORK copy and OUT, since the
# run folder and the .done markers live there), WORK [/tmp/repro] where the shards go (not sent back: frames
# are re-rendered from them). Logs, stats, the training run's plots / config and every
# evaluation report go under OUT; a summary of the headline numbers is printed at the end.
# GEN_MEM_FRACTION [XLA_PYTHON_CLIENT_MEM_FRACTION] the generation's share of the card (lower
# it when another process shares the card, as gpu_r50k.sh's compile-ahead does).
# DEADLINE_S []: seconds this script may run (e.g. 540 in a 600 s call). Each part then runs
# under `timeout --preserve-status`: SIGTERM a grace before the part's share ends, SIGKILL at
# its end (137), 20 s kept for packing. Training's grace is GRACE_S [120] (it checkpoints the
# step in flight and exits 143; a rerun resumes there); generation's and evaluation's is
# EVAL_GRACE_S [10]: a stopped evaluation starts over when rerun (session 26 lost a call to a
# 120 s grace that stopped the navigator's evaluation 160 s into a 279 s share; it needed 133 s).
# The generated shards (a few MB: poses and labels, frames are re-rendered) are copied to
# OUT/datasets with their .done markers, so a later call can carry them and skip generation:
# WORK=<carried copy> STEPS="train eval".
# STEPS=warm (not in the default): `train_navigator --compile-only` with the train step's own
# flags on WARM_DATA (XLA_PYTHON_CLIENT_MEM_FRACTION: WARM_MEM_FRACTION), so a train step that
# follows loads its programs from the persistent cache (gpu_r50k_chain.sh runs it beside gen).
# STEPS [gen train eval]: the parts to run; a part that finished (a .done marker in WORK) is
# skipped, so on a warm machine (WORK survives between calls) a second call goes on where the
# first stopped: e.g. STEPS="gen train" then STEPS=eval. Only 8 files come back from $OUT, so
# point OUT outside it and pack it (the whole run: generation 184 s, evaluation ~110 s per agent
# at 1000 episodes on an H100, session 20):
#   timeout 540 bash tools/gpu_reproduce.sh /tmp/r869 869; tar czf $OUT/r869.tgz -C /tmp r869
out=${1:?usage: gpu_reproduce.sh OUT [N] [ITERATIONS]}
n=${2:-869}
iters=${3:-300}
E=${E:-1000} BS=${BS:-16} NAV=${NAV:-paper} WORLD=${WORLD:-paper} GEN_B=${GEN_B:-1024}
EVAL_B=${EVAL_B:-1024} TRAIN_HOUSES=${TRAIN_HOUSES:-64} EVAL_HOUSES=${EVAL_HOUSES:-16}
AGENTS=${AGENTS-oracle forward random} WORK=${WORK:-/tmp/repro} STEPS=${STEPS:-gen train eval}
TBUCKETS=${TBUCKETS:-1} TRAIN_PRECISION=${TRAIN_PRECISION:-tensorfloat32}
EVAL_PRECISION=${EVAL_PRECISION:-$TRAIN_PRECISION}
# JAX's default pool is 75% of the card (60 GB of an H100). The paper train step at BS=16 and
# T=148 (padding to the longest episode) sends B*T=2368 frames through ResNet-18 at once: B=32 x
# T=64 (2048 frames) peaked at 58.9 GiB, so expect ~68 GiB. Each part runs alone: give it 94%.
export XLA_PYTHON_CLIENT_MEM_FRACTION=${XLA_PYTHON_CLIENT_MEM_FRACTION:-0.94}
mkdir -p "$out" "$WORK"
t_script=$(date +%s) GRACE_S=${GRACE_S:-120} EVAL_GRACE_S=${EVAL_GRACE_S:-10}
for v in DEADLINE_S GRACE_S EVAL_GRACE_S; do
  if [ -n "${!v:-}" ] && ! [[ ${!v} =~ ^[0-9]+$ ]]; then echo "$v=${!v}: must be whole seconds"; exit 2; fi
done
train=$WORK/train_$n unseen=$WORK/unseen_$E run=$WORK/nav_${NAV}_$n

wants() { [[ " $STEPS " == *" $1 "* ]]; }  # wants PART: is PART in STEPS

step() {  # step NAME CMD...: run CMD with its log in OUT/NAME.log; print rc, seconds, log tail
  local name=$1 t0 grace=$EVAL_GRACE_S
  shift
  [ "$name" = train ] && grace=$GRACE_S
  if [ -e "$WORK/.done_$name" ]; then echo "$name: done in an earlier call"; return 0; fi
  t0=$(date +%s)
  local limit=()
  if [ -n "${DEADLINE_S:-}" ]; then  # this part's share: what is left, less 20 s for packing
    local left=$(( t_script + DEADLINE_S - t0 - 20 ))
    if [ $left -lt $(( grace + 30 )) ]; then echo "$name: skipped, ${left} s left of DEADLINE_S=$DEADLINE_S"; return 1; fi
    limit=(timeout --preserve-status -s TERM -k "$grace" $(( left - grace )))
  fi
  "${limit[@]}" "$@" > "$out/$name.log" 2>&1
  local rc=$?
  local why=""
  [ $rc -eq 143 ] && why=" (stopped by SIGTERM; a rerun resumes)"
  [ $rc -eq 143 ] && [[ $name == eval_* ]] && why=" (stopped by SIGTERM; a rerun starts it over)"
  [ $rc -eq 137 ] && why=" (killed)"
  echo "$name rc=$rc$why $(( $(date +%s) - t0 )) s"
  tail -3 "$out/$name.log"
  [ $rc -eq 0 ] && touch "$WORK/.done_$name"
  return $rc
}

gen() {  # gen NAME EPISODES DIR SEED HOUSES
  step "$1" env XLA_PYTHON_CLIENT_MEM_FRACTION="${GEN_MEM_FRACTION:-$XLA_PYTHON_CLIENT_MEM_FRACTION}" \
    python -m experiments.generate_dataset --episodes "$2" --out "$3" --seed "$4" \
    --houses "$5" --batch "$GEN_B" --preset "$WORLD" --no-progress $GEN_ARGS || return 1
  mkdir -p "$out/$1" "$out/datasets"
  cp "$3"/stats.json "$3"/config.json "$3"/manifest.json "$out/$1/" 2>/dev/null
  cp -r "$3" "$WORK/.done_$1" "$out/datasets/"  # for WORK=<carried copy> in a later call
  return 0
}

if wants gen; then
  gen gen_train "$n" "$train" 0 "$TRAIN_HOUSES" || exit 1
  gen gen_unseen "$E" "$unseen" 1 "$EVAL_HOUSES" || exit 1
fi
# the training command less --data / --out: the train step's, and the warm step's (which must
# compile the very programs the train step then loads from the cache)
train_cmd=(python -m experiments.train_navigator --preset "$NAV" --iterations "$iters" --batch-size "$BS"
  --t-buckets "$TBUCKETS" --matmul-precision "$TRAIN_PRECISION" --no-progress $TRAIN_ARGS)
if wants warm; then  # WARM_DATA: another dataset of the same shapes (gpu_r50k_chain.sh)
  step warm env XLA_PYTHON_CLIENT_MEM_FRACTION="${WARM_MEM_FRACTION:-$XLA_PYTHON_CLIENT_MEM_FRACTION}" \
    "${train_cmd[@]}" --data "${WARM_DATA:?STEPS=warm needs WARM_DATA}" --out "$WORK/warm_run" --compile-only
fi
if wants train; then
  step train "${train_cmd[@]}" --data "$train" --out "$run"
  mkdir -p "$out/train"
  for f in log.jsonl loss.png actions.png confusion.json config.json; do
    cp "$run/$f" "$out/train/" 2>/dev/null
  done
fi
wants eval || exit 0
if [ -e "$WORK/.done_train" ]; then  # a stopped run's checkpoint is not the trained navigator
  step eval_navigator python -m experiments.evaluate --checkpoint "$run" --data "$unseen" --split unseen \
    --episodes "$E" --batch "$EVAL_B" --out "$out/eval_navigator" --videos 1 --maps 2 \
    --matmul-precision "$EVAL_PRECISION" --no-progress
fi
for a in $AGENTS; do
  step "eval_$a" python -m experiments.evaluate --agent "$a" --data "$unseen" --split unseen \
    --episodes "$E" --batch "$EVAL_B" --out "$out/eval_$a" --videos 0 --maps 1 --no-progress
done
python tools/repro_table.py "$out"  # table.md / table.json in OUT (issue 6's table)
log=$out/train/log.jsonl
[ -f "$log" ] && echo "last validation: $(grep '"val' "$log" | tail -1)"
