#!/usr/bin/env bash
# Issue 7's two long-horizon sets generated at once on the GPU machine (after `source
# tools/gpu_env.sh`), with the argv of the ablation's gen steps (only --out differs), so rows
# started with `SETS=DIR tools/gpu_ablation_rows.sh ...` find them complete instead of each row
# generating its own copy:
#   bash tools/gpu_lh_sets.sh DIR OUT
# DIR/long_horizon_train (869 tasks, seed 0, 64 houses) and DIR/long_horizon_eval (1000 tasks,
# seed 1, 16 houses): both generate at the same time (XLA_PYTHON_CLIENT_MEM_FRACTION [0.4] each),
# a set found complete is left as it is (generate_dataset's resume: a cut call goes on in the next
# one on a warm machine), and both come back as OUT/lh_data.tgz, to commit as
# data/repro/lh869g/{train_869,eval_1000}.tgz (each a tarball holding its set renamed so).
# env: DRY ["": "1" prints the two commands only].
set -u
DIR=${1:?usage: gpu_lh_sets.sh DIR OUT}
OUT=${2:?usage: gpu_lh_sets.sh DIR OUT}
mkdir -p "$DIR/logs" "$OUT"
gen_argv() {  # gen_argv NAME EPISODES SEED HOUSES: the ablation's gen step for that set
  echo python -m experiments.generate_dataset --episodes "$2" --out "$DIR/$1" --task long_horizon --seed "$3" \
    --houses "$4" --batch 1024 --preset paper --no-progress
}
sets=("long_horizon_train 869 0 64" "long_horizon_eval 1000 1 16")
if [ -n "${DRY:-}" ]; then
  for s in "${sets[@]}"; do gen_argv $s; done
  exit 0
fi
pids=()
for s in "${sets[@]}"; do
  read -r name _ <<< "$s"
  XLA_PYTHON_CLIENT_MEM_FRACTION=${MEM_FRACTION:-0.4} $(gen_argv $s) > "$DIR/logs/$name.log" 2>&1 &
  pids+=($!)
done
rc=0
for i in "${!pids[@]}"; do
  read -r name _ <<< "${sets[$i]}"
  wait "${pids[$i]}" || rc=1
  echo "=== $name (rc of the set's generation: see DIR/logs/$name.log)"; tail -n 4 "$DIR/logs/$name.log"
done
[ $rc -eq 0 ] || { echo "gpu_lh_sets: a generation failed"; exit 1; }
tar czf "$OUT/lh_data.tgz" -C "$DIR" long_horizon_train long_horizon_eval && ls -la "$OUT/lh_data.tgz"
