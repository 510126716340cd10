"""Write config/<scenario>.yaml, each scenario of yaw_retuner.core.scenario as a ROS 2 parameters file.

    .venv/bin/python scripts/write_params.py [--check]

--check: exit 1 if a file differs from what the scenario gives (test_scenario runs the same comparison).
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

from yaw_retuner.core.scenario import SCENARIOS, params_yaml

CONFIG = Path(__file__).resolve().parents[1] / "config"


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--check", action="store_true", help="compare, write nothing")
    a = ap.parse_args()
    stale = []
    for name, scenario in SCENARIOS.items():
        path, text = CONFIG / f"{name}.yaml", params_yaml(scenario)
        if a.check:
            if not path.is_file() or path.read_text() != text:
                stale.append(str(path))
        else:
            CONFIG.mkdir(exist_ok=True)
            path.write_text(text)
            print(f"wrote {path}")
    if stale:
        print(f"out of date (run scripts/write_params.py): {', '.join(stale)}", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
