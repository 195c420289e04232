#!/usr/bin/env bash
# One GPU call that runs every benchmark with a per-suite time limit, so one slow suite cannot
# cost the others (the session has about 10 minutes per call). Usage on the device machine:
#   source tools/gpu_env.sh <commit> && bash tools/gpu_bench_all.sh "$OUT" [suite ...]
# Suites: locomotion dataset navigator eval render (default: all, in that order). Each writes
# its JSON under $OUT as it goes and its log to $OUT/<suite>.log.
out=${1:?usage: gpu_bench_all.sh OUT [suite ...]}; shift
suites=${*:-locomotion dataset navigator eval render}
for s in $suites; do
  t0=$(date +%s)
  case $s in
    locomotion) timeout 230 python -m experiments.benchmark locomotion --part all --envs 1024 --seconds 20 \
                  --houses 8 --batches 1024,8192 --n-ctrl 25 --reps 3 --out "$out" ;;
    dataset)    timeout 120 python -m experiments.benchmark dataset --batches 4096 --chunk-factor 1 \
                  --houses 16 --nav.max_control_steps 1600 --out "$out" ;;
    navigator)  timeout 140 python -m experiments.benchmark navigator --preset paper --batches 2,16 --steps 64 \
                  --precision tf32 --reps 5 --warmup 2 --budget-s 90 --grace-s 40 --out "$out" ;;
    eval)       timeout 100 python -m experiments.benchmark eval --batches 1024 --out "$out" ;;
    render)     timeout 120 python -m experiments.benchmark world --part render --pallas --out "$out" ;;
    *) echo "unknown suite $s"; continue ;;
  esac > "$out/$s.log" 2>&1
  echo "$s rc=$? $(( $(date +%s) - t0 )) s"; tail -4 "$out/$s.log"
done
