"""The tuner's trust checks on the default model (the E2 WaveNet), measured with the tuner's own decision code.

    .venv/bin/python benchmarks/trust.py [--windows 1000] [--off-windows 300] [--json FILE]

Every window goes through `WindowTuner.judge` (what the node, the replay and `predict --checks` run) with the
shipped settings and interval calibration (models/e2_wavenet.intervals.json, calibrated on seed 5151):
- in the family: fresh E2 windows (seed 424242): the share accepted, why the others were refused, the
  coverage of the 95 % intervals of kp, Ti, μ and ΔM, the accuracy of μ̂ and ΔM̂, the worst phase margin the
  accepted gains give the true plant;
- off the family (the car at 20 m/s, linear tyres): 60 ms of actuator lag, 4 samples of yaw-rate latency: the
  share refused, the share refused of those whose gains would miss the spec (|PM − 80| > 5° or crossover
  off by > 15 %), the worst phase margin among the accepted;
- past the friction limit: the car with Pacejka tyres driven to 1.3 μg: the share refused;
- cost: `evaluate` per window (every check, the network, the decision), one core, p50 and p90.
"""
from __future__ import annotations

import argparse
import json
import time
from dataclasses import asdict

import numpy as np


def _pct(a, q):
    return [round(float(v), 4) for v in np.percentile(a, q)]


def _judge(tuner, u, y):
    stamps = np.arange(u.shape[1], dtype=np.int64) * 20_000_000
    return [tuner.judge(stamps, u[i], y[i], np.full(u.shape[1], np.nan)) for i in range(len(u))]


def _kinds(verdicts):
    kinds = [v.kind for v in verdicts if v.reason is not None]
    return {k: kinds.count(k) for k in sorted(set(kinds))}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--windows", type=int, default=1000)
    ap.add_argument("--off-windows", type=int, default=300)
    ap.add_argument("--timed-windows", type=int, default=300)
    ap.add_argument("--json", help="write the figures here too")
    a = ap.parse_args()
    import torch
    torch.set_num_threads(1)
    from yaw_retuner.core.analysis import loop_margins, loop_margins_tf
    from yaw_retuner.core.car import Plants, transfer_functions
    from yaw_retuner.core.e2 import generate_e2
    from yaw_retuner.core.e3 import E3Spec, generate_e3
    from yaw_retuner.core.vehicle import discrete_matrices
    from yaw_retuner.learning.predictor import Predictor
    from yaw_retuner.core.scenario import PAPER_TWIN
    from yaw_retuner.resources import shipped_model
    from yaw_retuner.retuner import offline_tuner

    model = str(shipped_model(PAPER_TWIN.tuner_model))
    p = Predictor(model, experiment="e2", threads=1)
    tuner = offline_tuner(p, model, "")
    calibration = next(iter(tuner.family.calibrations.values()), None)
    out: dict = {"model": "models/" + shipped_model(PAPER_TWIN.tuner_model).name, "settings": asdict(tuner.settings),
                 "intervals": calibration.to_dict() if calibration else None}

    d = generate_e2(a.windows, 424242)
    vs = _judge(tuner, d["u"], d["y"])
    ok = np.array([v.reason is None for v in vs])
    signal_ok = np.array([v.kind not in ("window", "speed") for v in vs])
    # The signal checks (excitation, saturation: the tuner's gate before the trust checks) refuse some windows of the
    # family; the trust checks' share is of the windows they pass.
    fam = {"windows": a.windows, "accepted_share": float(ok.mean()), "refused_by": _kinds(vs),
           "passed_signal_checks": int(signal_ok.sum()),
           "trust_accepted_share_of_those": float(ok[signal_ok].mean()) if signal_ok.any() else None}
    acc = [i for i in range(a.windows) if ok[i]]
    if calibration is not None and acc:
        cover = {}
        for name, truth in (("kp", d["kp"]), ("ti", d["ti"]), ("mu", d["mu"]), ("mass_delta", d["mass_delta"])):
            lo = np.array([vs[i].plant[f"{name}_low"] for i in acc])
            hi = np.array([vs[i].plant[f"{name}_high"] for i in acc])
            cover[name] = float(np.mean((truth[acc] >= lo) & (truth[acc] <= hi)))
        fam["interval_coverage"] = cover
        w = np.array([[vs[i].plant["kp_halfwidth"], vs[i].plant["ti_halfwidth"]] for i in acc])
        fam["interval_halfwidth_pct_p50_p99_max"] = {"kp": _pct(100 * w[:, 0], [50, 99, 100]),
                                                     "ti": _pct(100 * w[:, 1], [50, 99, 100])}
    mu = np.array([vs[i].plant["mu"] for i in acc])
    dm = np.array([vs[i].plant["mass_delta"] for i in acc])
    fam["mu_rms"] = float(np.sqrt(np.mean((mu - d["mu"][acc]) ** 2)))
    fam["mass_delta_rms_kg"] = float(np.sqrt(np.mean((dm - d["mass_delta"][acc]) ** 2)))
    kp = np.array([vs[i].kp for i in acc])
    ti = np.array([vs[i].ti for i in acc])
    fam["kp_rms_pct"] = float(100 * np.sqrt(np.mean((kp / d["kp"][acc] - 1) ** 2)))
    fam["ti_rms_pct"] = float(100 * np.sqrt(np.mean((ti / d["ti"][acc] - 1) ** 2)))
    m = loop_margins(kp, ti, *discrete_matrices(d["mu"][acc], d["mass_delta"][acc]), 0.02)
    fam["accepted_worst_pm_deg"] = float(np.nanmin(m.phase_margin_deg))
    out["in_family"] = fam
    # The excitation check's frequency floor switched off: do the intervals take its place?
    loose = offline_tuner(p, model, "")
    loose.update(min_steer_frequency_hz=0.0)
    vl = _judge(loose, d["u"], d["y"])
    okl = np.array([v.reason is None for v in vl])
    accl = np.flatnonzero(okl)
    kpl = np.array([vl[i].kp for i in accl])
    inside = [(d["kp"][i] >= vl[i].plant["kp_low"]) & (d["kp"][i] <= vl[i].plant["kp_high"]) for i in accl] \
        if calibration is not None else []
    out["in_family_without_frequency_floor"] = {
        "accepted_share": float(okl.mean()), "refused_by": _kinds(vl),
        "kp_interval_coverage": float(np.mean(inside)) if len(inside) else None,
        "kp_rms_pct": float(100 * np.sqrt(np.mean((kpl / d["kp"][accl] - 1) ** 2)))}

    cases = {"actuator lag 60 ms": E3Spec(speed_range=(20.0, 20.0), pacejka_fraction=0.0,
                                          actuator_lag_range=(0.06, 0.06), sensor_delays=(0,)),
             "4 samples of latency": E3Spec(speed_range=(20.0, 20.0), pacejka_fraction=0.0,
                                            actuator_lag_range=(0.0, 0.0), sensor_delays=(4,)),
             "Pacejka tyres at 1.3 mu g": E3Spec(speed_range=(20.0, 20.0), pacejka_fraction=1.0,
                                                 actuator_lag_range=(0.0, 0.0), sensor_delays=(0,),
                                                 request_fraction_range=(1.3, 1.3), max_lateral_fraction=10.0)}
    off = {}
    for name, spec in cases.items():
        e = generate_e3(a.off_windows, 7, spec)
        vs = _judge(tuner, e["u"], e["y"])
        refused = np.array([v.reason is not None for v in vs])
        kp_n, ti_n = p.predict(e["u"], e["y"])        # the network's gains, as applied without the checks
        plants = Plants.make(e["mu"], e["mass_delta"], e["speed"], e["actuator_lag"], e["sensor_delay"].astype(int),
                             model="car")                    # the linearised car: its margins are those of R
        mm = loop_margins_tf(kp_n, ti_n, transfer_functions(plants))
        miss = (np.abs(mm.phase_margin_deg - 80) > 5) | (np.abs(mm.crossover_hz / e["crossover_hz"] - 1) > 0.15) \
            | ~mm.stable
        pm_acc = mm.phase_margin_deg[~refused]
        off[name] = {"windows": a.off_windows, "refused_share": float(refused.mean()), "refused_by": _kinds(vs),
                     "would_miss_spec": int(miss.sum()),
                     "of_those_refused_share": float(refused[miss].mean()) if miss.any() else None,
                     "accepted_worst_pm_deg": float(np.nanmin(pm_acc)) if pm_acc.size else None,
                     "unchecked_worst_pm_deg": float(np.nanmin(mm.phase_margin_deg))}
    out["off_family"] = off

    timed = window_timer(tuner, d, min(a.timed_windows, a.windows))
    out["cost_ms"] = timed
    print(json.dumps(out, indent=1))
    if a.json:
        from yaw_retuner.files import atomic_write_text
        atomic_write_text(a.json, json.dumps(out, indent=1) + "\n")


def window_timer(tuner, d, n: int) -> dict:
    """`evaluate` per window (the node's whole decision, every check), and the network's share of it."""
    stamps = np.arange(d["u"].shape[1], dtype=np.int64) * 20_000_000
    tuner.evaluate(stamps, d["u"][0], d["y"][0])                      # warm-up
    total, net = [], []
    for i in range(n):
        t0 = time.perf_counter()
        r = tuner.evaluate(stamps, d["u"][i], d["y"][i])
        total.append(time.perf_counter() - t0)
        net.append(r.network_s)
    total, net = 1e3 * np.array(total), 1e3 * np.array(net)
    return {"windows": n, "evaluate_p50": float(np.median(total)), "evaluate_p90": float(np.percentile(total, 90)),
            "network_p50": float(np.median(net)), "checks_p50": float(np.median(total - net))}


if __name__ == "__main__":
    main()
