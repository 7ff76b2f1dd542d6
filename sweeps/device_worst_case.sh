#!/usr/bin/env bash
# The worst-case search against a 20,000-plant Monte Carlo of the same box, on one GPU (run on the GPU machine
# from the project root; OUT: a folder). For each gains set: asmc worst-case at its defaults (8 starts x 10 steps
# over lambda, the masses and the friction: 616 rollout-equivalents, 3% of the Monte Carlo's rollouts) with
# --monte-carlo N, re-run in MJX only; worst_case.json, report.md and scenarios.json come back, and
# `asmc validate --gains G --scenarios OUT/wc_G/scenarios.json` re-runs them in C MuJoCo on any CPU.
set -uo pipefail
OUT=${OUT:-runs/device_worst_case}
N=${N:-20000}
GAINS=${GAINS:-paper basmc_cmaes_tv09}
LIMIT_S=${LIMIT_S:-240}  # per gains set
WC_ARGS=${WC_ARGS:-}  # more flags (a CPU dry run: --horizon 1.2 --starts 2 --steps 1)
mkdir -p "$OUT"
nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv,noheader > "$OUT/gpu.txt" 2>&1
for g in $GAINS; do
  t0=$(date +%s.%N)
  # shellcheck disable=SC2086
  timeout -s INT "$LIMIT_S" python3 -m asmc_jax.cli worst-case --gains "$g" --monte-carlo "$N" --chunk "$N" --engine mjx \
    --no-figures --out "$OUT/wc_$g" $WC_ARGS > "$OUT/wc_$g.log" 2>&1
  rc=$?
  echo "wc_$g rc=$rc wall_s=$(awk "BEGIN {print $(date +%s.%N) - $t0}")" | tee -a "$OUT/timings.txt"
  rm -rf "$OUT/wc_$g/validate"/*.npz
  tail -4 "$OUT/wc_$g.log"
done
