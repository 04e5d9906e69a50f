#!/usr/bin/env bash
# The main job of the README: set up .venv, then `evade reproduce` (arguments pass through).
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup.sh
exec .venv/bin/evade reproduce "$@"
