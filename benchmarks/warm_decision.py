"""Experiment, not the product's path: a warm-started decision in steady driving. Not a test: a measurement.

    .venv/bin/python benchmarks/warm_decision.py [--windows 30] [--json FILE]

Four steady cars (linear tyres, lag 20 ms told, latency 1; one road, load and speed each), consecutive fresh
windows. For each window after the first:
- the full path, as the tuner refines today: the E3 network's start, two Levenberg-Marquardt steps of the car's
  output error (`car_refine`), R with its gradient on the refined car;
- the warm path: one Gauss-Newton step from the previous window's car (one evaluation: the car and its two
  forward-difference neighbours, `car_lm` with no iteration), the gains moved from the previous window's by R's gradient
  there (first order), no network and no rule.
Printed: both paths' kp and Ti rms against R of the true car, the first-order gains against R exactly at the warm
car, the warm gains against the full path's, and the p50 time of each (the checks of `judge` are in neither).
"""
from __future__ import annotations

import argparse
import json
import time

import numpy as np


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--windows", type=int, default=30)
    ap.add_argument("--json", help="also write the result to this file")
    a = ap.parse_args()
    import torch
    torch.set_num_threads(1)
    from yaw_retuner.core.blas import one_blas_thread
    one_blas_thread()
    from yaw_retuner.core.car import Plants
    from yaw_retuner.core.e3 import E3Spec, generate_e3
    from yaw_retuner.core.rule import tune_plants
    from yaw_retuner.identification.graybox import CAR_BOUNDS, car_lm, car_refine
    from yaw_retuner.identification.information import rule_with_gradient
    from yaw_retuner.learning.predictor import Predictor
    from yaw_retuner.resources import shipped_model
    from yaw_retuner.retuner.tuner import network_estimate
    e3 = Predictor(shipped_model("e3_wavenet.pt"), threads=1)
    lo, hi = CAR_BOUNDS[0][:2], CAR_BOUNDS[1][:2]
    rows = []
    for car, (mu, dm, v) in enumerate([(0.8, 100.0, 20.0), (0.45, 250.0, 15.0), (1.0, 0.0, 30.0), (0.6, 50.0, 25.0)]):
        w = generate_e3(a.windows, seed=100 + car, spec=E3Spec(
            mu_range=(mu, mu), mass_delta_range=(dm, dm), speed_range=(v, v), actuator_lag_range=(0.02, 0.02),
            sensor_delays=(1,), pacejka_fraction=0.0))
        truth = tune_plants(Plants.make(mu, dm, v, 0.02, 1))
        kp_t, ti_t = float(truth.kp[0]), float(truth.ti[0])
        prev = None
        for i in range(a.windows):
            u, y = w["u"][i], w["y"][i]
            t0 = time.perf_counter()
            th = network_estimate(e3, u, y, v, start_only=True)[2]
            f = car_refine(u, y, v, 1, (th["mu"], th["mass_delta"], 0.02), lag=0.02, iterations=2)
            kp_a, ti_a, _, grad_a = rule_with_gradient(f.mu, f.mass_delta, v, 0.02, 1)
            t_full = time.perf_counter() - t0
            if prev is None:
                prev = (np.array([f.mu, f.mass_delta, 0.02]), float(kp_a[0]), float(ti_a[0]), grad_a[0])
                continue
            t0 = time.perf_counter()
            theta = prev[0]
            _, r0, jac, _, _, _, _, scale = car_lm(u, y, v, 1, theta, lag=0.02, iterations=0)   # one evaluation
            step = np.linalg.solve(jac.T @ jac, -jac.T @ r0) * scale
            new = theta.copy()
            new[:2] = np.clip(theta[:2] + step, lo, hi)
            dl = prev[3][:, :2] @ (new[:2] - theta[:2])          # d(log kp, log ki) to first order
            kp_b = prev[1] * np.exp(dl[0])
            ti_b = kp_b / (prev[1] / prev[2] * np.exp(dl[1]))
            t_warm = time.perf_counter() - t0
            kp_e, ti_e, _, grad_e = rule_with_gradient(new[0], new[1], v, 0.02, 1)   # R exactly at the warm car
            rows.append([kp_a[0] / kp_t - 1, ti_a[0] / ti_t - 1, kp_b / kp_t - 1, ti_b / ti_t - 1,
                         kp_b / kp_e[0] - 1, ti_b / ti_e[0] - 1, kp_b / kp_a[0] - 1, t_full, t_warm])
            prev = (new, float(kp_e[0]), float(ti_e[0]), grad_e[0])
    r = np.array(rows)

    def rms(x):
        return float(100 * np.sqrt(np.mean(x ** 2)))

    out = {"windows": len(r), "full_kp_rms_pct": rms(r[:, 0]), "full_ti_rms_pct": rms(r[:, 1]),
           "warm_kp_rms_pct": rms(r[:, 2]), "warm_ti_rms_pct": rms(r[:, 3]),
           "first_order_kp_max_rel": float(np.max(np.abs(r[:, 4]))),
           "first_order_ti_max_rel": float(np.max(np.abs(r[:, 5]))), "warm_vs_full_kp_rms_pct": rms(r[:, 6]),
           "full_ms_p50": float(1e3 * np.median(r[:, 7])), "warm_ms_p50": float(1e3 * np.median(r[:, 8]))}
    print(f"{out['windows']} windows of 4 steady cars (linear tyres, lag 20 ms told, latency 1)")
    for path in ("full", "warm"):
        print(f"{path} path against R of the true car: kp {out[path + '_kp_rms_pct']:.3f} %, Ti "
              f"{out[path + '_ti_rms_pct']:.3f} % rms")
    print(f"first-order gains against R exactly at the warm car: kp {out['first_order_kp_max_rel']:.1e}, Ti "
          f"{out['first_order_ti_max_rel']:.1e} at most; warm against full kp "
          f"{out['warm_vs_full_kp_rms_pct']:.3f} % rms")
    print(f"p50: full {out['full_ms_p50']:.2f} ms, warm {out['warm_ms_p50']:.2f} ms "
          f"({out['full_ms_p50'] / out['warm_ms_p50']:.1f}x)")
    if a.json:
        with open(a.json, "w") as fh:
            json.dump(out, fh, indent=1)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
