"""Discrete PI controller: Tustin image of C(s) = kp (1 + 1/(Ti s)) (docs/design.md §2, §5).

C(z) = kp (1 + Ts/(2 Ti) · (z + 1)/(z − 1)). The paper prints kp/(1 + 2Ti/Ts) · (z + 1)/(z + (Ts − 2Ti)/(Ts + 2Ti)),
which is the Tustin image of kp/(1 + Ti s), a lag without integral action; we implement the PI.

Realisation: u_k = sat(kp e_k + I_k), I_k = I_{k-1} + kp Ts/(2 Ti) (e_k + e_{k-1}). Anti-windup by
conditional integration: the trapezoid increment is dropped while the output is saturated and the
increment would push it further. A gain swap is bumpless in kp and Ti: the step at which new gains arrive
outputs what the old gains give for that error, and the integrator is re-based so that
kp_new e_k + I_k' = kp_old e_k + I_k.
"""
from __future__ import annotations

import math

import numpy as np

__all__ = ["DEFAULT_STEER_LIMIT_RAD", "validate_gains", "pi_update", "rebase_integrator", "PIController",
           "pi_frequency_response"]

DEFAULT_STEER_LIMIT_RAD = math.radians(10.0)


def validate_gains(kp, ti) -> None:
    """Raise ValueError unless kp > 0 and Ti > 0 are finite (element-wise)."""
    kp = np.asarray(kp, dtype=float)
    ti = np.asarray(ti, dtype=float)
    if not np.all(np.isfinite(kp)) or np.any(kp <= 0):
        raise ValueError(f"kp must be finite and > 0, got {kp.ravel()[0] if kp.size == 1 else kp}")
    if not np.all(np.isfinite(ti)) or np.any(ti <= 0):
        raise ValueError(f"Ti must be finite and > 0 s, got {ti.ravel()[0] if ti.size == 1 else ti}")


def pi_update(integrator, e_prev, e, kp, ti, ts_s: float, limit: float):
    """One PI step, element-wise over any batch shape. Returns (u, integrator_k).

    `integrator` is I_{k-1}, `e_prev` is e_{k-1}; the caller keeps e as the next e_prev.
    """
    increment = kp * ts_s / (2.0 * ti) * (e + e_prev)
    v = kp * e + integrator + increment
    if isinstance(v, float):           # one loop (the controller node): the same arithmetic without NumPy's calls
        u = max(min(v, limit), -limit)
        hold = u != v and increment * v > 0
        return u, (integrator if hold else integrator + increment)
    u = np.clip(v, -limit, limit)
    hold = (u != v) & (increment * v > 0)
    return u, np.where(hold, integrator, integrator + increment)


def rebase_integrator(integrator, e, kp_old, kp_new):
    """Integrator after a bumpless swap: kp_new e + I' = kp_old e + I."""
    return integrator + (kp_old - kp_new) * e


class PIController:
    """PI with saturation, anti-windup and bumpless hot swap of (kp, Ti), one sample at a time."""

    def __init__(self, kp: float, ti: float, ts_s: float = 0.02,
                 steer_limit_rad: float = DEFAULT_STEER_LIMIT_RAD) -> None:
        validate_gains(kp, ti)
        if not (math.isfinite(ts_s) and ts_s > 0):
            raise ValueError(f"Ts must be finite and > 0, got {ts_s!r}")
        if not (math.isfinite(steer_limit_rad) and steer_limit_rad > 0):
            raise ValueError(f"steer limit must be finite and > 0 rad, got {steer_limit_rad!r}")
        self.ts_s = float(ts_s)
        self.steer_limit_rad = float(steer_limit_rad)
        self.kp, self.ti = float(kp), float(ti)
        self._pending: tuple[float, float] | None = None
        self.reset()

    def reset(self) -> None:
        self.integrator = 0.0
        self.e_prev = 0.0
        self.saturated = False

    @property
    def gains(self) -> tuple[float, float]:
        """The gains that the next step will leave in force."""
        return self._pending if self._pending is not None else (self.kp, self.ti)

    def set_gains(self, kp: float, ti: float) -> None:
        """Schedule new gains; they take over bumplessly at the next `step`. Raises ValueError if invalid."""
        validate_gains(kp, ti)
        self._pending = (float(kp), float(ti))

    def step(self, error: float) -> float:
        """u_k for e_k = r_ref,k − y_k."""
        if not math.isfinite(error):
            raise ValueError(f"control error must be finite, got {error!r}")
        u, integ = pi_update(self.integrator, self.e_prev, error, self.kp, self.ti, self.ts_s,
                             self.steer_limit_rad)
        if self._pending is not None:
            kp_new, ti_new = self._pending
            integ = rebase_integrator(integ, error, self.kp, kp_new)
            self.kp, self.ti = kp_new, ti_new
            self._pending = None
        self.integrator = float(integ)
        self.e_prev = float(error)
        self.saturated = bool(abs(u) >= self.steer_limit_rad)
        return float(u)


def pi_frequency_response_scalar(kp: float, ti: float, omega: float, ts_s: float) -> complex:
    """`pi_frequency_response` for one frequency in plain floats (fifty times faster than NumPy on one value:
    the tuner's per-window margin check); equal to it (test_pi)."""
    w_prime = (2.0 / ts_s) * math.tan(omega * ts_s / 2.0)
    return kp * (1.0 - 1j / (w_prime * ti))


def pi_frequency_response(kp, ti, omega, ts_s: float):
    """C(e^{j omega Ts}) = kp (1 − j/(omega' Ti)), omega' = (2/Ts) tan(omega Ts/2)."""
    w_prime = (2.0 / ts_s) * np.tan(np.asarray(omega, dtype=float) * ts_s / 2.0)
    return kp * (1.0 - 1j / (w_prime * ti))
