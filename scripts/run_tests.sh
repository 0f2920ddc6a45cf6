#!/usr/bin/env bash
# `make test`: linter, then pytest over tests/ and every package's test/ directory, with
# its own ROS_DOMAIN_ID and loopback-only discovery; one summary line at the end.
set -uo pipefail
ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
cd "$ROOT"
set +u; . ./env.sh; set -u
# A domain id of this run only (1..101), so that concurrent runs on one host do not mix: a
# lease on /tmp/gran_ros_domains/<id>.lock, the lock files of gran_common.ros_domain, held by
# this shell until it exits (a suite or another test run on the host then takes other ids).
. "$ROOT/scripts/lease_domain.sh"
lease_ros_domain "${GRAN_TEST_DOMAIN_ID:-}" || exit 1
# DDS stays on loopback: env.sh (and conftest.py, through gran_common.dds) set the project's
# Fast DDS profile; the tests check that no socket is bound outside 127.0.0.0/8.
t0=$(date +%s)
echo "== ruff check (linter)"
ruff check . && lint=ok || lint=FAILED
echo "== pytest (ROS_DOMAIN_ID=$ROS_DOMAIN_ID)"
report="$ROOT/ros_ws/log/pytest-last.txt"
mkdir -p "$(dirname "$report")"
python -m pytest tests src/*/test "$@" 2>&1 | tee "$report"
rc_py=${PIPESTATUS[0]}
summary=$(grep -E '^=+ .*(passed|failed|error).* in .*=+$' "$report" | tail -1 | sed 's/=//g; s/^ *//; s/ *$//')
status=PASSED
[[ $lint == ok && $rc_py == 0 ]] || status=FAILED
echo "make test: $status (lint: $lint; pytest: ${summary:-no result}; total $(( $(date +%s) - t0 )) s)"
[[ $status == PASSED ]]
