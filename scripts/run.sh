#!/usr/bin/env bash
# The main job: set up (first run only) and run the simulation on the embedded default scene,
# headless, printing a status line every second. Extra arguments are passed on.
set -euo pipefail
cd "$(dirname "$0")/.."
scripts/bootstrap.sh
source scripts/env.sh
exec .venv/bin/csm_sim "$@"
