#!/usr/bin/env bash
# `make demo`: the closed loop with the committed reference model toward the example-1
# target in feedback mode; records the bag, evaluates it and prints where the report is.
set -euo pipefail
ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
cd "$ROOT"
set +u; . ./env.sh; set -u
MODEL="${MODEL:-$ROOT/models/reference}"
TARGET="${TARGET:-example1}"
MODE="${MODE:-feedback}"
[[ -f "$MODEL/metadata.json" ]] || { echo "demo: no model at $MODEL (run make reference-model)" >&2; exit 1; }
# a domain id leased for this run (scripts/lease_domain.sh): no other run on the host shares it
. "$ROOT/scripts/lease_domain.sh"
lease_ros_domain "${ROS_DOMAIN_ID:-}"
OUT="$ROOT/runs/demo-$(date +%Y%m%d-%H%M%S)"
t0=$(date +%s)
ros2 run gran_eval closed_loop --model "$MODEL" --target "$TARGET" --mode "$MODE" --out "$OUT"
echo
echo "demo finished in $(( $(date +%s) - t0 )) s"
echo "bag:    $OUT/bag"
echo "report: $OUT/report/report.md"
