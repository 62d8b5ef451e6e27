#!/usr/bin/env bash
# Every GPU benchmark in one or two device calls, each part's log and JSON written to OUT.
#   bash benchmarks/gpu_suite.sh DATA_DIR OUT part1|part2
# part1: the seed's experiment, the Dragon raster, CPU/CUDA agreement, the seed sweep. The
#   agreement reads DATA_DIR/agreement_cpu.npz, written beforehand where Warp's CPU backend runs:
#   python -m benchmarks.cpu_cuda_agreement DATA_DIR --save DATA_DIR/agreement_cpu.npz
# part2: every AO kernel against its floor and the speed variants (perf), then every estimator on
#   one harness.
set -u
if [ $# -ne 3 ] || { [ "$3" != part1 ] && [ "$3" != part2 ]; }; then
  echo "usage: bash benchmarks/gpu_suite.sh DATA_DIR OUT part1|part2" >&2
  exit 2
fi
mkdir -p "$2"
data=$(realpath "$1"); out=$(realpath "$2"); part=$3
cd "$(dirname "$0")/.." || exit 1  # the scripts run as modules of the benchmarks package, from the root
export PYTHONUNBUFFERED=1
run() {  # name, limit in seconds, command...: its log written to OUT as it runs (a call cut off keeps it)
  local name=$1 limit=$2; shift 2
  echo "=== $name"
  timeout "$limit" "$@" 2>&1 | grep --line-buffered -v "^Warp CUDA warning" | tee "$out/$name.log" | tail -n 60
  echo "=== $name exit ${PIPESTATUS[0]}"
}
if [ "$part" = part1 ]; then
  run seed_dragon 150 python3 -m benchmarks.seed_dragon "$data" --repeats 100 --json "$out/seed_dragon.json"
  run raster_dragon 60 python3 -m benchmarks.raster_dragon "$data" --json "$out/raster_dragon.json"
  run agreement 90 python3 -m benchmarks.cpu_cuda_agreement "$data" --compare "$data/agreement_cpu.npz" \
    --json "$out/agreement.json"
  run seed_sweep 240 python3 -m benchmarks.seed_sweep "$data" --out "$out/sweep"
else
  run perf 330 python3 -m benchmarks.perf "$data" --json "$out/perf.json"
  run estimators 240 python3 -m benchmarks.estimators "$data" --scenes dragon,room --directions 4,8,16 --steps 4,8,16 \
    --json "$out/estimators.json"
fi
