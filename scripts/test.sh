#!/usr/bin/env bash
# The README's second command: set up .venv if needed, then run the whole test suite (what CI runs).
#   scripts/test.sh            the whole suite (~15 minutes on 2 cores)
#   scripts/test.sh --fast     without the tests marked slow (multi-process, training, long graphs): ~3 minutes
# Further arguments go to pytest (e.g. -k probation, -x).
set -euo pipefail
root="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
"$root/scripts/setup-venv.sh"
export ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST
cd "$root"
args=()
for a in "$@"; do
  if [ "$a" = "--fast" ]; then args+=(-m "not slow"); else args+=("$a"); fi
done
exec "$root/.venv/bin/python" -m pytest -q ${args[@]+"${args[@]}"} test
