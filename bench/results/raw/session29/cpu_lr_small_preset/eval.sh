#!/bin/bash
cd /work/main
export JAX_COMPILATION_CACHE_DIR=/tmp/lr/cache MUJOCO_GL=disable
E=/tmp/lr/eval_data
/usr/bin/time -f "gen_eval %e s" .venv/bin/python -m experiments.generate_dataset --episodes 48 --out $E --preset small \
  --houses 4 --seed 1 --batch 48 --no-progress task.max_distance=8 > /tmp/lr/gen_eval.log 2>&1 || exit 1
for A in run_3e-4 forward run_1e-5 random; do
  if [ -d /tmp/lr/$A ]; then W="--checkpoint /tmp/lr/$A"; else W="--agent $A"; fi
  /usr/bin/time -f "eval $A %e s" .venv/bin/python -m experiments.evaluate $W --data $E --split unseen --episodes 48 --batch 48 \
    --out /tmp/lr/ev_$A --videos 0 --maps 1 --no-progress > /tmp/lr/eval_$A.log 2>&1
done
