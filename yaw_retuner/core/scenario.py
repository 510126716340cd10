"""Which car and which tuner: the one place that says it.

A `Scenario` is a plant (`PlantConfig`), the controller's start (R of that plant on a dry, unloaded road), the
tuner's shipped model and the experiment it was trained on, and the events of a drive as shares of its
duration. Three are defined:

- `NODE_DEFAULTS`: what `ros2 run` starts with no arguments (the car of the real-car family at its nominal
  values, no lag, no latency, linear tyres; the E3 WaveNet; no events);
- `CAR`: the demo's car (20 ms of actuator lag, one sample of latency, Pacejka tyres; μ 1.0 → 0.4 at a quarter
  of the drive, ΔM 0 → 200 kg at half, 28 m/s at three quarters);
- `PAPER_TWIN`: the paper's Euler twin and the E2 WaveNet (μ 1.0 → 0.4 at a third, ΔM → 200 kg at two thirds).

The demo, the graph, the benchmarks and the nodes' defaults read them, and `params_yaml` writes each as a ROS
parameters file (`config/*.yaml`, for `--params-file`).
"""
from __future__ import annotations

from dataclasses import dataclass, field, replace
from fractions import Fraction

from ..resources import shipped_model
from .plant_config import PlantConfig

__all__ = ["Scenario", "NODE_DEFAULTS", "CAR", "PAPER_TWIN", "SCENARIOS", "ACTUATOR_SETTINGS", "controller_start",
           "tuner_actuator", "params_yaml"]

ACTUATOR_SETTINGS = ("learned", "known", "estimated")
_DEFAULT = object()


def controller_start(plant: PlantConfig) -> dict:
    """The controller's start on `plant`: R of it on a dry, unloaded road."""
    kp, ti = plant.dry_road_gains()
    return {"kp": kp, "ti": ti}


def tuner_actuator(plant: PlantConfig, actuator: str) -> dict:
    """The tuner's parameters for the car's actuator: learned (the tuner's defaults), told its lag and latency
    (known), or estimated on each window without learning."""
    if actuator not in ACTUATOR_SETTINGS:
        raise ValueError(f"actuator must be one of {', '.join(ACTUATOR_SETTINGS)}, got {actuator!r}")
    if plant.model != "car" or actuator == "learned":
        return {}
    if actuator == "estimated":
        return {"learn_actuator": False}
    return {"actuator_lag": float(plant.actuator_lag), "sensor_delay": int(plant.sensor_delay)}


@dataclass(frozen=True)
class Scenario:
    name: str
    plant: PlantConfig
    tuner_model: str                 # a shipped model file (models/)
    experiment: str                  # the experiment that model was trained on
    # (share of the duration as "k/n", parameter, value): exact shares, so that 60 s gives "20 mu 0.4"
    events: tuple[tuple[str, str, float], ...] = field(default_factory=tuple)

    def event_lines(self, duration_s: float) -> list[str]:
        """The drive's events for a drive of `duration_s`, as the plant node's `events` parameter takes them."""
        return [f"{float(Fraction(share) * Fraction(duration_s)):g} {name} {value:g}"
                for share, name, value in self.events]

    def controller(self) -> dict:
        return controller_start(self.plant)

    def plant_parameters(self) -> dict:
        """The plant node's parameters where they differ from its defaults (NODE_DEFAULTS)."""
        base = NODE_DEFAULTS.plant.node_parameters()
        return {k: v for k, v in self.plant.node_parameters().items() if base.get(k, _DEFAULT) != v}

    def tuner_parameters(self) -> dict:
        """The tuner node's model (resolved to its shipped file) and experiment."""
        return {"model": str(shipped_model(self.tuner_model)), "experiment": self.experiment}

    def graph(self, plant: dict | None = None, controller: dict | None = None, tuner=_DEFAULT) -> dict:
        """GraphConfig's plant, controller and tuner parameters of this scenario, with overrides (`tuner` None:
        no tuner in the graph): `GraphConfig(**PAPER_TWIN.graph(...))`."""
        return {"plant": {**self.plant_parameters(), **(plant or {})},
                "controller": {**self.controller(), **(controller or {})},
                "tuner": None if tuner is None else {**self.tuner_parameters(),
                                                     **({} if tuner is _DEFAULT else tuner)}}

    def with_plant(self, **changed) -> "Scenario":
        return replace(self, plant=replace(self.plant, **changed))


NODE_DEFAULTS = Scenario("node", PlantConfig(model="car"), "e3_wavenet.pt", "e3")
CAR = Scenario("car", PlantConfig(model="car", tyre="pacejka", actuator_lag=0.02, sensor_delay=1), "e3_wavenet.pt",
               "e3", (("1/4", "mu", 0.4), ("1/2", "mass_delta", 200.0), ("3/4", "speed", 28.0)))
PAPER_TWIN = Scenario("paper", PlantConfig(model="paper"), "e2_wavenet.pt", "e2",
                      (("1/3", "mu", 0.4), ("2/3", "mass_delta", 200.0)))
SCENARIOS = {s.name: s for s in (CAR, PAPER_TWIN)}     # the demo's --scenario


def params_yaml(scenario: Scenario, duration_s: float = 60.0) -> str:
    """The scenario as a ROS 2 parameters file for the plant, controller and tuner nodes (`--params-file`),
    its events for a drive of `duration_s`. The tuner's model is the shipped file's name, which the node
    resolves among the shipped models."""
    def value(v) -> str:
        if isinstance(v, bool):
            return "true" if v else "false"
        if isinstance(v, str):
            return f"'{v}'"
        if isinstance(v, list):
            return "[" + ", ".join(value(x) for x in v) + "]"
        return repr(float(v)) if isinstance(v, float) else str(v)

    nodes = {"plant": {**scenario.plant_parameters(), **({"events": scenario.event_lines(duration_s)}
                                                         if scenario.events else {})},
             "controller": scenario.controller(),
             "tuner": {"model": scenario.tuner_model, "experiment": scenario.experiment}}
    lines = [f"# The {scenario.name} scenario (yaw_retuner.core.scenario), written by scripts/write_params.py;",
             f"# events for a drive of {duration_s:g} s. Use: ros2 run yaw_retuner <node> --ros-args --params-file "
             "THIS_FILE"]
    for node, params in nodes.items():
        lines += [f"{node}:", "  ros__parameters:"]
        lines += [f"    {k}: {value(v)}" for k, v in params.items()]
    return "\n".join(lines) + "\n"
