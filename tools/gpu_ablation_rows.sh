#!/usr/bin/env bash
# Several of issue 7's rows at once on one GPU machine (after `source tools/gpu_env.sh`):
#   bash tools/gpu_ablation_rows.sh OUT ROWS [TIMEOUT_S]
# e.g. TASKS=long_horizon bash tools/gpu_ablation_rows.sh $OUT topological,short_long,combined 520
# Each row of ROWS (comma-separated) runs as its own `tools/gpu_ablation.sh PIPELINE=1` pipeline,
# all at the same time on the one card: the small-preset navigator trains at batch 16 and DAgger
# rolls out 64 episodes, far from filling an H100 alone, so rows that would take one call each
# share the card's idle time. A row gets RUN=BASE/<row>/lh and WORK=BASE/<row>/work (BASE
# [/tmp/abl/rows]): its own datasets, step markers, pipeline, dagger_copy/ and tf_copy/ (a
# shared RUN/.. would let the rows' packing steps delete each other's copies), and its tarball
# comes back as OUT/<row>/abl.tgz (one file per row: the device returns at most 8 files per call,
# so at most 8 rows; the calls' own logs stay in BASE/<row>/call.log and their tails are printed).
# A later call with the same arguments watches the same pipelines (they go on between calls);
# a merged table comes from `python -m experiments.ablation --out X --table-only --merge
# <the unpacked lh folders>` on the development machine.
# Host memory: a long-horizon teacher-forced training holds its rendered frames, ~25 GiB of the
# machine's 128 GiB (session 42: "76,909 fed observations, 25.16 GiB held"); with four at once the
# kernel killed one (rc -9), so at most MAX_ROWS [3] rows start together.
# SETS=DIR (e.g. tools/gpu_lh_sets.sh's DIR): DIR/<set> (long_horizon_train, long_horizon_eval,
# r2r_train, r2r_eval, those it holds) is linked into every row's WORK that lacks it, so the rows
# share one copy of sets generated once (their gen steps find them complete; a linked set is not
# packed into the row's lh_data.tgz).
# env: BASE, MAX_ROWS, MEM_FRACTION [0.9 / the number of rows: XLA_PYTHON_CLIENT_MEM_FRACTION of each
# row's processes, so no one process preallocates the card], and everything gpu_ablation.sh reads
# (TASKS, EVAL_EPISODES, EVAL_BATCH, EXTRA, ADOPT, DRY, KILL_S) is passed through to every row,
# except RESUME=DIR: row <row> gets RESUME=DIR/<row> (unpack OUT/<row>/abl.tgz of an earlier
# call into DIR/<row>/), and a row without that folder resumes nothing.
set -u
OUT=${1:?usage: gpu_ablation_rows.sh OUT ROWS [TIMEOUT_S]}
ROWS=${2:?usage: gpu_ablation_rows.sh OUT ROWS [TIMEOUT_S]}
TIMEOUT_S=${3:-540}
BASE=$(realpath -m "${BASE:-/tmp/abl/rows}") OUT=$(realpath -m "$OUT")
[ -n "${RESUME:-}" ] && RESUME=$(realpath -m "$RESUME")
[ -n "${SETS:-}" ] && SETS=$(realpath -m "$SETS")
cd "$(dirname "$0")/.." || exit 2  # gpu_ablation.sh reads data/repro/ and tools/ from the tree's root
IFS=, read -ra rows <<< "$ROWS"
n=${#rows[@]}
MAX_ROWS=${MAX_ROWS:-3}
[[ $MAX_ROWS =~ ^[1-8]$ ]] || { echo "gpu_ablation_rows: MAX_ROWS=$MAX_ROWS: must be a whole number in [1, 8]"; exit 2; }
[ "$n" -ge 1 ] && [ "$n" -le "$MAX_ROWS" ] || {
  echo "gpu_ablation_rows: ROWS=$ROWS: give 1 to MAX_ROWS=$MAX_ROWS rows (each training holds ~25 GiB of host memory)"; exit 2; }
declare -A seen=()
for r in "${rows[@]}"; do
  case " baseline dagger short_long topological combined " in
    *" $r "*) ;;
    *) echo "gpu_ablation_rows: row '$r' is not one of baseline, dagger, short_long, topological, combined"; exit 2 ;;
  esac
  [ -z "${seen[$r]:-}" ] || { echo "gpu_ablation_rows: row '$r' given twice"; exit 2; }
  seen[$r]=1
done
FRACTION=${MEM_FRACTION:-$(awk -v n="$n" 'BEGIN { printf "%.3f", 0.9 / n }')}
awk -v f="$FRACTION" 'BEGIN { exit !(f > 0 && f <= 1) }' \
  || { echo "gpu_ablation_rows: MEM_FRACTION=$FRACTION: must be in (0, 1]"; exit 2; }
echo "gpu_ablation_rows: $n rows at once (${rows[*]}), XLA_PYTHON_CLIENT_MEM_FRACTION=$FRACTION each"
pids=()
for r in "${rows[@]}"; do
  mkdir -p "$OUT/$r" "$BASE/$r"
  if [ -n "${SETS:-}" ]; then
    mkdir -p "$BASE/$r/work"
    for d in long_horizon_train long_horizon_eval r2r_train r2r_eval; do
      [ -d "$SETS/$d" ] && [ ! -e "$BASE/$r/work/$d" ] && ln -s "$(realpath "$SETS/$d")" "$BASE/$r/work/$d"
    done
  fi
  resume=""
  [ -n "${RESUME:-}" ] && [ -d "$RESUME/$r" ] && resume=$(realpath "$RESUME/$r")
  RESUME=$resume RUN=$BASE/$r/lh WORK=$BASE/$r/work PIPELINE=1 XLA_PYTHON_CLIENT_MEM_FRACTION=$FRACTION \
    bash tools/gpu_ablation.sh "$OUT/$r" "$r" "$TIMEOUT_S" > "$BASE/$r/call.log" 2>&1 &
  pids+=($!)
done
rc=0
for i in "${!rows[@]}"; do
  wait "${pids[$i]}" || rc=1
  echo "=== row ${rows[$i]} (BASE/${rows[$i]}/call.log, last lines)"
  tail -n 12 "$BASE/${rows[$i]}/call.log"
done
exit $rc
