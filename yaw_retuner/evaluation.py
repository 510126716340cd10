"""The paper's comparison (Table II, Figs. 5-7) on an E1 test set: GB, BB, VRFT, CNN and WaveNet; the same on an
E2 test set (closed-loop windows of the twin) for GB, VRFT and the E2 models.

Every method sees the same test windows; the black-box workflow also gets a second, independent E1
window of the same plant (other PRBS offset, fresh noise) as its validation data. On E2 windows, which start
mid-drive, the gray-box estimates the initial state too. Times are wall-clock
per window, single thread, measured in this run; they include applying R where a method needs it.
"""
from __future__ import annotations

import json
import math
import os
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from .core import discrete_matrices, loop_margins, tune, tune_from_response
from .core.experiments import E1Spec, e1_windows
from .files import atomic_write_text, prepare_output_dir

__all__ = ["PAPER_TABLE", "MethodResult", "run_baseline", "run_model", "evaluate", "write_results"]

PAPER_TABLE = {"GB": (0.14, 0.33), "BB": (0.75, 1.01), "VRFT": (3.80, 22.79), "CNN": (2.57, 4.09),
               "WN": (0.63, 0.58)}
VALIDATION_SEED_OFFSET = 1_000_003


@dataclass
class MethodResult:
    name: str
    kp: np.ndarray
    ti: np.ndarray
    seconds: np.ndarray                       # per window
    note: str = ""
    extra: dict = field(default_factory=dict)

    def errors(self, kp_true: np.ndarray, ti_true: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Per-window 1 − k/k̂ (NaN where the method gave no gains)."""
        with np.errstate(invalid="ignore", divide="ignore"):
            return 1.0 - kp_true / self.kp, 1.0 - ti_true / self.ti


def _rms_pct(e: np.ndarray) -> float:
    e = e[np.isfinite(e)]
    return float(np.sqrt(np.mean(e * e)) * 100.0) if e.size else math.nan


def _bar(total: int, desc: str, show: bool = True):
    from tqdm import tqdm
    return tqdm(total=total, desc=desc, unit="win", file=sys.stderr, leave=False, delay=1.0, disable=not show)


def run_baseline(name: str, u: np.ndarray, y: np.ndarray, spec: E1Spec = E1Spec(), u_val: np.ndarray | None = None,
                 y_val: np.ndarray | None = None, progress: bool = True) -> MethodResult:
    """GB, BB or VRFT over windows (M, N), one at a time, timed; the twin and the rule of `spec` (E1 or E2)."""
    from .identification.blackbox import blackbox_fit
    from .identification.graybox import graybox_fit
    from .identification.vrft import vrft_pi
    m = len(u)
    kp, ti, secs = np.full(m, np.nan), np.full(m, np.nan), np.empty(m)
    structures: dict[str, int] = {}
    params, rule, ts_s = spec.vehicle, spec.rule, spec.vehicle.ts_s
    closed_loop = spec.experiment == "e2"
    if name == "BB" and closed_loop:
        raise ValueError("BB needs a validation experiment of the same plant, which E2 windows do not have")
    with _bar(m, name, progress) as bar:
        for i in range(m):
            t0 = time.perf_counter()
            if name == "GB":
                f = graybox_fit(u[i], y[i], params=params, estimate_x0=closed_loop)
                g = tune(f.mu, f.mass_delta, params, rule)
                k, t = float(g.kp), float(g.ti)
            elif name == "BB":
                f = blackbox_fit(u[i], y[i], u_val[i], y_val[i])
                g = tune_from_response(f.model.frequency_response(rule.omega_c, ts_s), ts_s, rule)
                k, t = float(g.kp), float(g.ti)
                structures[f"{f.model.structure}{f.order}"] = structures.get(f"{f.model.structure}{f.order}", 0) + 1
            elif name == "VRFT":
                f = vrft_pi(u[i], y[i], ts_s, rule)
                k, t = f.kp, f.ti
            else:
                raise ValueError(f"unknown baseline {name!r}")
            secs[i] = time.perf_counter() - t0
            kp[i], ti[i] = k, t
            bar.update(1)
    extra = {"chosen_models": dict(sorted(structures.items(), key=lambda kv: -kv[1]))} if structures else {}
    return MethodResult(name, kp, ti, secs, extra=extra)


def run_model(name: str, path: str, u: np.ndarray, y: np.ndarray, experiment: str = "e1") -> MethodResult:
    """A trained network: per-window latency (batch of one) and the batched throughput."""
    from .learning.predictor import Predictor
    p = Predictor(path, experiment=experiment, window=u.shape[1], threads=1)   # latency per window on one core
    p.predict(u[:1], y[:1])                                        # warm-up outside the timing
    t0 = time.perf_counter()
    kp, ti = p.predict(u, y)                                      # batched: the estimates and their cost
    batched = (time.perf_counter() - t0) / len(u)
    secs = np.empty(len(u))
    for i in range(len(u)):                                       # the predictor runs in inference mode
        t0 = time.perf_counter()
        p.predict(u[i:i + 1], y[i:i + 1])
        secs[i] = time.perf_counter() - t0
    params = sum(q.numel() for q in p.model.parameters())
    return MethodResult(name, kp, ti, secs, note=Path(path).name,
                        extra={"batched_seconds_per_window": batched, "parameters": params,
                               "config": dict(p.config.__dict__), "recorded_metrics": p.metrics})


CHUNK = 50                 # windows per task of a baseline (BB: ~15 s of work on this machine)


def _task(kind: str, name: str, u: np.ndarray, y: np.ndarray, spec: E1Spec, u_val, y_val) -> MethodResult:
    """Task: a baseline on a chunk of windows, or a model (`name`: its label, `kind` 'model:PATH') on all."""
    if kind.startswith("model:"):
        return run_model(name, kind.removeprefix("model:"), u, y, spec.experiment)
    return run_baseline(name, u, y, spec, u_val, y_val, progress=False)


def _joined(parts: list[MethodResult]) -> MethodResult:
    """One baseline's chunks as one result, in window order (its chosen models counted over all of them)."""
    counts: dict[str, int] = {}
    for p in parts:
        for k, v in p.extra.get("chosen_models", {}).items():
            counts[k] = counts.get(k, 0) + v
    extra = {"chosen_models": dict(sorted(counts.items(), key=lambda kv: -kv[1]))} if counts else {}
    joined = (np.concatenate([getattr(p, k) for p in parts]) for k in ("kp", "ti", "seconds"))
    return MethodResult(parts[0].name, *joined, extra=extra)


def evaluate(test: dict, spec: E1Spec, models: dict[str, str], baselines: tuple[str, ...], seed: int,
             scheduler: str | None = None) -> dict:
    """Table II's figures: each baseline on chunks of CHUNK windows and each model on all, as independent tasks
    (`parallel.Tasks`: in this process, or on `scheduler`); every figure but the times is the same whatever ran
    them."""
    from .parallel import Tasks, chunks
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    u, y = test["u"], test["y"]
    u_val = y_val = None
    if "BB" in baselines:
        u_val, y_val = e1_windows(test["mu"], test["mass_delta"], seed + VALIDATION_SEED_OFFSET, spec)
    plan = [(name, ("baseline", name, u[sl], y[sl], spec, None if u_val is None else u_val[sl],
                    None if y_val is None else y_val[sl]))
            for name in ("GB", "BB", "VRFT") if name in baselines for sl in chunks(len(u), CHUNK)]
    plan += [(name, ("model:" + path, name, u, y, spec, None, None)) for name, path in models.items()]
    with Tasks(scheduler) as tasks:
        done = tasks.map(_task, [args for _, args in plan], desc=f"{spec.experiment} table")
    results = []
    for name in dict.fromkeys(name for name, _ in plan):
        parts = [r for (n, _), r in zip(plan, done) if n == name]
        results.append(parts[0] if name in models else _joined(parts))
    a, b = discrete_matrices(test["mu"], test["mass_delta"], spec.vehicle)
    out = {"windows": int(len(u)), "spec": spec.to_dict(), "seed": seed, "methods": {}}
    for r in results:
        ek, et = r.errors(test["kp"], test["ti"])
        ok = np.isfinite(r.kp) & np.isfinite(r.ti) & (r.kp > 0) & (r.ti > 0)
        pm = np.full(len(u), np.nan)
        if ok.any():
            pm[ok] = loop_margins(r.kp[ok], r.ti[ok], a[ok], b[ok], spec.vehicle.ts_s).phase_margin_deg
        paper = PAPER_TABLE.get(r.name.split("-")[0]) if spec.experiment == "e1" else None   # WN-paper: with WN
        out["methods"][r.name] = {
            "kp_rms_pct": _rms_pct(ek), "ti_rms_pct": _rms_pct(et), "failed": int((~ok).sum()),
            "paper_kp_rms_pct": paper[0] if paper else None, "paper_ti_rms_pct": paper[1] if paper else None,
            "seconds_median": float(np.median(r.seconds)), "seconds_p90": float(np.percentile(r.seconds, 90)),
            "phase_margin_deg_median": float(np.nanmedian(pm)), "phase_margin_deg_min": float(np.nanmin(pm)),
            "phase_margin_deg_max": float(np.nanmax(pm)), "note": r.note, **r.extra,
            "_errors_kp": ek, "_errors_ti": et, "_pm": pm, "_seconds": r.seconds}
    return out


def _table(res: dict) -> str:
    lines = ["| method | rms(1 − kp/k̂p)·100 [%] | rms(1 − Ti/T̂i)·100 [%] | paper kp [%] | paper Ti [%] | "
             "median time / window | PM median [min, max] |",
             "|---|---|---|---|---|---|---|"]
    for name, m in res["methods"].items():
        paper = (f"{m['paper_kp_rms_pct']:.2f} | {m['paper_ti_rms_pct']:.2f}" if m["paper_kp_rms_pct"] is not None
                 else "– | –")
        t = m["seconds_median"]
        ts = f"{t * 1e3:.2f} ms" if t >= 1e-3 else f"{t * 1e6:.0f} µs"
        fail = f" ({m['failed']} failed)" if m["failed"] else ""
        lines.append(f"| {name}{fail} | {m['kp_rms_pct']:.2f} | {m['ti_rms_pct']:.2f} | {paper} | {ts} | "
                     f"{m['phase_margin_deg_median']:.2f}° [{m['phase_margin_deg_min']:.2f}, "
                     f"{m['phase_margin_deg_max']:.2f}] |")
    return "\n".join(lines) + "\n"


def _plots(res: dict, out: Path) -> list[str]:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    names = list(res["methods"])
    files = []
    for key, label, fname in (("_errors_kp", r"$1 - k_p/\hat{k}_p$", "fig5a_errors_kp.png"),
                              ("_errors_ti", r"$1 - T_i/\hat{T}_i$", "fig5b_errors_ti.png")):
        fig, ax = plt.subplots(figsize=(6, 3.5))
        data = [100 * res["methods"][n][key][np.isfinite(res["methods"][n][key])] for n in names]
        ax.boxplot(data, tick_labels=names, showfliers=True, flierprops={"markersize": 2})
        ax.set_ylabel(f"{label} [%]")
        ax.set_title(f"Fig. 5: {label} on {res['windows']} test windows")
        ax.grid(alpha=0.3)
        fig.tight_layout()
        fig.savefig(out / fname, dpi=120)
        plt.close(fig)
        files.append(fname)
    fig, ax = plt.subplots(figsize=(6, 3.5))
    ax.boxplot([res["methods"][n]["_pm"][np.isfinite(res["methods"][n]["_pm"])] for n in names], tick_labels=names,
               flierprops={"markersize": 2})
    ax.axhline(80.0, color="k", lw=0.8, ls="--")
    ax.set_ylabel("phase margin on the true plant [deg]")
    ax.set_title("Fig. 6: phase margin achieved by each method's gains")
    ax.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(out / "fig6_phase_margin.png", dpi=120)
    plt.close(fig)
    files.append("fig6_phase_margin.png")
    fig, ax = plt.subplots(figsize=(6, 3.5))
    ax.boxplot([res["methods"][n]["_seconds"] * 1e3 for n in names], tick_labels=names, flierprops={"markersize": 2})
    ax.set_yscale("log")
    ax.set_ylabel("time per window [ms], single thread")
    ax.set_title("Fig. 7: computation time")
    ax.grid(alpha=0.3, which="both")
    fig.tight_layout()
    fig.savefig(out / "fig7_time.png", dpi=120)
    plt.close(fig)
    files.append("fig7_time.png")
    return files


def write_results(res: dict, out: Path) -> list[str]:
    """Table, figures and their data in `out`; each text file appears whole or not at all."""
    out = prepare_output_dir(out)
    atomic_write_text(out / "table.md", _table(res), perm=0o666)
    files = ["table.md"] + _plots(res, out)
    summary = {k: v for k, v in res.items() if k != "methods"}
    summary["methods"] = {n: {k: v for k, v in m.items() if not k.startswith("_")} for n, m in res["methods"].items()}
    atomic_write_text(out / "results.json", json.dumps(summary, indent=2, default=float), perm=0o666)
    for key, fname in (("_errors_kp", "fig5a_errors_kp.json"), ("_errors_ti", "fig5b_errors_ti.json"),
                       ("_pm", "fig6_phase_margin.json"), ("_seconds", "fig7_time.json")):
        data = {n: [None if not np.isfinite(v) else float(v) for v in m[key]] for n, m in res["methods"].items()}
        unit = {"_errors_kp": "1 - kp/kp_hat", "_errors_ti": "1 - Ti/Ti_hat", "_pm": "deg", "_seconds": "s"}[key]
        atomic_write_text(out / fname, json.dumps({"unit": unit, "values": data}), perm=0o666)
    return files + ["results.json", "fig5a_errors_kp.json", "fig5b_errors_ti.json", "fig6_phase_margin.json",
                    "fig7_time.json"]
