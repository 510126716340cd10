"""Inference: windows of (steer, yaw rate) → PI gains, with the model's own normalisation.

The predictor refuses a model whose sample time, window length or experiment do not match what the
caller runs (the tuner node, `yaw-retuner predict`), and windows of the wrong shape or with NaN/inf.
"""
from __future__ import annotations

import os
from functools import lru_cache

import numpy as np
import torch

from ..core.experiments import sign_symmetric
from .checkpoint import CheckpointError, load_checkpoint
from .fastpath import NumpyWaveNet
from .models import build_model, config_from_dict
from .normalise import NormalisationError, Normaliser

__all__ = ["Predictor", "CheckpointError", "NormalisationError"]


# A WaveNet runs on the NumPy forward pass (fastpath.py) in chunks of this many rows: for one window it
# has a fraction of PyTorch's per-call overhead, and batched it is still ~2x faster on this CPU
# (measured: benchmarks/bench_learning.py). The CNN runs on the traced PyTorch model.
NUMPY_CHUNK = 8


@lru_cache(maxsize=8)
def cached_predictor(path: str, experiment: str | None = None, window: int | None = None) -> "Predictor":
    """A model on one thread, loaded once per process: the offline tasks a worker runs share it."""
    return Predictor(path, experiment=experiment, window=window, threads=1)


class Predictor:
    def __init__(self, path: str | os.PathLike, experiment: str | None = None, ts_s: float | None = None,
                 window: int | None = None, optimise: bool = True, threads: int | None = None) -> None:
        """`threads`: how many threads torch may use in this process (None: leave it as it is)."""
        if threads is not None:
            if not (isinstance(threads, int) and 1 <= threads <= (os.cpu_count() or 1)):
                raise ValueError(f"threads must be an integer in [1, {os.cpu_count() or 1}], got {threads!r}")
            torch.set_num_threads(threads)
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
        self._numpy = None
        self.takes_speed = self.normaliser.takes_speed
        speed_input = getattr(self.config, "speed_input", "none")
        if optimise and self.config.arch == "wavenet" and speed_input in ("none", "channel"):
            self._numpy = NumpyWaveNet(self.model)
        elif optimise and not self.takes_speed:          # the traced path: the speed-free CNN
            self._forward = self._traced()
        self.path = str(path)
        self.spec = ck["experiment"]
        self.metrics = ck["metrics"]
        self.label_bounds = ck["label_bounds"]
        self.window = int(self.spec["window"])
        self.ts_s = float(self.spec["vehicle"]["ts_s"])
        self.experiment = str(self.spec["experiment"])
        self.sign_average = sign_symmetric(self.spec)
        # A model of one speed (E1, E2) knows only the plant at the speed it was trained at; one of the family
        # takes the speed as an input and checks it against its trained range (label_bounds["speed"]).
        self.trained_speed = None if self.takes_speed else float(self.spec["vehicle"]["speed_mps"])
        if experiment is not None and experiment != self.experiment:
            raise CheckpointError(f"{path}: trained on experiment {self.experiment}, expected {experiment}")
        if ts_s is not None and abs(ts_s - self.ts_s) > 1e-12:
            raise CheckpointError(f"{path}: trained with Ts = {self.ts_s} s, expected {ts_s} s")
        if window is not None and window != self.window:
            raise CheckpointError(f"{path}: trained on windows of {self.window} samples, expected {window}")

    def _traced(self):
        # TorchScript trace + freeze: ~30 % less per-call overhead for one-window calls.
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

    def predict(self, u: np.ndarray, y: np.ndarray, batch: int = 4096, speed=None) -> tuple[np.ndarray, np.ndarray]:
        """kp, Ti (M,) for u, y of shape (M, N) or (N,) in rad and rad/s; raises NormalisationError.

        A model of the real-car family needs each window's measured speed [m/s] (`speed`, (M,) or scalar);
        one without a speed input refuses one. For a sign-symmetric experiment
        (core.experiments.sign_symmetric) the estimate is the mean, in log-gain space, of the estimates for
        the window and its mirror image.
        """
        return self.normaliser.gains(self.outputs(u, y, batch, speed))

    def predict_plant(self, u: np.ndarray, y: np.ndarray, speed=None, batch: int = 4096,
                      mirror: bool = True) -> dict[str, np.ndarray]:
        """kp, ti and the model's plant estimates (mu, mass_delta, actuator_lag, sensor_delay where it has them);
        `mirror` False: one pass, without the mirror image's average of a sign-symmetric experiment."""
        z = self.outputs(u, y, batch, speed, mirror)
        kp, ti = self.normaliser.gains(z)
        return {"kp": kp, "ti": ti, **self.normaliser.plant(z)}

    def outputs(self, u: np.ndarray, y: np.ndarray, batch: int = 4096, speed=None, mirror: bool = True) -> np.ndarray:
        """The network's standardised outputs (M, outputs); `mirror` as in `predict_plant`."""
        xn = self.normaliser.inputs(u, y, self.window)
        average = self.sign_average and mirror
        if self.takes_speed and speed is None:
            raise NormalisationError(f"{self.path} was trained over speeds: it needs each window's speed")
        if not self.takes_speed and speed is not None:
            raise NormalisationError(f"{self.path} was trained at one speed: it takes no speed")
        if self._numpy is not None:
            step = NUMPY_CHUNK // 2 if average else NUMPY_CHUNK
            if not self.takes_speed:
                return np.concatenate([self._z(xn[i:i + step], self._numpy, np.concatenate, average)
                                       for i in range(0, len(xn), step)])
            vs = np.broadcast_to(np.asarray(self.normaliser.speed(speed), np.float32), (len(xn),))
            return np.concatenate([self._z(xn[i:i + step], lambda xs, vi=vs[i:i + step]: self._numpy(
                xs, np.tile(vi, len(xs) // len(vi))), np.concatenate, average) for i in range(0, len(xn), step)])
        x = torch.from_numpy(xn)
        v = None
        if self.takes_speed:
            v = torch.from_numpy(np.broadcast_to(self.normaliser.speed(speed), (len(xn),)).copy())
        with torch.inference_mode():
            if v is None:
                return torch.cat([self._z(x[i:i + batch], self._forward, torch.cat, average)
                                  for i in range(0, len(x), batch)]).numpy()
            return torch.cat([self._z(x[i:i + batch], lambda xs, vs=v[i:i + batch]: self._forward(
                xs, vs.repeat(len(xs) // len(vs))), torch.cat, average) for i in range(0, len(x), batch)]).numpy()

    @staticmethod
    def _z(x, forward, cat, average: bool):
        """forward(x), or with `average` (a sign-symmetric experiment) the mean of forward over x and −x."""
        if not average:
            return forward(x)
        both = forward(cat([x, -x]))
        return 0.5 * (both[:len(x)] + both[len(x):])
