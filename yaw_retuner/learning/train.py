"""Training of the WaveNet and CNN on an E1 dataset: 90/10 split, Adam, checkpoint every epoch, resume.

The model file keeps the weights of the best validation epoch; `<model>.ckpt` keeps everything needed to
resume after an interruption (last weights, optimiser, scheduler, RNG states, log).
"""
from __future__ import annotations

import math
import sys
import time
from dataclasses import asdict, dataclass, replace
from pathlib import Path
from typing import Callable

import numpy as np
import torch
from torch import nn

from ..core.datasets import load_npz
from ..core.experiments import sign_symmetric
from .checkpoint import CheckpointError, load_checkpoint, resume_path, save_checkpoint
from .models import build_model, config_from_dict, config_to_dict
from .normalise import Normaliser

__all__ = ["TrainConfig", "TrainingError", "train", "relative_rms_pct", "PRECISIONS"]

# bf16 runs the forward pass (and so the backward) under CPU autocast: matrix products and convolutions in
# bfloat16 on oneDNN (AMX / AVX512-BF16 where the CPU has them), weights, optimiser state, loss and the
# validation in float32. Measured for the paper's CNN, batch 128, one core of this machine: 0.98 s per
# step in fp32, 0.13 s in bf16.
PRECISIONS = ("fp32", "bf16")


def native_bf16() -> bool:
    """Whether the CPU computes in bfloat16 natively (x86: AVX512-BF16 or AMX; Arm: BF16), from /proc/cpuinfo."""
    try:
        with open("/proc/cpuinfo") as f:
            flags = set(f.read().split())
    except OSError:
        return False
    return bool(flags & {"avx512_bf16", "amx_bf16", "bf16"})


class TrainingError(ValueError):
    """Bad training input: a dataset that is not suitable, a resume that does not match."""


@dataclass
class TrainConfig:
    epochs: int = 50
    batch: int = 128
    lr: float = 1e-3
    beta1: float = 0.9
    beta2: float = 0.999
    schedule: str = "cosine"          # "cosine" decay to 0 over the epochs, or "constant"
    seed: int = 0
    val_fraction: float = 0.1
    fresh_windows: bool = False       # draw new training windows from the twin every epoch
    threads: int = 2
    init_from: str | None = None      # continue from the weights (and normalisation) of this model file
    low_mass_fraction: float = 0.0    # E2 fresh windows: share drawn from the lowest tenth of the ΔM range
    # "fp32" or "bf16" (autocast of the forward pass); None: fp32, or as the checkpoint was trained when resuming
    precision: str | None = None
    device: str = "cpu"               # "cpu" or "cuda" (with torchrun: each process its own local GPU)
    target: str = "ti"                # the second gain output: log Ti, or log ki = log(kp/Ti)
    aux: bool = False                 # also estimate the plant (μ, ΔM, actuator lag, latency where the data has them)
    aux_weight: float = 0.5           # weight of the plant estimates in the loss (the gains' weight is 1)


def relative_rms_pct(true: np.ndarray, est: np.ndarray) -> float:
    """The paper's metric: rms(1 − k/k̂)·100."""
    return float(np.sqrt(np.mean((1.0 - np.asarray(true) / np.asarray(est)) ** 2)) * 100.0)


def _split(m: int, val_fraction: float, seed: int) -> tuple[np.ndarray, np.ndarray]:
    perm = np.random.default_rng(seed).permutation(m)
    n_val = max(1, int(round(m * val_fraction)))
    return perm[n_val:], perm[:n_val]


def _fresh_seed(seed: int, epoch: int) -> int:
    return int(np.random.SeedSequence([seed, epoch, 0x5EED]).generate_state(1)[0])


def _load_data(path: str) -> tuple[dict, dict]:
    arrays, meta = load_npz(path, required=("u", "y", "kp", "ti"))
    u, y = arrays["u"], arrays["y"]
    if u.ndim != 2 or u.shape != y.shape or arrays["kp"].shape != (u.shape[0],) or arrays["ti"].shape != (u.shape[0],):
        raise TrainingError(f"{path}: expected u, y (M, N) and kp, ti (M), got {u.shape}, {y.shape}, "
                            f"{arrays['kp'].shape}, {arrays['ti'].shape}")
    if "spec" not in meta:
        raise TrainingError(f"{path}: no experiment metadata; make datasets with `yaw-retuner dataset`")
    if u.shape[1] != meta["spec"]["window"]:
        raise TrainingError(f"{path}: windows have {u.shape[1]} samples, metadata says {meta['spec']['window']}")
    return arrays, meta


def _forward(model: nn.Module, x: torch.Tensor, v: torch.Tensor | None, device=None) -> torch.Tensor:
    if device is not None:
        x = x.to(device, non_blocking=True)
        v = None if v is None else v.to(device, non_blocking=True)
    return model(x) if v is None else model(x, v)


def _distributed(device: str) -> tuple[int, int, torch.device]:
    """(rank, world size, device) — under torchrun (WORLD_SIZE > 1) the process group is set up here: gloo
    on CPUs, NCCL on GPUs. Data-parallel: every process takes its share of each batch, DDP averages the
    gradients, so the trajectory is the one-process run's (a test checks it)."""
    import os
    world = int(os.environ.get("WORLD_SIZE", "1"))
    if device not in ("cpu", "cuda"):
        raise TrainingError(f"device must be cpu or cuda, got {device!r}")
    if device == "cuda" and not torch.cuda.is_available():
        raise TrainingError("--device cuda: no CUDA device is visible to torch here (this build or machine)")
    local = int(os.environ.get("LOCAL_RANK", "0"))
    dev = torch.device("cuda", local) if device == "cuda" else torch.device("cpu")
    if world == 1:
        return 0, 1, dev
    import torch.distributed as dist
    if not dist.is_initialized():
        dist.init_process_group(backend="nccl" if device == "cuda" else "gloo")
    if device == "cuda":
        torch.cuda.set_device(dev)
    return dist.get_rank(), dist.get_world_size(), dev


def _evaluate(model: nn.Module, x: torch.Tensor, kp: np.ndarray, ti: np.ndarray, norm: Normaliser,
              batch: int = 2048, sign_average: bool = False, v: torch.Tensor | None = None,
              aux: dict | None = None) -> dict:
    """Validation metrics, computed as the Predictor estimates (incl. its sign averaging): rms relative error
    [%] of kp, Ti and ki = kp/Ti, and the rms error of each plant estimate (in its own unit)."""
    model.eval()
    device = next(model.parameters()).device
    with torch.no_grad():
        def run(xs):
            return torch.cat([_forward(model, xs[i:i + batch], None if v is None else v[i:i + batch], device).cpu()
                              for i in range(0, len(xs), batch)]).numpy()
        z = run(x)
        if sign_average:
            z = 0.5 * (z + run(-x))
    kp_hat, ti_hat = norm.gains(z)
    out = {"kp": relative_rms_pct(kp, kp_hat), "ti": relative_rms_pct(ti, ti_hat),
           "ki": relative_rms_pct(kp / ti, kp_hat / ti_hat)}
    for name, est in norm.plant(z).items():
        out[f"{name}_rms"] = float(np.sqrt(np.mean((est - aux[name]) ** 2)))
    return out


def train(data: str, out: str, model_cfg, cfg: TrainConfig, resume: bool = False,
          log: Callable[[str], None] = lambda s: print(s, file=sys.stderr), progress: bool = True,
          stop_after: int | None = None) -> dict:
    """Train and write `out` (best weights) and `out.ckpt` (resume state). Returns the metrics.

    `stop_after` ends this run after that many epochs (time-boxed sessions); `resume` continues it. Every
    epoch ends with both files written whole, so an interruption (Ctrl-C) loses at most the epoch under way.
    """
    out = Path(out)
    torch.set_num_threads(cfg.threads)
    arrays, meta = _load_data(data)
    state = None
    if resume:
        state, model_cfg, cfg = _resume_state(resume_path(out), data, meta["spec"], model_cfg, cfg)
    cfg = _settle_precision(cfg, log)
    init = None
    if state is None and cfg.init_from:
        init, model_cfg = _init_model(cfg.init_from, data, meta["spec"])
    run = _Run(out, data, arrays, meta, model_cfg, cfg, _Continuation(state, init), log, progress)
    last_epoch = cfg.epochs if stop_after is None else min(cfg.epochs, run.start_epoch + stop_after)
    for epoch in range(run.start_epoch, last_epoch):
        run.epoch(epoch)
        run.save(epoch)
    if run.world > 1:
        import torch.distributed as dist
        dist.barrier()
    return load_checkpoint(out)["metrics"]


def _resume_state(ckpt_path: Path, data: str, spec: dict, model_cfg,
                  cfg: TrainConfig) -> tuple[dict, object, TrainConfig]:
    """The resume checkpoint, and the architecture and settings it was trained with (epochs, threads and a
    precision asked for now override): a resume that does not match the data or the architecture is refused."""
    if not ckpt_path.exists():
        raise TrainingError(f"--resume: no checkpoint {ckpt_path}")
    try:
        state = load_checkpoint(ckpt_path, required=("last_model", "optimizer", "epoch", "train"))
    except CheckpointError as e:
        raise TrainingError(f"--resume: {e}") from e
    if not _same_spec(state["experiment"], spec, other_car=False):
        raise TrainingError(f"--resume: {ckpt_path} was trained on another experiment spec than {data}")
    asked, held = config_to_dict(model_cfg)["arch"], state["config"].get("arch")
    if asked != held:
        raise TrainingError(f"--resume: {ckpt_path} holds a {held}, not the {asked} asked for "
                            f"(--arch {held}, or --force to start a {asked} over)")
    cfg = TrainConfig(**{**state["train"], "epochs": cfg.epochs, "threads": cfg.threads,
                         "precision": cfg.precision or state["train"].get("precision")})
    return state, config_from_dict(state["config"]), cfg


def _settle_precision(cfg: TrainConfig, log: Callable[[str], None]) -> TrainConfig:
    """fp32 unless bf16 is asked for (or resumed); bf16 only where oneDNN computes it. Checks the settings that
    need no data too."""
    precision = cfg.precision or "fp32"
    if precision not in PRECISIONS:
        raise TrainingError(f"precision must be one of {PRECISIONS}, got {precision!r}")
    if precision == "bf16" and not torch.ops.mkldnn._is_mkldnn_bf16_supported():
        raise TrainingError("precision bf16: this CPU has no bfloat16 support in oneDNN (it would be emulated, "
                            "far slower than fp32); train with fp32")
    if precision == "bf16" and cfg.device == "cpu" and not native_bf16():
        log("warning: this CPU has no bfloat16 instructions (avx512_bf16 / amx_bf16): oneDNN emulates bf16, "
            "measured 2-4x slower than fp32 here; --precision fp32 is faster")
    cfg = replace(cfg, precision=precision)
    if not 0.0 <= cfg.low_mass_fraction <= 1.0:
        raise TrainingError(f"--low-mass-fraction must be in [0, 1], got {cfg.low_mass_fraction!r}")
    return cfg


# The spec fields in which a model of the real-car family may be continued on another car's data (a fine-tuning
# for a described car, `yaw-retuner adapt`): its physics and the speeds it is driven at.
CAR_FIELDS = ("vehicle", "speed_range")


def _init_model(path: str, data: str, spec: dict) -> tuple[dict, object]:
    """The model file `--init` continues from, and its architecture: it must have been trained on this data's spec
    (an E3 model: or the same spec on another car, CAR_FIELDS)."""
    try:
        init = load_checkpoint(path)
    except CheckpointError as e:
        raise TrainingError(f"--init: {e}") from e
    if not _same_spec(init["experiment"], spec):
        raise TrainingError(f"--init: {path} was trained on another experiment spec than {data}")
    return init, config_from_dict(init["config"])


def _same_spec(was: dict, spec: dict, other_car: bool = True) -> bool:
    """Whether a model trained on spec `was` may continue on data of `spec`: the same spec as read (fields added
    since the model was written take their defaults), or (`other_car`) an E3 spec on another car (CAR_FIELDS)."""
    if was == spec:
        return True
    from dataclasses import replace as replaced

    from ..core.experiments import spec_from_dict
    try:
        a, b = spec_from_dict(was), spec_from_dict(spec)
    except (ValueError, TypeError, KeyError):
        return False
    if a == b:
        return True
    return other_car and spec.get("experiment") == "e3" and type(a) is type(b) and \
        replaced(a, **{k: getattr(b, k) for k in CAR_FIELDS}) == b


class _Continuation:
    """What an earlier run hands on: the resume checkpoint (`state`) or the `--init` model file (`init`).

    A continued run numbers its epochs after the earlier ones (and draws new fresh windows for them), adds
    their time and keeps their log.
    """

    def __init__(self, state: dict | None = None, init: dict | None = None) -> None:
        self.state, self.init = state, init
        self.prior = state if state is not None else init
        if state is not None:
            self.offset = int(state.get("epoch_offset", 0))
            self.previous_seconds = float(state.get("previous_seconds", 0.0))
            self.previous_log = list(state.get("previous_log", []))
        elif init is not None:
            self.offset = int(init["metrics"]["epochs"])
            self.previous_seconds = float(init["metrics"]["train_seconds"])
            self.previous_log = list(init.get("previous_log", [])) + list(init["log"])
        else:
            self.offset, self.previous_seconds, self.previous_log = 0, 0.0, []


class _Run:
    """One training run: built from the data and what an earlier run hands on, then advanced (`epoch`) and
    written (`save`) one epoch at a time."""

    def __init__(self, out: Path, data: str, arrays: dict, meta: dict, model_cfg, cfg: TrainConfig,
                 cont: _Continuation, log: Callable[[str], None], progress: bool) -> None:
        self.out, self.ckpt_path, self.data, self.meta = out, resume_path(out), data, meta
        self.spec, self.cfg, self.cont = meta["spec"], cfg, cont
        self.log, self.progress = log, progress
        self.scenarios = len(arrays["kp"])
        if model_cfg.window != self.spec["window"]:
            raise TrainingError(f"model window {model_cfg.window} != dataset window {self.spec['window']}")
        self.model_cfg = self._prepare_data(arrays, model_cfg)
        self._build()
        self.gen_fresh = self._fresh_generator()

    # -- build -----------------------------------------------------------------------------------------------
    def _prepare_data(self, arrays: dict, model_cfg):
        """Split, normalise (fitted on the training part, or the earlier run's) and make the tensors; returns the
        model config with the normaliser's outputs."""
        cfg, spec, data = self.cfg, self.spec, self.data
        tr_idx, va_idx = _split(len(arrays["kp"]), cfg.val_fraction, cfg.seed)
        self.train_size = len(tr_idx)
        takes_speed = getattr(model_cfg, "speed_input", "none") != "none"
        if takes_speed and "speed" not in arrays:
            raise TrainingError(f"{data}: a model with a speed input needs windows with their speed (experiment e3)")
        if cfg.target not in ("ti", "ki"):
            raise TrainingError(f"target must be ti or ki, got {cfg.target!r}")
        from .normalise import AUX_NAMES
        aux_names = [n for n in AUX_NAMES if n in arrays] if cfg.aux else []
        if cfg.aux and not aux_names:
            raise TrainingError(f"{data}: --aux needs the plant in the data set (mu, mass_delta, …)")
        prior = self.cont.prior
        if prior is None:
            norm = Normaliser.fit(arrays["kp"][tr_idx], arrays["ti"][tr_idx], arrays["u"][tr_idx],
                                  arrays["y"][tr_idx], second=cfg.target,
                                  aux={n: arrays[n][tr_idx] for n in aux_names} or None,
                                  speed=arrays["speed"][tr_idx] if takes_speed else None)
            model_cfg = replace(model_cfg, outputs=norm.outputs)
        else:
            norm = Normaliser.from_dict(prior["normalisation"])
        self.norm = norm
        x_all = torch.from_numpy(norm.inputs(arrays["u"], arrays["y"], spec["window"]))
        t_all = torch.from_numpy(norm.targets(arrays["kp"], arrays["ti"], arrays))
        v_all = torch.from_numpy(norm.speed(arrays["speed"])) if norm.takes_speed else None
        self.x_va, self.kp_va, self.ti_va = x_all[va_idx], arrays["kp"][va_idx], arrays["ti"][va_idx]
        self.v_va = None if v_all is None else v_all[va_idx]
        self.aux_va = {n: arrays[n][va_idx] for n in norm.aux}
        self.x_tr, self.t_tr = x_all[tr_idx], t_all[tr_idx]
        self.v_tr = None if v_all is None else v_all[tr_idx]
        self.second = "ki" if spec.get("experiment") == "e3" else "ti"     # the gain the best epoch is chosen by
        self.weights = torch.tensor([1.0, 1.0] + [cfg.aux_weight] * len(norm.aux))
        self.bounds = {"kp": [float(arrays["kp"].min()), float(arrays["kp"].max())],
                       "ti": [float(arrays["ti"].min()), float(arrays["ti"].max())]}
        if "speed" in arrays:
            self.bounds["speed"] = [float(arrays["speed"].min()), float(arrays["speed"].max())]
        return model_cfg

    def _build(self) -> None:
        """Processes, model (with the `--init` weights), optimiser and schedule; a resume restores them all."""
        cfg, state, init = self.cfg, self.cont.state, self.cont.init
        self.rank, self.world, self.device = _distributed(cfg.device)
        if self.rank != 0:                                    # one voice and one writer
            self.log, self.progress = (lambda s: None), False
        if cfg.batch % self.world:
            raise TrainingError(f"batch {cfg.batch} must divide among {self.world} processes")
        torch.manual_seed(cfg.seed)
        model = build_model(self.model_cfg)
        if init is not None:
            model.load_state_dict(init["model"])
            self.log(f"continuing from {cfg.init_from} (trained {self.cont.offset} epochs)")
        model.to(self.device)
        self.model = model
        self.opt = torch.optim.Adam(model.parameters(), lr=cfg.lr, betas=(cfg.beta1, cfg.beta2))
        if cfg.schedule not in ("cosine", "constant"):
            raise TrainingError(f"schedule must be 'cosine' or 'constant', got {cfg.schedule!r}")
        self.sched = (torch.optim.lr_scheduler.CosineAnnealingLR(self.opt, T_max=cfg.epochs) if cfg.schedule == "cosine"
                      else torch.optim.lr_scheduler.ConstantLR(self.opt, factor=1.0, total_iters=0))
        self.history: list[dict] = []
        self.start_epoch, self.best, self.best_weights, self.elapsed = 0, math.inf, None, 0.0
        if state is not None:
            model.load_state_dict(state["last_model"])
            self.opt.load_state_dict(state["optimizer"])
            self.sched.load_state_dict(state["scheduler"])
            torch.set_rng_state(state["torch_rng"])
            self.history, self.start_epoch = list(state["log"]), int(state["epoch"])
            self.best, self.best_weights = float(state["best_val"]), state["model"]
            self.elapsed = float(state["train_seconds"])
            self.log(f"resuming {self.out} at epoch {self.start_epoch}/{cfg.epochs} (best val {self.best:.3f})")
        if self.start_epoch >= cfg.epochs:
            self.log(f"{self.out}: already trained for {self.start_epoch} epochs")
        self.net = model
        if self.world > 1:
            from torch.nn.parallel import DistributedDataParallel
            # The WaveNet's last residual convolution feeds nothing (the readout takes the skips): unused.
            self.net = DistributedDataParallel(model, device_ids=[self.device.index] if self.device.type == "cuda"
                                               else None, find_unused_parameters=True)
        self.weights = self.weights.to(self.device)

    def _fresh_generator(self):
        """(scenarios, seed) → new training windows of the data's experiment, with --fresh-windows; else None."""
        cfg = self.cfg
        if cfg.fresh_windows:
            from ..core.experiments import generator_for
            try:
                return generator_for(self.spec, low_mass_fraction=cfg.low_mass_fraction)
            except ValueError as e:
                raise TrainingError(f"--low-mass-fraction: {e}") from None
        if cfg.low_mass_fraction:
            raise TrainingError("--low-mass-fraction shapes the fresh windows: it needs --fresh-windows")
        return None

    # -- epochs ----------------------------------------------------------------------------------------------
    def epoch(self, epoch: int) -> None:
        """Train one epoch (in bf16 autocast if so chosen), validate, log it and keep the best weights; a loss
        that is no longer finite stops the run with what the files hold."""
        from tqdm import tqdm
        cfg, norm, spec, offset, device = self.cfg, self.norm, self.spec, self.cont.offset, self.device
        model, rank, world = self.model, self.rank, self.world
        t0 = time.perf_counter()
        if self.gen_fresh is not None and epoch > 0:
            d = self.gen_fresh(self.train_size, _fresh_seed(cfg.seed, offset + epoch))
            self.x_tr = torch.from_numpy(norm.inputs(d["u"], d["y"], spec["window"]))
            self.t_tr = torch.from_numpy(norm.targets(d["kp"], d["ti"], d))
            self.v_tr = torch.from_numpy(norm.speed(d["speed"])) if norm.takes_speed else None
        x_tr, t_tr, v_tr = self.x_tr, self.t_tr, self.v_tr
        model.train()
        order = torch.randperm(len(x_tr))
        total, count = 0.0, 0
        bar = tqdm(range(0, len(order), cfg.batch), desc=f"epoch {offset + epoch + 1}/{offset + cfg.epochs}",
                   leave=False, file=sys.stderr, disable=not self.progress, unit="batch")
        for i in bar:
            idx = order[i:i + cfg.batch][rank::world]                  # this process's share of the batch
            with torch.autocast(device.type, dtype=torch.bfloat16, enabled=cfg.precision == "bf16"):
                z = _forward(self.net, x_tr[idx], None if v_tr is None else v_tr[idx], device)
            loss = torch.mean(self.weights * (z.float() - t_tr[idx].to(device)) ** 2)
            self.opt.zero_grad(set_to_none=True)
            loss.backward()
            self.opt.step()
            value = loss.item()
            if not math.isfinite(value):
                kept = f"{self.out} keeps the best finished epoch" if offset + epoch > 0 and self.out.exists() else \
                    "no model was written"
                raise TrainingError(f"the training loss became {value} in epoch {offset + epoch + 1} (a learning rate "
                                    f"of {cfg.lr:g} too high?); {kept}")
            total += value * len(idx)
            count += len(idx)
            if (i // cfg.batch) % 20 == 0:
                bar.set_postfix(loss=f"{total / count:.4f}")
        bar.close()
        if world > 1:                                    # the epoch's loss over every process's samples
            import torch.distributed as dist
            sums = torch.tensor([total, float(count)], dtype=torch.float64)
            dist.all_reduce(sums)
            total, count = float(sums[0]), int(sums[1])
        self.sched.step()
        val = _evaluate(model, self.x_va, self.kp_va, self.ti_va, norm, sign_average=sign_symmetric(spec), v=self.v_va,
                        aux=self.aux_va)
        kp_pct, ti_pct = val["kp"], val["ti"]
        dt = time.perf_counter() - t0
        self.elapsed += dt
        self.history.append({"epoch": offset + epoch + 1, "train_loss": total / count, "val_kp_pct": kp_pct,
                             "val_ti_pct": ti_pct, "val_ki_pct": val["ki"], "lr": self.opt.param_groups[0]["lr"],
                             "seconds": dt, **{f"val_{k}": v for k, v in val.items() if k.endswith("_rms")}})
        score = kp_pct + val[self.second]
        if score < self.best:
            self.best = score
            self.best_weights = {k: v.detach().cpu().clone() for k, v in model.state_dict().items()}
        self.log(f"epoch {offset + epoch + 1}/{offset + cfg.epochs}  train loss {total / count:.5f}  val rms kp "
                 f"{kp_pct:.3f} %  Ti {ti_pct:.3f} %  ki {val['ki']:.3f} %"
                 + "".join(f"  {k[:-4]} {v:.4g}" for k, v in val.items() if k.endswith("_rms")) + f"  ({dt:.0f} s)")

    def save(self, epoch: int) -> None:
        """Write the model file (best weights, metrics of the best epoch) and the resume checkpoint after `epoch`,
        each atomically; only the first process writes."""
        second, offset, prev_seconds = self.second, self.cont.offset, self.cont.previous_seconds
        best_entry = min(self.history, key=lambda h: h["val_kp_pct"] + h.get(f"val_{second}_pct", h["val_ti_pct"]))
        common = {"model": self.best_weights, "config": config_to_dict(self.model_cfg),
                  "normalisation": self.norm.to_dict(), "experiment": self.spec, "train": asdict(self.cfg),
                  "log": self.history, "label_bounds": self.bounds,
                  "dataset": {"path": str(self.data), "seed": self.meta.get("seed"), "scenarios": self.scenarios},
                  "epoch_offset": offset, "previous_log": self.cont.previous_log, "previous_seconds": prev_seconds,
                  "metrics": {"val_kp_rms_pct": best_entry["val_kp_pct"], "val_ti_rms_pct": best_entry["val_ti_pct"],
                              "val_ki_rms_pct": best_entry.get("val_ki_pct"),
                              **{k: v for k, v in best_entry.items() if k.endswith("_rms")},
                              "best_epoch": best_entry["epoch"], "epochs": offset + epoch + 1,
                              "train_seconds": prev_seconds + self.elapsed,
                              "parameters": sum(p.numel() for p in self.model.parameters())}}
        if self.rank == 0:
            last = {k: v.detach().cpu() for k, v in self.model.state_dict().items()}
            save_checkpoint(self.ckpt_path, {**common, "last_model": last, "optimizer": self.opt.state_dict(),
                                             "scheduler": self.sched.state_dict(),
                                             "epoch": epoch + 1, "torch_rng": torch.get_rng_state(),
                                             "best_val": self.best, "train_seconds": self.elapsed})
            save_checkpoint(self.out, common)
