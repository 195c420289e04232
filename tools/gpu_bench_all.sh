#!/usr/bin/env bash
# One GPU call that runs every benchmark with a per-suite time limit, so one slow suite cannot
# cost the others (the session has about 10 minutes per call). Usage on the device machine:
#   source tools/gpu_env.sh <commit> && bash tools/gpu_bench_all.sh "$OUT" [suite ...]
# Suites: locomotion (quality) throughput dataset navigator eval render (default: all, in that order). Each writes
# its JSON under $OUT as it goes and its log to $OUT/<suite>.log. The limits add up to more than
# one 600 s call: pass two or three suites per call (measured compiles: dataset B=1024 71 s,
# eval whole rollout B=256 96 s, both on an H200).
out=${1:?usage: gpu_bench_all.sh OUT [suite ...]}; shift
suites=${*:-locomotion throughput dataset navigator eval render}
for s in $suites; do
  t0=$(date +%s)
  case $s in
    locomotion) timeout 230 python -m experiments.benchmark locomotion --part quality --envs 1024 --seconds 20 \
                  --houses 8 --out "$out" ;;
    throughput) timeout 200 python -m experiments.benchmark locomotion --part throughput --houses 8 \
                  --batches 8192,16384 --n-ctrl 25 --reps 3 --out "$out" ;;
    dataset)    timeout 200 python -m experiments.benchmark dataset --batches 1024,4096 --chunk-factor 1 \
                  --houses 16 --physics-decisions 2 --out "$out" ;;
    navigator)  timeout 140 python -m experiments.benchmark navigator --preset paper --batches 2,16 --steps 64 \
                  --precision tf32 --reps 5 --warmup 2 --budget-s 90 --grace-s 40 --out "$out" ;;
    eval)       timeout 240 python -m experiments.benchmark eval --batches 256,1024 --decisions 4 --reps 1 \
                  --out "$out" ;;
    render)     timeout 120 python -m experiments.benchmark world --part render --pallas --out "$out" ;;
    *) echo "unknown suite $s"; continue ;;
  esac > "$out/$s.log" 2>&1
  echo "$s rc=$? $(( $(date +%s) - t0 )) s"; tail -4 "$out/$s.log"
done
