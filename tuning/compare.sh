#!/usr/bin/env bash
# The tuners side by side on one config at equal wall time, each job on its own 2 CPU cores (taskset), as many
# at once as the machine has free pairs of cores (on a 2-core machine: one after another). From the project root:
#
#   CONFIG=tuning/studies/cpu_tail10_basmc.json MINUTES=6 OUT=runs/compare_basmc bash tuning/compare.sh
#
#   JOBS     which tuners (default "tr adam cma8 cma16 hybrid"):
#              tr      asmc tune --method trust-region       adam    asmc tune --method adam
#              cma8    asmc tune-cmaes --popsize 8           cma16   asmc tune-cmaes --popsize 16
#              hybrid  tune-cmaes --popsize 8 for a third of MINUTES, then asmc tune --init from its best
#              tr:G    asmc tune --method trust-region --init G (a gains file or a committed set: G=basmc_cmaes
#                      polishes the CMA-ES set by gradient), in OUT/tr_G
#   MINUTES  the wall-clock budget of every job (default 6): SIGTERM stops a job at MINUTES (each tuner then saves
#            its best candidate), and tune's --max-minutes stops it at the end of the iteration that spends them.
#   CORES    how many cores to use (default: all), from core FIRST_CORE (default 0: several scripts at once can
#            take disjoint cores); PAIR: cores per job (default 2).
#
# Every run folder's history.json / cmaes.json has the command, commit, device and the wall time of every
# iteration; draw the comparison with asmc figures --compare OUT/* (tuning_cmaes_vs_gradient.png).
set -uo pipefail
CONFIG=${CONFIG:?set CONFIG to a tuning config}
OUT=${OUT:-runs/compare}
MINUTES=${MINUTES:-6}
JOBS=${JOBS:-tr adam cma8 cma16 hybrid}
PAIR=${PAIR:-2}
CORES=${CORES:-$(nproc)}
FIRST_CORE=${FIRST_CORE:-0}
mkdir -p "$OUT"
export JAX_PLATFORMS=${JAX_PLATFORMS:-cpu}
asmc_for() { local s=$1; shift; timeout -s TERM "$s" python3 -m asmc_jax.cli "$@"; }  # asmc_for SECONDS ARGS...
asmc() { asmc_for "$seconds" "$@"; }
seconds=$(python3 -c "print(round($MINUTES * 60))")

job() {  # job NAME: one tuner for MINUTES, its log beside its folder
  case "$1" in
    tr) asmc tune --config "$CONFIG" --method trust-region --iterations 1000 --max-minutes "$MINUTES" --no-figures \
          --out "$OUT/tr" ;;
    tr:*) asmc tune --config "$CONFIG" --method trust-region --init "${1#tr:}" --iterations 1000 \
          --max-minutes "$MINUTES" --no-figures --out "$OUT/tr_$(basename "${1#tr:}" .json)" ;;
    adam) asmc tune --config "$CONFIG" --method adam --iterations 1000 --max-minutes "$MINUTES" --no-figures \
          --out "$OUT/adam" ;;
    cma8|cma16) asmc tune-cmaes --config "$CONFIG" \
          --popsize "${1#cma}" --generations 1000 --out "$OUT/$1" ;;
    hybrid) asmc_for "$((seconds / 3))" tune-cmaes --config "$CONFIG" --popsize 8 --generations 1000 \
          --out "$OUT/hybrid_cmaes"
        asmc_for "$((seconds * 2 / 3))" tune --config "$CONFIG" --method trust-region --init "$OUT/hybrid_cmaes" \
          --iterations 1000 --max-minutes "$(python3 -c "print($MINUTES * 2 / 3)")" --no-figures --out "$OUT/hybrid" ;;
    *) echo "unknown job $1 (tr, tr:GAINS, adam, cma8, cma16, hybrid)" >&2; return 2 ;;
  esac
}

slots=$((CORES / PAIR)); [ "$slots" -ge 1 ] || slots=1
export CONFIG OUT MINUTES seconds
export -f asmc_for asmc job
i=0
for name in $JOBS; do
  if [ "$slots" -gt 1 ]; then
    first=$(( FIRST_CORE + (i % slots) * PAIR ))
    taskset -c "$first-$((first + PAIR - 1))" bash -c 'job "$0"' "$name" > "$OUT/${name//[:\/]/_}.log" 2>&1 &
  else
    job "$name" > "$OUT/${name//[:\/]/_}.log" 2>&1
  fi
  i=$((i + 1))
  if [ "$slots" -gt 1 ] && [ $((i % slots)) -eq 0 ]; then wait; fi
done
wait
for f in "$OUT"/*.log; do echo "== $f"; tail -3 "$f"; done
