"""What a run of the loop did: per-window gains scored against R on the plant that really ran, a summary
and a figure.

Input is the monitor's arrays (nodes.monitor.COLUMNS); no ROS here, so the bag replay reuses it. Every
window is scored by `core.scoring.score_gains` on the plant in force at its end (its speed, actuator,
latency and tyres from /plant/theta): the same helper as the replay and the evaluations.
"""
from __future__ import annotations

import math

import numpy as np

from .core.car import GRAVITY, TYRES
from .core.plant_config import PlantHistory
from .core.scoring import score_gains
from .core.vehicle import NOMINAL, VehicleParams

__all__ = ["score_windows", "window_table", "summarise", "human_summary", "plot_run", "plot_replay"]


def _pct(x):
    return None if x is None else x * 100.0


def score_windows(truth: PlantHistory, start_ns, end_ns, kp, ti, params: VehicleParams = NOMINAL) -> list[dict]:
    """Per window: the true plant at its end, whether it stayed constant, R on it, errors [%] and margins
    (`params`: the car, when not the paper's)."""
    end_ns = np.asarray(end_ns, dtype=np.int64)
    if end_ns.size == 0:
        return []
    plants = truth.at(end_ns)
    score = score_gains(kp, ti, plants, params)
    constant = truth.constant(start_ns, end_ns)
    rows = []
    for i in range(end_ns.size):
        r = score.row(i)
        rows.append({
            "mu": float(plants.mu[i]), "mass_delta": float(plants.mass_delta[i]), "speed": float(plants.speed[i]),
            "actuator_lag": float(plants.actuator_lag[i]), "sensor_delay": int(plants.sensor_delay[i]),
            "tyre": TYRES[int(plants.pacejka[i])], "theta_constant": bool(constant[i]),
            "kp_rule": r["kp_rule"], "ti_rule": r["ti_rule"], "crossover_rule_hz": r["crossover_rule_hz"],
            "crossover_reduced": r["crossover_reduced"],
            "kp_error_pct": _pct(r["kp_error"]), "ti_error_pct": _pct(r["ti_error"]),
            "ki_error_pct": _pct(r["ki_error"]),
            "phase_margin_deg": r["phase_margin_deg"], "crossover_hz": r["crossover_hz"], "stable": r["stable"]})
    return rows


def window_table(arrays: dict, params: VehicleParams = NOMINAL) -> list[dict]:
    """One row per published estimate: stamps, gains, applied, the true plant, R on it, errors [%], margins
    achieved there, tracking, and the window's peak lateral acceleration vx·|r| / (μ g) (measured r)."""
    g = arrays["gains"]
    if len(g["stamp_ns"]) == 0:
        return []
    start_ns = np.round(g["window_start_s"] * 1e9).astype(np.int64)
    truth = PlantHistory(arrays["theta"])
    scored = score_windows(truth, start_ns, g["stamp_ns"], g["kp"], g["ti"], params)
    y, r = arrays["yaw_rate"], arrays["reference"]
    ok = y["stamp_ns"] >= truth.stamp_ns[0]
    lateral = np.full(len(y["stamp_ns"]), np.nan)           # vx·|r| / (μ g) with the plant of each sample
    i_y = truth.index(y["stamp_ns"][ok])
    lateral[ok] = np.abs(y["yaw_rate"][ok]) * truth.values["speed"][i_y] / (truth.values["mu"][i_y] * GRAVITY)
    rows = []
    for i, sc in enumerate(scored):
        sel_y = (y["stamp_ns"] >= start_ns[i]) & (y["stamp_ns"] <= g["stamp_ns"][i])
        r_at = np.interp(y["stamp_ns"][sel_y], r["stamp_ns"], r["reference"]) if len(r["stamp_ns"]) else np.nan
        peak = float(np.nanmax(lateral[sel_y])) if sel_y.any() else math.nan
        rows.append({
            "stamp_s": g["stamp_ns"][i] * 1e-9, "window_start_s": start_ns[i] * 1e-9,
            "kp": float(g["kp"][i]), "ti": float(g["ti"][i]), "applied": bool(g["applied"][i] == 1.0),
            "apply_at_s": float(g["apply_at_s"][i]), **sc,
            "peak_lateral_accel_mu_g": peak,
            "tracking_rms_rad_s": (float(np.sqrt(np.mean((r_at - y["yaw_rate"][sel_y]) ** 2))) if sel_y.any()
                                   else math.nan),
        })
    return rows


def summarise(arrays: dict, tuner_counts: dict | None = None, tolerance_pct: float = 2.0,
              params: VehicleParams = NOMINAL, **extra) -> dict:
    """summary.json: the windows, each Θ change with the first window fully after it, and counts (`params`: the
    car, when not the paper's: R of it is the truth)."""
    windows = window_table(arrays, params)
    th = arrays["theta"]
    changes = []
    for j in range(1, len(th["stamp_ns"])):
        t = th["stamp_ns"][j] * 1e-9
        first = next((w for w in windows if w["window_start_s"] >= t - 1e-9 and w["theta_constant"]), None)
        entry = {"time_s": t, **{k: float(th[k][j]) for k in ("mu", "mass_delta", "speed", "actuator_lag",
                                                              "sensor_delay") if k in th},
                 "first_window": first}
        if first is not None:
            entry["within_tolerance"] = bool(max(abs(first["kp_error_pct"]), abs(first["ti_error_pct"]))
                                             <= tolerance_pct)
        changes.append(entry)
    steady = [w for w in windows if w["theta_constant"]]
    return {
        "windows": windows,
        "changes": changes,
        "tolerance_pct": tolerance_pct,
        "windows_theta_constant_within_tolerance": sum(
            max(abs(w["kp_error_pct"]), abs(w["ti_error_pct"])) <= tolerance_pct for w in steady),
        "windows_theta_constant": len(steady),
        # Windows of a constant plant are the scored ones; one that straddles a sudden friction drop can
        # briefly exceed 0.5 μg (the car was driven for the old road) until the driver adapts.
        "peak_lateral_accel_mu_g_max": max((w["peak_lateral_accel_mu_g"] for w in steady), default=None),
        "peak_lateral_accel_mu_g_max_all_windows": max((w["peak_lateral_accel_mu_g"] for w in windows), default=None),
        "gains_applied": [{"stamp_s": s * 1e-9, "kp": kp, "ti": ti} for s, kp, ti in zip(
            arrays["gains_applied"]["stamp_ns"], arrays["gains_applied"]["kp"], arrays["gains_applied"]["ti"])],
        "tuner": tuner_counts or {},
        **extra,
    }


def decision_row(res) -> dict:
    """One tuner decision (a `retuner.WindowResult`) for summary.json: the window, what was decided and why,
    the gains, and the plant estimate with its intervals where the model makes one."""
    return {"stamp_s": res.end_ns * 1e-9, "window_start_s": res.start_ns * 1e-9, "decision": res.why,
            "kind": res.kind, "kp": res.kp, "ti": res.ti, "applied": res.applied, "reverted": res.reverted,
            "plant": res.plant}


def _decision_line(d: dict) -> str:
    p = d.get("plant") or {}
    gains = "" if not math.isfinite(d["kp"]) else f"kp {d['kp']:.4f}"
    if gains and "kp_low" in p:
        gains += f" [{p['kp_low']:.4f}, {p['kp_high']:.4f}], Ti {d['ti']:.4f} [{p['ti_low']:.4f}, {p['ti_high']:.4f}] s"
    elif gains:
        gains += f", Ti {d['ti']:.4f} s"
    est = ""
    if "mu" in p:
        est = f"mu {p['mu']:.3f}"
        if "mu_low" in p:
            est += f" [{p['mu_low']:.3f}, {p['mu_high']:.3f}]"
        if "mass_delta" in p:
            est += f", dM {p['mass_delta']:.0f}" + (f" [{p['mass_delta_low']:.0f}, {p['mass_delta_high']:.0f}]"
                                                    if "mass_delta_low" in p else "") + " kg"
        if "residual_ratio" in p:
            est += f", residual {p['residual_ratio']:.2f} sigma"
    parts = [x for x in (gains, est) if x]
    return f"  {d['window_start_s']:6.2f}-{d['stamp_s']:6.2f} s  {d['decision']}" + (
        f"\n                     {'; '.join(parts)}" if parts else "")


def human_summary(summary: dict) -> str:
    lines = []
    if summary.get("decisions"):
        lines.append("every window the tuner judged (decision; gains with 95 % intervals; plant estimate):")
        lines += [_decision_line(d) for d in summary["decisions"]]
    w = summary["windows"]
    lines.append(f"{len(w)} windows estimated, {sum(x['applied'] for x in w)} applied; tuner counts: "
                 + ", ".join(f"{k} {v}" for k, v in summary["tuner"].items()))
    for c in summary["changes"]:
        f = c["first_window"]
        head = (f"t = {c['time_s']:5.1f} s  mu {c['mu']:.3g}, mass_delta {c['mass_delta']:.4g} kg, "
                f"speed {c.get('speed', 20.0):.3g} m/s:")
        if f is None:
            lines.append(f"{head} no window fully after the change")
        else:
            lines.append(f"{head} first window {f['window_start_s']:.2f}-{f['stamp_s']:.2f} s gives kp {f['kp']:.4f} "
                         f"(rule {f['kp_rule']:.4f}, {f['kp_error_pct']:+.2f} %), Ti {f['ti']:.4f} s (rule "
                         f"{f['ti_rule']:.4f} s, {f['ti_error_pct']:+.2f} %) -> "
                         f"{'within' if c['within_tolerance'] else 'OUTSIDE'} {summary['tolerance_pct']:g} %"
                         + (f", phase margin {f['phase_margin_deg']:.1f} deg on the true plant"
                            if f.get("phase_margin_deg") is not None else ""))
    lines.append(f"windows with constant Θ within {summary['tolerance_pct']:g} % of R(Θ true): "
                 f"{summary['windows_theta_constant_within_tolerance']}/{summary['windows_theta_constant']}")
    if summary.get("peak_lateral_accel_mu_g_max") is not None:
        lines.append(f"peak lateral acceleration vx·|r|/(μg): {summary['peak_lateral_accel_mu_g_max']:.2f} "
                     f"in windows of constant plant, {summary['peak_lateral_accel_mu_g_max_all_windows']:.2f} in all")
    return "\n".join(lines)


def plot_run(arrays: dict, summary: dict, path, params: VehicleParams = NOMINAL) -> None:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    y, r, u, ga = arrays["yaw_rate"], arrays["reference"], arrays["steer"], arrays["gains_applied"]
    fig, ax = plt.subplots(4, 1, figsize=(10, 10), sharex=True)
    deg = math.degrees(1.0)
    ax[0].plot(y["stamp_ns"] * 1e-9, y["yaw_rate"] * deg, lw=0.7, label="yaw rate (measured)")
    ax[0].plot(r["stamp_ns"] * 1e-9, r["reference"] * deg, lw=0.7, label="request")
    ax[0].set_ylabel("yaw rate [deg/s]")
    ax[1].plot(u["stamp_ns"] * 1e-9, u["steer"] * deg, lw=0.7, color="C2")
    ax[1].set_ylabel("steer [deg]")
    w = summary["windows"]
    t_end = (y["stamp_ns"][-1] * 1e-9) if len(y["stamp_ns"]) else 0.0
    th = arrays["theta"]
    t_th = np.append(th["stamp_ns"] * 1e-9, t_end)
    truth = PlantHistory(th)
    rule = score_gains(1.0, 1.0, truth.plants(np.arange(len(th["stamp_ns"]))), params)
    for a, key, label in ((ax[2], "kp", "kp"), (ax[3], "ti", "Ti [s]")):
        a.step(np.append(ga["stamp_ns"] * 1e-9, t_end), np.append(ga[key], ga[key][-1:]), where="post",
               label="in the controller")
        ruled = getattr(rule, f"{key}_rule")
        a.step(t_th, np.append(ruled, ruled[-1:]), where="post", ls="--", color="k", label="R(true plant)")
        a.plot([x["stamp_s"] for x in w], [x[key] for x in w], "o", ms=4, color="C3", label="tuner estimate")
        a.set_ylabel(label)
    for a in ax:
        for t in t_th[1:-1]:
            a.axvline(t, color="0.6", lw=0.8, ls=":")
        a.grid(alpha=0.3)
    ax[0].legend(loc="upper right", fontsize=8)
    ax[2].legend(loc="upper left", fontsize=8)
    ax[3].set_xlabel("time [s]")
    fig.suptitle("yaw_retuner demo: plant changes, learned re-tuning")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def plot_replay(result: dict, path) -> None:
    """Online gains, replayed gains and R(Θ true) per window, and the replayed errors."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    w = result["windows"]
    t = [x["stamp_s"] for x in w]
    fig, ax = plt.subplots(3, 1, figsize=(10, 8), sharex=True)
    for a, key, label in ((ax[0], "kp", "kp"), (ax[1], "ti", "Ti [s]")):
        a.plot(t, [x[key] for x in w], "o", ms=5, mfc="none", label=f"replayed ({result['model'].split('/')[-1]})")
        a.plot(t, [x[f"online_{key}"] if x[f"online_{key}"] is not None else np.nan for x in w], "x", ms=5,
               label="online")
        a.plot(t, [x.get(f"{key}_rule", np.nan) for x in w], "_", ms=12, color="k", label="R(Θ true)")
        a.set_ylabel(label)
        a.grid(alpha=0.3)
    ax[0].legend(fontsize=8)
    for key in ("kp", "ti"):
        ax[2].plot(t, [x.get(f"{key}_error_pct") if x.get(f"{key}_error_pct") is not None else np.nan for x in w],
                   "o-", ms=3, lw=0.7, label=f"{key} replayed vs rule")
    ax[2].axhline(0, color="k", lw=0.6)
    ax[2].set_ylabel("error [%]")
    ax[2].set_xlabel("window end [s]")
    ax[2].legend(fontsize=8)
    ax[2].grid(alpha=0.3)
    fig.suptitle(f"replay of {result['bag']}")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
