#!/usr/bin/env bash
# `make reproduce`: the whole pipeline from nothing, results generated, not copied:
#   dataset -> base model -> target-motion data -> fine-tuned model (+ its held-out
#   evaluation) -> target suite (make_targets --suite)
#   -> per-target baselines (target_baselines) -> suite (every evaluation target x MODES,
#   each run scored settled) -> results/ (results.json, RESULTS.md, figures) -> README block.
# The wall time of every stage goes to $RESULTS/timings.json (and into results.json).
# Resumable: the datasets and the suite resume, a trained model / written targets are kept
# (delete $OUT/model_base, $OUT/model or $OUT/targets to redo them); a kept stage keeps its
# recorded time.
#
# Configuration (environment variables, defaults in brackets):
#   OUT [runs/reproduce]      work directory (data/, model_base/, data_targets/, model/,
#                             targets/, baselines.json, suite/)
#   RESULTS [results]         results directory; the README block is spliced only when it is
#                             the repository's results/ (SPLICE_README=1/0 overrides)
#   ENGINE [local] WORKERS [2] engine and parallel cases / dataset workers (local or ray)
#   MODES ["open_loop feedback mpc"]
#   DESIGN [augmented]        dataset design (augmented: the paper's 324 sinusoids + 96
#                             planner-like episodes, the reference model's; default: the 324)
#   DATASET_ARGS [""]         extra generate_dataset arguments (--limit, --set ...)
#   TRAIN_ARGS [models/reference.args]  gran_model train arguments of the base model
#   FINETUNE [1]              1: fine-tune the base on FINETUNE_DESIGN (the default model's
#                             recipe, README "The targets' own families as data"); 0: the
#                             base model is the model
#   FINETUNE_DESIGN [augmented_targets]  design of the fine-tuning data: DESIGN's episodes
#                             (linked from data/, not simulated again) plus the new ones
#   FINETUNE_DATASET_ARGS [$DATASET_ARGS]  generate_dataset arguments of the fine-tuning data
#   FINETUNE_ARGS [models/finetune.args]  gran_model train arguments of the fine-tuning
#                             (--init is added)
#   EVAL_ARGS [""]            extra gran_model evaluate arguments
#   MODEL [""]                an existing model directory: skips dataset and training
#   TARGET_ARGS [""]          extra make_targets --suite arguments (--only, --n-particles)
#   SUITE_ARGS [""]           extra suite arguments (--max-iterations, --steps, ...)
set -euo pipefail
ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
cd "$ROOT"
set +u; . ./env.sh; set -u
# a domain id leased for this run (scripts/lease_domain.sh): no other run on the host shares it
. "$ROOT/scripts/lease_domain.sh"
. "$ROOT/scripts/finetune_data.sh"
lease_ros_domain "${ROS_DOMAIN_ID:-}"
OUT="$(realpath -m "${OUT:-$ROOT/runs/reproduce}")"
RESULTS="$(realpath -m "${RESULTS:-$ROOT/results}")"
ENGINE="${ENGINE:-local}"
WORKERS="${WORKERS:-2}"
MODES="${MODES:-open_loop feedback mpc}"
DESIGN="${DESIGN:-augmented}"
DATASET_ARGS="${DATASET_ARGS:-}"
TRAIN_ARGS="${TRAIN_ARGS:-$(cat "$ROOT/models/reference.args" 2>/dev/null || true)}"
FINETUNE="${FINETUNE:-1}"
FINETUNE_DESIGN="${FINETUNE_DESIGN:-augmented_targets}"
FINETUNE_DATASET_ARGS="${FINETUNE_DATASET_ARGS-$DATASET_ARGS}"
FINETUNE_ARGS="${FINETUNE_ARGS:-$(cat "$ROOT/models/finetune.args" 2>/dev/null || true)}"
EVAL_ARGS="${EVAL_ARGS:-}"
MODEL="${MODEL:-}"
TARGET_ARGS="${TARGET_ARGS:-}"
SUITE_ARGS="${SUITE_ARGS:-}"
if [[ -z "${SPLICE_README:-}" ]]; then
  [[ "$RESULTS" == "$ROOT/results" ]] && SPLICE_README=1 || SPLICE_README=0
fi
mkdir -p "$OUT" "$RESULTS"
TIMINGS="$RESULTS/timings.json"
[[ -f "$TIMINGS" ]] || echo '{}' > "$TIMINGS"
t_all=$(date +%s)

# stage NAME CMD...: run CMD, record its wall time [s] under NAME in $TIMINGS
stage() {
  local name="$1"; shift
  echo "=== reproduce: $name: $*" >&2
  local t0; t0=$(date +%s.%N)
  "$@"
  python3 - "$TIMINGS" "$name" "$t0" "$(date +%s.%N)" <<'PY'
import json, sys
path, name, t0, t1 = sys.argv[1], sys.argv[2], float(sys.argv[3]), float(sys.argv[4])
doc = json.load(open(path))
doc[name] = round(t1 - t0, 1)
json.dump(doc, open(path, "w"), indent=1)
PY
}

# word-split the *_ARGS strings on purpose
# shellcheck disable=SC2086
if [[ -z "$MODEL" ]]; then
  stage dataset ros2 run gran_sim generate_dataset --out "$OUT/data" --design "$DESIGN" \
    --workers "$WORKERS" --engine "$ENGINE" $DATASET_ARGS
  BASE="$OUT/model_base"
  if [[ -f "$BASE/metadata.json" ]]; then
    echo "=== reproduce: base model: kept $BASE (delete it to train again)" >&2
  else
    stage train ros2 run gran_model train --data "$OUT/data" --out "$BASE" $TRAIN_ARGS
  fi
  EVAL_DATA="$OUT/data"
  UNSEEN=()
  if [[ "$FINETUNE" == 1 ]]; then
    # the fine-tuning data holds DESIGN's episodes: linked, then only the new ones simulated
    link_episodes "$OUT/data" "$OUT/data_targets"
    stage dataset_targets ros2 run gran_sim generate_dataset --out "$OUT/data_targets" \
      --design "$FINETUNE_DESIGN" --workers "$WORKERS" --engine "$ENGINE" \
      $FINETUNE_DATASET_ARGS
    check_linked_data "$OUT/data" "$OUT/data_targets" "reproduce: give FINETUNE_DATASET_ARGS \
the same --set/--material options as DATASET_ARGS, or delete data_targets"
    MODEL="$OUT/model"
    if [[ -f "$MODEL/metadata.json" ]]; then
      echo "=== reproduce: model: kept $MODEL (delete it to fine-tune again)" >&2
    else
      stage finetune ros2 run gran_model train --data "$OUT/data_targets" --out "$MODEL" \
        --init "$BASE" $FINETUNE_ARGS
    fi
    EVAL_DATA="$OUT/data_targets"
    UNSEEN=(--unseen-by "$BASE")  # held out from the fine-tuning and from the base
  else
    MODEL="$BASE"
  fi
  stage model_evaluation ros2 run gran_model evaluate --model "$MODEL" --data "$EVAL_DATA" \
    --out "$MODEL/evaluation" "${UNSEEN[@]}" $EVAL_ARGS
fi
MODEL="$(realpath "$MODEL")"
if [[ -f "$OUT/targets/suite.json" ]]; then
  echo "=== reproduce: targets: kept $OUT/targets (delete it to simulate them again)" >&2
else
  # shellcheck disable=SC2086
  stage targets ros2 run gran_ddp make_targets --suite --out "$OUT/targets" $TARGET_ARGS
fi
stage baselines ros2 run gran_eval target_baselines --targets "$OUT/targets/eval" \
  --model "$MODEL" --out "$OUT/baselines.json"
stage own_motion ros2 run gran_ddp own_motion --model "$MODEL" --targets "$OUT/targets/eval" \
  --out "$OUT/own_motion.json"
# a failed case is a result (recorded, shown as FAIL), not a reason to stop
# shellcheck disable=SC2086
stage suite bash -c 'ros2 run gran_eval suite "$@" || echo "reproduce: suite: some cases failed (see suite_results.json)" >&2' \
  suite --model "$MODEL" --targets "$OUT/targets/eval" --modes $MODES --out "$OUT/suite" \
  --engine "$ENGINE" --workers "$WORKERS" $SUITE_ARGS
stage settle bash -c 'ros2 run gran_eval settle "$@" || echo "reproduce: settle: not every run was settled and verified" >&2' \
  settle --suite "$OUT/suite"
model_eval=()
[[ -f "$MODEL/evaluation/evaluation.json" ]] && model_eval=(--model-eval "$MODEL/evaluation")
ros2 run gran_eval results --suite "$OUT/suite" --baselines "$OUT/baselines.json" \
  "${model_eval[@]}" --own-motion "$OUT/own_motion.json" --timings "$TIMINGS" --out "$RESULTS"
if [[ "$SPLICE_README" == 1 ]]; then
  python3 "$ROOT/scripts/readme_results.py" --results "$RESULTS/results.json"
fi
echo "reproduce finished in $(( $(date +%s) - t_all )) s; results: $RESULTS/RESULTS.md"
