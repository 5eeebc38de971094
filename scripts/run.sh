#!/usr/bin/env bash
# The main job: set up (first run only) and run the simulation on the embedded default scene,
# headless (the ROS 2 node csm_node), logging a status line every second. Extra arguments
# are passed on (e.g. --ros-args -p scene:=bar -p solver.device:=cpu).
set -euo pipefail
cd "$(dirname "$0")/.."
scripts/bootstrap.sh
source scripts/env.sh
exec .venv/bin/csm_node "$@"
