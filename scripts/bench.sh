#!/usr/bin/env bash
# `make bench`: the benchmarks, each printing baseline vs new side by side from one run, then
# the README benchmark table (bench/bench_table.py splices it between the bench-table markers).
set -euo pipefail
ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
cd "$ROOT"
set +u; . ./env.sh; set -u
export GRAN_THREADS="${GRAN_THREADS:-1}"  # thread policy of every benchmark (gran_common.threads)
MODEL="${MODEL:-$ROOT/models/reference}"
OUT="${BENCH_OUT:-$ROOT/bench/results}"
mkdir -p "$OUT"
uptime | tee "$OUT/uptime.txt"
python bench/bench_sim.py
python bench/bench_model.py --model "$MODEL" --sim --json "$OUT/model.json"
python bench/bench_compile.py --model "$MODEL" --json "$OUT/compile.json"
python bench/bench_ddp.py --model "$MODEL" --closed-loop --json "$OUT/ddp.json"
python bench/bench_table.py --model-json "$OUT/model.json" --ddp-json "$OUT/ddp.json" \
    --out "$OUT/table.md" --readme README.md
