#!/usr/bin/env bash
# Full-scale tuning on one GPU (run on the GPU machine from the project root; OUT: a folder for the results).
#
#   STEP=tune   (default) the paper's law, the bounded law and SMC tuned by gradient (tuning/configs/gpu_tail_*.json:
#               1024 x 10 s each, forward mode), and CMA-ES on the paper's law with the same config, all four side by
#               side on the one GPU for the same wall time (MINUTES, default 7): the GPU is latency-bound at
#               these batch sizes, so the four share it. --resume continues runs already in OUT.
#   STEP=hybrid basmc_cmaes_tv09 (CMA-ES) refined by the trust region, plain and min-max
#               (tuning/studies/gpu_tail64_basmc_tv09_tr{,_minmax}.json: 64 x 10 s), side by side for MINUTES.
#   STEP=hybrid-laws  asmc_cmaes and smc_cmaes refined by the min-max trust region, the same way
#               (tuning/studies/gpu_tail64_{asmc,smc}_tr_minmax.json), side by side for MINUTES. Both hybrid
#               steps write OUT/hybrid_<config suffix>/.
#   STEP=bench  asmc bench --tuning: one iteration by gradient mode and batch, alone on the GPU (comparable
#               timings), then the same again to measure what the persistent compilation cache saves.
#
# Each run's history.json / cmaes.json records its command, commit, device and wall time; the gains come back in
# OUT/tune_<law>/gains.json. Validate them on the C engine with asmc tune-report (any CPU).
set -uo pipefail
OUT=${OUT:-runs/device_tune}
MINUTES=${MINUTES:-7}
STEP=${STEP:-tune}
BENCH_BATCHES=${BENCH_BATCHES:-1024 4096}
BENCH_HORIZON=${BENCH_HORIZON:-10}
CONFIGS=${CONFIGS:-tuning/configs}  # another folder of gpu_tail_*.json: a dry run of the script on a CPU
mkdir -p "$OUT"
asmc() { python3 -m asmc_jax.cli "$@"; }
nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv,noheader > "$OUT/gpu.txt" 2>&1
if [ "$STEP" = tune ]; then
  # several processes on one GPU: each takes memory as it needs it, not 75% up front
  export XLA_PYTHON_CLIENT_PREALLOCATE=false
  RESUME=()
  [ -e "$OUT/tune_asmc/history.json" ] && RESUME=(--resume)
  for law in asmc basmc smc; do
    asmc tune --config "$CONFIGS/gpu_tail_$law.json" --out "$OUT/tune_$law" --max-minutes "$MINUTES" \
      --no-figures "${RESUME[@]}" > "$OUT/tune_$law.log" 2>&1 &
  done
  # CMA-ES has no time budget of its own: SIGTERM makes it save its best candidate and stop
  timeout -s TERM "$((MINUTES * 60))" python3 -m asmc_jax.cli tune-cmaes --config "$CONFIGS/gpu_tail_asmc.json" \
    --popsize 16 --generations 1000 --out "$OUT/cmaes_asmc" "${RESUME[@]}" > "$OUT/cmaes_asmc.log" 2>&1 &
  wait
  for f in "$OUT"/*.log; do echo "== $f"; tail -4 "$f"; done
elif [ "$STEP" = hybrid ] || [ "$STEP" = hybrid-laws ]; then
  export XLA_PYTHON_CLIENT_PREALLOCATE=false
  RUNS="basmc_tv09_tr basmc_tv09_tr_minmax"
  [ "$STEP" = hybrid-laws ] && RUNS="asmc_tr_minmax smc_tr_minmax"
  for run in $RUNS; do
    RESUME=()
    [ -e "$OUT/hybrid_$run/history.json" ] && RESUME=(--resume)
    asmc tune --config "tuning/studies/gpu_tail64_$run.json" --out "$OUT/hybrid_$run" \
      --max-minutes "$MINUTES" --no-figures "${RESUME[@]}" > "$OUT/hybrid_$run.log" 2>&1 &
  done
  wait
  for f in "$OUT"/hybrid_*.log; do echo "== $f"; tail -6 "$f"; done
elif [ "$STEP" = bench ]; then
  export ASMC_COMPILE_CACHE="$OUT/xla_cache"
  asmc bench --tuning --config "$CONFIGS/gpu_tail_asmc.json" --gradient forward --tune-batch $BENCH_BATCHES --tune-horizon "$BENCH_HORIZON" \
    --out "$OUT/bench_forward" 2>&1 | tee "$OUT/bench_forward.log"
  asmc bench --tuning --config "$CONFIGS/gpu_tail_asmc.json" --gradient reverse forward --tune-batch 256 --tune-horizon "$BENCH_HORIZON" \
    --out "$OUT/bench_reverse" 2>&1 | tee "$OUT/bench_reverse.log"
  # the same measurement again: every program now comes from the cache
  asmc bench --tuning --config "$CONFIGS/gpu_tail_asmc.json" --gradient forward --tune-batch ${BENCH_BATCHES%% *} --tune-horizon "$BENCH_HORIZON" \
    --out "$OUT/bench_cached" 2>&1 | tee "$OUT/bench_cached.log"
  du -sh "$OUT/xla_cache" > "$OUT/xla_cache_size.txt"
  rm -rf "$OUT/xla_cache"
else
  echo "STEP must be tune, hybrid, hybrid-laws or bench, got $STEP" >&2
  exit 2
fi
