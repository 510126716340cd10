#!/usr/bin/env bash
# The README's first command: set up .venv and run the main job — the closed loop with the learned
# re-tuner (all four nodes in one process, lock-step, 60 s of sim time) → results/demo/summary.json, demo.png.
# Usage: scripts/demo.sh [OUT_DIR] [extra `yaw-retuner demo` flags]
set -euo pipefail
root="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
"$root/scripts/setup-venv.sh"
export ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST
out="${1:-$root/results/demo}"
[ $# -gt 0 ] && shift
exec "$root/.venv/bin/yaw-retuner" demo --out "$out" "$@"
