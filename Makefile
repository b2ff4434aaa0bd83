# The two commands of the README:  `make run`  and  `make test`.
.PHONY: run test setup setup-dev bench sample-data

# The browser workbench on 127.0.0.1 (the sample policies and episodes by default).
run: setup
	.venv/bin/workbench serve

# pytest exits 5 when it collects no test: that is a failure, never a pass. No test reads a terminal:
# stdin is /dev/null, so nothing can wait on an input that never comes.
test: setup-dev
	@.venv/bin/python -m pytest -q tests </dev/null; rc=$$?; \
	if [ $$rc -eq 5 ]; then echo "pytest collected no tests" >&2; exit 1; fi; exit $$rc

setup:
	@bash scripts/setup.sh run

setup-dev:
	@bash scripts/setup.sh dev

# Regenerate sample_data/ from scratch (seeded, resumable; see sample_data/README.md).
sample-data: setup
	.venv/bin/python scripts/sample_data.py --stage all

bench: setup-dev
	.venv/bin/python bench/encode_fuse.py --quick
