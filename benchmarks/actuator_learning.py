"""Benchmark: the tuner learns an unmeasured car's actuator. Not a test: a measurement.

    .venv/bin/python benchmarks/actuator_learning.py [--cars 40] [--windows 24] [--seed 7] [--vehicle CAR]
                                                     [--model FILE] [--json FILE]

Each car: a lag τ drawn from {0, 10, 20, 30} ms and a latency d from {0, 1, 2}, linear or Pacejka tyres (every
other car), its windows fresh closed-loop E3 windows of that car on mixed roads, loads and speeds. Each car's
windows go, in order, through one tuner (`WindowTuner.evaluate`, log only, the shipped E3 WaveNet with both
interval calibrations), told nothing (learned), told the truth (told), and told wrongly (mistold: 20 ms / 1
for a car of 0 / 0 and the reverse, the two extreme cars). Reported per tyre model:
- learned: the share of cars whose pooled d is exact and τ within ±2 ms after ≤ 8 windows (`identify`'s
  computation: the pool over the first 8 windows), the windows the tuner needed to know the actuator, and
  from then on the accepted share, kp and ki rms against R of the true car, the share within 80 ± 3°, and
  the coverage of the 95 % intervals of kp, Ti and μ;
- told: the same figures with the truth told from the first window;
- mistold: the window of the WARN line, and the accepted share and the share within spec after it;
- tyres: the share of cars whose tyre model the pooled evidence named rightly, and after how many windows.
Targets: d exact and τ ± 2 ms from ≤ 8 windows in ≥ 95 % of cars;
then ≥ 95 % accepted, kp and ki ≤ 1 % rms, 100 % within spec; coverage 93-97 %; mistold: WARN within 8
windows, then ≥ 90 % accepted in spec.
"""
from __future__ import annotations

import argparse
import json
import time

import numpy as np

from yaw_retuner.core.car import Plants
from yaw_retuner.core.e3 import E3Spec, generate_e3
from yaw_retuner.core.scoring import score_gains
from yaw_retuner.core.vehicle import NOMINAL
from yaw_retuner.identification.intervals import calibrations_for
from yaw_retuner.learning.predictor import Predictor
from yaw_retuner.resources import shipped_model
from yaw_retuner.retuner import TunerSettings, WindowTuner

LAGS, DELAYS = (0.0, 0.01, 0.02, 0.03), (0, 1, 2)
TS_NS = 20_000_000


def _run(tuner: WindowTuner, w: dict) -> list:
    n = w["u"].shape[1]
    out = []
    for i in range(len(w["u"])):
        stamps = (np.arange(n, dtype=np.int64) + i * (n + 50)) * TS_NS
        for s in stamps:
            tuner.stream.speeds.add(int(s), float(w["speed"][i]))
        out.append(tuner.evaluate(stamps, w["u"][i], w["y"][i]))
    return out


def _score(results: list, w: dict, first: int, params=NOMINAL) -> dict:
    """Figures of the windows from `first` on (scored on the car `params`)."""
    sel = np.arange(len(results)) >= first
    ok = np.array([r.reason is None for r in results]) & sel
    kp = np.array([r.kp for r in results])
    ti = np.array([r.ti for r in results])
    plants = Plants.make(w["mu"], w["mass_delta"], w["speed"], w["actuator_lag"], w["sensor_delay"],
                         np.where(w["pacejka"], "pacejka", "linear"))
    s = score_gains(np.where(ok, kp, 1.0), np.where(ok, ti, 1.0), plants, params)
    cover = {}
    for name, truth in (("kp", w["kp"]), ("ti", w["ti"]), ("mu", w["mu"])):
        lo = np.array([(r.plant or {}).get(f"{name}_low", np.nan) for r in results])
        hi = np.array([(r.plant or {}).get(f"{name}_high", np.nan) for r in results])
        has = ok & np.isfinite(lo)
        cover[name] = [int(np.sum((truth[has] >= lo[has]) & (truth[has] <= hi[has]))), int(has.sum())]
    kinds = [r.kind or "refused" for r, on in zip(results, sel) if on and r.reason is not None]
    return {"windows": int(sel.sum()), "accepted": int(ok.sum()), "kp_err": s.kp_error[ok].tolist(),
            "refused": {k: kinds.count(k) for k in sorted(set(kinds))},
            "ki_err": s.ki_error[ok].tolist(), "in_spec": int(np.sum(s.meets_spec[ok])), "cover": cover}


def _merge(parts: list[dict]) -> dict:
    if not parts:
        return {}
    kp = np.concatenate([p["kp_err"] for p in parts])
    ki = np.concatenate([p["ki_err"] for p in parts])
    acc = sum(p["accepted"] for p in parts)
    out = {"windows": sum(p["windows"] for p in parts), "accepted": acc,
           "accepted_share": acc / max(sum(p["windows"] for p in parts), 1),
           "kp_rms_pct": float(100 * np.sqrt(np.mean(kp ** 2))) if kp.size else None,
           "ki_rms_pct": float(100 * np.sqrt(np.mean(ki ** 2))) if ki.size else None,
           "in_spec_share": sum(p["in_spec"] for p in parts) / max(acc, 1), "coverage": {},
           "refused": {k: sum(p["refused"].get(k, 0) for p in parts) for k in sorted({k for p in parts
                                                                                      for k in p["refused"]})}}
    for name in ("kp", "ti", "mu"):
        hit, n = (sum(p["cover"][name][k] for p in parts) for k in (0, 1))
        out["coverage"][name] = hit / n if n else None
    return out


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--cars", type=int, default=40)
    ap.add_argument("--windows", type=int, default=24)
    ap.add_argument("--seed", type=int, default=7)
    ap.add_argument("--vehicle", default="", help="the cars' vehicle file or shipped name (default the paper's car)")
    ap.add_argument("--model", default="", help="an E3 model with both calibrations beside it (default the shipped "
                    "E3 WaveNet)")
    ap.add_argument("--json", help="also write the result to this file")
    a = ap.parse_args()
    from yaw_retuner.core.vehicle_file import vehicle_of
    veh = vehicle_of(a.vehicle)
    import torch
    torch.set_num_threads(1)
    model = a.model or str(shipped_model("e3_wavenet.pt"))
    p = Predictor(model, experiment="e3", threads=1)
    cals, _ = calibrations_for(model, "", ("known", "estimated"))
    rng = np.random.default_rng(a.seed)
    per = {t: {"found8": 0, "cars": 0, "known_after": [], "learned": [], "told": [], "mistold": [],
               "tyres_named_after": [], "tyres_right": 0} for t in ("linear", "pacejka")}
    t0 = time.perf_counter()
    for car in range(a.cars):
        tyre = "pacejka" if car % 2 else "linear"
        lag, delay = float(rng.choice(LAGS)), int(rng.choice(DELAYS))
        w = generate_e3(a.windows, seed=a.seed * 1000 + car, spec=E3Spec(
            actuator_lag_range=(lag, lag), sensor_delays=(delay,), pacejka_fraction=float(tyre == "pacejka"),
            vehicle=veh.params, speed_range=veh.speed_range))
        g = per[tyre]
        g["cars"] += 1
        tuner = WindowTuner(p, TunerSettings(vehicle=a.vehicle, apply_mode="log_only"), cals)
        res = _run(tuner, w)
        learned = tuner.learner.learned
        # known after this many windows: the later ones are judged with the learned actuator
        known_at = next((i + 1 for i, r in enumerate(res) if (r.plant or {}).get("actuator_state") == 1.0), None)
        ok8 = learned is not None and known_at is not None and known_at <= 8 and learned.delay == delay \
            and abs(learned.lag - lag) <= 0.002
        g["found8"] += int(ok8)
        g["known_after"].append(known_at)
        # the tyre model: the window after which the pooled evidence named it, and whether rightly
        named_at = next((i + 1 for i, r in enumerate(res) if (r.plant or {}).get("tyres_state", 0.0) > 0), None)
        named = tuner.learner.tyres.decided(tuner.settings)
        g["tyres_named_after"].append(named_at)
        g["tyres_right"] += int(named == tyre)
        if known_at is not None:
            g["learned"].append(_score(res, w, known_at, veh.params))
        told = WindowTuner(p, TunerSettings(vehicle=a.vehicle, apply_mode="log_only", actuator_lag=lag,
                                            sensor_delay=delay), cals)
        g["told"].append(_score(_run(told, w), w, 0, veh.params))
        if (lag, delay) in ((0.0, 0), (0.02, 1)):
            wrong = (0.02, 1) if (lag, delay) == (0.0, 0) else (0.0, 0)
            mt = WindowTuner(p, TunerSettings(vehicle=a.vehicle, apply_mode="log_only", actuator_lag=wrong[0],
                                              sensor_delay=wrong[1]), cals)
            said = []
            mt.learner.warn = said.append
            rs = _run(mt, w)
            warn_at = next((i + 1 for i, r in enumerate(rs) if (r.plant or {}).get("actuator_state") == 1.0), None)
            g["mistold"].append({"lag": lag, "delay": delay, "warned": any("disagrees" in s for s in said),
                                 "warn_window": warn_at,
                                 **({} if warn_at is None else _merge([_score(rs, w, warn_at, veh.params)]))})
        print(f"car {car:2d} {tyre:7s} lag {1e3 * lag:4.0f} ms d {delay}: known after {known_at} windows, "
              f"learned {'%.1f' % (1e3 * learned.lag) if learned else '-'} ms / {learned.delay if learned else '-'}"
              f" {'ok' if ok8 else 'MISSED'}; tyres {named or '-'} after {named_at} windows", flush=True)
    out = {"cars": a.cars, "windows_per_car": a.windows, "seed": a.seed, "vehicle": veh.name, "model": model,
           "seconds": time.perf_counter() - t0}
    for tyre, g in per.items():
        out[tyre] = {"cars": g["cars"], "found_within_8_share": g["found8"] / max(g["cars"], 1),
                     "known_after_windows": g["known_after"], "learned": _merge(g["learned"]),
                     "told": _merge(g["told"]), "mistold": g["mistold"],
                     "tyres_right_share": g["tyres_right"] / max(g["cars"], 1),
                     "tyres_named_after_windows": g["tyres_named_after"]}
        print(tyre, json.dumps({k: v for k, v in out[tyre].items() if k != "known_after_windows"}, indent=1))
    if a.json:
        with open(a.json, "w") as f:
            json.dump(out, f, indent=1)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
