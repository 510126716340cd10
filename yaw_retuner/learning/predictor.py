"""Inference: windows of (steer, yaw rate) → PI gains, with the model's own normalisation.

The predictor refuses a model whose sample time, window length or experiment do not match what the
caller runs (the tuner node, `yaw-retuner predict`), and windows of the wrong shape or with NaN/inf.
"""
from __future__ import annotations

import os

import numpy as np
import torch

from ..core.experiments import sign_symmetric
from .checkpoint import CheckpointError, load_checkpoint
from .models import build_model, config_from_dict
from .normalise import Normaliser

__all__ = ["Predictor", "CheckpointError"]


class Predictor:
    def __init__(self, path: str | os.PathLike, experiment: str | None = None, ts_s: float | None = None,
                 window: int | None = None, optimise: bool = True) -> None:
        ck = load_checkpoint(path)
        try:
            self.config = config_from_dict(ck["config"])
            self.model = build_model(self.config)
            self.model.load_state_dict(ck["model"])
            self.normaliser = Normaliser.from_dict(ck["normalisation"])
        except (ValueError, KeyError, TypeError, RuntimeError) as e:
            raise CheckpointError(f"{path}: inconsistent model file ({str(e)[:200]})") from e
        self.model.eval()
        self._forward = self.model
        if optimise:
            self._forward = self._traced()
        self.path = str(path)
        self.spec = ck["experiment"]
        self.metrics = ck["metrics"]
        self.label_bounds = ck["label_bounds"]
        self.window = int(self.spec["window"])
        self.ts_s = float(self.spec["vehicle"]["ts_s"])
        self.experiment = str(self.spec["experiment"])
        self.sign_average = sign_symmetric(self.spec)
        if experiment is not None and experiment != self.experiment:
            raise CheckpointError(f"{path}: trained on experiment {self.experiment}, expected {experiment}")
        if ts_s is not None and abs(ts_s - self.ts_s) > 1e-12:
            raise CheckpointError(f"{path}: trained with Ts = {self.ts_s} s, expected {ts_s} s")
        if window is not None and window != self.window:
            raise CheckpointError(f"{path}: trained on windows of {self.window} samples, expected {window}")

    def _traced(self):
        # TorchScript trace + freeze: ~30 % less per-call overhead for the tuner's one-window calls.
        # The eager model stays the reference; a test checks both agree for several batch sizes.
        import warnings
        example = torch.zeros(1, 2, self.model.cfg.window)
        try:
            with warnings.catch_warnings(), torch.inference_mode():
                warnings.simplefilter("ignore")
                traced = torch.jit.optimize_for_inference(torch.jit.trace(self.model, example))
                traced(example)
            return traced
        except (RuntimeError, TypeError):
            return self.model

    def predict(self, u: np.ndarray, y: np.ndarray, batch: int = 4096) -> tuple[np.ndarray, np.ndarray]:
        """kp, Ti (M,) for u, y of shape (M, N) or (N,) in rad and rad/s; raises NormalisationError.

        For a sign-symmetric experiment (core.experiments.sign_symmetric) the estimate is the mean, in
        log-gain space, of the estimates for the window and its mirror image.
        """
        x = torch.from_numpy(self.normaliser.inputs(u, y, self.window))
        with torch.inference_mode():
            z = torch.cat([self._z(x[i:i + batch]) for i in range(0, len(x), batch)]).numpy()
        return self.normaliser.gains(z)

    def _z(self, x: torch.Tensor) -> torch.Tensor:
        if not self.sign_average:
            return self._forward(x)
        both = self._forward(torch.cat([x, -x]))
        return 0.5 * (both[:len(x)] + both[len(x):])
