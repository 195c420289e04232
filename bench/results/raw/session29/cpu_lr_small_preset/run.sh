#!/bin/bash
# CPU: does the small preset learn beyond forward-only, by lr? (session 29)
cd /work/main
export JAX_COMPILATION_CACHE_DIR=/tmp/lr/cache MUJOCO_GL=disable
D=/tmp/lr/data
/usr/bin/time -f "gen %e s" .venv/bin/python -m experiments.generate_dataset --episodes ${EPS:-160} --out $D --preset small \
  --houses 8 --batch 32 --no-progress task.max_distance=8 > /tmp/lr/gen.log 2>&1 || exit 1
for LR in $LRS; do
  /usr/bin/time -f "train $LR %e s" .venv/bin/python -m experiments.train_navigator --data $D --out /tmp/lr/run_$LR --preset small \
    --iterations ${ITERS:-300} --batch-size 16 --t-buckets 3 --lr $LR --no-progress > /tmp/lr/train_$LR.log 2>&1
done
