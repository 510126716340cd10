"""Benchmark: a model of the real-car family on fresh E3 windows, per tyre model, against the rule on the true
plant and against the extended gray-box on the same windows. Not a test: a measurement.

    .venv/bin/python benchmarks/e3_accuracy.py [--model models/e3_wavenet.pt] [--windows 1000] [--seed 31]
                                               [--graybox-windows 1000] [--refine-steps 2] [--json FILE]

Per tyre model: rms relative error of kp, ki = kp/Ti and Ti against R of docs/design.md §13; the share of
windows whose gains have a gain crossover within 80 ± 3° and none below 70° (and a stable loop); the plant
estimates' accuracy; the extended gray-box (μ, ΔM, τ, d at the known speed) on the first --graybox-windows
of the same windows and the ratio of the errors; inference per window (p50, one thread, one window at a
time) and batched; the tuner's estimate (the network refined on the window by the car's output error, gains
of the refined car), with the car's actuator lag and latency estimated or known. Targets: kp and ki rms ≤ 1 %
each, ≥ 99 % of windows within the spec, inference ≤ 0.5 ms p50.
"""
from __future__ import annotations

import argparse
import dataclasses
import json
import time

import numpy as np

from yaw_retuner.core.car import Plants
from yaw_retuner.core.e3 import E3Spec, generate_e3
from yaw_retuner.core.scoring import score_gains
from yaw_retuner.learning.predictor import Predictor

TARGETS = {"kp_rms_pct": 1.0, "ki_rms_pct": 1.0, "meets_spec_share": 0.99, "inference_p50_ms": 0.5}


def _rms(e) -> float:
    e = np.asarray(e)[np.isfinite(e)]
    return float(np.sqrt(np.mean(e * e)) * 100) if e.size else float("nan")


def _figures(kp, ti, plants: Plants) -> dict:
    s = score_gains(kp, ti, plants)
    return {"kp_rms_pct": _rms(s.kp_error), "ki_rms_pct": _rms(s.ki_error), "ti_rms_pct": _rms(s.ti_error),
            "meets_spec_share": float(np.mean(s.meets_spec)), "pm_median_deg": float(np.nanmedian(s.phase_margin_deg)),
            "pm_worst_deg": float(np.nanmin(s.phase_margin_deg)), "unstable": int(np.sum(~s.stable))}


def _graybox(d: dict, n: int) -> tuple[np.ndarray, np.ndarray, float]:
    from yaw_retuner.core.car import transfer_functions
    from yaw_retuner.core.rule import tune_transfer_functions
    from yaw_retuner.identification.graybox import car_graybox_fit
    kp, ti, secs = np.full(n, np.nan), np.full(n, np.nan), []
    for i in range(n):
        t0 = time.perf_counter()
        f = car_graybox_fit(d["u"][i], d["y"][i], float(d["speed"][i]))
        g = tune_transfer_functions(transfer_functions(Plants.make(f.mu, f.mass_delta, float(d["speed"][i]),
                                                                   f.actuator_lag, f.sensor_delay)))
        secs.append(time.perf_counter() - t0)
        kp[i], ti[i] = g.kp[0], g.ti[0]
    return kp, ti, float(np.median(secs))


def _tuner(p: Predictor, d: dict, known: bool, steps: int, cal=None) -> dict:
    """The tuner's own judgement of each window (`retuner.judge_windows`: the network, then `steps` refinement
    steps of the car's output error, gains R of the refined car; the signal checks off), with the car's
    actuator lag and latency known (as a user who measured them sets them) or estimated; with `cal` (the
    model's interval calibration for this setting) the judgement includes the intervals."""
    from yaw_retuner.retuner import judge_windows
    return judge_windows(p, d["u"], d["y"], d["speed"], d["actuator_lag"] if known else None,
                         d["sensor_delay"] if known else None, steps, intervals=cal)


def _coverage(r: dict, d: dict) -> dict:
    """Of the windows the tuner accepted (`r`: `_tuner`'s output): the share whose true value lies in the
    published 95 % interval, per quantity, and the intervals' half-widths."""
    ok = (r["kind"] == "") & np.isfinite(r["kp_low"])
    truth = {"kp": d["kp"], "ti": d["ti"], "mu": d["mu"], "mass_delta": d["mass_delta"]}
    out = {f"{k}_covered_share": float(np.mean((r[f"{k}_low"][ok] <= truth[k][ok])
                                               & (truth[k][ok] <= r[f"{k}_high"][ok]))) for k in truth}
    out.update(intervals_of=int(ok.sum()), kp_halfwidth_median_pct=float(np.median(r["kp_halfwidth"][ok]) * 100),
               ti_halfwidth_median_pct=float(np.median(r["ti_halfwidth"][ok]) * 100),
               halfwidth_max_pct=float(np.max(np.maximum(r["kp_halfwidth"][ok], r["ti_halfwidth"][ok])) * 100),
               refused_for_width=int(np.sum(r["kind"] == "interval")))
    return out


OFF_FAMILY = {"actuator lag 60 ms": {"actuator_lag_range": (0.06, 0.06)},
              "latency 4 samples": {"sensor_delays": (4,)},
              "Pacejka at 1.3 μg": {"pacejka_fraction": 1.0, "max_lateral_fraction": 1.3,
                                    "request_fraction_range": (1.1, 1.3)}}


def _off_family(p: Predictor, n: int, seed: int, steps: int) -> dict:
    """Cars outside the family: how many windows the tuner refuses (its consistency check), and how the gains
    of those it accepts do on the true car, with the actuator estimated and known."""
    out = {}
    for name, change in OFF_FAMILY.items():
        spec = dataclasses.replace(E3Spec(), **change)
        d = generate_e3(n, seed + 7, spec)
        plants = Plants.make(d["mu"], d["mass_delta"], d["speed"], d["actuator_lag"], d["sensor_delay"],
                             d["pacejka"])
        for known in (False, True):
            r = _tuner(p, d, known, steps)
            kp, ti, refused = r["kp"], r["ti"], int(np.sum(r["kind"] != ""))
            ok = np.isfinite(kp)
            fig = _figures(kp[ok], ti[ok], plants.subset(np.flatnonzero(ok))) if ok.any() else {}
            out[f"{name}, actuator {'known' if known else 'estimated'}"] = {
                "refused_share": refused / n, "accepted_meets_spec_share": fig.get("meets_spec_share"),
                "accepted_pm_worst_deg": fig.get("pm_worst_deg")}
            print(f"{name}, actuator {'known' if known else 'estimated'}: {100 * refused / n:.1f} % refused; "
                  f"of the accepted {100 * fig.get('meets_spec_share', float('nan')):.1f} % within the spec, "
                  f"worst PM {fig.get('pm_worst_deg', float('nan')):.1f}°", flush=True)
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--model", default="models/e3_wavenet.pt")
    ap.add_argument("--windows", type=int, default=1000)
    ap.add_argument("--seed", type=int, default=31, help="test windows' seed (training uses 21 and its fresh seeds)")
    ap.add_argument("--graybox-windows", type=int, default=1000)
    ap.add_argument("--refine-steps", type=int, default=2, help="the tuner's car_refine_steps")
    ap.add_argument("--off-family", type=int, default=300, metavar="N",
                    help="windows per off-family case (60 ms lag, 4 samples latency, Pacejka at 1.3 μg; 0: none)")
    ap.add_argument("--json")
    args = ap.parse_args()
    p = Predictor(args.model, experiment="e3", threads=1)
    from yaw_retuner.identification.intervals import calibration_for
    cals, paths = {}, {}                    # the model's own calibration per actuator setting, if any
    for setting in ("known", "estimated"):
        cals[setting], paths[setting] = calibration_for(args.model, "", setting)
    out = {"model": args.model, "windows": args.windows, "seed": args.seed, "targets": TARGETS, "tyres": {},
           "intervals": {k: v or None for k, v in paths.items()}}
    for tyre, frac in (("linear", 0.0), ("pacejka", 1.0)):
        spec = dataclasses.replace(E3Spec(), pacejka_fraction=frac)
        d = generate_e3(args.windows, args.seed, spec)
        plants = Plants.make(d["mu"], d["mass_delta"], d["speed"], d["actuator_lag"], d["sensor_delay"], d["pacejka"])
        p.predict(d["u"][:1], d["y"][:1], speed=d["speed"][:1])
        t0 = time.perf_counter()
        est = p.predict_plant(d["u"], d["y"], speed=d["speed"])
        batched_ms = (time.perf_counter() - t0) / args.windows * 1e3
        single = []
        for i in range(min(200, args.windows)):
            t0 = time.perf_counter()
            p.predict(d["u"][i:i + 1], d["y"][i:i + 1], speed=d["speed"][i:i + 1])
            single.append(time.perf_counter() - t0)
        net = _figures(est["kp"], est["ti"], plants)
        net.update(inference_p50_ms=float(np.median(single) * 1e3), inference_batched_ms=batched_ms)
        net["plant"] = {k: float(np.sqrt(np.mean((est[k] - d[k]) ** 2))) for k in p.normaliser.aux}
        if "sensor_delay" in est:
            net["plant"]["sensor_delay_correct_share"] = float(
                np.mean(np.round(est["sensor_delay"]) == d["sensor_delay"]))
        row = {"network": net}
        for key, known in (("tuner_refined", False), ("tuner_refined_known_actuator", True)):
            c = cals["known" if known else "estimated"]
            c = c if c is not None and c.actuator == ("known" if known else "estimated") else None
            t = _tuner(p, d, known, args.refine_steps, c)
            kp, ti, sec, refused = t["kp"], t["ti"], float(np.median(t["seconds"])), int(np.sum(t["kind"] != ""))
            ok = np.isfinite(kp)
            row[key] = {**_figures(kp[ok], ti[ok], plants.subset(np.flatnonzero(ok))), "seconds_median": sec,
                        "refused": refused, "refine_steps": args.refine_steps}
            r = row[key]
            if c is not None:
                r["intervals"] = _coverage(t, d)
                print(f"{tyre}: intervals ({c.source}): {r['intervals']}", flush=True)
            print(f"{tyre}: tuner, {args.refine_steps} refinement steps, actuator lag and latency "
                  f"{'known' if known else 'estimated'}: kp {r['kp_rms_pct']:.2f} %, ki {r['ki_rms_pct']:.2f} %, "
                  f"within spec {100 * r['meets_spec_share']:.1f} % (of the accepted), worst PM "
                  f"{r['pm_worst_deg']:.1f}°, {sec * 1e3:.1f} ms/window, {refused} refused", flush=True)
        n = min(args.graybox_windows, args.windows)
        if n:
            kp, ti, sec = _graybox(d, n)
            gb = _figures(kp, ti, plants.subset(np.arange(n)))
            gb["seconds_median"] = sec
            row["graybox_ext"] = gb
            sub = _figures(est["kp"][:n], est["ti"][:n], plants.subset(np.arange(n)))
            row["ratio_network_to_graybox"] = {k: sub[k] / gb[k] for k in ("kp_rms_pct", "ki_rms_pct", "ti_rms_pct")}
        out["tyres"][tyre] = row
        print(f"{tyre}: network kp {net['kp_rms_pct']:.2f} %, ki {net['ki_rms_pct']:.2f} %, "
              f"Ti {net['ti_rms_pct']:.2f} %, "
              f"within spec {100 * net['meets_spec_share']:.1f} %, PM median {net['pm_median_deg']:.1f}°, worst "
              f"{net['pm_worst_deg']:.1f}°, inference p50 {net['inference_p50_ms']:.3f} ms (batched "
              f"{net['inference_batched_ms']:.3f} ms); plant {net['plant']}")
        if n:
            print(f"{tyre}: extended gray-box ({n} windows) kp {gb['kp_rms_pct']:.2f} %, ki {gb['ki_rms_pct']:.2f} %, "
                  f"within spec {100 * gb['meets_spec_share']:.1f} %, {gb['seconds_median'] * 1e3:.0f} ms/window")
    if args.off_family:
        out["off_family"] = _off_family(p, args.off_family, args.seed, args.refine_steps)
    if args.json:
        with open(args.json, "w") as f:
            json.dump(out, f, indent=1)


if __name__ == "__main__":
    main()
