#!/usr/bin/env bash
# The test command of the README: set up .venv with the test extras (pytest, pytest-xdist, ambiance,
# hypothesis, Stable-Baselines3 with a CPU torch for the ecosystem test, onnx + onnxruntime for the
# export test, Ray for the two-node cluster test), then run the whole suite on two pytest-xdist
# workers, a test file per worker (so the session's one smoke run of `evade reproduce` is made once),
# the slowest files first (tests/conftest.py); they share the compile cache.
# Measured here (docs/testing.md): 818 s on two workers against 1237 s in one process.
set -euo pipefail
cd "$(dirname "$0")/.."
EXTRAS="test,sb3,export,distributed${EXTRAS:+,$EXTRAS}" bash scripts/setup.sh
# torch is erratic with more than one thread on these 2-core machines.
export OMP_NUM_THREADS=1
# A private compile cache: tests must not depend on what an earlier run left in ~/.cache.
export EVADE_JAX_CACHE="${EVADE_JAX_CACHE:-$(mktemp -d)}"
# Every compiled program goes in it, the small ones too: the suite starts ~20 processes (two workers,
# the sweep's workers, CLI subprocesses, Ray workers), and each would compile them again.
export EVADE_JAX_CACHE_MIN_COMPILE_S="${EVADE_JAX_CACHE_MIN_COMPILE_S:-0}"
# Each test's time (setup, call and teardown) goes to a JUnit XML file; scripts/suite_times.py sums it
# per file (docs/testing.md, "A map of the suite").
report="${EVADE_TEST_REPORT:-.test-results/junit.xml}"
mkdir -p "$(dirname "$report")"
exec .venv/bin/python -m pytest -n "${EVADE_TEST_WORKERS:-2}" --dist loadfile --no-loadscope-reorder \
    --junitxml="$report" -o junit_duration_report=total "$@"
