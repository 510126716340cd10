"""A NumPy forward pass of a trained WaveNet, for the tuner's small batches (one window, or a window and
its mirror image).

Why: for a batch of one, PyTorch spends most of the time in per-operator overhead (~80 operators), not in
arithmetic. Here each dilated causal convolution is one matrix product over the stacked, shifted copies of
its input (im2col), and a tap whose shift is at least the sequence length — it only ever sees the causal
zero padding — is dropped, which turns the layers with dilation ≥ T into 1×1 convolutions. The
arithmetic is the same as `models.WaveNet.forward` (float32); the PyTorch model stays the reference and a
test checks both agree on every shipped WaveNet. A speed given as a constant input channel (the models of
the real-car family) is one more input row; FiLM conditioning is not implemented here (PyTorch runs it).
"""
from __future__ import annotations

import threading

import numpy as np

__all__ = ["NumpyWaveNet"]


def _taps(weight: np.ndarray, dilation: int, length: int) -> tuple[int, np.ndarray]:
    """Kept taps of a causal convolution (shift (K-1-j)·d < length) → (largest shift, (cout, taps·cin))."""
    k = weight.shape[2]
    keep = [j for j in range(k) if (k - 1 - j) * dilation < length]
    return (k - 1 - keep[0]) * dilation, np.concatenate([weight[:, :, j] for j in keep], axis=1)


class _Net:
    """One WaveNet's weights, rearranged for im2col products, and per-batch-size work buffers.

    The input and the hidden state live in buffers with `pad` zeros on their left; the shifted copies a
    dilated convolution needs are one strided view of that buffer (the shifts (K-1-j)·d are evenly
    spaced), copied once into a block whose last row is ones, so that the bias is a column of the weight.
    The sigmoid is (1 + tanh(g/2))/2: the /2 is folded into the gate weights and the residual/skip weights.
    """

    def __init__(self, state: dict[str, np.ndarray], cfg) -> None:
        self.interleave, self.readout, self.c = cfg.interleave, cfg.readout, cfg.channels
        speed_input = getattr(cfg, "speed_input", "none")
        if speed_input not in ("none", "channel"):
            raise ValueError(f"the NumPy forward pass knows no speed input {speed_input!r} (only a channel)")
        self.speed_channel = speed_input == "channel"
        self.cin = (1 if cfg.interleave else 2) + self.speed_channel
        self.length = cfg.window * (2 if cfg.interleave else 1)
        c = self.c
        convs = [("input.", 1)] + [(f"layers.{i}.dilated.", 2 ** i) for i in range(cfg.layers)]
        self.convs = []                                   # (dilation, first shift, taps, weight | bias)
        for i, (prefix, d) in enumerate(convs):
            w, b = state[prefix + "weight"], state[prefix + "bias"]
            first, wt = _taps(w, d, self.length)
            full = np.concatenate([wt, b[:, None]], axis=1).astype(np.float64)
            if i > 0:
                full[c:] *= 0.5                           # gate half: tanh(g / 2)
            taps = wt.shape[1] // w.shape[1]
            self.convs.append((d, first, taps, np.ascontiguousarray(full, np.float32)))
        self.rs = []                                      # residual and skip 1x1 as one (2C, C+1)
        for i in range(cfg.layers):
            p = f"layers.{i}."
            w = np.concatenate([state[p + "residual.weight"][:, :, 0], state[p + "skip.weight"][:, :, 0]]) * 0.5
            b = np.concatenate([state[p + "residual.bias"], state[p + "skip.bias"]])[:, None]
            self.rs.append(np.ascontiguousarray(np.concatenate([w, b], axis=1), np.float32))
        self.out_w = np.ascontiguousarray(state["output.weight"][:, :, 0], np.float32)
        self.out_b = np.asarray(state["output.bias"], np.float32)
        self.pad = max(first for _, first, _, _ in self.convs)
        self._plans: dict[int, dict] = {}
        self._lock = threading.Lock()

    def _plan(self, b: int) -> dict:
        plan = self._plans.get(b)
        if plan is not None:
            return plan
        c, t, pad = self.c, self.length, self.pad
        xp = np.zeros((b, self.cin, pad + t), np.float32)
        hs = [np.zeros((b, c, pad + t), np.float32) for _ in range(2)]
        sources = [xp] + [hs[i % 2] for i in range(len(self.convs) - 1)]
        stacks, views = [], []
        for (d, first, taps, _), src in zip(self.convs, sources):
            ch = src.shape[1]
            stack = np.ones((b, taps * ch + 1, t), np.float32)          # last row stays ones: the bias
            sb, sc, st = src.strides
            start = src[:, :, pad - first:]
            views.append(np.lib.stride_tricks.as_strided(start, shape=(b, taps, ch, t),
                                                         strides=(sb, d * st, sc, st), writeable=False))
            stacks.append(stack)
        plan = {"xp": xp, "hs": hs, "stacks": stacks, "views": views,
                "a0": np.empty((b, c, t), np.float32), "a": np.empty((b, 2 * c, t), np.float32),
                "z": np.ones((b, c + 1, t), np.float32), "rs": np.empty((b, 2 * c, t), np.float32),
                "skips": np.empty((b, c, t), np.float32)}
        self._plans[b] = plan
        return plan

    def __call__(self, x: np.ndarray, v: np.ndarray | None = None) -> np.ndarray:   # x (B, 2, N), v (B,) → (B, outputs)
        b, _, n = x.shape
        c, pad = self.c, self.pad
        with self._lock:
            pl = self._plan(b)
            xin = x.transpose(0, 2, 1).reshape(b, 1, 2 * n) if self.interleave else x
            pl["xp"][:, :xin.shape[1], pad:] = xin
            if self.speed_channel:                            # the constant channel (zero in the causal padding)
                pl["xp"][:, -1, pad:] = v[:, None]
            hs, stacks, views = pl["hs"], pl["stacks"], pl["views"]
            a, z, rs, skips = pl["a"], pl["z"], pl["rs"], pl["skips"]
            f, g, zc = a[:, :c], a[:, c:], z[:, :c]
            for i, ((_, _, _, w), stack, view) in enumerate(zip(self.convs, stacks, views)):
                stack[:, :-1].reshape(view.shape)[...] = view      # splitting an axis: a view, no copy
                if i == 0:
                    np.matmul(w, stack, out=pl["a0"])
                    hs[0][:, :, pad:] = pl["a0"]
                    continue
                np.matmul(w, stack, out=a)
                np.tanh(a, out=a)                             # filter half: tanh(f); gate half: tanh(g / 2)
                g += 1.0
                np.multiply(f, g, out=zc)                     # 2 · tanh(f) · sigmoid(g); the 1/2 is in rs
                np.matmul(self.rs[i - 1], z, out=rs)
                h, nxt = hs[(i - 1) % 2], hs[i % 2]
                np.add(h[:, :, pad:], rs[:, :c], out=nxt[:, :, pad:])
                if i == 1:
                    skips[...] = rs[:, c:]
                else:
                    skips += rs[:, c:]
            r = np.maximum(skips, 0.0)
        last = r.mean(axis=2) if self.readout == "mean" else r[:, :, -1]
        return last @ self.out_w.T + self.out_b


class NumpyWaveNet:
    """Built from a `WaveNet` or `ParallelWaveNets` (torch module); call with float32 (B, 2, N), and for a
    model with a speed channel the standardised speeds (B,)."""

    def __init__(self, model) -> None:
        state = {k: v.detach().cpu().numpy().astype(np.float32) for k, v in model.state_dict().items()}
        cfg = model.cfg
        if getattr(cfg, "arch", None) != "wavenet":
            raise ValueError(f"NumpyWaveNet needs a WaveNet, got {getattr(cfg, 'arch', type(model).__name__)!r}")
        if cfg.separate:
            from dataclasses import replace
            one = replace(cfg, outputs=1, separate=False)
            self.nets = [_Net({k[len(f"nets.{i}."):]: v for k, v in state.items() if k.startswith(f"nets.{i}.")},
                              one) for i in range(cfg.outputs)]
        else:
            self.nets = [_Net(state, cfg)]
        self.window = cfg.window
        self.takes_speed = self.nets[0].speed_channel

    def __call__(self, x: np.ndarray, speed: np.ndarray | None = None) -> np.ndarray:
        x = np.asarray(x, np.float32)
        if x.ndim != 3 or x.shape[1] != 2 or x.shape[2] != self.window:
            raise ValueError(f"expected (B, 2, {self.window}), got {x.shape}")
        if (speed is not None) != self.takes_speed:
            raise ValueError("a speed is given iff the model takes one")
        v = None if speed is None else np.broadcast_to(np.asarray(speed, np.float32), (x.shape[0],))
        outs = [net(x, v) for net in self.nets]
        return outs[0] if len(outs) == 1 else np.concatenate(outs, axis=1)
