#!/usr/bin/env bash
# The tuner comparison of tuning/compare.sh on a many-core machine, on its CPUs (JAX_PLATFORMS=cpu): every job
# on its own 2 cores, all side by side, so that one call runs what takes hours one after another on 2 cores.
#
#   STEP=warm  compile every program once into the compilation cache (ASMC_COMPILE_CACHE, default
#              .xla-cache at the project root): one short run of each tuner on each config
#   STEP=run   the comparison itself, MINUTES (default 7) of wall time per job, from the warm cache
#
# CONFIGS: the configs (default the bounded and the paper's law at 16 training scenarios x 10 s); JOBS: the
# tuners for each (default "tr cma8 cma16 adam"). Results in OUT/<config>/<job>/.
set -uo pipefail
OUT=${OUT:-runs/device_compare}
STEP=${STEP:-run}
MINUTES=${MINUTES:-7}
CONFIGS=${CONFIGS:-tuning/studies/cpu_tail10_basmc_tr.json tuning/studies/cpu_tail10_asmc_tr.json}
JOBS=${JOBS:-tr cma8 cma16 adam}
export JAX_PLATFORMS=cpu ASMC_COMPILE_CACHE=${ASMC_COMPILE_CACHE:-$PWD/.xla-cache}
mkdir -p "$OUT"
n_jobs=$(( $(echo $CONFIGS | wc -w) * $(echo $JOBS | wc -w) ))
pair=$(( $(nproc) / n_jobs )); [ "$pair" -ge 1 ] || pair=1
first=0
for config in $CONFIGS; do
  name=$(basename "$config" .json)
  n=$(echo $JOBS | wc -w)
  if [ "$STEP" = warm ]; then
    # one iteration / generation each: every program the run will need is compiled and kept
    (for job in $JOBS; do
       case "$job" in
         tr) echo "python3 -m asmc_jax.cli tune --config $config --iterations 1 --no-figures --out $OUT/warm/$name/tr" ;;
         adam) echo "python3 -m asmc_jax.cli tune --config $config --method adam --iterations 1 --no-figures --out $OUT/warm/$name/adam" ;;
         cma*) echo "python3 -m asmc_jax.cli tune-cmaes --config $config --popsize ${job#cma} --generations 1 --out $OUT/warm/$name/$job" ;;
       esac
     done) | (c=$first; while read -r cmd; do
       taskset -c "$c-$((c + pair - 1))" bash -c "$cmd" > /dev/null 2>&1 &
       c=$((c + pair))
     done; wait) &
  else
    CONFIG=$config OUT=$OUT/$name JOBS="$JOBS" MINUTES=$MINUTES CORES=$((n * pair)) PAIR=$pair FIRST_CORE=$first \
      bash tuning/compare.sh > "$OUT/$name.out" 2>&1 &
  fi
  first=$((first + n * pair))
done
wait
du -sh "$ASMC_COMPILE_CACHE" 2>/dev/null
