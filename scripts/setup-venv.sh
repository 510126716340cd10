#!/usr/bin/env bash
# Create or refresh .venv at the repository root from the registries. Idempotent: a stamp of the
# requirements and setup files skips pip when nothing changed.
set -euo pipefail
root="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
venv="$root/.venv"
python="${PYTHON:-python3.11}"
command -v "$python" >/dev/null 2>&1 || python=python3

stamp_of() { cat "$root/requirements.txt" "$root/setup.py" "$root/setup.cfg" | sha256sum | cut -d' ' -f1; }

if [ ! -x "$venv/bin/python" ]; then
  echo "setup: creating $venv" >&2
  "$python" -m venv "$venv"
fi
want="$(stamp_of)"
have="$(cat "$venv/.yaw-retuner-stamp" 2>/dev/null || true)"
if [ "$want" != "$have" ]; then
  echo "setup: installing dependencies into $venv (a minute or two the first time)" >&2
  "$venv/bin/python" -m pip install -q --disable-pip-version-check "setuptools<80" wheel
  "$venv/bin/python" -m pip install -q --disable-pip-version-check -r "$root/requirements.txt"
  # Editable install: setup.cfg sends scripts to lib/yaw_retuner (the ROS layout), so put the
  # command-line entry point into .venv/bin ourselves.
  "$venv/bin/python" -m pip install -q --disable-pip-version-check --no-deps --no-build-isolation -e "$root"
  cat > "$venv/bin/yaw-retuner" <<PY
#!$venv/bin/python
import sys
from yaw_retuner.cli import main
if __name__ == "__main__":       # a Dask worker process started by spawn re-imports this file
    sys.exit(main())
PY
  chmod +x "$venv/bin/yaw-retuner"
  echo "$want" > "$venv/.yaw-retuner-stamp"
fi
