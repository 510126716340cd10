"""Numerical core: twin, signals, tuning rule, PI, loop analysis, experiments. NumPy only — no rclpy, no torch."""
from .analysis import LoopMargins, closed_loop_poles, loop_margins
from .closed_loop import ClosedLoopRun, run_closed_loop, run_open_loop
from .experiments import E1Spec, generate_e1
from .pi import DEFAULT_STEER_LIMIT_RAD, PIController, pi_frequency_response, pi_update, validate_gains
from .rule import DEFAULT_SPEC, LoopShapingSpec, RuleResult, tune, tune_from_response
from .vehicle import (MASS_DELTA_RANGE, MU_RANGE, NOMINAL, NOMINAL_MASS_DELTA, NOMINAL_MU, Twin, VehicleParams,
                      advance, discrete_matrices, frequency_response, simulate_open_loop, steady_state_gain)

__all__ = [
    "LoopMargins", "closed_loop_poles", "loop_margins", "ClosedLoopRun", "run_closed_loop", "run_open_loop", "E1Spec",
    "generate_e1", "DEFAULT_STEER_LIMIT_RAD",
    "PIController", "pi_frequency_response", "pi_update", "validate_gains", "DEFAULT_SPEC", "LoopShapingSpec",
    "RuleResult", "tune", "tune_from_response", "MASS_DELTA_RANGE", "MU_RANGE", "NOMINAL", "NOMINAL_MASS_DELTA",
    "NOMINAL_MU", "Twin", "VehicleParams", "advance", "discrete_matrices", "frequency_response",
    "simulate_open_loop", "steady_state_gain",
]
