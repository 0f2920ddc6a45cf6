#!/usr/bin/env bash
# `make reference-model`: regenerate the committed models from nothing, as `make reproduce`
# does: the "augmented" dataset (the paper's 324 sinusoids + 96 planner-like episodes), the
# base model (models/reference.args, 5-step unrolled loss) into models/base, the
# "augmented_targets" data (those episodes linked, plus the 144 target-motion episodes), the
# default model fine-tuned from the base (models/finetune.args, 10-step loss) into
# models/reference, and its held-out evaluation (episodes neither model trained on).
set -euo pipefail
ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
cd "$ROOT"
set +u; . ./env.sh; set -u
DATA="${DATA:-$ROOT/data/augmented}"
DESIGN="${DESIGN:-augmented}"
DATA_TARGETS="${DATA_TARGETS:-$ROOT/data/augmented_targets}"
FINETUNE_DESIGN="${FINETUNE_DESIGN:-augmented_targets}"
BASE="${BASE:-$ROOT/models/base}"
OUT="${OUT:-$ROOT/models/reference}"
WORKERS="${WORKERS:-1}"
ros2 run gran_sim generate_dataset --out "$DATA" --design "$DESIGN" --workers "$WORKERS" --batch-size 16
# shellcheck disable=SC2046
ros2 run gran_model train --data "$DATA" --out "$BASE" $(cat "$ROOT/models/reference.args")
ros2 run gran_model evaluate --model "$BASE" --data "$DATA" --out "$BASE/evaluation"
. "$ROOT/scripts/finetune_data.sh"
link_episodes "$DATA" "$DATA_TARGETS"
ros2 run gran_sim generate_dataset --out "$DATA_TARGETS" --design "$FINETUNE_DESIGN" \
  --workers "$WORKERS" --batch-size 16
check_linked_data "$DATA" "$DATA_TARGETS" "delete $DATA_TARGETS and run again"
# shellcheck disable=SC2046
ros2 run gran_model train --data "$DATA_TARGETS" --out "$OUT" --init "$BASE" \
  $(cat "$ROOT/models/finetune.args")
ros2 run gran_model evaluate --model "$OUT" --data "$DATA_TARGETS" --out "$OUT/evaluation" \
  --unseen-by "$BASE"
