# The two commands of the README:  `make run`  and  `make test`.
.PHONY: run test test-kernels setup setup-dev bench sample-data

# The browser workbench on 127.0.0.1 (the sample policies and episodes by default).
run: setup
	.venv/bin/workbench serve

# The whole suite (scripts/run_tests.sh): two lanes at once, the server and browser tests (then
# LeRobot's, in .venv-lerobot, built in the background meanwhile) beside every other test (then the
# numeric tests again under a second CPU kernel set); any failing, or collecting no test, fails
# `make test`. No test reads a terminal: stdin is /dev/null.
test: setup-dev
	@bash scripts/run_tests.sh

# Only the second kernel set's pass (the list and what it leaves out: NUMERIC_TESTS in
# scripts/run_tests.sh; docs/evaluation.md, "Reproducibility").
test-kernels: setup-dev
	@bash scripts/run_tests.sh kernels

setup:
	@bash scripts/setup.sh run

setup-dev:
	@bash scripts/setup.sh dev

# Regenerate sample_data/ from scratch (seeded, resumable; see sample_data/README.md).
sample-data: setup
	.venv/bin/python scripts/sample_data.py --stage all

bench: setup-dev
	.venv/bin/python bench/encode_fuse.py --quick
