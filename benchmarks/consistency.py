"""The tuner's consistency check on the default model (the E2 WaveNet), measured.

    .venv/bin/python benchmarks/consistency.py [--windows 1000] [--off-windows 300] [--json FILE]

- In the family: fresh E2 windows (seed 424242, never trained on): the share the check accepts at the
  default limit, the residual ratio's percentiles (the limit is calibrated on them), and the plant estimate's
  accuracy (μ̂, ΔM̂) from the gains alone and after 1-2 Gauss-Newton steps.
- Off the family: the car at 20 m/s with linear tyres and 60 ms of actuator lag, or 4 samples of yaw-rate
  latency (E3's driver): the share refused, the share of the windows whose network gains would miss the
  spec on the true car (|PM − 80| > 5° or crossover off by > 15 %) that are refused, and the worst phase
  margin among the accepted ones.
- Refinement: the gains R(Θ̂) of the refined estimate against the network's own, and the full gray-box,
  on the same in-family windows, with their cost per window (one core).
"""
from __future__ import annotations

import argparse
import json
import time

import numpy as np


def _pct(a, q):
    return [round(float(v), 4) for v in np.percentile(a, q)]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--windows", type=int, default=1000)
    ap.add_argument("--off-windows", type=int, default=300)
    ap.add_argument("--graybox-windows", type=int, default=200)
    ap.add_argument("--json", help="write the figures here too")
    a = ap.parse_args()
    import torch
    torch.set_num_threads(1)
    from yaw_retuner.core.analysis import loop_margins_tf
    from yaw_retuner.core.car import Plants, transfer_functions
    from yaw_retuner.core.e2 import generate_e2
    from yaw_retuner.core.e3 import E3Spec, generate_e3
    from yaw_retuner.core.rule import tune
    from yaw_retuner.identification.consistency import check_consistency, twin_inverse
    from yaw_retuner.identification.graybox import graybox_fit
    from yaw_retuner.learning.predictor import Predictor
    from yaw_retuner.core.scenario import PAPER_TWIN
    from yaw_retuner.resources import shipped_model
    from yaw_retuner.retuner import TunerSettings

    limit = TunerSettings.consistency_limit
    p = Predictor(shipped_model(PAPER_TWIN.tuner_model), experiment="e2", threads=1)
    sigma = float(p.spec["noise_std"])
    inv = twin_inverse()
    out: dict = {"limit": limit, "model": p.path}

    d = generate_e2(a.windows, 424242)
    kp, ti = p.predict(d["u"], d["y"])
    fam = {}
    for steps in (0, 1, 2):
        t = []
        cs = []
        for i in range(a.windows):
            t0 = time.perf_counter()
            cs.append(check_consistency(d["u"][i], d["y"][i], kp[i], ti[i], sigma, inv, steps))
            t.append(time.perf_counter() - t0)
        ratio = np.array([c.ratio for c in cs])
        mu = np.array([c.mu for c in cs])
        dm = np.array([c.mass_delta for c in cs])
        g = tune(mu, dm)
        fam[steps] = {
            "accepted_share": float(np.mean(ratio <= limit)),
            "ratio_p50_p90_p98_p99_max": _pct(ratio, [50, 90, 98, 99, 100]),
            "mu_rms": float(np.sqrt(np.mean((mu - d["mu"]) ** 2))),
            "mass_delta_rms_kg": float(np.sqrt(np.mean((dm - d["mass_delta"]) ** 2))),
            "rule_of_estimate_kp_rms_pct": float(100 * np.sqrt(np.mean((g.kp / d["kp"] - 1) ** 2))),
            "rule_of_estimate_ti_rms_pct": float(100 * np.sqrt(np.mean((g.ti / d["ti"] - 1) ** 2))),
            "check_ms_p50": float(1e3 * np.median(t)), "check_ms_p90": float(1e3 * np.percentile(t, 90))}
    out["in_family"] = {"windows": a.windows, "by_refine_steps": fam,
                        "network_kp_rms_pct": float(100 * np.sqrt(np.mean((kp / d["kp"] - 1) ** 2))),
                        "network_ti_rms_pct": float(100 * np.sqrt(np.mean((ti / d["ti"] - 1) ** 2)))}
    t = []
    p.predict(d["u"][:1], d["y"][:1])                    # warm-up
    for i in range(min(200, a.windows)):
        t0 = time.perf_counter()
        p.predict(d["u"][i:i + 1], d["y"][i:i + 1])
        t.append(time.perf_counter() - t0)
    out["in_family"]["network_ms_p50"] = float(1e3 * np.median(t))

    gb_t, gb_mu, gb_dm = [], [], []
    for i in range(min(a.graybox_windows, a.windows)):
        t0 = time.perf_counter()
        f = graybox_fit(d["u"][i], d["y"][i], estimate_x0=True)
        gb_t.append(time.perf_counter() - t0)
        gb_mu.append(f.mu)
        gb_dm.append(f.mass_delta)
    n = len(gb_t)
    g = tune(np.array(gb_mu), np.array(gb_dm))
    out["graybox"] = {"windows": n, "ms_p50": float(1e3 * np.median(gb_t)),
                      "mu_rms": float(np.sqrt(np.mean((np.array(gb_mu) - d["mu"][:n]) ** 2))),
                      "mass_delta_rms_kg": float(np.sqrt(np.mean((np.array(gb_dm) - d["mass_delta"][:n]) ** 2))),
                      "kp_rms_pct": float(100 * np.sqrt(np.mean((g.kp / d["kp"][:n] - 1) ** 2))),
                      "ti_rms_pct": float(100 * np.sqrt(np.mean((g.ti / d["ti"][:n] - 1) ** 2)))}

    off = {}
    for name, kw in (("actuator lag 60 ms", dict(actuator_lag_range=(0.06, 0.06), sensor_delays=(0,))),
                     ("4 samples of latency", dict(actuator_lag_range=(0.0, 0.0), sensor_delays=(4,)))):
        spec = E3Spec(speed_range=(20.0, 20.0), pacejka_fraction=0.0, **kw)
        e = generate_e3(a.off_windows, 7, spec)
        kp_o, ti_o = p.predict(e["u"], e["y"])
        ratio = np.array([check_consistency(e["u"][i], e["y"][i], kp_o[i], ti_o[i], sigma, inv,
                                            TunerSettings.refine_steps).ratio for i in range(a.off_windows)])
        plants = Plants.make(e["mu"], e["mass_delta"], e["speed"], e["actuator_lag"], e["sensor_delay"].astype(int),
                             model="car")
        m = loop_margins_tf(kp_o, ti_o, transfer_functions(plants))
        miss = (np.abs(m.phase_margin_deg - 80) > 5) | (np.abs(m.crossover_hz / e["crossover_hz"] - 1) > 0.15) \
            | ~m.stable
        refused = ratio > limit
        accepted_pm = m.phase_margin_deg[~refused]
        off[name] = {"windows": a.off_windows, "refused_share": float(refused.mean()),
                     "would_miss_spec": int(miss.sum()),
                     "of_those_refused_share": float(refused[miss].mean()) if miss.any() else None,
                     "ratio_p2_p10_p50": _pct(ratio, [2, 10, 50]),
                     "accepted_worst_pm_deg": float(np.nanmin(accepted_pm)) if accepted_pm.size else None,
                     "network_pm_worst_deg": float(np.nanmin(m.phase_margin_deg))}
    out["off_family"] = off
    print(json.dumps(out, indent=1))
    if a.json:
        from yaw_retuner.files import atomic_write_text
        atomic_write_text(a.json, json.dumps(out, indent=1) + "\n")


if __name__ == "__main__":
    main()
