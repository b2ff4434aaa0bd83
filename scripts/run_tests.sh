#!/usr/bin/env bash
# The whole suite, as `make test` runs it (the Makefile calls this after `scripts/setup.sh dev`).
#
# Two lanes run at the same time, because about half of the suite waits (servers starting, browsers
# drawing, subprocesses) rather than computes, and the machine this targets has 2 cores:
#
#   lane A  the server and browser tests (tests/app, tests/e2e, tests/rollout, tests/policy_server,
#           tests/remote), then tests/lerobot once .venv-lerobot is there (built in the background by
#           scripts/lerobot_env.sh while lane A's first tests run: about 7 GB and a few minutes fresh);
#   lane B  every other test folder, then the numeric tests again under a second CPU kernel set
#           (scripts/kernel_set.py; the list is NUMERIC_TESTS below, see docs/evaluation.md,
#           "Reproducibility").
#
# Every part runs whatever another part gives; any failing (or collecting no test: pytest's exit
# code 5) fails the whole. Lane A's output is kept in .test-lane-a.log and printed once it is done,
# so the two never interleave. No test reads a terminal: stdin is /dev/null.
#
#   bash scripts/run_tests.sh             # both lanes (what `make test` and CI run)
#   bash scripts/run_tests.sh kernels     # only the second kernel set's pass (`make test-kernels`)
set -uo pipefail
cd "$(dirname "$0")/.."
PY=.venv/bin/python

LANE_A=(tests/app tests/e2e tests/rollout tests/policy_server tests/remote)
# The tests that touch numerics (policy, training, evaluation, diagnostics, encoders, the simulator,
# golden files, the studies' numeric ones) under the second kernel set. Left out, because the kernel
# set cannot change what they check: robosuite's tests (its physics and rendering are MuJoCo's, in
# .venv-robosuite's own process), and orchestration whose numbers are compared within one run (Ray
# against serial, kill and resume, probe resume): the first pass runs all of them.
NUMERIC_TESTS=(tests/policy tests/train tests/diagnostics tests/encoders tests/envs
  tests/core/test_compact_encoders.py tests/core/test_fusion.py tests/core/test_geometry.py
  tests/study/test_positions.py tests/study/test_report.py tests/study/test_rq2_diagnostics.py)
KERNEL_SKIP=(--ignore=tests/envs/test_robosuite.py --ignore=tests/envs/test_robosuite_pipeline.py
  --ignore=tests/train/test_closed_loop_probe.py
  --deselect=tests/train/test_eval_campaign.py::test_killed_campaign_resumes_without_redoing_finished_episodes
  --deselect=tests/diagnostics/test_probe_study.py::test_units_on_an_embedded_ray_equal_the_in_process_ones
  --deselect=tests/diagnostics/test_probe_study.py::test_sigkill_mid_job_loses_no_finished_unit)

pytest_rc() {  # run pytest; a run that collects nothing is a failure (exit 5 -> 1)
  "$PY" -m pytest -q "$@" </dev/null
  local rc=$?
  if [ "$rc" -eq 5 ]; then echo "pytest collected no tests: $*" >&2; rc=1; fi
  return "$rc"
}

kernels() {
  local ks
  ks=$("$PY" scripts/kernel_set.py) || return 1
  if [ -z "$ks" ]; then echo "test-kernels: this CPU has one kernel set only; second pass skipped" >&2; return 0; fi
  echo "test-kernels: numeric tests again under ATEN_CPU_CAPABILITY=$ks" >&2
  ATEN_CPU_CAPABILITY=$ks pytest_rc "${NUMERIC_TESTS[@]}" "${KERNEL_SKIP[@]}" ||
    { echo "test-kernels: failed under ATEN_CPU_CAPABILITY=$ks" >&2; return 1; }
}

if [ "${1:-}" = kernels ]; then kernels; exit $?; fi

lane_b=()
for d in tests/*/; do
  d=${d%/}
  case " ${LANE_A[*]} tests/lerobot tests/golden tests/__pycache__ " in *" $d "*) continue ;; esac
  lane_b+=("$d")
done

start=$(date +%s)
lane_a() {
  bash scripts/lerobot_env.sh > .lerobot_env.log 2>&1 & local lr=$!
  local rc=0 rc3=0
  pytest_rc "${LANE_A[@]}" || rc=1
  if wait "$lr"; then pytest_rc tests/lerobot || rc3=1
  else echo "scripts/lerobot_env.sh failed (the LeRobot tests cannot run):" >&2; tail -20 .lerobot_env.log >&2; rc3=1; fi
  echo "lane A done after $(( $(date +%s) - start )) s" >&2
  [ "$rc" -eq 0 ] && [ "$rc3" -eq 0 ]
}
lane_a > .test-lane-a.log 2>&1 & a=$!

rcb=0
pytest_rc "${lane_b[@]}" || rcb=1
kernels || rcb=1
echo "lane B done after $(( $(date +%s) - start )) s" >&2
wait "$a"; rca=$?
echo "===== lane A: ${LANE_A[*]}, then tests/lerobot =====" >&2
cat .test-lane-a.log
[ "$rca" -eq 0 ] && [ "$rcb" -eq 0 ]
