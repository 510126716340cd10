"""Score a model on E1 windows made by an independent generator written from docs/design.md §2-3 alone.

Nothing from yaw_retuner is used to make the windows or the labels: the single-track matrices are typed
from the paper, the PRBS is a textbook 9-bit Fibonacci LFSR (taps 9, 5), and the labels come from the
loop-shaping closed form evaluated with python-control. The windows go through the real command line,
`yaw-retuner predict`, as a user would run it.

    .venv/bin/python benchmarks/independent_e1.py --model models/e1_wavenet.pt [--scenarios 2000] [--seed 777]
"""
from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
from pathlib import Path

import control
import numpy as np

TS, VX = 0.02, 20.0
M0, LF, LR, JZ, CF, CR = 1729.0, 1.49, 1.16, 2483.0, 1.42e5, 2.93e5


def lfsr9_period() -> np.ndarray:
    state, out = 0x1FF, []
    for _ in range(511):
        out.append(state & 1)
        bit = (state ^ (state >> 4)) & 1
        state = (state >> 1) | (bit << 8)
    return np.array(out)


def matrices(mu: float, dm: float):
    cf, cr, m = mu * CF, mu * CR, M0 + dm
    ac = np.array([[-(cf + cr) / (m * VX), (LR * cr - LF * cf) / (m * VX ** 2) - 1],
                   [(LR * cr - LF * cf) / JZ, -(LF ** 2 * cf + LR ** 2 * cr) / (JZ * VX)]])
    bc = np.array([cf / (m * VX), cf * LF / JZ])
    return np.eye(2) + TS * ac, TS * bc


def rule(a, b):
    wc = 2 * np.pi * 3.5
    sys_ = control.ss(a, b.reshape(2, 1), [[0, 1]], [[0]], TS)
    p = complex(control.frequency_response(sys_, [wc]).complex.ravel()[0])
    phi = np.deg2rad(-100.0) - np.angle(p)
    return np.cos(phi) / abs(p), 1 / ((2 / TS) * np.tan(wc * TS / 2) * np.tan(-phi))


def generate(m: int, seed: int):
    rng = np.random.default_rng(seed)
    seq = lfsr9_period()
    u = np.empty((m, 250))
    y = np.empty((m, 250))
    kp = np.empty(m)
    ti = np.empty(m)
    for i in range(m):
        mu, dm, off = rng.uniform(0.3, 1.1), rng.uniform(0, 300), rng.integers(0, 511)
        a, b = matrices(mu, dm)
        u[i] = np.where(seq[(off + np.arange(250)) % 511] == 1, 1.0, -1.0) * np.deg2rad(1.0)
        x, yc = np.zeros(2), np.empty(250)
        for k in range(250):
            yc[k] = x[1]
            x = a @ x + b * u[i, k]
        y[i] = yc + rng.normal(0, np.sqrt(np.mean(yc ** 2)) * 10 ** (-30 / 20), 250)
        kp[i], ti[i] = rule(a, b)
    return u, y, kp, ti


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--model", required=True, nargs="+")
    p.add_argument("--scenarios", type=int, default=2000)
    p.add_argument("--seed", type=int, default=777)
    args = p.parse_args()
    u, y, kp, ti = generate(args.scenarios, args.seed)
    exe = Path(sys.executable).parent / "yaw-retuner"
    cmd = [str(exe)] if exe.exists() else [sys.executable, "-m", "yaw_retuner.cli"]
    with tempfile.TemporaryDirectory() as d:
        win = Path(d) / "windows.npz"
        np.savez(win, u=u, y=y)
        for model in args.model:
            out = Path(d) / "pred.npz"
            proc = subprocess.run(cmd + ["predict", "--model", model, "--windows", str(win), "--out", str(out)],
                                  capture_output=True, text=True)
            if proc.returncode != 0:
                sys.exit(f"predict failed: {proc.stderr.strip()}")
            with np.load(out) as z:
                ek, et = 1 - kp / z["kp"], 1 - ti / z["ti"]
            print(json.dumps({"model": model, "windows": args.scenarios, "seed": args.seed,
                              "kp_rms_pct": float(np.sqrt(np.mean(ek ** 2)) * 100),
                              "ti_rms_pct": float(np.sqrt(np.mean(et ** 2)) * 100)}))


if __name__ == "__main__":
    main()
