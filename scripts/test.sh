#!/usr/bin/env bash
# The test command of the README: set up .venv with the test extra, then run the whole suite.
set -euo pipefail
cd "$(dirname "$0")/.."
EXTRAS="test${EXTRAS:+,$EXTRAS}" bash scripts/setup.sh
# A private compile cache: tests must not depend on what an earlier run left in ~/.cache.
export EVADE_JAX_CACHE="${EVADE_JAX_CACHE:-$(mktemp -d)}"
exec .venv/bin/python -m pytest "$@"
