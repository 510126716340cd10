"""`yaw-retuner rule`: the PI gains of the loop-shaping rule R for one car."""
from __future__ import annotations

import json
import math
import sys

from ..cli_common import PROG, CliError, add_vehicle, finite_number, nonneg_int, plant_config
from ..core import DEFAULT_SPEC, NOMINAL, LoopShapingSpec
from ..core.analysis import loop_margins_tf
from ..core.car import MODELS, SENSOR_DELAYS, TYRES, transfer_functions
from ..core.rule import MIN_CROSSOVER_HZ, tune_transfer_functions

NAME = "rule"
HELP = 'PI gains of the loop-shaping rule R for one car (JSON on stdout)'
DESCRIPTION = ("Loop-shaping PI (docs/design.md, 'Rule R'): the closed form at the target crossover, or on the real "
               'car (--plant car) a lower crossover with the margin kept where the plant lags too much. crossover_hz '
               'and phase_margin_deg are what the gains achieve on the plant. Exit 1 if the target is infeasible for a'
               ' PI, 2 on bad input.')


def add_arguments(r) -> None:
    r.add_argument("--plant", choices=MODELS, default="paper",
                   help="paper: the paper's Euler twin (default); car: the continuous car sampled exactly, with "
                   "actuator, latency and tyres")
    r.add_argument("--mu", type=finite_number, required=True, help="tyre-road friction scale (> 0; E1 range 0.3-1.1)")
    r.add_argument("--mass-delta", type=finite_number, required=True, help="extra mass [kg] (>= 0; E1 range 0-300)")
    r.add_argument("--speed", type=finite_number, default=NOMINAL.speed_mps,
                   help="longitudinal speed [m/s] (default 20)")
    r.add_argument("--actuator-lag", type=finite_number, default=0.0, metavar="S",
                   help="car: steering-actuator time constant [s] (family 0-0.03; default 0)")
    r.add_argument("--sensor-delay", type=nonneg_int, default=0, metavar="SAMPLES",
                   help=f"car: yaw-rate latency in samples of 20 ms (family {SENSOR_DELAYS[0]}-{SENSOR_DELAYS[-1]}; "
                        "default 0)")
    r.add_argument("--tyre", choices=TYRES, default="linear",
                   help="car: tyre model (R designs for the zero-slip linearisation either way; default linear)")
    r.add_argument("--crossover-hz", type=finite_number, default=DEFAULT_SPEC.crossover_hz,
                   help="target crossover [Hz]")
    r.add_argument("--phase-margin", type=finite_number, default=DEFAULT_SPEC.phase_margin_deg,
                   help="target phase margin [deg]")
    add_vehicle(r)
    r.add_argument("--compact", action="store_true", help="one-line JSON")


def _spec(args) -> LoopShapingSpec:
    try:
        return LoopShapingSpec(crossover_hz=args.crossover_hz, phase_margin_deg=args.phase_margin)
    except ValueError as e:
        raise CliError(str(e)) from None


def _none_if_nan(x) -> float | None:
    x = float(x)
    return x if math.isfinite(x) else None


def run(args) -> int:
    spec = _spec(args)
    cfg = plant_config(args)
    try:
        score_tf = transfer_functions(cfg.plants(), cfg.params())
        res = tune_transfer_functions(score_tf, spec, reduce=cfg.model == "car")
    except ValueError as e:
        raise CliError(str(e)) from None
    feasible = bool(res.feasible[0])
    out = {"plant": cfg.model, "mu": cfg.mu, "mass_delta": cfg.mass_delta, "speed": cfg.speed,
           "actuator_lag": cfg.actuator_lag, "sensor_delay": cfg.sensor_delay, "tyre": cfg.tyre,
           "ts": cfg.ts_s, "target_crossover_hz": spec.crossover_hz,
           "target_phase_margin_deg": spec.phase_margin_deg, "feasible": feasible,
           "kp": _none_if_nan(res.kp[0]), "ti": _none_if_nan(res.ti[0]),
           "ki": _none_if_nan(res.kp[0] / res.ti[0]) if feasible else None,
           "controller_phase_deg": _none_if_nan(res.controller_phase_deg[0]),
           "crossover_reduced": bool(res.crossover_reduced[0]),
           "design_crossover_hz": _none_if_nan(res.crossover_hz[0]),
           "phase_margin_deg": None, "crossover_hz": None, "gain_crossovers": None, "closed_loop_stable": None}
    if args.plant == "paper":
        for key in ("actuator_lag", "sensor_delay", "tyre"):
            del out[key]
    elif cfg.vehicle:
        from ..core.plant_config import plant_vehicle
        out["vehicle"] = plant_vehicle(cfg).name
    if feasible:
        m = loop_margins_tf(res.kp, res.ti, score_tf)
        out.update(phase_margin_deg=_none_if_nan(m.phase_margin_deg[0]), crossover_hz=_none_if_nan(m.crossover_hz[0]),
                   gain_crossovers=int(m.crossovers[0]), closed_loop_stable=bool(m.stable[0]))
    print(json.dumps(out, indent=None if args.compact else 2))
    if not feasible:
        print(f"{PROG} rule: infeasible: a PI cannot give {spec.phase_margin_deg} deg at {spec.crossover_hz} Hz "
              f"{'(nor at a crossover down to %g Hz) ' % MIN_CROSSOVER_HZ if args.plant == 'car' else ''}for this "
              f"plant (needed controller phase {res.controller_phase_deg[0]:.1f} deg at {spec.crossover_hz} Hz, "
              f"outside (-90, {-5 if args.plant == 'car' else 0}))",
              file=sys.stderr)
        return 1
    return 0
