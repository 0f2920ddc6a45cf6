#!/usr/bin/env bash
# `make bench`: the three benchmarks; each prints ratios measured side by side in one run.
set -euo pipefail
ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
cd "$ROOT"
set +u; . ./env.sh; set -u
MODEL="${MODEL:-$ROOT/models/reference}"
python bench/bench_sim.py
python bench/bench_model.py --model "$MODEL" --sim
python bench/bench_ddp.py --model "$MODEL"
