#!/usr/bin/env bash
# Runs sanerf-bench and the PyTorch reference scripts alternately (A B A B ...) on the same
# machine and prints their JSON lines, tagged, for tools/bench_summarize.py.
# Usage: tools/bench_vs_torch.sh PYTHON BASELINES_DIR ROUNDS  (PYTHON has torch installed)
set -euo pipefail
py=${1:?python with torch}; base=${2:?shared/baselines}; rounds=${3:-2}
bench=target/release/sanerf-bench
for r in $(seq "$rounds"); do
  for t in 1 2; do
    echo "ours mlp t$t $($bench train-step --field mlp --batch 1024 --threads $t --steps 2 --render)"
    echo "torch mlp t$t $($py "$base/nerf_torch_bench.py" --field mlp --batch 1024 --threads $t --steps 2)"
    echo "ours hashgrid t$t $($bench train-step --field hashgrid --batch 1024 --threads $t --steps 3 --render)"
    # fern's preset sampling: a proposal field, 64 + 32 samples, 2^17 entries a level.
    echo "ours hashgrid-fern t$t $($bench train-step --field hashgrid --batch 1024 --threads $t --steps 8 --render --n-coarse 64 --n-fine 32 --proposal --log2-table 17)"
    echo "torch hash t$t $($py "$base/nerf_torch_bench.py" --field hash --batch 1024 --threads $t --steps 3)"
    echo "torch hashc t$t $($py "$base/nerf_torch_bench.py" --field hashc --batch 1024 --threads $t --steps 3)"
    echo "ours posenet t$t $($bench pose-net --threads $t --reps 9)"
    echo "torch posenet t$t $($py "$base/posenet_bench.py" --threads $t --reps 9)"
  done
done
