"""Accuracy of the closed-loop (E2) models on fresh E2 windows, beside the gray-box on the same windows.

    .venv/bin/python benchmarks/e2_accuracy.py [--models models/e2_wavenet.pt models/e2_cnn.pt]
                                               [--scenarios 1000] [--seed 12] [--graybox 200]

The windows come from `generate_e2` with a seed neither training (11) nor validation used; the metric is
the paper's rms(1 − k/k̂)·100. The gray-box (output-error fit of μ, ΔM with the initial state estimated)
runs on the first --graybox windows; the models are also scored on that subset for a like-for-like line.
Each model is also scored on the windows the run-time tuner accepts (`core.window.check_window` with the
tuner's default checks — e.g. a steer rms frequency of at least 0.5 Hz): what the tuner publishes.
"""
from __future__ import annotations

import argparse
import json
import time
from collections import Counter

import numpy as np


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--models", nargs="+", default=["models/e2_wavenet.pt", "models/e2_cnn.pt"])
    ap.add_argument("--scenarios", type=int, default=1000)
    ap.add_argument("--seed", type=int, default=12)
    ap.add_argument("--graybox", type=int, default=200)
    args = ap.parse_args()
    import torch
    torch.set_num_threads(1)
    from yaw_retuner.core import tune
    from yaw_retuner.core.e2 import generate_e2
    from yaw_retuner.core.window import WindowChecks, check_window
    from yaw_retuner.identification.graybox import graybox_fit
    from yaw_retuner.learning.predictor import Predictor
    from yaw_retuner.learning.train import relative_rms_pct as rms

    d = generate_e2(args.scenarios, args.seed)
    g = min(args.graybox, args.scenarios)
    checks = WindowChecks()
    stamps = np.arange(checks.window, dtype=np.int64) * round(checks.ts_s * 1e9)
    reasons = [check_window(stamps, d["u"][i], d["y"][i], checks) for i in range(args.scenarios)]
    ok = np.array([r is None for r in reasons])
    out = {"scenarios": args.scenarios, "seed": args.seed, "tuner_accepts": int(ok.sum()),
           "tuner_rejects": dict(Counter(r.split(":")[0].split(" in ")[0] for r in reasons if r)), "models": {}}
    for path in args.models:
        p = Predictor(path, experiment="e2", ts_s=0.02, window=250)
        t0 = time.perf_counter()
        kp, ti = p.predict(d["u"], d["y"])
        dt = time.perf_counter() - t0
        err = np.maximum(np.abs(1 - d["kp"] / kp), np.abs(1 - d["ti"] / ti)) * 100
        out["models"][path] = {"kp_pct": rms(d["kp"], kp), "ti_pct": rms(d["ti"], ti),
                               **({"kp_pct_subset": rms(d["kp"][:g], kp[:g]), "ti_pct_subset": rms(d["ti"][:g], ti[:g])}
                                  if g else {}),
                               "windows_within_2pct_both": float(np.mean(err <= 2.0)),
                               "accepted_kp_pct": rms(d["kp"][ok], kp[ok]), "accepted_ti_pct": rms(d["ti"][ok], ti[ok]),
                               "accepted_within_2pct_both": float(np.mean(err[ok] <= 2.0)),
                               "batched_ms_per_window": dt / args.scenarios * 1e3,
                               "recorded_val": [p.metrics["val_kp_rms_pct"], p.metrics["val_ti_rms_pct"]],
                               "epochs": p.metrics["epochs"], "train_minutes": p.metrics["train_seconds"] / 60}
    if g:
        kp = np.empty(g)
        ti = np.empty(g)
        for i in range(g):
            fit = graybox_fit(d["u"][i], d["y"][i], estimate_x0=True)
            r = tune(fit.mu, fit.mass_delta)
            kp[i], ti[i] = float(r.kp), float(r.ti)
        out["graybox_subset"] = {"windows": g, "kp_pct": rms(d["kp"][:g], kp), "ti_pct": rms(d["ti"][:g], ti)}
    print(json.dumps(out, indent=1))


if __name__ == "__main__":
    main()
