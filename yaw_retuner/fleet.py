"""A fleet of recorded drives replayed: one task per bag (`parallel.Tasks`), one row per bag, a summary and a figure.

Each bag is replayed by `replay.replay_bag` in the task's process, exactly as `yaw-retuner replay BAG` does; a bag
that cannot be read becomes a row with its reason, never a failed run. The rows keep the order of the bags
found (sorted paths), whatever finished first.
"""
from __future__ import annotations

import csv
import glob
import io
import json
import math
import os
from pathlib import Path

import numpy as np

from .files import atomic_write_text, prepare_output_dir

__all__ = ["find_bags", "is_bag", "replay_predictor", "replay_task", "fleet_rows", "fleet_summary", "write_fleet",
           "FleetError"]

ROW_KEYS = ("name", "bag", "status", "reason", "windows", "accepted", "rejected", "reverted", "applied", "refused",
            "windows_theta_constant", "kp_rms_error_pct", "ti_rms_error_pct", "online_kp_rms_error_pct",
            "online_ti_rms_error_pct", "identical_to_online", "mu_first", "mu_last", "mass_delta_last",
            "actuator_lag_last", "sensor_delay_last", "duration_s", "model")


class FleetError(ValueError):
    """Arguments that name no bag at all."""


def is_bag(p: Path) -> bool:
    """An .mcap file or a directory with metadata.yaml or .mcap files (a bag of the rosbag2 layout)."""
    if p.is_file():
        return p.suffix == ".mcap"
    return (p / "metadata.yaml").is_file() or any(p.glob("*.mcap"))


def _bags_under(p: Path) -> list[Path]:
    """`p` if it is an .mcap file or a bag directory, else every bag directory below it (a bag's own .mcap files,
    its splits, belong to it)."""
    if p.is_file() or is_bag(p):
        return [p]
    return sorted({m.parent for pattern in ("metadata.yaml", "*.mcap") for m in p.rglob(pattern)})


def find_bags(items: list[str]) -> list[Path]:
    """The bags that `items` name: a bag directory (metadata.yaml and/or .mcap files), an .mcap file, a
    directory holding bags (searched recursively) or a glob pattern of any of these; sorted, each once.
    FleetError if an item names nothing."""
    out: list[Path] = []
    for item in items:
        if any(c in item for c in "*?["):
            matches = sorted(glob.glob(item, recursive=True))
            if not matches:
                raise FleetError(f"{item!r} matches no file or directory")
            paths = [Path(m) for m in matches]
        else:
            p = Path(item)
            if not p.exists():
                raise FleetError(f"{item} does not exist")
            paths = [p]
        found = [b for p in paths for b in _bags_under(p)]
        if not found:
            raise FleetError(f"{item} holds no bag (a directory with metadata.yaml or .mcap files, or an .mcap file)")
        out += found
    return sorted(dict.fromkeys(b.resolve() for b in out))


def replay_predictor(path: str | None):
    """The replay's Predictor of `path` (None: the tuner node's default model), on one thread as the tuner node:
    identical arithmetic, identical gains."""
    from .core.scenario import NODE_DEFAULTS
    from .core.vehicle import NOMINAL
    from .learning.predictor import Predictor
    from .resources import shipped_model
    return Predictor(path or shipped_model(NODE_DEFAULTS.tuner_model), ts_s=NOMINAL.ts_s, threads=1)


def replay_task(bag: str, model: str | None, hop: int | None) -> dict:
    """Task: one bag replayed with the online model (or `model`): {"bag", "result"} or {"bag", "error"}."""
    from .replay import ReplayError, replay_bag
    try:
        return {"bag": bag, "result": replay_bag(bag, replay_predictor, model=model, hop=hop)}
    except ReplayError as e:
        return {"bag": bag, "error": str(e)}
    except Exception as e:        # a bag no code path foresaw is still a row, not a fleet run lost
        return {"bag": bag, "error": f"{type(e).__name__}: {e}"}


def _estimates(rows: list[dict], key: str) -> list[float]:
    """The plant estimate `key` of each accepted window, in time order."""
    return [r["plant_estimate"][key] for r in rows if r.get("plant_estimate") and key in r["plant_estimate"]
            and r["rejected"] is None]


def fleet_rows(outcomes: list[dict]) -> list[dict]:
    """One row per bag of `replay_task` outcomes (ROW_KEYS; `refused`: {kind: windows})."""
    rows = []
    common = os.path.commonpath([str(Path(o["bag"]).parent) for o in outcomes]) if outcomes else ""
    for o in outcomes:
        name = os.path.relpath(o["bag"], common) if common else o["bag"]
        if "error" in o:
            rows.append({**{k: None for k in ROW_KEYS}, "name": name, "bag": o["bag"], "status": "unreadable",
                         "reason": o["error"], "refused": {}})
            continue
        r, s = o["result"], o["result"]["summary"]
        w = r["windows"]
        refused: dict[str, int] = {}
        for x in w:
            if x["rejected"] is not None:
                refused[x["kind"] or "refused"] = refused.get(x["kind"] or "refused", 0) + 1
        mu = _estimates(w, "mu")

        def last(key):
            v = _estimates(w, key)
            return v[-1] if v else None
        rows.append({
            "name": name, "bag": o["bag"], "status": "problems" if r["problems"] else "ok",
            "reason": "; ".join(r["problems"]),
            "windows": s["windows"], "accepted": s["windows"] - s.get("rejected", 0), "rejected": s.get("rejected", 0),
            "reverted": s.get("reverted", 0), "applied": s.get("applied", 0), "refused": dict(sorted(refused.items())),
            "windows_theta_constant": s["windows_theta_constant"],
            "kp_rms_error_pct": s["rms_kp_error_pct"], "ti_rms_error_pct": s["rms_ti_error_pct"],
            "online_kp_rms_error_pct": s["online_rms_kp_error_pct"],
            "online_ti_rms_error_pct": s["online_rms_ti_error_pct"],
            "identical_to_online": s["identical_to_online"] if s["matched_online"] else None,
            "mu_first": mu[0] if mu else None, "mu_last": mu[-1] if mu else None,
            "mass_delta_last": last("mass_delta"), "actuator_lag_last": last("actuator_lag"),
            "sensor_delay_last": last("sensor_delay"),
            "duration_s": (w[-1]["stamp_s"] - w[0]["window_start_s"]) if w else None, "model": r["model"]})
    return rows


def _pct(values, q):
    v = np.asarray([x for x in values if x is not None and math.isfinite(x)], float)
    return float(np.percentile(v, q)) if v.size else None


def _errors(outcomes: list[dict], key: str) -> list[float]:
    """Every accepted window of constant Θ across the fleet: its error `key` [%] against R(Θ true)."""
    return [x[key] for o in outcomes if "result" in o for x in o["result"]["windows"]
            if x.get("theta_constant") and x["rejected"] is None and x.get(key) is not None]


def fleet_summary(rows: list[dict], outcomes: list[dict]) -> dict:
    replayed = [r for r in rows if r["status"] != "unreadable"]
    refused: dict[str, int] = {}
    for r in replayed:
        for k, v in r["refused"].items():
            refused[k] = refused.get(k, 0) + v
    kp, ti = _errors(outcomes, "kp_error_pct"), _errors(outcomes, "ti_error_pct")

    def rms(e):
        return float(np.sqrt(np.mean(np.square(e)))) if e else None
    return {"bags": len(rows), "replayed": len(replayed), "with_problems": sum(r["status"] == "problems" for r in rows),
            "unreadable": len(rows) - len(replayed), "windows": sum(r["windows"] for r in replayed),
            "accepted": sum(r["accepted"] for r in replayed), "reverted": sum(r["reverted"] for r in replayed),
            "refused": dict(sorted(refused.items())), "scored_windows": len(kp),
            "kp_rms_error_pct": rms(kp), "ti_rms_error_pct": rms(ti),
            "kp_abs_error_pct_p50_p95_max": [_pct(np.abs(kp), q) for q in (50, 95, 100)] if kp else None,
            "ti_abs_error_pct_p50_p95_max": [_pct(np.abs(ti), q) for q in (50, 95, 100)] if ti else None,
            "identical_to_online": sum(r["identical_to_online"] is True for r in replayed)}


def _csv(rows: list[dict]) -> str:
    kinds = sorted({k for r in rows for k in r["refused"]})
    head = [k for k in ROW_KEYS if k != "refused"] + [f"refused_{k}" for k in kinds]
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(head)
    for r in rows:
        w.writerow([("" if r[k] is None else (f"{r[k]:.6g}" if isinstance(r[k], float) else r[k]))
                    for k in head if not k.startswith("refused_")] + [r["refused"].get(k, 0) for k in kinds])
    return buf.getvalue()


def _plot(rows: list[dict], outcomes: list[dict], summary: dict, path: Path) -> None:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    fig, ax = plt.subplots(1, 3, figsize=(15, 4.2))
    kp, ti = _errors(outcomes, "kp_error_pct"), _errors(outcomes, "ti_error_pct")
    if kp:
        lim = max(2.0, float(np.max(np.abs(kp + ti))))
        bins = np.linspace(-lim, lim, 41)
        ax[0].hist(kp, bins, alpha=0.6, label=f"kp (rms {summary['kp_rms_error_pct']:.2f} %)")
        ax[0].hist(ti, bins, alpha=0.6, label=f"Ti (rms {summary['ti_rms_error_pct']:.2f} %)")
        ax[0].legend()
    ax[0].set_xlabel("error against R(Θ true) [%], accepted windows of constant Θ")
    ax[0].set_ylabel("windows")
    ax[0].set_title(f"errors across the fleet ({summary['scored_windows']} windows, {summary['replayed']} bags)")
    kinds = list(summary["refused"])
    ax[1].barh(kinds or ["none"], [summary["refused"][k] for k in kinds] or [0])
    ax[1].set_xlabel("windows refused")
    ax[1].set_title(f"refusal reasons ({sum(summary['refused'].values())} of {summary['windows']} windows)")
    for i, o in enumerate(outcomes):
        if "result" not in o:
            continue
        w = [x for x in o["result"]["windows"] if x["rejected"] is None and x.get("plant_estimate")
             and "mu" in x["plant_estimate"]]
        if w:
            ax[2].plot([x["stamp_s"] for x in w], [x["plant_estimate"]["mu"] for x in w], "o-", ms=3,
                       label=rows[i]["name"])
    ax[2].set_xlabel("time in the drive [s]")
    ax[2].set_ylabel("μ̂ of the accepted windows")
    ax[2].set_title("μ̂ over time, per drive")
    if len(outcomes) <= 12:
        ax[2].legend(fontsize=7)
    for a in ax:
        a.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def write_fleet(outcomes: list[dict], out) -> tuple[list[dict], dict, list[str]]:
    """OUT/fleet.csv, OUT/fleet.json (rows, summary), OUT/fleet.png and, per replayed bag, OUT/bags/NNN_NAME/
    replay.json; returns rows, summary and the files written."""
    out = prepare_output_dir(out)
    rows = fleet_rows(outcomes)
    summary = fleet_summary(rows, outcomes)
    files = []
    for i, o in enumerate(outcomes):
        if "result" in o:
            name = Path(o["bag"]).name.removesuffix(".mcap")
            d = prepare_output_dir(out / "bags" / f"{i:03d}_{name}")
            atomic_write_text(d / "replay.json", json.dumps(o["result"], indent=1) + "\n")
            files.append(str((d / "replay.json").relative_to(out)))
    atomic_write_text(out / "fleet.csv", _csv(rows))
    atomic_write_text(out / "fleet.json", json.dumps({"summary": summary, "bags": rows}, indent=1) + "\n")
    _plot(rows, outcomes, summary, out / "fleet.png")
    return rows, summary, ["fleet.csv", "fleet.json", "fleet.png", *files]
