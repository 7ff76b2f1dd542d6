#!/usr/bin/env bash
# The GPU throughput figures of docs/sweeps.md in one command (run on the GPU machine from the project root; OUT: a folder).
# 1. asmc bench at three batch sizes (the best is reported), ideal and realistic profiles (bench/bench.json); 2. the MJX closed loop again with XLA's
# command buffers (CUDA graphs) extended to while loops (bench_cmdbuf/bench.json); 3. the 100k x 10 s sweep end to end.
set -uo pipefail
OUT=${OUT:-runs/device}
mkdir -p "$OUT"
asmc() { python3 -m asmc_jax.cli "$@"; }
nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv,noheader | tee "$OUT/gpu.txt"
asmc bench --profiles ideal realistic --batch 16384 65536 262144 --steps 500 --grad-batch 1024 --c-batch 16 --out "$OUT/bench" \
  2>&1 | tee "$OUT/bench.log"
XLA_FLAGS="--xla_gpu_enable_command_buffer=FUSION,CUBLAS,CUBLASLT,CUSTOM_CALL,WHILE,CONDITIONAL" \
  asmc bench --mjx-only --batch 65536 --steps 500 --out "$OUT/bench_cmdbuf" 2>&1 | tail -4 | tee "$OUT/bench_cmdbuf.log"
{ time asmc sweep --n 100000 --chunk-size 100000 --format npz --no-figures --out "$OUT/sweep100k"; } \
  2> "$OUT/sweep100k.log"; tail -5 "$OUT/sweep100k.log"
cp "$OUT/sweep100k/resources.json" "$OUT/sweep100k_resources.json" 2>/dev/null
cp "$OUT/sweep100k/summary.json" "$OUT/sweep100k_summary.json" 2>/dev/null
rm -rf "$OUT/sweep100k"
