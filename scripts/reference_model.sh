#!/usr/bin/env bash
# `make reference-model`: regenerate the committed reference model from nothing:
# the "augmented" dataset (the paper's 324 sinusoids + 96 planner-like episodes), training
# with the 5-step unrolled loss (models/reference.args), held-out evaluation with baselines.
set -euo pipefail
ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
cd "$ROOT"
set +u; . ./env.sh; set -u
DATA="${DATA:-$ROOT/data/augmented}"
DESIGN="${DESIGN:-augmented}"
OUT="${OUT:-$ROOT/models/reference}"
WORKERS="${WORKERS:-1}"
ros2 run gran_sim generate_dataset --out "$DATA" --design "$DESIGN" --workers "$WORKERS" --batch-size 16
TRAIN_ARGS=(--data "$DATA" --out "$OUT" $(cat "$ROOT/models/reference.args" 2>/dev/null || true))
ros2 run gran_model train "${TRAIN_ARGS[@]}"
ros2 run gran_model evaluate --model "$OUT" --data "$DATA" --out "$OUT/evaluation"
