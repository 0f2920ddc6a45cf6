#!/usr/bin/env bash
# `make reference-model`: regenerate the committed reference model from nothing:
# the paper's 324-episode dataset, training, held-out evaluation with baselines.
set -euo pipefail
ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
cd "$ROOT"
set +u; . ./env.sh; set -u
DATA="${DATA:-$ROOT/data/default}"
OUT="${OUT:-$ROOT/models/reference}"
WORKERS="${WORKERS:-1}"
ros2 run gran_sim generate_dataset --out "$DATA" --design default --workers "$WORKERS" --batch-size 16
TRAIN_ARGS=(--data "$DATA" --out "$OUT" $(cat "$ROOT/models/reference.args" 2>/dev/null || true))
ros2 run gran_model train "${TRAIN_ARGS[@]}"
ros2 run gran_model evaluate --model "$OUT" --data "$DATA" --out "$OUT/evaluation"
