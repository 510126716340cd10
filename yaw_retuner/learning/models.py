"""The two networks of the paper: WaveNet (§III-B, §V-F) and CNN (§III-A, §V-E).

Shape: both take x of shape (B, 2, N) — row 0 the normalised steer u, row 1 the normalised yaw rate y —
and return (B, outputs): standardised log-gains, then any plant estimates (see `normalise.py`).

Models of the real-car family also take the window's standardised speed v (B,) (`speed_input`):
"channel" adds it as a constant input channel; "film" scales and shifts every layer's features by
(1 + γ(v), β(v)), a linear map of v initialised to zero (FiLM, Perez et al. 2018), so that training starts
from the unconditioned network.
"""
from __future__ import annotations

from dataclasses import asdict, dataclass, fields

import torch
from torch import nn
from torch.nn import functional as F

__all__ = ["WaveNetConfig", "CNNConfig", "WaveNet", "ParallelWaveNets", "CNN", "build_model", "config_from_dict",
           "config_to_dict", "SPEED_INPUTS"]

SPEED_INPUTS = ("none", "channel", "film")


def _check_speed_input(mode: str) -> None:
    if mode not in SPEED_INPUTS:
        raise ValueError(f"speed_input must be one of {', '.join(SPEED_INPUTS)}, got {mode!r}")


class _FiLM(nn.Module):
    """γ, β (B, sizes…) from the standardised speed v (B,): one linear map, zero at the start."""

    def __init__(self, sizes: list[int]):
        super().__init__()
        self.sizes = sizes
        self.map = nn.Linear(1, 2 * sum(sizes))
        nn.init.zeros_(self.map.weight)
        nn.init.zeros_(self.map.bias)

    def forward(self, v: torch.Tensor) -> list[tuple[torch.Tensor, torch.Tensor]]:
        gb = self.map(v[:, None])
        out, i = [], 0
        for n in self.sizes:
            out.append((gb[:, i:i + n, None], gb[:, i + n:i + 2 * n, None]))       # (B, n, 1) each
            i += 2 * n
        return out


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
    speed_input: str = "none"    # "none" (E1, E2), "channel" or "film" (models of the real-car family)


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
    # paper: the fully connected layer sees every time step; "mean": it sees the time average of the last feature map
    # (for stationary, unaligned windows)
    readout: str = "flatten"
    speed_input: str = "none"    # "none" (E1, E2), "channel" or "film" (models of the real-car family)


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
        _check_speed_input(cfg.speed_input)
        self.cfg = cfg
        cin = (1 if cfg.interleave else 2) + (cfg.speed_input == "channel")
        self.input = _CausalConv1d(cin, cfg.channels, cfg.kernel)
        self.layers = nn.ModuleList(_WaveNetLayer(cfg.channels, cfg.kernel, 2 ** i) for i in range(cfg.layers))
        self.output = nn.Conv1d(cfg.channels, cfg.outputs, 1)
        self.film = _FiLM([cfg.channels] * cfg.layers) if cfg.speed_input == "film" else None

    @property
    def receptive_field(self) -> int:
        return 1 + (self.cfg.kernel - 1) * (1 + sum(2 ** i for i in range(self.cfg.layers)))

    def forward(self, x: torch.Tensor, speed: torch.Tensor | None = None) -> torch.Tensor:
        out = self.sequence(x, speed)                            # (B, outputs, T)
        return out[..., -1] if self.cfg.readout == "last" else out.mean(dim=-1)

    def sequence(self, x: torch.Tensor, speed: torch.Tensor | None = None) -> torch.Tensor:
        """The causal output sequence (B, outputs, T), T = 2N interleaved or N; speed (B,) if it takes one."""
        b, two, n = x.shape
        assert two == 2, f"expected (B, 2, N), got {tuple(x.shape)}"
        assert (speed is not None) == (self.cfg.speed_input != "none"), "speed given iff the model takes it"
        if self.cfg.interleave:
            x = x.transpose(1, 2).reshape(b, 1, 2 * n)          # (B, 1, 2N): u1, y1, u2, y2, …
        if self.cfg.speed_input == "channel":
            x = torch.cat([x, speed[:, None, None].expand(b, 1, x.shape[-1])], dim=1)
        h = self.input(x)
        skips = torch.zeros_like(h)
        film = self.film(speed) if self.film is not None else [None] * len(self.layers)
        for layer, gb in zip(self.layers, film):
            h, s = layer(h)
            if gb is not None:
                h = h * (1.0 + gb[0]) + gb[1]
            skips = skips + s
        return self.output(F.relu(skips))


class CNN(nn.Module):
    def __init__(self, cfg: CNNConfig):
        super().__init__()
        _check_speed_input(cfg.speed_input)
        self.cfg = cfg
        f1, f2, f3 = cfg.filters
        k1, k2, k3 = cfg.kernels
        width = 2 + (cfg.speed_input == "channel")                       # u, y (and the speed)
        self.features = nn.Sequential(
            nn.Conv2d(1, f1, (k1, width)), nn.BatchNorm2d(f1), nn.ReLU(),   # (B, f1, N-k1+1, 1)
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
        self.film = _FiLM([f1, f2, f3]) if cfg.speed_input == "film" else None

    def forward(self, x: torch.Tensor, speed: torch.Tensor | None = None) -> torch.Tensor:
        """The paper's 2-D network, computed as 1-D convolutions over time.

        `self.features` applied to the (B, 1, N, 2) image gives the same numbers (the tests check it), but
        every kernel of the image spans its full width (1 or 2), so each Conv2d is a Conv1d with the
        signals (or the filters) as channels; oneDNN runs those 1.5x faster in float32 and >10x faster in
        bfloat16 than width-1 2-D convolutions (measured on this machine's CPU). The parameters stay the
        Conv2d / BatchNorm2d ones, so model files keep their layout.
        """
        assert x.shape[1] == 2, f"expected (B, 2, N), got {tuple(x.shape)}"
        assert (speed is not None) == (self.cfg.speed_input != "none"), "speed given iff the model takes it"
        if self.cfg.speed_input == "channel":
            x = torch.cat([x, speed[:, None, None].expand(x.shape[0], 1, x.shape[-1])], dim=1)
        conv1, bn1, _, conv2, bn2, _, conv3, bn3, _ = self.features
        film = self.film(speed) if self.film is not None else [None] * 3

        def act(h, bn, gb):
            h = bn(h.unsqueeze(-1)).squeeze(-1)
            return F.relu(h if gb is None else h * (1.0 + gb[0]) + gb[1])
        h = act(F.conv1d(x, conv1.weight.squeeze(1).transpose(1, 2), conv1.bias),   # (f1, 1, k1, w) → (f1, w, k1)
                bn1, film[0])
        h = act(F.conv1d(h, conv2.weight.squeeze(-1), conv2.bias), bn2, film[1])
        h = act(F.conv1d(h, conv3.weight.squeeze(-1), conv3.bias), bn3, film[2])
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

    def forward(self, x: torch.Tensor, speed: torch.Tensor | None = None) -> torch.Tensor:
        return torch.cat([net(x, speed) for net in self.nets], dim=1)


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
