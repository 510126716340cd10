"""The two networks of the paper: WaveNet (§III-B, §V-F) and CNN (§III-A, §V-E).

Shape: both take x of shape (B, 2, N) — row 0 the normalised steer u, row 1 the normalised yaw rate y —
and return (B, outputs): standardised log-gains (see `normalise.py`).
"""
from __future__ import annotations

from dataclasses import asdict, dataclass, fields

import torch
from torch import nn
from torch.nn import functional as F

__all__ = ["WaveNetConfig", "CNNConfig", "WaveNet", "ParallelWaveNets", "CNN", "build_model", "config_from_dict",
           "config_to_dict"]


@dataclass
class WaveNetConfig:
    """Architecture only. Paper: kernel 5, 10 layers with dilations 2^l, 4 channels, interleaved input
    (u1, y1, u2, y2, …) of length 2N, readout = last entry of the output sequence."""

    arch: str = "wavenet"
    window: int = 250
    channels: int = 4
    kernel: int = 5
    layers: int = 10
    outputs: int = 2
    interleave: bool = True      # paper: one sequence of length 2N; False: u and y as 2 channels of length N
    readout: str = "last"        # paper: "last"; "mean": average of the output sequence over time
    separate: bool = False       # paper: two WaveNets in parallel, one per gain; False: one with two outputs


@dataclass
class CNNConfig:
    """Paper: 2x2 conv with 96 filters, then 120x1 with 48, 20x1 with 96, each + batch norm + ReLU,
    dropout, fully connected → (kp, Ti)."""

    arch: str = "cnn"
    window: int = 250
    filters: tuple[int, int, int] = (96, 48, 96)
    kernels: tuple[int, int, int] = (2, 120, 20)     # along time; the first spans both signals too
    dropout: float = 0.2
    outputs: int = 2
    readout: str = "flatten"     # paper: the fully connected layer sees every time step; "mean": it sees the
                                 # time average of the last feature map (for stationary, unaligned windows)


class _CausalConv1d(nn.Conv1d):
    def __init__(self, cin: int, cout: int, kernel: int, dilation: int = 1):
        super().__init__(cin, cout, kernel, dilation=dilation)
        self._left = (kernel - 1) * dilation

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return super().forward(F.pad(x, (self._left, 0)))


class _WaveNetLayer(nn.Module):
    def __init__(self, channels: int, kernel: int, dilation: int):
        super().__init__()
        self.dilated = _CausalConv1d(channels, 2 * channels, kernel, dilation)   # filter and gate halves
        self.residual = nn.Conv1d(channels, channels, 1)
        self.skip = nn.Conv1d(channels, channels, 1)

    def forward(self, h: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        f, g = self.dilated(h).chunk(2, dim=1)
        z = torch.tanh(f) * torch.sigmoid(g)
        return h + self.residual(z), self.skip(z)


class WaveNet(nn.Module):
    def __init__(self, cfg: WaveNetConfig):
        super().__init__()
        if cfg.readout not in ("last", "mean"):
            raise ValueError(f"readout must be 'last' or 'mean', got {cfg.readout!r}")
        self.cfg = cfg
        cin = 1 if cfg.interleave else 2
        self.input = _CausalConv1d(cin, cfg.channels, cfg.kernel)
        self.layers = nn.ModuleList(_WaveNetLayer(cfg.channels, cfg.kernel, 2 ** i) for i in range(cfg.layers))
        self.output = nn.Conv1d(cfg.channels, cfg.outputs, 1)

    @property
    def receptive_field(self) -> int:
        return 1 + (self.cfg.kernel - 1) * (1 + sum(2 ** i for i in range(self.cfg.layers)))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        out = self.sequence(x)                                   # (B, outputs, T)
        return out[..., -1] if self.cfg.readout == "last" else out.mean(dim=-1)

    def sequence(self, x: torch.Tensor) -> torch.Tensor:
        """The causal output sequence (B, outputs, T), T = 2N interleaved or N."""
        b, two, n = x.shape
        assert two == 2, f"expected (B, 2, N), got {tuple(x.shape)}"
        if self.cfg.interleave:
            x = x.transpose(1, 2).reshape(b, 1, 2 * n)          # (B, 1, 2N): u1, y1, u2, y2, …
        h = self.input(x)
        skips = torch.zeros_like(h)
        for layer in self.layers:
            h, s = layer(h)
            skips = skips + s
        return self.output(F.relu(skips))


class CNN(nn.Module):
    def __init__(self, cfg: CNNConfig):
        super().__init__()
        self.cfg = cfg
        f1, f2, f3 = cfg.filters
        k1, k2, k3 = cfg.kernels
        self.features = nn.Sequential(
            nn.Conv2d(1, f1, (k1, 2)), nn.BatchNorm2d(f1), nn.ReLU(),       # (B, f1, N-k1+1, 1)
            nn.Conv2d(f1, f2, (k2, 1)), nn.BatchNorm2d(f2), nn.ReLU(),
            nn.Conv2d(f2, f3, (k3, 1)), nn.BatchNorm2d(f3), nn.ReLU(),
        )
        length = cfg.window - (k1 - 1) - (k2 - 1) - (k3 - 1)
        if length <= 0:
            raise ValueError(f"kernels {cfg.kernels} do not fit a window of {cfg.window}")
        if cfg.readout not in ("flatten", "mean"):
            raise ValueError(f"CNN readout must be 'flatten' or 'mean', got {cfg.readout!r}")
        self.dropout = nn.Dropout(cfg.dropout)
        self.fc = nn.Linear(f3 * length if cfg.readout == "flatten" else f3, cfg.outputs)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """The paper's 2-D network, computed as 1-D convolutions over time.

        `self.features` applied to the (B, 1, N, 2) image gives the same numbers (the tests check it), but
        every kernel of the image spans its full width (1 or 2), so each Conv2d is a Conv1d with the
        signals (or the filters) as channels; oneDNN runs those 1.5x faster in float32 and >10x faster in
        bfloat16 than width-1 2-D convolutions (measured on this machine's CPU). The parameters stay the
        Conv2d / BatchNorm2d ones, so model files keep their layout.
        """
        assert x.shape[1] == 2, f"expected (B, 2, N), got {tuple(x.shape)}"
        conv1, bn1, _, conv2, bn2, _, conv3, bn3, _ = self.features
        h = F.conv1d(x, conv1.weight.squeeze(1).transpose(1, 2), conv1.bias)     # (f1, 1, k1, 2) → (f1, 2, k1)
        h = F.relu(bn1(h.unsqueeze(-1)).squeeze(-1))
        h = F.relu(bn2(F.conv1d(h, conv2.weight.squeeze(-1), conv2.bias).unsqueeze(-1)).squeeze(-1))
        h = F.relu(bn3(F.conv1d(h, conv3.weight.squeeze(-1), conv3.bias).unsqueeze(-1)).squeeze(-1))
        h = h.flatten(1) if self.cfg.readout == "flatten" else h.mean(dim=-1)
        return self.fc(self.dropout(h))


class ParallelWaveNets(nn.Module):
    """The paper's arrangement: one single-output WaveNet per gain, trained together."""

    def __init__(self, cfg: WaveNetConfig):
        super().__init__()
        from dataclasses import replace
        self.cfg = cfg
        one = replace(cfg, outputs=1, separate=False)
        self.nets = nn.ModuleList(WaveNet(one) for _ in range(cfg.outputs))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return torch.cat([net(x) for net in self.nets], dim=1)


def config_from_dict(d: dict):
    d = dict(d)
    arch = d.get("arch")
    cls = {"wavenet": WaveNetConfig, "cnn": CNNConfig}.get(arch)
    if cls is None:
        raise ValueError(f"unknown architecture {arch!r}")
    names = {f.name for f in fields(cls)}
    unknown = set(d) - names
    if unknown:
        raise ValueError(f"unknown {arch} config fields {sorted(unknown)}")
    for k in ("filters", "kernels"):
        if k in d:
            d[k] = tuple(d[k])
    return cls(**d)


def build_model(cfg) -> nn.Module:
    if cfg.arch == "cnn":
        return CNN(cfg)
    return ParallelWaveNets(cfg) if cfg.separate else WaveNet(cfg)


def config_to_dict(cfg) -> dict:
    d = asdict(cfg)
    return {k: list(v) if isinstance(v, tuple) else v for k, v in d.items()}
