"""The sim-to-real table: every method on closed-loop windows of each plant group of the real-car family.

Each group is a set of fresh E3-style windows (plausible driving, the in-loop gains of the same car at
another road) of one kind of plant: the paper's twin, the exactly sampled car, actuator lag, latency,
speed, Pacejka tyres, the whole family mixed, and — outside the family, shown apart — Pacejka tyres driven
past the friction limit. Every method's gains are scored by `core.scoring.score_gains` against R on the
window's true plant (for Pacejka tyres its linearisation): errors of kp, ki = kp/Ti and Ti, and the phase
margin and crossover the gains achieve there. Times are per window, single thread, in this run.
"""
from __future__ import annotations

import dataclasses
import json
import math
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .core.car import Plants
from .core.e3 import E3Spec, generate_e3
from .core.rule import tune_transfer_functions
from .core.scoring import score_gains
from .core.vehicle_file import vehicle_of
from .parallel import Tasks, chunks

__all__ = ["GROUPS", "Group", "group_windows", "run_sim2real", "write_sim2real"]

VALIDATION_SEED_OFFSET = 1_000_003
OTHER_CARS = ("bmw_320i", "bmw_5_series", "cadillac_srx")    # shipped vehicle files: a group each, the family mixed
SPEC_PM_DEG = 80.0


@dataclass(frozen=True)
class Group:
    name: str
    spec: E3Spec
    in_family: bool = True
    vehicle: str = ""          # a shipped car's name: the tuner is told it (spec.vehicle is its physics)


def _fixed(**kw) -> E3Spec:
    base = dict(speed_range=(20.0, 20.0), actuator_lag_range=(0.0, 0.0), sensor_delays=(0,), pacejka_fraction=0.0)
    base.update(kw)
    return dataclasses.replace(E3Spec(), **base)


GROUPS = (
    Group("twin 20 m/s", _fixed(plant_model="paper")),
    Group("car 20 m/s", _fixed()),
    Group("lag 10 ms", _fixed(actuator_lag_range=(0.01, 0.01))),
    Group("lag 20 ms", _fixed(actuator_lag_range=(0.02, 0.02))),
    Group("lag 30 ms", _fixed(actuator_lag_range=(0.03, 0.03))),
    Group("latency 1", _fixed(sensor_delays=(1,))),
    Group("latency 2", _fixed(sensor_delays=(2,))),
    Group("10 m/s", _fixed(speed_range=(10.0, 10.0))),
    Group("15 m/s", _fixed(speed_range=(15.0, 15.0))),
    Group("28 m/s", _fixed(speed_range=(28.0, 28.0))),
    Group("35 m/s", _fixed(speed_range=(35.0, 35.0))),
    Group("Pacejka", _fixed(pacejka_fraction=1.0)),
    Group("family", E3Spec()),
    Group("Pacejka 1.3 μg", _fixed(pacejka_fraction=1.0, request_fraction_range=(1.3, 1.3),
                                   max_lateral_fraction=10.0), in_family=False),
) + tuple(Group(f"car {name}", dataclasses.replace(E3Spec(), vehicle=vehicle_of(name).params,
                                                   speed_range=vehicle_of(name).speed_range), vehicle=name)
          for name in OTHER_CARS)
METHODS = ("GB", "GB-ext", "BB", "VRFT")


def group_windows(group: Group, windows: int, seed: int) -> dict[str, np.ndarray]:
    return generate_e3(windows, seed, group.spec)


def _true_plants(d: dict, spec: E3Spec) -> Plants:
    return Plants.make(d["mu"], d["mass_delta"], d["speed"], d["actuator_lag"], d["sensor_delay"], d["pacejka"],
                       model=spec.plant_model)


def _baseline(name: str, d: dict, spec: E3Spec, val: dict | None,
              limit: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """kp, Ti, seconds per window of a baseline on the first `limit` windows (NaN beyond)."""
    from .core import tune
    from .core.car import transfer_functions
    from .identification.blackbox import blackbox_fit
    from .identification.graybox import car_graybox_fit, graybox_fit
    from .identification.vrft import vrft_pi
    m = len(d["u"])
    kp, ti, secs = np.full(m, np.nan), np.full(m, np.nan), np.full(m, np.nan)
    ts = spec.vehicle.ts_s
    for i in range(min(m, limit)):
        t0 = time.perf_counter()
        u, y, v = d["u"][i], d["y"][i], float(d["speed"][i])
        if name == "GB":                                   # the paper's: μ, ΔM of the Euler twin at the known speed
            f = graybox_fit(u, y, params=spec.vehicle.with_speed(v), estimate_x0=True)
            g = tune(f.mu, f.mass_delta, spec.vehicle.with_speed(v), spec.rule)
            k, t = float(g.kp), float(g.ti)
        elif name == "GB-ext":                             # μ, ΔM, τ, d of the sampled car at the known speed
            f = car_graybox_fit(u, y, v, params=spec.vehicle)
            tf = transfer_functions(Plants.make(f.mu, f.mass_delta, v, f.actuator_lag, f.sensor_delay), spec.vehicle)
            g = tune_transfer_functions(tf, spec.rule)
            k, t = float(g.kp[0]), float(g.ti[0])
        elif name == "BB":            # the identified model's response, fed to R (reduced crossover)
            f = blackbox_fit(u, y, val["u"][i], val["y"][i])
            g = tune_transfer_functions(_poly_as_tf(f.model, ts), spec.rule)
            k, t = float(g.kp[0]), float(g.ti[0])
        elif name == "VRFT":
            f = vrft_pi(u, y, ts, spec.rule)
            k, t = f.kp, f.ti
        else:
            raise ValueError(f"unknown method {name!r}")
        secs[i] = time.perf_counter() - t0
        kp[i], ti[i] = k, t
    return kp, ti, secs


def _poly_as_tf(model, ts: float):
    """An identified model B/(A F) in powers of q^-1 as `TransferFunctions`: padded to one length n, the
    coefficient arrays are N and D in descending powers of z (both times z^(n−1))."""
    from .core.car import TransferFunctions
    b, a = np.atleast_1d(model.b), np.convolve(model.a, model.f)
    n = max(len(a), len(b))
    num, den = np.zeros((1, n)), np.zeros((1, n))
    num[0, :len(b)], den[0, :len(a)] = b, a
    return TransferFunctions(num, den, np.zeros(1, np.int64), ts)


def _network(path: str, d: dict) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    from .learning.predictor import cached_predictor
    p = cached_predictor(path, window=d["u"].shape[1])
    v = d["speed"] if p.takes_speed else None
    p.predict(d["u"][:1], d["y"][:1], speed=None if v is None else v[:1])
    secs = np.empty(len(d["u"]))
    for i in range(len(d["u"])):
        t0 = time.perf_counter()
        p.predict(d["u"][i:i + 1], d["y"][i:i + 1], speed=None if v is None else v[i:i + 1])
        secs[i] = time.perf_counter() - t0
    kp, ti = p.predict(d["u"], d["y"], speed=v)
    return kp, ti, secs


def _tuner(path: str, known: bool, vehicle: str, d: dict) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The tuner of a model of the family on each window alone (`retuner.judge_windows`): the network refined
    on the window, R of the refined car; `known`: told the car's actuator lag and latency; `vehicle` the car's
    file or name ('': the model's). Refused: NaN."""
    from .learning.predictor import cached_predictor
    from .retuner import judge_windows
    r = judge_windows(cached_predictor(path, window=d["u"].shape[1]), d["u"], d["y"], d["speed"],
                      d["actuator_lag"] if known else None, d["sensor_delay"] if known else None, vehicle=vehicle)
    return r["kp"], r["ti"], r["seconds"]


def _figures(kp, ti, secs, plants: Plants, spec: E3Spec) -> dict:
    s = score_gains(kp, ti, plants, spec.vehicle, spec.rule)
    ok = np.isfinite(s.phase_margin_deg)
    scored = np.isfinite(kp) & np.isfinite(ti)
    pm, fc = s.phase_margin_deg[ok], s.crossover_hz[ok]

    def rms(e):
        e = e[np.isfinite(e)]
        return float(np.sqrt(np.mean(e * e)) * 100) if e.size else None

    def q(a, f):
        return float(f(a)) if a.size else None
    tried = np.isfinite(secs)
    return {
        "windows": int(scored.sum()), "failed": int((tried & ~scored).sum()),
        "kp_rms_pct": rms(s.kp_error), "ki_rms_pct": rms(s.ki_error), "ti_rms_pct": rms(s.ti_error),
        "pm_median_deg": q(pm, np.median), "pm_p5_deg": q(pm, lambda a: np.percentile(a, 5)),
        "pm_worst_deg": q(pm, np.min),
        "crossover_median_hz": q(fc, np.median), "crossover_p5_hz": q(fc, lambda a: np.percentile(a, 5)),
        "crossover_p95_hz": q(fc, lambda a: np.percentile(a, 95)),
        "crossover_rule_median_hz": q(s.crossover_rule_hz[scored], np.median),
        "within_3deg_share": (float(np.mean(np.abs(s.phase_margin_deg[scored] - SPEC_PM_DEG) <= 3.0))
                              if scored.any() else None),
        "unstable": int((~s.stable[scored]).sum()),
        "seconds_median": float(np.nanmedian(secs)) if np.isfinite(secs).any() else None,
        "_kp_error": s.kp_error, "_ki_error": s.ki_error, "_pm": s.phase_margin_deg}


CHUNK = 30                 # windows per task of a per-window method (GB-ext: ~10 s of work on this machine)
_SLICED = ("u", "y", "speed", "actuator_lag", "sensor_delay")
# Seconds per window of each kind of method, roughly, on this machine: the order a cluster starts the tasks in.
_COST = {"BB": 0.6, "GB-ext": 0.3, "tuner": 0.03, "GB": 0.01, "VRFT": 0.001, "network": 0.001}


def _group_data(group: Group, windows: int, gseed: int, validation: bool) -> tuple[dict, dict | None]:
    """Task: a group's windows (and the black-box workflow's validation windows of the same plants)."""
    d = group_windows(group, windows, gseed)
    val = generate_e3(windows, gseed, group.spec, signal_seed=gseed + VALIDATION_SEED_OFFSET) if validation else None
    return d, val


def _method(kind: str, name: str, what, d: dict, spec: E3Spec, val: dict | None,
            limit: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Task: kp, Ti, seconds per window of one method on windows `d` (a whole group for a network, a chunk of
    it otherwise); `what` the model file (network), (model, actuator known) (tuner), unused for a baseline."""
    if kind == "network":
        return _network(what, d)
    if kind == "tuner":
        return _tuner(*what, d)
    return _baseline(name, d, spec, val, limit)


def _plan(d: dict, val, models: dict, tuners: dict, methods, windows: int, bb_windows: int, spec: E3Spec,
          vehicle: str = ""):
    """The method tasks of one group: (method name, slice of its windows, task arguments)."""
    cut = chunks(windows, CHUNK)

    def part(x: dict | None, sl: slice):
        return None if x is None else {k: x[k][sl] for k in _SLICED if k in x}
    plan = [(name, slice(0, windows), ("network", name, path, part(d, slice(0, windows)), spec, None, windows))
            for name, path in models.items()]
    plan += [(name, sl, ("tuner", name, (*tn, vehicle), part(d, sl), spec, None, 0)) for name, tn in tuners.items()
             for sl in cut]
    for name in methods:
        limit = bb_windows if name == "BB" else windows
        plan += [(name, sl, ("baseline", name, None, part(d, sl), spec, part(val, sl), limit - sl.start))
                 for sl in cut if sl.start < limit]
    return plan


def run_sim2real(windows: int, seed: int, models: dict[str, str], methods=METHODS, bb_windows: int = 60,
                 groups=GROUPS, progress=None, tuners: dict[str, tuple[str, bool]] | None = None,
                 scheduler: str | None = None) -> dict:
    """{group: {method: figures}} plus the run's settings; `tuners`: name → (model of the family, actuator
    known) for the tuner's own refined estimate. A group's windows are seeded from the group (its place in
    GROUPS), each method runs on them in chunks of CHUNK windows as independent tasks (`parallel.Tasks`: in this
    process, or on `scheduler`), so every figure but the times is the same whatever ran the tasks."""
    tuners = tuners or {}
    out = {"windows_per_group": windows, "bb_windows_per_group": bb_windows, "seed": seed, "groups": {}}
    seeds = [seed + 101 * (GROUPS.index(g) if g in GROUPS else i) for i, g in enumerate(groups)]
    with Tasks(scheduler) as tasks:
        data = tasks.map(_group_data, [(g, windows, s, "BB" in methods) for g, s in zip(groups, seeds)],
                         desc="groups' windows", unit="group")
        plan = [(gi, name, sl, args) for gi, (g, (d, val)) in enumerate(zip(groups, data))
                for name, sl, args in _plan(d, val, models, tuners, methods, windows, bb_windows, g.spec,
                                            g.vehicle)]
        left = [sum(1 for p in plan if p[0] == gi) for gi in range(len(groups))]

        def done(i, _):
            left[plan[i][0]] -= 1
            if left[plan[i][0]] == 0 and progress is not None:
                progress(groups[plan[i][0]].name)
        cost = [_COST.get(p[3][0] if p[3][0] != "baseline" else p[1], 0.0) * (p[2].stop - p[2].start) for p in plan]
        results = tasks.map(_method, [p[3] for p in plan], desc="methods", done=done, cost=cost)
    for gi, (group, (d, _)) in enumerate(zip(groups, data)):
        plants = _true_plants(d, group.spec)
        res = {}
        for name in (*models, *tuners, *methods):
            kp, ti, secs = (np.full(windows, np.nan) for _ in range(3))
            for (pg, pname, sl, _), r in zip(plan, results):
                if pg == gi and pname == name:
                    kp[sl], ti[sl], secs[sl] = r
            res[name] = _figures(kp, ti, secs, plants, group.spec)
        out["groups"][group.name] = {"in_family": group.in_family, "spec": group.spec.to_dict(),
                                     "lateral_accel_peak_max": float(d["lateral_accel_peak"].max()),
                                     "crossover_reduced_share": float(np.mean(d["crossover_reduced"])),
                                     "methods": res}
    return out


def _fmt(v, unit="", digits=1):
    return "–" if v is None or (isinstance(v, float) and not math.isfinite(v)) else f"{v:.{digits}f}{unit}"


def table(res: dict) -> str:
    lines = ["| group | method | kp rms [%] | ki rms [%] | Ti rms [%] | PM median / p5 / worst [°] | "
             "crossover median [p5, p95] [Hz] (R: median) | within 80 ± 3° | unstable | time / window |",
             "|---|---|---|---|---|---|---|---|---|---|"]
    for gname, g in res["groups"].items():
        label = gname if g["in_family"] else f"{gname} (outside the family)"
        for mname, m in g["methods"].items():
            t = m["seconds_median"]
            ts = "–" if t is None else (f"{t * 1e3:.2f} ms" if t >= 1e-3 else f"{t * 1e6:.0f} µs")
            n = f" ({m['windows']} windows)" if mname == "BB" else ""
            lines.append(
                f"| {label} | {mname}{n} | {_fmt(m['kp_rms_pct'])} | {_fmt(m['ki_rms_pct'])} | "
                f"{_fmt(m['ti_rms_pct'])} | "
                f"{_fmt(m['pm_median_deg'])} / {_fmt(m['pm_p5_deg'])} / {_fmt(m['pm_worst_deg'])} | "
                f"{_fmt(m['crossover_median_hz'], digits=2)} [{_fmt(m['crossover_p5_hz'], digits=2)}, "
                f"{_fmt(m['crossover_p95_hz'], digits=2)}] ({_fmt(m['crossover_rule_median_hz'], digits=2)}) | "
                f"{_fmt(None if m['within_3deg_share'] is None else 100 * m['within_3deg_share'], ' %', 0)} | "
                f"{m['unstable']} | {ts} |")
    return "\n".join(lines) + "\n"


def _plots(res: dict, out: Path) -> list[str]:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    groups = list(res["groups"])
    methods = list(next(iter(res["groups"].values()))["methods"])
    files = []
    for key, label, fname, scale in (("_kp_error", r"$\hat{k}_p/k_p - 1$ [%]", "errors_kp.png", 100),
                                     ("_ki_error", r"$\hat{k}_i/k_i - 1$ [%]", "errors_ki.png", 100),
                                     ("_pm", "phase margin on the true plant [deg]", "phase_margin.png", 1)):
        fig, axes = plt.subplots(len(methods), 1, figsize=(12, 2.2 * len(methods)), sharex=True)
        for ax, mname in zip(np.atleast_1d(axes), methods):
            data = [scale * np.asarray(res["groups"][g]["methods"][mname][key], float) for g in groups]
            data = [v[np.isfinite(v)] for v in data]
            ax.boxplot([v if v.size else [np.nan] for v in data], tick_labels=groups, showfliers=True,
                       flierprops={"markersize": 2})
            ax.set_ylabel(mname)
            if key == "_pm":
                ax.axhline(SPEC_PM_DEG, color="k", lw=0.8, ls="--")
                ax.set_ylim(-40, 180)
            else:
                ax.axhline(0.0, color="k", lw=0.6)
                lo, hi = np.nanpercentile(np.concatenate([v for v in data if v.size] or [np.zeros(1)]), [1, 99])
                ax.set_ylim(min(lo, -5) * 1.2, max(hi, 5) * 1.2)
            ax.grid(alpha=0.3)
        np.atleast_1d(axes)[-1].tick_params(axis="x", rotation=30)
        fig.suptitle(f"sim-to-real: {label}, {res['windows_per_group']} windows per group")
        fig.tight_layout()
        fig.savefig(out / fname, dpi=110)
        plt.close(fig)
        files.append(fname)
    return files


def write_sim2real(res: dict, out: Path) -> list[str]:
    from .core.datasets import atomic_write_text
    from .files import prepare_output_dir
    out = prepare_output_dir(out)
    files = _plots(res, out)
    atomic_write_text(out / "table.md", table(res))
    clean = json.loads(json.dumps({k: v for k, v in res.items() if k != "groups"}))
    clean["groups"] = {g: {**{k: v for k, v in gd.items() if k != "methods"},
                           "methods": {m: {k: v for k, v in md.items() if not k.startswith("_")}
                                       for m, md in gd["methods"].items()}} for g, gd in res["groups"].items()}
    atomic_write_text(out / "results.json", json.dumps(clean, indent=1))
    return files + ["table.md", "results.json"]
