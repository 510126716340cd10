"""Benchmark: the tuner on cars other than the one its network was trained on. Not a test: a measurement.

    .venv/bin/python benchmarks/vehicles.py [--windows 200] [--seed 4242] [--sweep] [--model M] [--cars NAME…]
                                           [--json FILE]

For each shipped vehicle file (config/vehicles): fresh closed-loop E3 windows of that car from the project's own
simulator (mixed μ, ΔM, speeds, actuators, linear and Pacejka tyres; the driver adapts to the car), judged one by
one by the shipped E3 WaveNet's tuner (`WindowTuner.evaluate`, log only) told the car's file and each window's
actuator (lag and latency), fitting both tyre models on each window (`tyres: either`: the windows are of
different cars, so no evidence is pooled). Reported per car, over the windows the signal checks pass: the
accepted share, kp and ki rms against R of the true car (the window's label, design §13 on that car), the share
of accepted gains within 80 ± 3° at the crossover (scored on the true car), the refusals by kind, the coverage
of the 95 % intervals of kp, Ti and μ, and the same without the refinement's start scan (the network's μ
alone), which shows what the scan does.

`--sweep`: how far from the network's car the start still converges: the paper's car with its cornering
stiffnesses, its mass and inertia, or its weight distribution scaled, each judged as above on fewer windows.
Targets (issue: any car): ≥ 95 % accepted, kp and ki ≤ 1.5 % rms, 100 % within 80 ± 3°.
"""
from __future__ import annotations

import argparse
import json
import tempfile
import time
from dataclasses import replace
from pathlib import Path

import numpy as np

from yaw_retuner.core.car import Plants
from yaw_retuner.core.e3 import E3Spec, generate_e3
from yaw_retuner.core.scoring import score_gains
from yaw_retuner.core.vehicle import NOMINAL
from yaw_retuner.core.vehicle_file import Vehicle, load_vehicle, shipped_vehicles, write_vehicle
from yaw_retuner.identification.intervals import calibrations_for
from yaw_retuner.learning.predictor import Predictor
from yaw_retuner.resources import shipped_model
from yaw_retuner.identification import graybox
from yaw_retuner.retuner import TunerSettings, WindowTuner

TS_NS = 20_000_000


def judge_car(p, cals, vehicle: Vehicle, windows: int, seed: int, folder: str) -> dict:
    """Fresh windows of `vehicle`, each judged with its actuator told (the tuner reads the car from a file)."""
    path = vehicle.path or write_vehicle(vehicle, Path(folder) / f"{vehicle.name}.yaml")
    w = generate_e3(windows, seed=seed, spec=E3Spec(vehicle=vehicle.params, speed_range=vehicle.speed_range))
    # each window is another car of the family: its actuator told, both tyre models fitted (`either`), nothing
    # pooled across windows
    tuner = WindowTuner(p, TunerSettings(apply_mode="log_only", learn_actuator=False, probation=False,
                                         tyres="either", vehicle=str(path)), cals)
    n = w["u"].shape[1]
    res = []
    t0 = time.perf_counter()
    for i in range(windows):
        tuner.update(actuator_lag=float(w["actuator_lag"][i]), sensor_delay=int(w["sensor_delay"][i]))
        stamps = (np.arange(n, dtype=np.int64) + i * (n + 50)) * TS_NS
        for s in stamps:
            tuner.stream.speeds.add(int(s), float(w["speed"][i]))
        res.append(tuner.evaluate(stamps, w["u"][i], w["y"][i]))
    seconds = time.perf_counter() - t0
    plants = Plants.make(w["mu"], w["mass_delta"], w["speed"], w["actuator_lag"], w["sensor_delay"],
                         np.where(w["pacejka"], "pacejka", "linear"))
    ok = np.array([r.reason is None for r in res])
    signal = np.array([r.kind != "window" for r in res])
    kp = np.where(ok, [r.kp for r in res], 1.0)
    ti = np.where(ok, [r.ti for r in res], 1.0)
    s = score_gains(kp, ti, plants, params=vehicle.params)
    kp_err = kp / w["kp"] - 1
    ki_err = (kp / ti) / (w["kp"] / w["ti"]) - 1
    kinds = [r.kind for r in res if r.reason is not None and r.kind != "window"]
    cover = {}
    for name, truth in (("kp", w["kp"]), ("ti", w["ti"]), ("mu", w["mu"])):
        lo = np.array([(r.plant or {}).get(f"{name}_low", np.nan) for r in res])
        hi = np.array([(r.plant or {}).get(f"{name}_high", np.nan) for r in res])
        has = ok & np.isfinite(lo)
        cover[name] = float(np.mean((truth[has] >= lo[has]) & (truth[has] <= hi[has]))) if has.any() else None
    return {"windows": windows, "signal_ok": int(signal.sum()), "accepted": int(ok.sum()),
            "accepted_share": float(ok.sum() / max(signal.sum(), 1)),
            "kp_rms_pct": float(100 * np.sqrt(np.mean(kp_err[ok] ** 2))) if ok.any() else None,
            "ki_rms_pct": float(100 * np.sqrt(np.mean(ki_err[ok] ** 2))) if ok.any() else None,
            "in_spec_share": float(np.mean(s.meets_spec[ok])) if ok.any() else None,
            "refused": {k: kinds.count(k) for k in sorted(set(kinds))}, "ms_per_window": 1e3 * seconds / windows,
            "coverage": cover}


def line(name: str, r: dict) -> str:
    f = (lambda v: "-" if v is None else f"{v:.2f}")
    return (f"{name:22s} accepted {r['accepted']:3d}/{r['signal_ok']:3d} ({100 * r['accepted_share']:5.1f} %), kp "
            f"{f(r['kp_rms_pct'])} %, ki {f(r['ki_rms_pct'])} % rms, in spec "
            f"{'-' if r['in_spec_share'] is None else '%.1f' % (100 * r['in_spec_share'])} %, "
            f"refused {r['refused']}, coverage kp/Ti/mu "
            f"{'/'.join('-' if v is None else '%.0f' % (100 * v) for v in r['coverage'].values())} %, "
            f"{r['ms_per_window']:.1f} ms/window")


def sweep_cars() -> list[tuple[str, Vehicle]]:
    out = []
    for k in (0.4, 0.6, 1.5, 2.5):
        out.append((f"stiffness x{k:g}", replace(NOMINAL, cf_n_per_rad=NOMINAL.cf_n_per_rad * k,
                                                 cr_n_per_rad=NOMINAL.cr_n_per_rad * k)))
    for k in (0.6, 1.6, 2.2):
        out.append((f"mass, Jz x{k:g}", replace(NOMINAL, mass_kg=NOMINAL.mass_kg * k, jz_kgm2=NOMINAL.jz_kgm2 * k)))
    wheelbase = NOMINAL.lf_m + NOMINAL.lr_m
    for share in (0.40, 0.60):                       # lf / L: the front's share of the wheelbase
        out.append((f"lf/L {share:g}", replace(NOMINAL, lf_m=share * wheelbase, lr_m=(1 - share) * wheelbase)))
    return [(name, Vehicle(name.replace(" ", "_").replace(",", "").replace("/", "_").replace(".", "_"), params))
            for name, params in out]


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--windows", type=int, default=200)
    ap.add_argument("--seed", type=int, default=4242)
    ap.add_argument("--sweep", action="store_true", help="also the cars between the paper's and far from it")
    ap.add_argument("--model", default="", help="the model (default the shipped E3 WaveNet); its own calibrations")
    ap.add_argument("--cars", nargs="+", metavar="NAME", help="only these shipped cars (default all)")
    ap.add_argument("--json", help="also write the result to this file")
    a = ap.parse_args()
    import torch
    torch.set_num_threads(1)
    model = a.model or str(shipped_model("e3_wavenet.pt"))
    p = Predictor(model, experiment="e3", threads=1)
    cals, _ = calibrations_for(model, "", ("known", "estimated"))
    out = {"windows": a.windows, "seed": a.seed, "date": time.strftime("%Y-%m-%d"), "model": model, "cars": {},
           "sweep": {}}
    t0 = time.perf_counter()
    tmp = tempfile.mkdtemp(prefix="vehicles-")
    scan = graybox.START_MUS
    for name, path in shipped_vehicles().items():
        if a.cars and name not in a.cars:
            continue
        vehicle = load_vehicle(path)
        r = judge_car(p, cals, vehicle, a.windows, a.seed, tmp)
        graybox.START_MUS = np.empty(0)                # the network's μ alone: what the start scan adds
        r["without_start_scan"] = judge_car(p, cals, vehicle, a.windows, a.seed, tmp)
        graybox.START_MUS = scan
        out["cars"][name] = {"vehicle": vehicle.summary(), **r}
        print(line(name, r), flush=True)
        print(line("  without start scan", r["without_start_scan"]), flush=True)
    if a.sweep:
        for name, vehicle in sweep_cars():
            r = judge_car(p, cals, vehicle, a.windows // 2, a.seed + 1, tmp)
            out["sweep"][name] = {"vehicle": vehicle.summary(), **r}
            print(line(name, r), flush=True)
    out["seconds"] = time.perf_counter() - t0
    if a.json:
        with open(a.json, "w") as f:
            json.dump(out, f, indent=1)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
