# Granular control: the two commands a user needs are `make demo` and `make test`.
# Both start with the idempotent `make setup` (seconds when nothing changed).
SHELL := /bin/bash
.DEFAULT_GOAL := help
PRESET ?= demo

.PHONY: help setup demo test lint bench reproduce reference-model lock clean

help:
	@echo "make demo       closed-loop run: sim + model + planner + recorder, then the report"
	@echo "make test       set-up, colcon build, linter, all tests (summary line at the end)"
	@echo "make setup      idempotent set-up: .venv, pinned deps, ROS fix-ups, colcon build, env.sh"
	@echo "make bench      benchmarks of simulator, model and optimiser (figures for the README)"
	@echo "make reproduce  full pipeline from nothing: dataset, training, all targets and modes"
	@echo "make lock       regenerate requirements/lock.txt from requirements/requirements.in"

setup:
	@bash scripts/setup.sh

demo: setup
	@bash scripts/demo.sh

test: setup
	@bash scripts/run_tests.sh

lint: setup
	@. ./env.sh && ruff check .

bench: setup
	@bash scripts/bench.sh

reproduce: setup
	@bash scripts/reproduce.sh

reference-model: setup
	@bash scripts/reference_model.sh

lock:
	@rm -rf .venv-lock && python3.11 -m venv .venv-lock \
	 && .venv-lock/bin/pip install -q -r requirements/requirements.in \
	 && .venv-lock/bin/python scripts/make_lock.py requirements && rm -rf .venv-lock

clean:
	rm -rf ros_ws env.sh
