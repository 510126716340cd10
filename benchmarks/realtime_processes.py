"""The README's four `ros2 run` lines in real time, four processes, recorded by a fifth.

    .venv/bin/python benchmarks/realtime_processes.py [--duration 120] [--mu 0.7] [--car demo]
                                                      [--drop-at 40 --drop-mu 0.45] [--json FILE]

Starts plant, reference, controller and tuner as separate processes in real-time mode (50 Hz on the wall
clock, the plant stamping sample k at t0 + k·Ts), a recorder beside them, lets them run `--duration` seconds
of wall time, stops them with SIGINT, and reports from the bag: the tuner's windows, how many it accepted and
why it rejected the others, the plant's stamp grid (steps off Ts), and the rms error of the accepted windows'
gains against R on the true plant, beside the same drive in lock-step in one process (the accuracy the
timing must not cost). Every node at its defaults (the tuner told nothing of the car's actuator: it learns it).
`--car demo`: the demo's car (20 ms lag, one sample of latency, Pacejka tyres); `--drop-at T --drop-mu M`: a
friction drop at T s of plant time (the plant's `events`), and the first window wholly after it scored against
R of the true car. Targets: ≥ 95 % of the windows accepted; the first window after the drop within 2 % of R,
none reverted; kp rms within 1.5× of lock-step on the same drive.
"""
from __future__ import annotations

import argparse
import collections
import json
import os
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

os.environ.setdefault("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")

from yaw_retuner.bags import read_bag  # noqa: E402
from yaw_retuner.core.plant_config import PlantHistory  # noqa: E402
from yaw_retuner.core.scenario import CAR  # noqa: E402
from yaw_retuner.demo_report import score_windows  # noqa: E402


def start(name: str, args: list[str], env: dict, log: Path) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "-m", f"yaw_retuner.nodes.{name}", "--ros-args", *args],
                            stdout=open(log, "w"), stderr=subprocess.STDOUT, env=env,
                            preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--duration", type=float, default=120.0, help="wall time of the run [s] (default 120)")
    ap.add_argument("--mu", type=float, default=0.7, help="road friction of the plant (default 0.7)")
    ap.add_argument("--domain", type=int, default=91, help="ROS_DOMAIN_ID of the run (default 91)")
    ap.add_argument("--car", choices=("default", "demo"), default="default",
                    help="default: the plant node's car (no lag, no latency, linear tyres); demo: the demo's car")
    ap.add_argument("--drop-at", type=float, default=0.0, help="a friction drop at this plant time [s] (0: none)")
    ap.add_argument("--drop-mu", type=float, default=0.45, help="the road friction after the drop (default 0.45)")
    ap.add_argument("--json", help="write the figures here")
    ap.add_argument("--keep", help="keep the bag and the logs in this directory")
    a = ap.parse_args()
    work = Path(a.keep) if a.keep else Path(tempfile.mkdtemp(prefix="rt_processes_"))
    work.mkdir(parents=True, exist_ok=True)
    env = dict(os.environ, PYTHONUNBUFFERED="1", ROS_DOMAIN_ID=str(a.domain), ROS_HOME=str(work / "ros_home"))
    bag = work / "bag"
    car = CAR.graph(tuner=None)["plant"] if a.car == "demo" else {}     # the demo's car: what differs from the node's
    events = [f"{a.drop_at:g} mu {a.drop_mu:g}"] if a.drop_at > 0 else []
    plant_args = [x for k, v in car.items() for x in ("-p", f"{k}:={v}")]
    if events:
        plant_args += ["-p", "events:=[" + ", ".join(f"'{e}'" for e in events) + "]"]
    lines = {  # the README's lines, and a recorder
        "recorder": ["-p", f"path:={bag}"],
        "tuner": [],
        "controller": ["-p", "mode:=realtime"],
        "reference": ["-p", "mode:=realtime", "-p", "profile:=random", "-p", "frequency_hz:=1.0"],
        "plant": ["-p", "mode:=realtime", "-p", f"mu:={a.mu}", *plant_args],
    }
    procs = {}
    for name, args in lines.items():
        procs[name] = start(name, args, env, work / f"{name}.log")
        time.sleep(3.0 if name == "tuner" else 1.0)                   # the listeners first
    t0 = time.monotonic()
    while time.monotonic() - t0 < a.duration:
        time.sleep(1.0)
        dead = [n for n, p in procs.items() if p.poll() is not None]
        if dead:
            raise SystemExit(f"{dead} exited early; logs in {work}")
    for name in ("plant", "reference", "controller", "tuner", "recorder"):
        procs[name].send_signal(signal.SIGINT)
        procs[name].wait(timeout=20)
    b = read_bag(bag)
    status = b.topics["/tuner/status"].messages
    reasons = collections.Counter()
    accepted = 0
    for m in status:
        msg = m.status[0].message
        if msg.startswith("rejected: "):
            reasons[msg.removeprefix("rejected: ").split(":")[0]] += 1
        else:
            accepted += 1
    windows = accepted + sum(reasons.values())
    y = b.topics["/yaw_rate"].arrays()["stamp_ns"]
    steps = np.diff(y) * 1e-9
    g = b.topics["/tuner/gains"].arrays()
    th = b.topics["/plant/theta"].arrays()
    truth = PlantHistory({"stamp_ns": th["stamp_ns"], **{k.removeprefix("position."): v for k, v in th.items()
                                                         if k.startswith("position.")}})
    start_ns = np.round(g["position.window_start_s"] * 1e9).astype(np.int64)
    rows = score_windows(truth, start_ns, g["stamp_ns"], g["position.kp"], g["position.ti"])
    steady = [r for r in rows if r["theta_constant"]]        # windows of one plant (not across the drop)
    kp_err = np.array([r["kp_error_pct"] for r in steady])
    ti_err = np.array([r["ti_error_pct"] for r in steady])
    out = {
        "duration_s": a.duration, "mu": a.mu, "samples": int(y.size), "sample_rate_hz": float(1 / np.mean(steps)),
        "stamp_steps_off_ts": int(np.count_nonzero(np.abs(steps - 0.02) > 1e-6)),
        "windows": windows, "accepted": accepted, "accepted_pct": 100.0 * accepted / windows if windows else None,
        "rejected_by_reason": dict(reasons),
        "rms_kp_error_pct": float(np.sqrt(np.mean(kp_err ** 2))) if steady else None,
        "rms_ti_error_pct": float(np.sqrt(np.mean(ti_err ** 2))) if steady else None,
        "plant_resyncs_logged": sum("re-anchored" in line for line in open(work / "plant.log")),
        "car": a.car, "reverted": int(np.sum(g["position.reverted"] == 1.0)) if "position.reverted" in g else 0,
        "learned": [line.strip() for line in open(work / "tuner.log") if "actuator" in line and "learn" in line],
    }
    timing = b.topics.get("/plant/timing")
    if timing is not None and timing.count:
        t = timing.arrays()
        out["late_steers"] = {"total": int(t["position.late_steers"].sum()),
                              "samples": int(t["position.samples"].sum()),
                              "missing": int(t["position.missing_steers"].sum()),
                              "max_late_ms": float(t["position.max_late_ms"].max()),
                              "per_250_samples": t["position.late_steers"].astype(int).tolist()}
    if a.drop_at > 0:                       # the drop's stamp: the truth's change of mu (stamps are wall-clock based)
        changed = np.flatnonzero(np.diff(th["position.mu"]) != 0)
        drop_ns = int(th["stamp_ns"][changed[0] + 1]) if changed.size else None
        out["drop_stamp_s"] = None if drop_ns is None else drop_ns * 1e-9
        after = [] if drop_ns is None else [i for i, s0 in enumerate(start_ns) if s0 >= drop_ns]
        out["first_window_after_drop"] = rows[after[0]] if after else None
        out["windows_after_drop"] = [{k: r[k] for k in ("kp_error_pct", "ti_error_pct")} for r in
                                     (rows[i] for i in after[:4])]
    # The same drive in lock-step in one process (the reference of accuracy): same plant, driver, model, seed.
    from yaw_retuner.demo_report import window_table
    from yaw_retuner.nodes.graph import Graph, GraphConfig
    cfg = GraphConfig(duration_s=round(y.size * 0.02, 2), log_level="error",
                      plant={"mu": a.mu, **car, "events": events}, reference={"profile": "random", "frequency_hz": 1.0})
    with Graph(cfg) as gr:
        gr.run(wall_timeout_s=600)
        table = [r for r in window_table(gr.nodes["monitor"].arrays()) if r["theta_constant"]]
        counts = dict(gr.nodes["tuner"].counts)
    lk = np.array([r["kp_error_pct"] for r in table])
    lt = np.array([r["ti_error_pct"] for r in table])
    out["lockstep_same_drive"] = {"windows": counts["windows"], "accepted": counts["published"],
                                  "rms_kp_error_pct": float(np.sqrt(np.mean(lk ** 2))) if table else None,
                                  "rms_ti_error_pct": float(np.sqrt(np.mean(lt ** 2))) if table else None}
    print(json.dumps(out, indent=1))
    if a.json:
        Path(a.json).parent.mkdir(parents=True, exist_ok=True)
        Path(a.json).write_text(json.dumps(out, indent=1) + "\n")


if __name__ == "__main__":
    main()
