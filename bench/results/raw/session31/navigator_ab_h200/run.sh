#!/bin/bash
# issue 5 A/B: old tree (96c2a0c) vs new tree vs unroll 8, against torch eager, one machine.
L=$OUT/run.log
echo "== old" >> $L
(cd ab_old && PYTHONPATH=/tmp/site:$PWD timeout 130 python -m bench.navigator --batches 36 --impls jax --out $OUT/old) >> $L 2>&1
echo "== new" >> $L
timeout 200 python -m bench.navigator --batches 36 --impls jax,torch_eager --out $OUT/new >> $L 2>&1
echo "== unroll8" >> $L
timeout 120 python -m bench.navigator --batches 36 --impls jax --scan-unroll 8 --out $OUT/unroll8 >> $L 2>&1
echo "== cmdbuf" >> $L
XLA_FLAGS=--xla_gpu_enable_command_buffer=FUSION,CUBLAS,CUBLASLT,CUSTOM_CALL,CUDNN,WHILE,CONDITIONAL timeout 100 python -m bench.navigator --batches 36 --impls jax --out $OUT/cmdbuf --name navigator_cmdbuf >> $L 2>&1
echo "== parts" >> $L
timeout 150 python -m bench.navigator_parts --preset paper --batch 36 --steps 64 --precision tf32 --impls jax,torch_eager --parts vision --profile $OUT/prof --timeout-s 70 --out $OUT/parts >> $L 2>&1
tail -5 $L
