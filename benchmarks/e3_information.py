"""Benchmark: how precisely can any estimator know the rule's gains from one E3 window? The Cramér-Rao bound
of the gains, window by window, against the accuracy targets of the models for the real car. Not a test: a
measurement.

    .venv/bin/python benchmarks/e3_information.py [--windows 1000] [--long-windows 300] [--seed 31]
                                                  [--json results/benchmarks/e3_information.json]

The E3 windows' only noise is the yaw-rate sensor's, white with σ = noise_std; the steer is measured. The
likelihood of a closed-loop window given Θ is then the output error's (the steer at k depends on the noise
before k only): `identification.information` computes the Fisher information of Θ and the bound on log kp
and log ki it sets (gᵀ I⁻¹ g, g the rule's gradient). Linear tyres only: the model is then exact, and the
bound is what an unbiased estimator with a perfect model can reach; the latency d is taken as known, which
only lowers the bound.

Cases: Θ = (μ, ΔM, τ) as the extended gray-box estimates it; τ known (measured once per car on the bench);
τ and ΔM known; longer windows (500, 1000 samples: the first samples of 1000-sample windows of the same
drives); and a PRBS dither added to the steer (0.25-1°). Reported per case: the rms over windows of the
bound's standard deviation (what an efficient estimator's rms error would be), its median, and the share of
windows whose bound allows ≤ 1 % on both kp and ki (the target).
"""
from __future__ import annotations

import argparse
import dataclasses
import json
import math
import time

import numpy as np

from yaw_retuner.core.car import ACTUATOR_LAG_RANGE
from yaw_retuner.core.e3 import E3Spec, generate_e3
from yaw_retuner.core.vehicle import MASS_DELTA_RANGE, MU_RANGE
from yaw_retuner.identification.information import PARAMS, car_information, gain_bound, log_gain_gradient

TARGET_PCT = 1.0
# The family's spread of each parameter as a Gaussian prior of the same variance (a uniform range of width w
# has variance w²/12): what the training set tells a learned estimator before it sees the window.
PRIOR_INFO = np.array([12.0 / (r[1] - r[0]) ** 2 for r in (MU_RANGE, MASS_DELTA_RANGE, ACTUATOR_LAG_RANGE)])
BINS = ((0.0, 1.0), (1.0, 3.0), (3.0, math.inf))    # bound on the worse of kp, ki [%]


def bounds(d: dict, n: int, sigma: float, known: tuple[str, ...] = (), prior: bool = False) -> dict[str, np.ndarray]:
    """Per window: the bound's standard deviation of log kp, log ki, log Ti and of each free parameter, over
    the window's first n samples (`prior`: the family's spread added to the information, PRIOR_INFO)."""
    grad = log_gain_gradient(d["mu"], d["mass_delta"], d["speed"], d["actuator_lag"], d["sensor_delay"])
    m = len(d["mu"])
    out = {k: np.full(m, np.nan) for k in ("kp", "ki", "ti", *PARAMS)}
    for i in range(m):
        theta = (d["mu"][i], d["mass_delta"][i], d["actuator_lag"][i])
        info = car_information(d["u"][i, :n], d["y_clean"][i, :n], float(d["speed"][i]), int(d["sensor_delay"][i]),
                               theta, sigma)
        b = gain_bound(info, grad[i], known, PRIOR_INFO if prior else None)
        out["kp"][i], out["ki"][i], out["ti"][i] = b.kp, b.ki, b.ti
        for j, p in enumerate(PARAMS):
            out[p][i] = b.theta[j]
    return out


def summary(b: dict[str, np.ndarray], known: tuple[str, ...]) -> dict:
    row = {}
    for g in ("kp", "ki", "ti"):
        s = b[g] * 100                                               # std of the log ≈ relative std, in %
        row[f"{g}_rms_pct"] = float(np.sqrt(np.mean(s * s)))
        row[f"{g}_median_pct"] = float(np.median(s))
    row["within_target_share"] = float(np.mean((b["kp"] * 100 <= TARGET_PCT) & (b["ki"] * 100 <= TARGET_PCT)))
    for p in PARAMS:
        if p not in known:
            row[f"{p}_rms"] = float(np.sqrt(np.mean(b[p] ** 2)))
    return row


def by_bound(model: str, d: dict, b: dict[str, np.ndarray]) -> list[dict]:
    """The model's rms errors on the same windows, grouped by the bound (Θ free) on the worse of kp and ki."""
    from yaw_retuner.learning.predictor import Predictor
    kp, ti = Predictor(model, experiment="e3", threads=1).predict(d["u"], d["y"], speed=d["speed"])
    e_kp, e_ki = kp / d["kp"] - 1.0, (kp / ti) / (d["kp"] / d["ti"]) - 1.0
    worse = np.maximum(b["kp"], b["ki"]) * 100
    rows = []
    for lo, hi in BINS:
        sel = (worse > lo) & (worse <= hi)
        rms = (lambda e: float(np.sqrt(np.mean(e[sel] ** 2)) * 100) if sel.any() else float("nan"))
        rows.append({"bound_pct": [lo, hi], "share": float(np.mean(sel)), "kp_rms_pct": rms(e_kp),
                     "ki_rms_pct": rms(e_ki), "bound_kp_rms_pct": rms(b["kp"]), "bound_ki_rms_pct": rms(b["ki"])})
        r = rows[-1]
        print(f"  bound {lo:g}-{hi:g} %: {100 * r['share']:5.1f} % of windows, model kp {r['kp_rms_pct']:.2f} % "
              f"ki {r['ki_rms_pct']:.2f} % (bound {r['bound_kp_rms_pct']:.2f} / {r['bound_ki_rms_pct']:.2f} %)",
              flush=True)
    return rows


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--windows", type=int, default=1000, help="250-sample windows (linear tyres)")
    ap.add_argument("--long-windows", type=int, default=300, help="1000-sample windows for the window-length cases")
    ap.add_argument("--seed", type=int, default=31)
    ap.add_argument("--model", default="models/e3_wavenet.pt", help="its errors on the same windows ('': none)")
    ap.add_argument("--json")
    args = ap.parse_args()
    if args.windows < 1 or args.long_windows < 1:
        ap.error("--windows and --long-windows must be positive")
    t_start = time.perf_counter()
    base = dataclasses.replace(E3Spec(), pacejka_fraction=0.0)
    sigma = base.noise_std
    cases = []

    def run(name: str, d: dict, n: int, known: tuple[str, ...] = (), prior: bool = False, **extra) -> dict:
        t0 = time.perf_counter()
        b = bounds(d, n, sigma, known, prior)
        row = {"case": name, "samples": n, "known": list(known), "prior": prior, **extra, **summary(b, known)}
        row["seconds"] = time.perf_counter() - t0
        cases.append(row)
        print(f"{name:<38} kp {row['kp_rms_pct']:6.2f} %  ki {row['ki_rms_pct']:6.2f} %  "
              f"(median {row['kp_median_pct']:.2f} / {row['ki_median_pct']:.2f} %)  "
              f"≤ 1 % on both: {100 * row['within_target_share']:5.1f} %", flush=True)
        return b

    d = generate_e3(args.windows, args.seed, base)
    free = run("window 250, mu, dM, tau free", d, 250)
    run("window 250, free, family spread as prior", d, 250, prior=True)
    run("window 250, tau known", d, 250, ("actuator_lag",))
    run("window 250, tau and dM known", d, 250, ("actuator_lag", "mass_delta"))
    long = generate_e3(args.long_windows, args.seed + 1, dataclasses.replace(base, window=1000))
    for n in (250, 500, 1000):
        run(f"window {n} (of 1000), mu, dM, tau free", long, n)
    run("window 1000, tau known", long, 1000, ("actuator_lag",))
    for deg in (0.25, 0.5):           # 1° pushes some slow, slippery windows past the lateral limit
        dither = dataclasses.replace(base, dither_amplitude_rad=math.radians(deg))
        dd = generate_e3(args.long_windows, args.seed + 2, dither)
        run(f"window 250, PRBS dither {deg:g} deg", dd, 250, dither_deg=deg)
    out = {"seed": args.seed, "windows": args.windows, "long_windows": args.long_windows, "noise_std": sigma,
           "target_pct": TARGET_PCT, "cases": cases}
    if args.model:
        out["model"] = {"path": args.model, "by_bound": by_bound(args.model, d, free)}
    out["seconds"] = time.perf_counter() - t_start
    if args.json:
        with open(args.json, "w") as f:
            json.dump(out, f, indent=1)


if __name__ == "__main__":
    main()
