"""The tuner's settings as one table: each field of `TunerSettings` carries its default, range, unit, text and
whether it may change at run time. Everything else is derived from it: the validation here, the tuner node's
parameter declarations and its run-time updates (`replace(settings, **changed)`, validated again), the
key-values of `/tuner/status` and the replay's parsing of them (`from_status`), and the window checks
(`checks`). Adding a setting is one entry below and its row in docs/runtime.md.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field, fields

from ..core.pi import DEFAULT_STEER_LIMIT_RAD
from ..core.window import WindowChecks
from ..identification.graybox import CAR_TYRES

__all__ = ["Setting", "TunerSettings", "APPLY_MODES", "MIN_HOP", "SETTINGS_TABLE",
           "LEGACY_STATUS_KEYS", "SAFETY_SETTINGS"]

# The settings that guard what the tuner publishes, and which way is looser: "up" a larger value (0 is off),
# "off" false, "on" true. A run-time change that loosens one is logged at WARN (`TunerSettings.loosened`).
SAFETY_SETTINGS = {"probation": "off", "consistency_limit": "up", "max_interval": "up", "oscillation_limit": "up",
                   "margin_tolerance_deg": "up", "crossover_tolerance": "up", "bound_tolerance": "up",
                   "trust_told": "on"}

APPLY_MODES = ("live", "log_only")
MIN_HOP = 10          # samples between windows: below it the network runs nearly every sample (0.2 s at 50 Hz)


@dataclass(frozen=True)
class Setting:
    """One row of the table: the range [lo, hi] (or the `choices` of a string), the unit, the description,
    `unknown` a value outside the range that means "not told" (-1), `off` the value that switches a check off
    (a session recorded before the check existed is replayed with it), and read-only (fixed at start-up)."""

    text: str
    lo: float | None = None
    hi: float | None = None
    unit: str = ""
    choices: tuple[str, ...] | None = None
    unknown: float | None = None
    off: object = None
    read_only: bool = False


def setting(default, text: str, lo=None, hi=None, unit: str = "", **kw):
    return field(default=default, metadata={"setting": Setting(text, lo, hi, unit, **kw)})


_CHECKS = WindowChecks()


@dataclass(frozen=True)
class TunerSettings:
    """How the tuner decides: the defaults of the node's parameters, of the replay and of `WindowTuner`."""

    hop: int = setting(250, "samples between two windows", MIN_HOP, 100_000, "samples")
    apply_mode: str = setting("live", "apply the gains or only publish them", choices=APPLY_MODES)
    hysteresis: float = setting(0.01, "relative change of kp or Ti needed to apply", 0.0, 1.0)
    bound_tolerance: float = setting(0.02, "relative margin around the training labels' range (and a one-speed "
                                     "model's speed)", 0.0, 1.0)
    apply_delay: int = setting(5, "samples from a window's end to the swap", 1, 10_000, "samples")
    merge_tolerance: float = setting(0.0, "publish the geometric mean with the previous window's estimate when "
                                     "both gains agree within this (relative); 0: each window alone", 0.0, 10.0)
    consistency_limit: float = setting(
        1.25, "refuse a window the model's family at the refined estimate (the twin for models of the twin, the "
        "car for models of the family) leaves more than this many sigma of rms residual (0: off)", 0.0, 100.0,
        "sigma", off=0.0)
    refine_steps: int = setting(1, "models of the twin: Gauss-Newton steps of the output error from the "
                                "estimate's plant", 0, 10, "steps")
    noise_std: float = setting(0.0, "yaw-rate sensor noise sigma for the consistency check (0: the model's)",
                               0.0, 1.0, "rad/s")
    refined_gains: bool = setting(False, "models of the twin: publish the rule's gains of the refined estimate, "
                                  "not the network's", off=False)
    max_interval: float = setting(0.05, "refuse a window whose 95 % interval on kp or Ti is wider than this "
                                  "(relative half-width; 0: off; with a learned lag: the lag held at its value)",
                                  0.0, 1.0, off=0.0)
    friction_limit: float = setting(0.0, "refuse a window whose vx|r| exceeds this share of the estimated mu g "
                                    "(0: off)", 0.0, 10.0, off=0.0)
    margin_tolerance_deg: float = setting(3.0, "before apply: phase margin on the identified plant within the "
                                          "spec +- this (0: no check)", 0.0, 90.0, "deg", off=0.0)
    crossover_tolerance: float = setting(0.10, "before apply: crossover within this relative tolerance of the "
                                         "rule's", 0.0, 1.0)
    oscillation_limit: float = setting(0.8, "refuse (on probation: revert) a window with more than this share of "
                                       "steer power above half the crossover (0: off)", 0.0, 1.0, off=0.0)
    probation: bool = setting(True, "windows under new gains judge them: a contradicting one's own gains replace "
                              "them; an oscillation, or two inconsistent windows on a steady plant, revert them to "
                              "the last good ones",
                              off=False)
    car_refine_steps: int = setting(2, "models of the real-car family: Levenberg-Marquardt steps of the car's "
                                    "output error from the network's plant estimate, gains of the refined car "
                                    "(0: the network's gains)", 0, 10, "steps", off=0)
    warm_windows: int = setting(10, "models of the real-car family: consecutive windows decided warm (one "
                                "Gauss-Newton step from the last full decision's refined car, R's gains to first "
                                "order from that decision's) before a full decision; a warm window that any check "
                                "would refuse, or whose gains moved too far, is decided in full (0: every window in "
                                "full)", 0, 1000, "windows", off=0)
    warm_step: float = setting(0.02, "a warm decision stands only while its gains are within this of the last full "
                               "decision's (largest change of log kp or log ki)", 0.0, 0.2)
    tyres: str = setting("learn", "models of the real-car family: the tyre model the refinement fits: linear, "
                         "pacejka, either (both, the smaller residual kept), or learn (either, until the accepted "
                         "windows' pooled evidence names the car's)", choices=CAR_TYRES + ("learn",), off="linear")
    learned_tyre_probability: float = setting(0.99, "the car's tyre model is known once the pooled evidence gives "
                                              "it at least this probability", 0.5, 1.0)
    actuator_lag: float = setting(-1.0, "models of the real-car family: the car's steering-actuator lag as told "
                                  "(-1: not told)", 0.0, 0.1, "s", unknown=-1.0)
    sensor_delay: int = setting(-1, "models of the real-car family: the car's yaw-rate latency as told (-1: not "
                                "told)", 0, 10, "samples", unknown=-1)
    learn_actuator: bool = setting(True, "models of the real-car family: pool the windows' evidence on the car's "
                                   "actuator lag and latency, and use them once known (or check told ones)",
                                   off=False)
    learned_lag_halfwidth: float = setting(0.002, "the pooled lag is known once its 95 % interval is narrower than "
                                           "+- this", 0.0001, 0.05, "s")
    learned_lag_prior: bool = setting(True, "a learned lag enters the refinement as a prior (the lag fitted too, its "
                                      "uncertainty in the intervals); false: held at the learned value", off=False)
    learned_lag_settle: float = setting(0.0002, "once known, the pool goes on taking windows until the lag's 95 % "
                                        "interval is narrower than +- this (0: it stops when known)", 0.0, 0.05,
                                        "s", off=0.0)
    learned_delay_probability: float = setting(0.99, "and the most probable latency has at least this "
                                               "probability", 0.5, 1.0)
    learn_min_windows: int = setting(3, "and at least this many windows were pooled", 1, 1000, "windows")
    vehicle: str = setting("", "the car tuned: a vehicle file or a shipped car's name; the refinement and the rule "
                           "take its physics, the network gives the start ('': the model's own car; models of the "
                           "real-car family only)", read_only=True)
    trust_told: bool = setting(False, "keep told actuator values the windows contradict (false: warn once and use "
                               "what the windows say)")
    # The window checks (core.window.WindowChecks), in the node's units.
    gap_tolerance: float = setting(_CHECKS.gap_tolerance, "a stamp step may deviate from Ts by this fraction",
                                   0.01, 1.0)
    min_steer_rms_deg: float = setting(math.degrees(_CHECKS.min_steer_rms_rad), "least steer rms of a window",
                                       0.0, 30.0, "deg")
    min_steer_frequency_hz: float = setting(_CHECKS.min_steer_frequency_hz, "least rms frequency of a window's "
                                            "steer, rms(du)/(2 pi Ts rms(u))", 0.0, 25.0, "Hz")
    steer_limit_deg: float = setting(math.degrees(DEFAULT_STEER_LIMIT_RAD), "the controller's steer limit",
                                     0.1, 45.0, "deg")
    max_saturated_fraction: float = setting(_CHECKS.max_saturated_fraction, "share of samples at the limit",
                                            0.0, 1.0)
    max_speed_change: float = setting(_CHECKS.max_speed_change, "models over speeds: most the measured speed may "
                                      "change within a window, relative to its mean", 0.0, 1.0)

    def __post_init__(self) -> None:
        for f in fields(self):
            _validate(f.name, f.type, getattr(self, f.name), f.metadata["setting"])

    @staticmethod
    def table() -> dict[str, tuple[type, object, Setting]]:
        """name → (type, default, Setting), in declaration order."""
        return {f.name: (_TYPES[f.type], f.default, f.metadata["setting"]) for f in fields(TunerSettings)}

    def checks(self, window: int, ts_s: float) -> WindowChecks:
        return WindowChecks(window=window, ts_s=ts_s, gap_tolerance=self.gap_tolerance,
                            min_steer_rms_rad=math.radians(self.min_steer_rms_deg),
                            min_steer_frequency_hz=self.min_steer_frequency_hz,
                            steer_limit_rad=math.radians(self.steer_limit_deg),
                            max_saturated_fraction=self.max_saturated_fraction,
                            max_speed_change=self.max_speed_change)

    def loosened(self, new: "TunerSettings") -> list[str]:
        """The safety settings (SAFETY_SETTINGS) that `new` loosens against these: one line each."""
        out = []
        for name, way in SAFETY_SETTINGS.items():
            a, b = getattr(self, name), getattr(new, name)
            looser = (way == "off" and a and not b) or (way == "on" and b and not a) or \
                (way == "up" and a != b and (b == 0 or (a != 0 and b > a)))
            if looser:
                what = "off" if (way == "up" and b == 0) or way == "off" else f"{a!r} -> {b!r}"
                out.append(f"{name} {what}")
        return out

    def tyres_to_fit(self, named: str | None = None) -> str:
        """The tyre model a fit uses (one of CAR_TYRES): the one the windows named, else `either` while the tyres
        are learned, else the setting's."""
        return named or ("either" if self.tyres == "learn" else self.tyres)

    def status_values(self) -> dict[str, str]:
        """Every setting as the text /tuner/status carries (repr: a float reads back bit for bit)."""
        return {f.name: getattr(self, f.name) if isinstance(getattr(self, f.name), str) else repr(getattr(self, f.name))
                for f in fields(self)}

    @classmethod
    def from_status(cls, values: dict[str, str]) -> "TunerSettings":
        """The settings a recorded /tuner/status names; a setting it lacks gets its `off` value where it has one
        (the session ran before that check existed), else the default. ValueError on a malformed value."""
        kw = {}
        for old, (new, convert) in LEGACY_STATUS_KEYS.items():
            if old in values and new not in values:
                kw[new] = convert(_parse(old, float, values[old]))
        for name, (typ, default, s) in cls.table().items():
            if name in values:
                kw[name] = _parse(name, typ, values[name])
            elif name not in kw and s.off is not None:
                kw[name] = s.off
        return cls(**kw)


_TYPES = {"int": int, "float": float, "bool": bool, "str": str, int: int, float: float, bool: bool, str: str}
# Keys older sessions' /tuner/status carried for the window checks (SI units).
LEGACY_STATUS_KEYS = {"min_steer_rms_rad": ("min_steer_rms_deg", math.degrees),
                      "steer_limit_rad": ("steer_limit_deg", math.degrees)}


def _parse(name: str, typ: type, text: str):
    text = str(text).strip()
    if typ is bool:
        if text in ("True", "true", "1", "1.0"):
            return True
        if text in ("False", "false", "0", "0.0"):
            return False
        raise ValueError(f"{name}: {text!r} is not a boolean")
    if typ is str:
        return text
    try:
        v = float(text)
    except ValueError:
        raise ValueError(f"{name}: {text!r} is not a number") from None
    if typ is int:
        if not v.is_integer():
            raise ValueError(f"{name}: {text!r} is not a whole number")
        return int(v)
    return v


def _validate(name: str, typ, value, s: Setting) -> None:
    typ = _TYPES[typ]
    if typ is str:
        if not isinstance(value, str) or (s.choices and value not in s.choices):
            raise ValueError(f"{name} must be one of {', '.join(s.choices or ())}, got {value!r}")
        return
    if typ is bool:
        if not isinstance(value, (bool, int)) or value not in (0, 1):
            raise ValueError(f"{name} must be true or false, got {value!r}")
        return
    if isinstance(value, bool) or not isinstance(value, (int, float)) or \
            (typ is int and float(value) != int(value)):
        raise ValueError(f"{name} must be {'a whole number' if typ is int else 'a number'}, got {value!r}")
    if s.unknown is not None and value == s.unknown:
        return
    unit = f" {s.unit}" if s.unit else ""
    if not (math.isfinite(value) and s.lo <= value <= s.hi):
        also = f"{s.unknown:g} (not told) or " if s.unknown is not None else ""
        raise ValueError(f"{name} must be {also}in [{s.lo:g}, {s.hi:g}]{unit}, got {value!r}")


SETTINGS_TABLE = TunerSettings.table()
