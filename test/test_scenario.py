"""Which car and which tuner, said once (core.scenario): the scenarios' events, graph parameters and node
defaults against reference values, and their ROS parameters files read by the real nodes."""
from pathlib import Path

import pytest
import rclpy
from rclpy.context import Context
from rclpy.parameter import Parameter

from yaw_retuner.core.plant_config import PlantConfig
from yaw_retuner.core.scenario import CAR, NODE_DEFAULTS, PAPER_TWIN, SCENARIOS, params_yaml, tuner_actuator
from yaw_retuner.resources import shipped_model

CONFIG = Path(__file__).resolve().parents[1] / "config"


@pytest.mark.parametrize("duration", [60.0, 30.0, 7.3, 3600.0, 0.1])
def test_the_events_are_the_shares_of_the_drive_exactly(duration):
    t = duration                                   # the formulas the demo used before the scenarios existed
    assert PAPER_TWIN.event_lines(t) == [f"{t / 3:g} mu 0.4", f"{2 * t / 3:g} mass_delta 200"]
    assert CAR.event_lines(t) == [f"{t / 4:g} mu 0.4", f"{t / 2:g} mass_delta 200", f"{3 * t / 4:g} speed 28"]
    assert NODE_DEFAULTS.event_lines(t) == []


def test_a_scenarios_graph_is_its_plant_its_dry_road_gains_and_its_model():
    kp, ti = PlantConfig(model="paper").dry_road_gains()
    g = PAPER_TWIN.graph(plant={"seed": 3}, tuner={"hop": 125})
    assert g == {"plant": {"plant": "paper", "seed": 3}, "controller": {"kp": kp, "ti": ti},
                 "tuner": {"model": str(shipped_model("e2_wavenet.pt")), "experiment": "e2", "hop": 125}}
    assert PAPER_TWIN.graph(tuner=None)["tuner"] is None
    car = CAR.graph()
    assert car["plant"] == {"actuator_lag": 0.02, "sensor_delay": 1, "tyre": "pacejka"}   # the rest: node defaults
    assert car["controller"] == dict(zip(("kp", "ti"), CAR.plant.dry_road_gains()))
    assert NODE_DEFAULTS.plant == PlantConfig(model="car") and NODE_DEFAULTS.graph()["plant"] == {}
    assert set(SCENARIOS) == {"car", "paper"}
    assert tuner_actuator(CAR.plant, "known") == {"actuator_lag": 0.02, "sensor_delay": 1}
    assert tuner_actuator(CAR.plant, "learned") == {} and tuner_actuator(PAPER_TWIN.plant, "known") == {}
    with pytest.raises(ValueError, match="actuator must be one of learned, known, estimated"):
        tuner_actuator(CAR.plant, "guessed")


@pytest.mark.parametrize("name", sorted(SCENARIOS))
def test_the_shipped_params_files_are_the_scenarios(name):
    assert (CONFIG / f"{name}.yaml").read_text() == params_yaml(SCENARIOS[name]), \
        "config/ is out of date: run scripts/write_params.py"


@pytest.mark.parametrize("name", sorted(SCENARIOS))
def test_the_nodes_started_with_a_params_file_run_its_scenario(name, tmp_path):
    from yaw_retuner.nodes.controller import Controller
    from yaw_retuner.nodes.plant import Plant
    from yaw_retuner.nodes.tuner import Tuner
    sc = SCENARIOS[name]
    context = Context()
    rclpy.init(args=["--ros-args", "--params-file", str(CONFIG / f"{name}.yaml")], context=context, domain_id=197,
               signal_handler_options=rclpy.signals.SignalHandlerOptions.NO)
    nodes = []
    try:
        nodes.append(Plant(context=context))
        assert nodes[-1].config == sc.plant
        assert list(nodes[-1].get_parameter("events").value) == sc.event_lines(60.0)
        nodes.append(Controller(context=context, parameter_overrides=[Parameter("state_dir", value="")]))
        assert (nodes[-1].pi.kp, nodes[-1].pi.ti) == (sc.controller()["kp"], sc.controller()["ti"])
        nodes.append(Tuner(context=context, parameter_overrides=[Parameter("state_dir", value="")]))
        assert nodes[-1].predictor.path == str(shipped_model(sc.tuner_model))      # the bare name resolved
        assert nodes[-1].predictor.experiment == sc.experiment
    finally:
        for n in nodes:
            n.destroy_node()
        rclpy.try_shutdown(context=context)


def test_the_tuners_model_is_a_path_or_a_shipped_name(tmp_path):
    from yaw_retuner.nodes.tuner import model_path
    assert model_path("") == str(shipped_model(NODE_DEFAULTS.tuner_model))
    assert model_path("e2_wavenet.pt") == str(shipped_model("e2_wavenet.pt"))
    assert model_path("no_such_model.pt") == "no_such_model.pt"         # left as given: the node names it
    local = tmp_path / "e2_wavenet.pt"
    assert model_path(str(local)) == str(local)                          # a path is never a shipped name
