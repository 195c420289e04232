#!/usr/bin/env bash
# One GPU call that runs every benchmark with a per-suite time limit, so one slow suite cannot
# cost the others (the session has about 10 minutes per call). Usage on the device machine:
#   source tools/gpu_env.sh <commit> && bash tools/gpu_bench_all.sh "$OUT" [suite ...]
# Suites: locomotion (quality) throughput dataset navigator eval render (default: all, in that order),
# and navigator_parts (the navigator step split into vision / language / recurrent, JAX vs torch). Each writes
# its JSON under $OUT as it goes and its log to $OUT/<suite>.log. The limits add up to more than
# one 600 s call: pass two or three suites per call (measured compiles: dataset B=1024 71 s,
# eval whole rollout B=256 96 s, both on an H200). A suite's limit and batches can be overridden
# from the environment: T_<suite>=SECONDS, B_<suite>=LIST (e.g. T_dataset=400 B_eval=256);
# EVAL_ARGS adds flags to the eval suite (EVAL_ARGS=--skip-whole: the model / physics / render split only).
out=${1:?usage: gpu_bench_all.sh OUT [suite ...]}; shift
suites=${*:-locomotion throughput dataset navigator eval render}
for s in $suites; do
  t0=$(date +%s)
  case $s in
    locomotion) timeout ${T_locomotion:-230} python -m experiments.benchmark locomotion --part quality --envs 1024 --seconds 20 \
                  --houses 8 --out "$out" ;;
    throughput) timeout ${T_throughput:-200} python -m experiments.benchmark locomotion --part throughput --houses 8 \
                  --batches ${B_throughput:-8192,16384} --n-ctrl 25 --reps 3 --out "$out" ;;
    dataset)    timeout ${T_dataset:-200} python -m experiments.benchmark dataset --batches ${B_dataset:-1024,4096} --chunk-factor 1 \
                  --houses 16 --physics-decisions 2 --out "$out" ;;
    navigator)  timeout ${T_navigator:-140} python -m experiments.benchmark navigator --preset paper --batches ${B_navigator:-2,16} --steps 64 \
                  --precision tf32 --impls ${NAV_IMPLS:-jax,torch_eager,torch_compile} --reps 5 --warmup 2 --budget-s ${NAV_BUDGET:-90} --grace-s ${NAV_GRACE:-40} --out "$out" ;;
    navigator_parts) timeout ${T_navigator_parts:-430} python -m experiments.benchmark navigator_parts --preset paper \
                  --batch ${B_navigator_parts:-32} --steps 64 --precision tf32 --impls ${NAV_IMPLS:-jax,torch_eager} \
                  --reps 5 --warmup 2 --timeout-s 200 --out "$out" ;;
    eval)       timeout ${T_eval:-240} python -m experiments.benchmark eval --batches ${B_eval:-256,1024} --decisions 4 --reps 1 \
                  --out "$out" ${EVAL_ARGS} ;;
    render)     timeout ${T_render:-120} python -m experiments.benchmark world --part render --pallas --out "$out" ;;
    *) echo "unknown suite $s"; continue ;;
  esac > "$out/$s.log" 2>&1
  echo "$s rc=$? $(( $(date +%s) - t0 )) s"; tail -4 "$out/$s.log"
done
