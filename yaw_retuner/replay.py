"""Replay evaluation: re-run the tuner offline over a recorded drive and score it against R(Θ true).

The recorded halves (steer on /steer, yaw rate on /yaw_rate) and the controller's gain changes
(/controller/gains) are fed in the order the recorder received them into the same `retuner.WindowTuner`
the tuner node runs, so with the online model the replayed gains equal the online ones bit for bit. With
another model it scores that model on the recorded drive.
"""
from __future__ import annotations

import json
from dataclasses import replace
from pathlib import Path

import numpy as np

from .bags import BagError, read_bag, require_topics
from .core.plant_config import PlantHistory
from .core.vehicle import VehicleParams
from .identification.intervals import IntervalError, calibrations_for
from .demo_report import score_windows
from .retuner import TunerSettings, WindowTuner

__all__ = ["replay_bag", "ReplayError", "bag_events", "bag_windows", "NEEDED"]

NEEDED = ("/yaw_rate", "/steer")


class ReplayError(ValueError):
    """A bag that cannot be replayed at all (nothing readable, needed topics missing)."""


def _tuner_config(bag) -> dict:
    """The online tuner's model, its settings (retuner.TunerSettings: hop, apply mode, hysteresis, the checks, …)
    and its interval calibration, from its last /tuner/status message (a bag without some settings gets the
    defaults for those, or for a trust check it lacks that check switched off)."""
    t = bag.topics.get("/tuner/status")
    if t is None or not t.messages:
        return {}
    status = t.messages[-1].status[0]
    values = {kv.key: kv.value for kv in status.values}
    cfg = {"model": status.hardware_id, "intervals": values.get("intervals", ""),
           "actuator_start": values.get("actuator_start", "")}
    try:
        cfg["settings"] = TunerSettings.from_status(values)
    except ValueError as e:
        raise ReplayError(f"/tuner/status carries a malformed setting: {e}") from e
    return cfg


def bag_events(bag) -> list[tuple]:
    """(log_time, stamp, "u"|"y", value) and (log_time, stamp, "gains", (kp, ti)) in the recorder's order."""
    y, u = bag.topics["/yaw_rate"], bag.topics["/steer"]
    ya, ua = y.arrays(), u.arrays()
    if "position.steer" not in ua:
        raise ReplayError("/steer messages carry no 'steer' entry")
    rows = [(int(t), int(s), "y", float(v)) for t, s, v in zip(y.log_time_ns, ya["stamp_ns"], ya["angular_velocity.z"])]
    rows += [(int(t), int(s), "u", float(v)) for t, s, v in zip(u.log_time_ns, ua["stamp_ns"], ua["position.steer"])]
    v = bag.topics.get("/speed")
    if v is not None and v.count:
        va = v.arrays()
        rows += [(int(t), int(s), "v", float(x))
                 for t, s, x in zip(v.log_time_ns, va["stamp_ns"], va["twist.linear.x"])]
    g = bag.topics.get("/controller/gains")
    if g is not None and g.count:
        ga = g.arrays()
        rows += [(int(t), int(s), "gains", (float(kp), float(ti))) for t, s, kp, ti in
                 zip(g.log_time_ns, ga["stamp_ns"], ga["position.kp"], ga["position.ti"])]
    rows.sort(key=lambda r: r[0])          # stable: ties keep topic order, as the executor delivered them
    return rows


def bag_windows(path, window: int) -> list[tuple]:
    """The recorded drive cut into consecutive windows of `window` paired samples, as the tuner's sample stream
    pairs them (gains changes do not cut them: the actuator's evidence does not depend on the controller):
    (stamps, u, y, speeds) each."""
    from .retuner.stream import SampleStream
    try:
        bag = read_bag(path)
        require_topics(bag, NEEDED)
    except BagError as e:
        raise ReplayError(str(e)) from e
    stream, out = SampleStream(window), []
    for _, stamp, name, value in bag_events(bag):
        if name == "gains":
            continue
        _, w = stream.add(stamp, name, value, window)
        if w is not None:
            out.append((*w, stream.speeds_at(w[0])))
    return out


def replay_bag(path, predictor_factory, model: str | None = None, hop: int | None = None) -> dict:
    """Replay one bag; `predictor_factory(path_or_None)` builds the Predictor (None: the online model)."""
    try:
        bag = read_bag(path)
        require_topics(bag, NEEDED)
    except BagError as e:
        raise ReplayError(str(e)) from e
    cfg = _tuner_config(bag)
    online_model = cfg.get("model")
    use = model or (online_model if online_model and Path(online_model).is_file() else None)
    predictor = predictor_factory(use)
    if (model and online_model and Path(online_model).is_file()
            and Path(online_model).resolve() != Path(model).resolve()):
        online_exp = predictor_factory(online_model).experiment
        if predictor.experiment != online_exp:
            raise ReplayError(f"--model {model} was trained on {predictor.experiment}; the session ran a model of "
                              f"{online_exp} ({online_model}): their windows are not comparable")
    problems = list(bag.problems)
    calibration = None
    if model and Path(model).resolve() != Path(online_model or "").resolve():
        try:                                   # another model: its own calibrations, if it has them
            calibration, _ = calibrations_for(model, "", ("known", "estimated") if predictor.experiment == "e3"
                                              else (None,))
        except IntervalError as e:
            problems.append(f"replayed without intervals: {e}")
    elif cfg.get("intervals"):                 # the online model: the calibrations it ran with
        try:
            calibration, _ = calibrations_for(predictor.path, cfg["intervals"])
        except IntervalError as e:
            problems.append(f"replayed without intervals, the online tuner had them: {e}")
    try:
        settings = cfg.get("settings") or TunerSettings()
        tuner = WindowTuner(predictor, replace(settings, hop=hop) if hop else settings, intervals=calibration)
        if cfg.get("actuator_start") and tuner.learner is not None:    # what the online tuner had learned before
            tuner.learner.restore(json.loads(cfg["actuator_start"]), tuner.settings)
    except ValueError as e:                    # json.JSONDecodeError included
        raise ReplayError(f"the recorded tuner settings are not usable: {e}") from e
    gains = bag.topics.get("/tuner/gains")
    online = {}
    if gains is not None and gains.count:
        g = gains.arrays()
        online = {int(s): (kp, ti, ap) for s, kp, ti, ap in zip(g["stamp_ns"], g["position.kp"], g["position.ti"],
                                                                g["position.applied"])}
    theta = bag.topics.get("/plant/theta")
    truth = None
    if theta is not None and theta.count:
        th = theta.arrays()
        try:
            truth = PlantHistory({"stamp_ns": th["stamp_ns"], **{k.removeprefix("position."): v for k, v in th.items()
                                                                 if k.startswith("position.")}})
        except ValueError as e:
            problems.append(f"/plant/theta is not usable ({e}): errors against R(true plant) cannot be computed")
    else:
        problems.append("no /plant/theta: errors against R(true plant) cannot be computed")

    rows = []
    for _, stamp, name, value in bag_events(bag):
        if name == "gains":
            res = tuner.controller_changed(stamp, value)
            if res is not None:
                rows.append(_row(res, online.get(res.end_ns)))
            continue
        res = tuner.add(stamp, name, value)
        if res is not None:
            rows.append(_row(res, online.get(res.end_ns)))
    if truth is not None:
        _score(rows, truth, tuner.car)                   # R of the car the tuner tunes
    if not rows:
        raise ReplayError(f"{path}: no complete window of {predictor.window} samples in the bag")
    for r in rows:
        del r["_span"]
    return {"bag": str(path), "model": predictor.path, "online_model": online_model, "hop": tuner.settings.hop,
            "problems": problems, "windows": rows, "summary": _summary(rows, tuner.counts, len(online))}


def _row(res, online) -> dict:
    row = {"stamp_s": res.end_ns * 1e-9, "window_start_s": res.start_ns * 1e-9, "kp": res.kp, "ti": res.ti,
           "rejected": res.reason, "kind": res.kind, "reverted": res.reverted, "decision": res.why,
           "applied": res.applied, "online_kp": None, "online_ti": None, "online_applied": None,
           "plant_estimate": res.plant, "_span": (res.start_ns, res.end_ns)}
    if online is not None:
        row.update(online_kp=float(online[0]), online_ti=float(online[1]), online_applied=bool(online[2] == 1.0))
    return row


def _score(rows: list[dict], truth: PlantHistory, params: VehicleParams) -> None:
    """Scores each row (replayed and online gains) on the plant that ran, car `params`, with the demo's helper."""
    inside = [r for r in rows if r["_span"][1] >= truth.stamp_ns[0]]
    if not inside:
        return
    start, end = np.array([r["_span"] for r in inside]).T
    kp = np.array([r["kp"] for r in inside], float)
    ti = np.array([r["ti"] for r in inside], float)
    for row, sc in zip(inside, score_windows(truth, start, end, kp, ti, params)):
        row.update(sc)
    online = [r for r in inside if r["online_kp"] is not None]
    if online:
        start, end = np.array([r["_span"] for r in online]).T
        scored = score_windows(truth, start, end, [r["online_kp"] for r in online], [r["online_ti"] for r in online],
                               params)
        for row, sc in zip(online, scored):
            for key in ("kp", "ti", "ki"):
                row[f"online_{key}_error_pct"] = sc[f"{key}_error_pct"]
            row["online_phase_margin_deg"] = sc["phase_margin_deg"]


def _rms(values) -> float | None:
    v = [x for x in values if x is not None]
    return float(np.sqrt(np.mean(np.square(v)))) if v else None


def _summary(rows: list[dict], counts: dict, n_online: int) -> dict:
    both = [r for r in rows if r["online_kp"] is not None and r["rejected"] is None]
    steady = [r for r in rows if r.get("theta_constant")]
    return {
        **counts,
        "matched_online": len(both),
        "online_gains_messages": n_online,
        "online_without_replay": n_online - len(both),
        "identical_to_online": bool(both) and all(r["kp"] == r["online_kp"] and r["ti"] == r["online_ti"]
                                                  for r in both),
        "max_abs_diff_kp": max((abs(r["kp"] - r["online_kp"]) for r in both), default=None),
        "max_abs_diff_ti": max((abs(r["ti"] - r["online_ti"]) for r in both), default=None),
        "windows_theta_constant": len(steady),
        "rms_kp_error_pct": _rms(r.get("kp_error_pct") for r in steady),
        "rms_ti_error_pct": _rms(r.get("ti_error_pct") for r in steady),
        "online_rms_kp_error_pct": _rms(r.get("online_kp_error_pct") for r in steady),
        "online_rms_ti_error_pct": _rms(r.get("online_ti_error_pct") for r in steady),
    }
