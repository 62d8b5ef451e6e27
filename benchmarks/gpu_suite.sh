#!/usr/bin/env bash
# Every GPU benchmark in one or two device calls, each part's log and JSON written to OUT.
#   bash benchmarks/gpu_suite.sh DATA_DIR OUT part1|part2|trials
# part1: the seed's experiment, the Dragon raster, CPU/CUDA agreement, the seed sweep. The
#   agreement reads DATA_DIR/agreement_cpu.npz, written beforehand where Warp's CPU backend runs:
#   python benchmarks/cpu_cuda_agreement.py DATA_DIR --save DATA_DIR/agreement_cpu.npz
# part2: performance variants against their floors, then every estimator on one harness.
# trials: each lean-kernel copy under trial (hbao_warp/_lean_alt*.py) against the current kernels
#   at the register caps in $CAPS (default 48,40,32: registers go to a warp in units of 256, so only
#   multiples of 8 change how many warps fit), the layered launches in blocks of $BLOCKS threads
#   (default 128), 4K and 1080p, fast math; then perf.py --quick.
set -u
data=$1; out=$2; part=$3
mkdir -p "$out"
export PYTHONUNBUFFERED=1
run() {  # name, limit in seconds, command...: its log written to OUT as it runs (a call cut off keeps it)
  local name=$1 limit=$2; shift 2
  echo "=== $name"
  timeout "$limit" "$@" 2>&1 | grep --line-buffered -v "^Warp CUDA warning" | tee "$out/$name.log" | tail -n 60
  echo "=== $name exit ${PIPESTATUS[0]}"
}
if [ "$part" = part1 ]; then
  run seed_dragon 150 python3 benchmarks/seed_dragon.py "$data" --repeats 100 --json "$out/seed_dragon.json"
  run raster_dragon 60 python3 benchmarks/raster_dragon.py "$data" --json "$out/raster_dragon.json"
  run agreement 90 python3 benchmarks/cpu_cuda_agreement.py "$data" --compare "$data/agreement_cpu.npz" --json "$out/agreement.json"
  run seed_sweep 240 python3 benchmarks/seed_sweep.py "$data" --out "$out/sweep"
  cp out/sweep_seed_dragon/*.png "$out/" 2>/dev/null
elif [ "$part" = trials ]; then
  run before_after 300 python3 benchmarks/before_after.py "$data" --before current --lean-only --fast-only \
    --caps "${CAPS:-48,40,32}" --blocks "${BLOCKS:-128}" --sizes 3840x2160,1920x1080 --json "$out/before_after.json"
  run perf 270 python3 benchmarks/perf.py "$data" --quick --json "$out/perf.json"
else
  run perf 330 python3 benchmarks/perf.py "$data" --json "$out/perf.json"
  run estimators 240 python3 benchmarks/estimators.py "$data" --scenes dragon,room --directions 4,8,16 --steps 4,8,16
fi
