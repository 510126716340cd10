#!/usr/bin/env bash
# The README's first command: set up .venv and run the main job.
set -euo pipefail
root="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
"$root/scripts/setup-venv.sh"
export ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST
out="${1:-$root/results/demo}"
mkdir -p "$out"
bin="$root/.venv/bin/yaw-retuner"
echo "== loop-shaping rule R for the nominal car (mu = 1.0, mass_delta = 0 kg, 20 m/s)"
"$bin" rule --mu 1.0 --mass-delta 0
echo "== a small E1 dataset (2,000 PRBS windows, seed 1)"
"$bin" dataset --experiment e1 --scenarios 2000 --seed 1 --out "$out/e1_small.npz"
"$bin" inspect "$out/e1_small.npz"
