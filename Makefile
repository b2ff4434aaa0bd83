# The two commands of the README:  `make run`  and  `make test`.
.PHONY: run test test-kernels test-kernels-only setup setup-dev bench sample-data

# The browser workbench on 127.0.0.1 (the sample policies and episodes by default).
run: setup
	.venv/bin/workbench serve

# pytest exits 5 when it collects no test: that is a failure, never a pass. No test reads a terminal:
# stdin is /dev/null, so nothing can wait on an input that never comes. The whole suite runs under
# the machine's own CPU kernel set, then the numeric tests again under a second one (test-kernels);
# both run, and either failing fails `make test`. LeRobot lives in its own environment
# (.venv-lerobot, scripts/lerobot_env.sh: about 7 GB and a few minutes fresh), built in the background
# while the first pass runs; its tests (tests/lerobot) run once it is there.
test: setup-dev
	@bash scripts/lerobot_env.sh > .lerobot_env.log 2>&1 & lr=$$!; \
	.venv/bin/python -m pytest -q tests --ignore=tests/lerobot </dev/null; rc=$$?; \
	if [ $$rc -eq 5 ]; then echo "pytest collected no tests" >&2; rc=1; fi; \
	if wait $$lr; then \
	  .venv/bin/python -m pytest -q tests/lerobot </dev/null; rc3=$$?; \
	else echo "scripts/lerobot_env.sh failed (the LeRobot tests cannot run):" >&2; tail -20 .lerobot_env.log >&2; rc3=1; fi; \
	$(MAKE) --no-print-directory test-kernels-only; rc2=$$?; \
	if [ $$rc -ne 0 ]; then exit $$rc; fi; if [ $$rc3 -ne 0 ]; then exit $$rc3; fi; exit $$rc2

# The tests that touch numerics (policy, training, evaluation, diagnostics, studies, encoders, the
# simulator, golden files) under a second CPU kernel set (scripts/kernel_set.py: `default` where the
# machine runs avx2/avx512 kernels, else avx2): a test that passes only on the kernels of the machine
# that wrote its expectations fails here, not on a user's machine (docs/evaluation.md,
# "Reproducibility"). Of the studies, the tests that compare numbers (Ray vs serial evaluation, replays,
# reports, diagnostics), not the orchestration ones (kill, resume, locks: 8 more minutes). Measured
# under ATEN_CPU_CAPABILITY=default on the shared 2-core CPU at load 4-6: policy 40 s, train 97 s,
# diagnostics 86 s, encoders + envs + core 30 s, studies 260 s: under 10 minutes in all.
NUMERIC_TESTS = tests/policy tests/train tests/diagnostics tests/encoders tests/envs \
	tests/core/test_compact_encoders.py tests/core/test_fusion.py tests/core/test_geometry.py \
	tests/study/test_positions.py tests/study/test_report.py tests/study/test_rq2_diagnostics.py \
	tests/study/test_runner.py::test_ray_evaluation_equals_the_serial_one

test-kernels: setup-dev
	@$(MAKE) --no-print-directory test-kernels-only

test-kernels-only:
	@ks=$$(.venv/bin/python scripts/kernel_set.py) || exit 1; \
	if [ -z "$$ks" ]; then echo "test-kernels: this CPU has one kernel set only; second pass skipped" >&2; exit 0; fi; \
	echo "test-kernels: numeric tests again under ATEN_CPU_CAPABILITY=$$ks" >&2; \
	ATEN_CPU_CAPABILITY=$$ks .venv/bin/python -m pytest -q $(NUMERIC_TESTS) </dev/null; rc=$$?; \
	if [ $$rc -eq 5 ]; then echo "pytest collected no tests (ATEN_CPU_CAPABILITY=$$ks)" >&2; exit 1; fi; \
	if [ $$rc -ne 0 ]; then echo "test-kernels: failed under ATEN_CPU_CAPABILITY=$$ks" >&2; fi; exit $$rc

setup:
	@bash scripts/setup.sh run

setup-dev:
	@bash scripts/setup.sh dev

# Regenerate sample_data/ from scratch (seeded, resumable; see sample_data/README.md).
sample-data: setup
	.venv/bin/python scripts/sample_data.py --stage all

bench: setup-dev
	.venv/bin/python bench/encode_fuse.py --quick
