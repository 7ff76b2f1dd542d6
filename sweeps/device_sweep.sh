#!/usr/bin/env bash
# The sweep's GPU targets in one command (run on the GPU machine from the project root; OUT: a folder):
#   1. asmc sweep --n 100000 (10 s each, the default chunking) with an empty compilation cache: end to end;
#   2. the identical sweep again: what the persistent cache leaves of compilation (resources.json);
#   3. asmc bench --mjx-only: the closed loop beside the bare mjx.step loop of the same model, same batch;
#   4. 1,000,000 scenarios x 1 s: peak host RSS at a million scenarios (a tenth of the 10 s sweep's work);
#   5. sweeps/profile_step.py: the closed loop against its variants (dense mass matrix, library friction
#      solve, unrolled substeps, Euler) and the bare mjx.step loop, with each program's kernel count.
# Each step has its own time limit, so the whole fits one 10-minute device call; the chunks and results
# tables are removed afterwards, summary.json and resources.json kept beside each log.
set -uo pipefail
OUT=${OUT:-runs/device_sweep}
N=${N:-100000}
N_BIG=${N_BIG:-1000000}
BIG_HORIZON=${BIG_HORIZON:-1}
BENCH_BATCH=${BENCH_BATCH:-65536}
SWEEP_ARGS=${SWEEP_ARGS:-}  # more sweep flags (a CPU dry run of the script: --horizon 0.5)
STEPS=${STEPS:-cold warm bench big profile}  # a subset where the device time is short
has() { [[ " $STEPS " == *" $1 "* ]]; }
mkdir -p "$OUT"
export ASMC_COMPILE_CACHE="$OUT/xla_cache"
rm -rf "$ASMC_COMPILE_CACHE"
nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv,noheader > "$OUT/gpu.txt" 2>&1
timed() {  # timed NAME LIMIT_S ARGS...: wall time and exit status of one asmc command, its log in OUT/NAME.log
  local name=$1 limit=$2; shift 2
  timed_py "$name" "$limit" -m asmc_jax.cli "$@"
}
timed_py() {  # timed_py NAME LIMIT_S PYTHON_ARGS...: the same for any python3 command line
  local name=$1 limit=$2; shift 2
  local t0 rc
  t0=$(date +%s.%N)
  timeout -s INT "$limit" python3 "$@" > "$OUT/$name.log" 2>&1
  rc=$?
  echo "$name rc=$rc wall_s=$(awk "BEGIN {print $(date +%s.%N) - $t0}")" | tee -a "$OUT/timings.txt"
  tail -3 "$OUT/$name.log"
}
keep() {  # keep NAME: a sweep's resources.json and summary.json beside its log, the rest removed (at once:
  local d="$OUT/$1"  # a call that runs out of time still brings back what finished)
  cp "$d/resources.json" "$OUT/${1}_resources.json" 2>/dev/null
  cp "$d/summary.json" "$OUT/${1}_summary.json" 2>/dev/null
  rm -rf "$d"
}
for run in cold warm; do
  if has "$run"; then
    timed "sweep_${run}" 200 sweep --n "$N" --no-figures --out "$OUT/sweep_$run" $SWEEP_ARGS
    keep "sweep_$run"
  fi
done
has bench && timed bench 150 bench --mjx-only --batch "$BENCH_BATCH" --steps 500 --out "$OUT/bench"
if has big; then
  timed sweep_big 170 sweep --n "$N_BIG" --horizon "$BIG_HORIZON" --no-figures --out "$OUT/sweep_big"
  keep sweep_big
fi
has profile && timed_py profile 240 sweeps/profile_step.py --batch "$BENCH_BATCH" --steps 400 --hlo --variants closed_loop \
  dense_m dense_m_library_solve library_solve unrolled_substeps euler bare_mjx_step bare_mjx_step_dense_m \
  --out "$OUT/profile.json"
du -sh "$ASMC_COMPILE_CACHE" > "$OUT/xla_cache_size.txt" 2>&1
rm -rf "$ASMC_COMPILE_CACHE"
