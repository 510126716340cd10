"""The sim-to-real table serially and on Dask: wall time of each run as a ratio to the serial one, and whether
every figure but the times is the same.

    .venv/bin/python benchmarks/fleet_scaling.py [--windows 240] [--bb-windows 60] [--schedulers local:2 local:1]
                                                 [--json results/benchmarks/fleet_scaling.json]

Each run is `yaw-retuner evaluate --experiment e3` in its own process, as a user starts it (a cluster's start-up
included), on the same seed; the serial run first, then each scheduler. The black-box rows are compared to 1e-6
relative (yaw_retuner.parallel says why), every other figure exactly.
"""
from __future__ import annotations

import argparse
import datetime
import json
import math
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def run(windows: int, bb: int, scheduler: str | None, out: Path) -> float:
    cmd = [str(ROOT / ".venv/bin/yaw-retuner"), "evaluate", "--experiment", "e3", "--windows", str(windows),
           "--bb-windows", str(bb), "--out", str(out)] + (["--scheduler", scheduler] if scheduler else [])
    t0 = time.perf_counter()
    subprocess.run(cmd, check=True, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                   env={**os.environ, "TQDM_DISABLE": "1"})
    return time.perf_counter() - t0


def differences(a: dict, b: dict) -> list[str]:
    """The figures (times left out) in which two results.json differ; BB's to 1e-6 relative."""
    out = []
    for g, ga in a["groups"].items():
        for m, fa in ga["methods"].items():
            for k, va in fa.items():
                vb = b["groups"][g]["methods"][m][k]
                if "seconds" in k or va == vb:
                    continue
                if m == "BB" and isinstance(va, float) and isinstance(vb, float) and math.isclose(va, vb, rel_tol=1e-6):
                    continue
                out.append(f"{g} / {m} / {k}: {va} against {vb}")
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--windows", type=int, default=240)
    ap.add_argument("--bb-windows", type=int, default=60)
    ap.add_argument("--schedulers", nargs="+", default=["local:2", "local:1"])
    ap.add_argument("--json", help="write the result here too")
    a = ap.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        serial_s = run(a.windows, a.bb_windows, None, Path(tmp) / "serial")
        serial = json.loads((Path(tmp) / "serial" / "results.json").read_text())
        print(f"serial: {serial_s:.0f} s", file=sys.stderr, flush=True)
        rows = {"serial": {"wall_s": round(serial_s, 1), "ratio_to_serial": 1.0}}
        for s in a.schedulers:
            wall = run(a.windows, a.bb_windows, s, Path(tmp) / s.replace(":", "_"))
            other = json.loads((Path(tmp) / s.replace(":", "_") / "results.json").read_text())
            diff = differences(serial, other)
            rows[s] = {"wall_s": round(wall, 1), "ratio_to_serial": round(wall / serial_s, 3),
                       "figures_equal_to_serial": not diff, "differences": diff[:20]}
            print(f"{s}: {wall:.0f} s ({wall / serial_s:.2f} x serial), equal: {not diff}", file=sys.stderr,
                  flush=True)
    res = {"date": datetime.date.today().isoformat(), "cpus": os.cpu_count(), "windows_per_group": a.windows,
           "bb_windows_per_group": a.bb_windows, "groups": len(serial["groups"]), "runs": rows}
    print(json.dumps(res, indent=1))
    if a.json:
        Path(a.json).write_text(json.dumps(res, indent=1) + "\n")


if __name__ == "__main__":
    main()
