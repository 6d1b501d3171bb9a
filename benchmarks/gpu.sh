#!/usr/bin/env bash
# The GPU benchmarks of benchmarks/RESULTS.md on one GPU, from the repository root:
# the reactive-step QP, the reduced-order closed loop and its 1e7-rollout push map, the
# MJX humanoid's full stack on MJX-JAX and MJX-Warp, the 1e5-rollout humanoid map on
# both backends and the 1e6-rollout one on MJX-Warp. Needs a CUDA build of jax and
# `pip install ".[bench]"` (quadprog, qpax, warp-lang).
#
#   bash benchmarks/gpu.sh [OUT]
#
# OUT (default benchmarks/out/gpu) receives one log per benchmark, with its wall time,
# the figures and the maps. The maps start from empty chunk folders; `dcmjax capture`
# keeps its compiled programs in JAX's persistent compilation cache (~/.cache/dcmjax/jax,
# or DCMJAX_JAX_CACHE), so empty that folder to time a cold start.
set -euo pipefail
out=${1:-benchmarks/out/gpu}
mkdir -p "$out"
export PYTHONPATH=.:benchmarks${PYTHONPATH:+:$PYTHONPATH}
export PYTHONUNBUFFERED=1

run() {  # run NAME COMMAND...: the command's output and wall time, in OUT/NAME.txt
  local name=$1; shift
  echo "== $name: $*" | tee "$out/$name.txt"
  { time "$@"; } 2>&1 | tee -a "$out/$name.txt"
}

map() {  # map NAME CAPTURE-ARGS...: a capture map from empty chunks, written to OUT
  local name=$1; shift
  rm -rf "$out/$name.npz" "$out/$name.npz.chunks"
  run "$name" python3 -m dcmjax capture "$@" --out "$out/$name.npz" --quiet
}

{ date -u; nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv
  python3 -c "import jax; print('jax', jax.__version__, jax.devices())"
  git rev-parse --short HEAD 2>/dev/null || true; } | tee "$out/machine.txt"

run step python3 benchmarks/bench_step.py --batches 10000 100000 1000000 --no-qpax
run lip python3 benchmarks/bench_lip.py --batches 10000 100000 1000000 10000000 \
  --horizon 0.5 --horizons 0.5 2 --sweep-batch 100000 --map 100 100 --out "$out"
map map_lip_1e7 --directions 1000 --magnitude 0 400 10000
for impl in jax warp; do
  run "humanoid_$impl" python3 benchmarks/bench_humanoid.py --impls "$impl" \
    --batches 1024 8192 32768 --horizon 1.0 --repeats 1
done
for backend in jax warp; do
  map "map_humanoid_$backend" --config benchmarks/map_humanoid_1e5.json --backend "$backend"
done
map map_humanoid_1e6 --config benchmarks/map_humanoid_1e6.json --backend warp
