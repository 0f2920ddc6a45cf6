#!/usr/bin/env bash
# `make reproduce`: the full pipeline from nothing: the paper's 324-episode dataset,
# reference-size training, both example targets, each in open-loop (the paper), feedback
# and MPC modes, and the table of results (runs/reproduce/table.md).
set -euo pipefail
ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
cd "$ROOT"
set +u; . ./env.sh; set -u
export ROS_DOMAIN_ID="${ROS_DOMAIN_ID:-$(( 1 + ($$ + $(date +%s)) % 101 ))}"
OUT="${OUT:-$ROOT/runs/reproduce}"
WORKERS="${WORKERS:-2}"
t0=$(date +%s)
mkdir -p "$OUT"
ros2 run gran_sim generate_dataset --out "$OUT/data" --design default --workers "$WORKERS"
ros2 run gran_model train --data "$OUT/data" --out "$OUT/model" \
  $(cat "$ROOT/models/reference.args" 2>/dev/null || true)
ros2 run gran_model evaluate --model "$OUT/model" --data "$OUT/data" --out "$OUT/model/evaluation"
ros2 run gran_ddp make_targets --out "$OUT/targets"
for target in example1 example2; do
  for mode in open_loop feedback mpc; do
    run="$OUT/runs/$target-$mode"
    [[ -f "$run/summary.json" ]] && continue
    rm -rf "$run"
    ros2 run gran_eval closed_loop --model "$OUT/model" --target "$OUT/targets/$target.npz" \
      --mode "$mode" --out "$run"
  done
done
labels=(); files=()
for run in "$OUT"/runs/*/; do labels+=("$(basename "$run")"); files+=("$run/report/metrics.json"); done
ros2 run gran_eval evaluate "${files[@]}" --labels "${labels[@]}" --out "$OUT/table"
echo "reproduce finished in $(( $(date +%s) - t0 )) s; table: $OUT/table/comparison.md"
