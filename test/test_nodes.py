"""The nodes with real rclpy (no mocks): lock-step equals the batch simulation, parameters and gains are
validated, the tuner refuses bad models and bad windows, real-time mode runs at 50 Hz."""
import math
import time
from pathlib import Path

import numpy as np
import pytest
import rclpy
from rclpy.context import Context
from rclpy.parameter import Parameter
from rclpy.parameter_client import AsyncParameterClient
from sensor_msgs.msg import Imu, JointState

from yaw_retuner.core import run_closed_loop, tune
from yaw_retuner.core.car import Cars, Plants
from yaw_retuner.core.driver import Driver, DriverProfile, nominal_yaw_gain
from yaw_retuner.core.e2 import DEFAULT_NOISE_STD
from yaw_retuner.core.plant_config import sensor_noise_rng
from yaw_retuner.core.signals import prbs_windows
from yaw_retuner.nodes.common import QOS_COMMAND, QOS_SENSOR, TOPICS, named_vector, ns_to_time
from yaw_retuner.core.scenario import PAPER_TWIN
from yaw_retuner.nodes.graph import Graph, GraphConfig
from yaw_retuner.nodes.runner import StartupError
from yaw_retuner.nodes.tuner import Tuner

MODELS = Path(__file__).resolve().parents[1] / "models"
E2_MODEL = str(MODELS / "e2_wavenet.pt")
E2 = Parameter("experiment", value="e2")
TS_NS = 20_000_000


def _spin_until(graph, cond, wall_s=10.0):
    t0 = time.perf_counter()
    while not cond():
        graph.executor.spin_once(timeout_sec=0.01)
        assert time.perf_counter() - t0 < wall_s, "timed out"


@pytest.mark.parametrize("dither_deg, offset", [(0.0, 0), (0.5, 123)])
def test_lockstep_graph_reproduces_the_batch_closed_loop_sample_for_sample(dither_deg, offset):
    n, plant_seed, ref_seed = 500, 3, 5
    cfg = GraphConfig(duration_s=n * 0.02, reference={"seed": ref_seed, "max_lateral_accel": 0.0},
                      **PAPER_TWIN.graph(plant={"seed": plant_seed}, tuner=None,
                                         controller={"dither_deg": dither_deg, "dither_offset": offset}))
    with Graph(cfg) as g:
        g.run(wall_timeout_s=60)
        a = g.nodes["monitor"].arrays()
    np.testing.assert_array_equal(a["yaw_rate"]["stamp_ns"], np.arange(n) * TS_NS)
    np.testing.assert_array_equal(a["steer"]["stamp_ns"], np.arange(n) * TS_NS)
    # The request is the nominal gain times the driver profile of that seed.
    ref = nominal_yaw_gain() * Driver(DriverProfile("random"), 0.02, np.random.default_rng(ref_seed)).run(n)
    # The reference runs ahead of the loop (lookahead): compare the samples the loop used.
    np.testing.assert_array_equal(a["reference"]["stamp_ns"][:n], np.arange(n) * TS_NS)
    np.testing.assert_allclose(a["reference"]["reference"][:n], ref, rtol=0, atol=1e-15)
    nominal = tune(1.0, 0.0)
    noise = DEFAULT_NOISE_STD * sensor_noise_rng(plant_seed).standard_normal(n)
    dither = prbs_windows([offset], n, math.radians(dither_deg)) if dither_deg else None
    run = run_closed_loop(Cars(Plants.make(1.0, 0.0, model="paper")), ref[None], nominal.kp, nominal.ti, 0.02,
                          noise=noise[None], dither=dither)
    np.testing.assert_allclose(a["yaw_rate"]["yaw_rate"], run.y[0], rtol=0, atol=1e-14)
    np.testing.assert_allclose(a["steer"]["steer"], run.u[0], rtol=0, atol=1e-14)


def test_lockstep_graph_on_the_car_reproduces_the_batch_closed_loop_and_drives_plausibly():
    from yaw_retuner.core.closed_loop import run_closed_loop
    from yaw_retuner.core.driver import plausible_request, plausible_steer_rms
    n, plant_seed, ref_seed, mu, vx = 400, 4, 6, 0.8, 28.0
    car = {"plant": "car", "mu": mu, "speed": vx, "actuator_lag": 0.02, "sensor_delay": 1, "tyre": "pacejka"}
    cfg = GraphConfig(duration_s=n * 0.02, tuner=None, plant={"seed": plant_seed, **car},
                      reference={"seed": ref_seed, "amplitude_deg": 3.0, "max_lateral_accel": 0.4})
    with Graph(cfg) as g:
        speeds = []
        helper = rclpy.create_node("speed_listener", context=g.context)
        from geometry_msgs.msg import TwistStamped
        helper.create_subscription(TwistStamped, TOPICS["speed"], lambda m: speeds.append(m.twist.linear.x),
                                   QOS_SENSOR)
        g.executor.add_node(helper)
        _spin_until(g, lambda: g.nodes["plant"].pub_speed.get_subscription_count() > 0)
        g.run(wall_timeout_s=60)
        a = g.nodes["monitor"].arrays()
        g.executor.remove_node(helper)
        helper.destroy_node()
    assert speeds and set(speeds) == {vx}
    th = a["theta"]
    assert (th["mu"][0], th["speed"][0], th["actuator_lag"][0], th["sensor_delay"][0], th["tyre"][0],
            th["model"][0]) == (mu, vx, 0.02, 1.0, 1.0, 1.0)
    steer = Driver(DriverProfile("random", amplitude_rad=math.radians(3.0)), 0.02,
                   np.random.default_rng(ref_seed)).run(n)
    scale = min(1.0, plausible_steer_rms(mu, vx, 0.4) / math.radians(3.0))
    ref = plausible_request(nominal_yaw_gain(speed=np.array([vx]))[0] * steer * scale, mu, vx, 0.4)
    np.testing.assert_allclose(a["reference"]["reference"][:n], ref, rtol=0, atol=1e-15)
    plants = Plants.make(mu, 0.0, vx, 0.02, 1, "pacejka")
    noise = DEFAULT_NOISE_STD * sensor_noise_rng(plant_seed).standard_normal(n)
    c = g.nodes["controller"]
    kp0, ti0 = c.applied[0][1:3]                                     # the controller's initial gains
    run = run_closed_loop(Cars(plants), ref[None], kp0, ti0, 0.02, noise=noise[None])
    np.testing.assert_allclose(a["yaw_rate"]["yaw_rate"], run.y[0], rtol=0, atol=1e-14)
    np.testing.assert_allclose(a["steer"]["steer"], run.u[0], rtol=0, atol=1e-14)
    assert np.max(np.abs(run.yaw_rate)) * vx <= 0.5 * mu * 9.81


def test_plant_events_take_effect_at_their_sample_and_are_published():
    cfg = GraphConfig(duration_s=3.0, tuner=None, plant={"events": ["2 mass_delta 150", "1 mu 0.5"]})
    with Graph(cfg) as g:
        g.run(wall_timeout_s=60)
        th = g.nodes["monitor"].arrays()["theta"]
        assert (g.nodes["plant"].plant.mu[0], g.nodes["plant"].plant.mass_delta[0]) == (0.5, 150.0)
        assert g.nodes["plant"].get_parameter("mu").value == 0.5
    np.testing.assert_array_equal(th["stamp_ns"], [0, 50 * TS_NS, 100 * TS_NS])
    np.testing.assert_array_equal(th["mu"], [1.0, 0.5, 0.5])
    np.testing.assert_array_equal(th["mass_delta"], [0.0, 0.0, 150.0])


def _set(graph, client_node, target, params):
    client = AsyncParameterClient(client_node, target)
    assert client.wait_for_services(timeout_sec=10.0) or True
    _spin_until(graph, lambda: client.services_are_ready())
    fut = client.set_parameters(params)
    _spin_until(graph, fut.done)
    return fut.result().results


def test_a_steer_before_the_first_sample_is_ignored():
    # The plant waits for its subscribers before sample 0; a steer arriving meanwhile (e.g. from another
    # graph on the same ROS domain) must neither advance the twin nor crash the callback.
    with Graph(GraphConfig(duration_s=10.0, tuner=None, monitor=False, plant={"wait_subscribers": 50})) as g:
        helper = rclpy.create_node("early_steer", context=g.context)
        g.executor.add_node(helper)
        pub = helper.create_publisher(JointState, TOPICS["steer"], QOS_COMMAND)
        try:
            plant = g.nodes["plant"]
            for stamp in (0, 20_000_000):
                pub.publish(named_vector(stamp, ["steer"], [0.01]))
            deadline = time.monotonic() + 2.0
            while time.monotonic() < deadline:
                g.executor.spin_once(timeout_sec=0.05)
            assert plant._last_u == 0.01                                  # received,
            assert plant.k == 0 and plant._y_meas is None                  # but no step and no sample
        finally:
            g.executor.remove_node(helper)
            helper.destroy_node()


def test_parameters_are_validated_through_the_parameter_service():
    with Graph(GraphConfig(duration_s=1e6, monitor=False, **PAPER_TWIN.graph(tuner=None))) as g:
        helper = rclpy.create_node("param_helper", context=g.context)
        g.executor.add_node(helper)
        try:
            r = _set(g, helper, "/plant", [Parameter("mu", value=10.0)])[0]
            assert not r.successful and "out of range" in r.reason
            r = _set(g, helper, "/plant", [Parameter("speed", value=2.0)])[0]
            assert not r.successful and "out of range" in r.reason
            r = _set(g, helper, "/plant", [Parameter("sensor_delay", value=1)])[0]
            assert not r.successful and "plant:=car" in r.reason
            r = _set(g, helper, "/plant", [Parameter("mode", value="realtime")])[0]
            assert not r.successful and "read-only" in r.reason
            r = _set(g, helper, "/controller", [Parameter("kp", value=-1.0)])[0]
            assert not r.successful
            r = _set(g, helper, "/controller", [Parameter("ti", value=50.0)])[0]
            assert not r.successful
            c = g.nodes["controller"]
            before = c.pi.gains
            r = _set(g, helper, "/controller", [Parameter("kp", value=0.3)])[0]
            assert r.successful
            k = g.nodes["plant"].k
            _spin_until(g, lambda: g.nodes["plant"].k > k + 2)
            assert c.pi.gains == (0.3, before[1])
            assert c.applied[-1][1:] == (0.3, before[1], "parameter")
            r = _set(g, helper, "/plant", [Parameter("mu", value=0.6)])[0]
            assert r.successful
            k = g.nodes["plant"].k
            _spin_until(g, lambda: g.nodes["plant"].k > k + 2)
            assert g.nodes["plant"].plant.mu[0] == 0.6
        finally:
            g.executor.remove_node(helper)
            helper.destroy_node()


def _gains(apply_at_s, kp=0.3, ti=0.12, applied=1.0, names=("kp", "ti", "applied", "window_start_s", "apply_at_s")):
    values = dict(kp=kp, ti=ti, applied=applied, window_start_s=0.0, apply_at_s=apply_at_s)
    return named_vector(0, names, [values[n] for n in names])


def test_controller_rejects_invalid_gains_and_applies_a_valid_one_at_its_sample():
    with Graph(GraphConfig(duration_s=3.0, tuner=None)) as g:
        inj = rclpy.create_node("injector", context=g.context)
        pub = inj.create_publisher(JointState, TOPICS["gains"], QOS_COMMAND)
        g.executor.add_node(inj)
        try:
            _spin_until(g, lambda: pub.get_subscription_count() >= 2)   # controller and monitor
            initial = g.nodes["controller"].pi.gains
            for bad in (_gains(1.0, kp=-1.0), _gains(1.0, kp=math.nan), _gains(1.0, ti=1e6),
                        _gains(1.0, ti=math.inf), _gains(math.nan), _gains(1.0, names=("kp", "ti"))):
                pub.publish(bad)
            pub.publish(_gains(1.0, applied=0.0))                          # log-only: ignored, not an error
            _spin_until(g, lambda: g.nodes["controller"]._speed is not None)  # gains are judged at a speed
            pub.publish(_gains(2.0, kp=0.31, ti=0.125))
            g.run(wall_timeout_s=60)
            c = g.nodes["controller"]
            assert c.rejected == 6
            assert c.applied == [(0, *initial, "initial"), (100 * TS_NS, 0.31, 0.125, "tuner")]
            assert c.get_parameter("kp").value == 0.31 and c.get_parameter("ti").value == 0.125
            ga = g.nodes["monitor"].arrays()["gains_applied"]
            # Latched (depth 1): a late-matching listener may see only the newest value.
            assert list(ga["kp"])[-1] == 0.31 and set(ga["kp"]) <= {initial[0], 0.31}
        finally:
            g.executor.remove_node(inj)
            inj.destroy_node()


def test_realtime_mode_runs_at_50_hz():
    with Graph(GraphConfig(duration_s=1.0, mode="realtime", tuner=None)) as g:
        t0 = time.perf_counter()
        g.run(wall_timeout_s=20)
        wall = time.perf_counter() - t0
        a = g.nodes["monitor"].arrays()
    assert 0.9 < wall < 3.0
    steps = np.diff(a["yaw_rate"]["stamp_ns"]) * 1e-9
    assert len(steps) >= 40 and 0.015 < np.median(steps) < 0.03
    assert len(a["steer"]["stamp_ns"]) >= 40                      # the controller answered


# -- tuner ---------------------------------------------------------------------------------------------------

@pytest.fixture
def context():
    ctx = Context()
    rclpy.init(context=ctx, signal_handler_options=rclpy.signals.SignalHandlerOptions.NO)
    yield ctx
    rclpy.try_shutdown(context=ctx)


@pytest.mark.parametrize("model, extra, message", [
    ("/nonexistent/model.pt", {}, "not"),
    ("CORRUPT", {}, "model"),
    (str(MODELS / "e1_wavenet.pt"), {}, "experiment e1, expected e3"),
    (E2_MODEL, {}, "experiment e2, expected e3"),              # the default experiment is the real car's
    (E2_MODEL, {"experiment": "e2", "window": 200}, "windows of 250 samples, expected 200"),
])
def test_tuner_refuses_a_bad_model_before_spinning(context, tmp_path, model, extra, message):
    if model == "CORRUPT":
        model = str(tmp_path / "corrupt.pt")
        Path(model).write_bytes(b"PK\x03\x04 not a model")
    params = [Parameter("model", value=model)] + [Parameter(k, value=v) for k, v in extra.items()]
    with pytest.raises(StartupError, match=message):
        Tuner(parameter_overrides=params, context=context)


def _feed(tuner, context, samples):
    """Publish (stamp_ns, u, y) samples to the tuner and spin until it has seen them all."""
    from rclpy.executors import SingleThreadedExecutor
    inj = rclpy.create_node("feeder", context=context)
    pu = inj.create_publisher(JointState, TOPICS["steer"], QOS_COMMAND)
    py = inj.create_publisher(Imu, TOPICS["yaw_rate"], QOS_SENSOR)
    got = []
    inj.create_subscription(JointState, TOPICS["gains"], got.append, QOS_COMMAND)
    ex = SingleThreadedExecutor(context=context)
    ex.add_node(tuner)
    ex.add_node(inj)
    t0 = time.perf_counter()
    while (pu.get_subscription_count() < 1 or py.get_subscription_count() < 1
           or inj.count_publishers(TOPICS["gains"]) < 1):
        ex.spin_once(timeout_sec=0.01)
        assert time.perf_counter() - t0 < 10
    for s, u, y in samples:
        m = Imu()
        ns_to_time(s, m.header.stamp)
        m.angular_velocity.z = y
        py.publish(m)
        pu.publish(named_vector(s, ("steer",), (u,)))
        for _ in range(4):
            ex.spin_once(timeout_sec=0.001)
    t0 = time.perf_counter()
    while time.perf_counter() - t0 < 1.0:
        ex.spin_once(timeout_sec=0.01)
    ex.shutdown()
    inj.destroy_node()
    return got


def _closed_loop_window(n=250, seed=1):
    data = __import__("yaw_retuner.core.e2", fromlist=["generate_e2"]).generate_e2(1, seed)
    return data["u"][0], data["y"][0], data


def test_tuner_estimates_a_clean_window_and_rejects_nan_and_gaps(context):
    u, y, data = _closed_loop_window()
    tuner = Tuner(parameter_overrides=[Parameter("model", value=E2_MODEL), E2, Parameter("hop", value=250),
                                       Parameter("refined_gains", value=False)], context=context)
    y_nan = y.copy()
    y_nan[100] = np.nan
    stamps = np.arange(750) * TS_NS
    stamps_gap = stamps.copy()
    stamps_gap[600:] += TS_NS                              # one sample lost in the third window
    samples = list(zip(stamps[:250], u, y)) + list(zip(stamps[250:500], u, y_nan)) + \
        list(zip(stamps_gap[500:], u, y))
    got = _feed(tuner, context, samples)
    try:
        assert tuner.counts == {"windows": 3, "rejected": 2, "published": 1, "applied": 1, "reverted": 0,
                                "warm": 0}
        assert len(got) == 1
        g = dict(zip(got[0].name, got[0].position))
        assert got[0].header.stamp.sec * 10**9 + got[0].header.stamp.nanosec == 249 * TS_NS
        assert g["window_start_s"] == 0.0 and g["apply_at_s"] == pytest.approx((249 + 5) * 0.02)
        kp, ti = tuner.predictor.predict(u, y)
        assert (g["kp"], g["ti"]) == (float(kp[0]), float(ti[0]))   # what the model says, unchanged
        assert abs(g["kp"] / data["kp"][0] - 1) < 0.1
    finally:
        tuner.destroy_node()


def test_tuner_window_checks_change_at_run_time(context):
    u, y, _ = _closed_loop_window(seed=2)                    # steer rms frequency 1.27 Hz
    tuner = Tuner(parameter_overrides=[Parameter("model", value=E2_MODEL), E2], context=context)
    try:
        assert tuner.core.checks.min_steer_frequency_hz == 0.5
        res = tuner.set_parameters([Parameter("min_steer_frequency_hz", value=2.0)])
        assert res[0].successful and tuner.core.checks.min_steer_frequency_hz == 2.0
        assert not tuner.set_parameters([Parameter("min_steer_frequency_hz", value=-1.0)])[0].successful
        got = _feed(tuner, context, list(zip(np.arange(250) * TS_NS, u, y)))
        assert got == [] and tuner.counts["rejected"] == 1
        tuner.set_parameters([Parameter("min_steer_rms_deg", value=0.2),
                              Parameter("min_steer_frequency_hz", value=0.5)])
        assert tuner.core.checks.min_steer_rms_rad == pytest.approx(np.radians(0.2))
    finally:
        tuner.destroy_node()


def test_tuner_log_only_publishes_without_applying(context):
    u, y, _ = _closed_loop_window(seed=2)
    tuner = Tuner(parameter_overrides=[Parameter("model", value=E2_MODEL), E2,
                                       Parameter("apply_mode", value="log_only")], context=context)
    got = _feed(tuner, context, list(zip(np.arange(250) * TS_NS, u, y)))
    try:
        assert len(got) == 1 and dict(zip(got[0].name, got[0].position))["applied"] == 0.0
        assert tuner.counts["applied"] == 0
    finally:
        tuner.destroy_node()


def test_a_noise_free_plant_starts_and_measures_the_clean_yaw_rate():
    with Graph(GraphConfig(duration_s=1.0, **PAPER_TWIN.graph(plant={"noise_std": 0.0}, tuner=None))) as g:
        g.run(wall_timeout_s=60)
        assert g.nodes["plant"].noise_std == 0.0 and not g.nodes["plant"].has_parameter("noise_snr_db")
        a = g.nodes["monitor"].arrays()
    n = len(a["yaw_rate"]["yaw_rate"])
    nominal = tune(1.0, 0.0)
    run = run_closed_loop(Cars(Plants.make(1.0, 0.0, model="paper")), a["reference"]["reference"][None, :n],
                          nominal.kp, nominal.ti, 0.02)
    np.testing.assert_allclose(a["yaw_rate"]["yaw_rate"], run.y_clean[0], rtol=0, atol=1e-15)
