"""`yaw-retuner inspect`: a data set, prediction or model file summarised."""
from __future__ import annotations

import json

import numpy as np

from ..cli_common import CliError
from ..core.datasets import DatasetError, load_npz

NAME = "inspect"
HELP = 'summarise a dataset or prediction .npz file, or a model .pt file'
DESCRIPTION = None


def add_arguments(i) -> None:
    i.add_argument("file")
    i.add_argument("--json", action="store_true", help="the full summary, metadata included, as JSON")


def inspect_model(args) -> int:
    from ..learning.checkpoint import CheckpointError, load_checkpoint
    try:
        ck = load_checkpoint(args.file)
    except CheckpointError as e:
        raise CliError(str(e)) from None
    info = {"file": str(args.file), "config": ck["config"], "metrics": ck["metrics"],
            "experiment": ck["experiment"].get("experiment"), "train": ck.get("train"),
            "dataset": ck.get("dataset"), "label_bounds": ck["label_bounds"]}
    if args.json:
        info["log"] = ck.get("log")
        print(json.dumps(info, indent=2))
        return 0
    m, c = ck["metrics"], ck["config"]
    print(f"{args.file}: {c['arch']} ({m['parameters']:,} parameters), trained on {info['experiment']}")
    print("  config: " + ", ".join(f"{k}={v}" for k, v in c.items() if k != "arch"))
    ki = f", ki {m['val_ki_rms_pct']:.3f} %" if m.get("val_ki_rms_pct") is not None else ""
    print(f"  validation rms(1 - k/k^): kp {m['val_kp_rms_pct']:.3f} %, Ti {m['val_ti_rms_pct']:.3f} %{ki} "
          f"(best epoch {m['best_epoch']} of {m['epochs']})")
    plant = [(k[:-4], v) for k, v in m.items() if k.endswith("_rms") and k.startswith("val_")]
    if plant:
        print("  plant estimates, validation rms: " + ", ".join(f"{k[4:]} {v:.4g}" for k, v in plant))
    norm = ck.get("normalisation", {})
    if norm.get("speed_mean") is not None:
        print(f"  takes the window's speed; trained over {ck.get('label_bounds', {}).get('speed')} m/s")
    print(f"  training time {m['train_seconds'] / 60:.1f} min")
    return 0


def run(args) -> int:
    if str(args.file).endswith((".pt", ".ckpt")):
        return inspect_model(args)
    try:
        arrays, meta = load_npz(args.file)
    except DatasetError as e:
        raise CliError(str(e)) from None
    summary = {"file": str(args.file), "arrays": {k: list(v.shape) for k, v in arrays.items()}}
    not_numbers = [k for k, v in arrays.items() if not (np.issubdtype(v.dtype, np.number) or v.dtype == bool)]
    if not_numbers:
        summary["not_numeric"] = not_numbers
    for key in ("kp", "ti", "mu", "mass_delta"):
        if key in arrays and arrays[key].size and key not in not_numbers:
            v = arrays[key].astype(float)
            summary[key] = {"min": float(np.min(v)), "median": float(np.median(v)), "max": float(np.max(v))}
    if "y" in arrays and arrays["y"].ndim == 2 and "y" not in not_numbers:
        summary["y_rms_median"] = float(np.median(np.sqrt(np.mean(arrays["y"] ** 2, axis=1))))
    summary["meta"] = meta
    if args.json:
        print(json.dumps(summary, indent=2))
        return 0
    print(f"{args.file}")
    print("  arrays: " + ", ".join(f"{k} {'x'.join(map(str, v))}" for k, v in summary["arrays"].items()))
    if not_numbers:
        print(f"  not numbers (a data set holds none such): {', '.join(not_numbers)}")
    for key, unit in (("kp", ""), ("ti", " s"), ("mu", ""), ("mass_delta", " kg")):
        if key in summary:
            s = summary[key]
            print(f"  {key:<10} min {s['min']:.4g}  median {s['median']:.4g}  max {s['max']:.4g}{unit}")
    if "y_rms_median" in summary:
        print(f"  median rms of y: {summary['y_rms_median']:.4g} rad/s")
    spec = meta.get("spec") if isinstance(meta.get("spec"), dict) else {}
    if spec:
        noise = f"SNR {spec['snr_db']} dB" if "snr_db" in spec else f"noise σ {spec.get('noise_std')} rad/s"
        print(f"  experiment {spec.get('experiment')} v{spec.get('spec_version')}, seed {meta.get('seed')}, "
              f"N = {spec.get('window')}, {noise}, speed "
              f"{(spec.get('vehicle') if isinstance(spec.get('vehicle'), dict) else {}).get('speed_mps')} m/s")
    return 0
