#!/usr/bin/env bash
# `make reference-model`: regenerate the committed reference model from nothing:
# the medium dataset preset (48 episodes), training, held-out evaluation with baselines.
set -euo pipefail
ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
cd "$ROOT"
set +u; . ./env.sh; set -u
DATA="${DATA:-$ROOT/data/medium}"
OUT="${OUT:-$ROOT/models/reference}"
WORKERS="${WORKERS:-2}"
ros2 run gran_sim generate_dataset --out "$DATA" --design medium --workers "$WORKERS"
TRAIN_ARGS=(--data "$DATA" --out "$OUT" $(cat "$ROOT/models/reference.args" 2>/dev/null || true))
ros2 run gran_model train "${TRAIN_ARGS[@]}"
ros2 run gran_model evaluate --model "$OUT" --data "$DATA" --out "$OUT/evaluation"
