"""The loop against hostile or broken input: every field of a gains message range-checked,
stamps far from the clock refused, a plant that restarts from sample 0 followed, gains kept across restarts."""
import math

import numpy as np

import pytest
import yaml
from rclpy.node import Node
from rclpy.parameter import Parameter
from sensor_msgs.msg import Imu

from yaw_retuner.core.loop_state import GainStore, Timeline, stamp_problem
from yaw_retuner.nodes.common import QOS_COMMAND, QOS_SENSOR, TOPICS, named_vector, read_named
from yaw_retuner.nodes.controller import MAX_SCHEDULED
from yaw_retuner.nodes.graph import Graph, GraphConfig
from yaw_retuner.nodes.plant import Plant
from yaw_retuner.nodes.tuner import GAIN_NAMES

from graph_helpers import hostile_publisher, spin_until

TS_NS = 20_000_000


# -- the pure parts ---------------------------------------------------------------------------------------------
def test_read_named_refuses_fewer_values_than_names_and_says_so():
    msg = named_vector(0, ("kp", "ti"), (0.3, 0.1))
    msg.name = ["kp", "ti", "applied", "apply_at_s"]
    with pytest.raises(ValueError, match=r"4 names \(kp, ti, applied, apply_at_s\) but 2 values"):
        read_named(msg, ("kp", "ti", "applied", "apply_at_s"))


@pytest.mark.parametrize("stamp,now,problem", [(5 * 10**9, 5 * 10**9 + 10**8, False), (10**15, 10**9, True),
                                               (0, 2 * 10**9, True), (10**15, None, False)])
def test_stamp_problem_is_the_distance_to_the_clock(stamp, now, problem):
    assert (stamp_problem(stamp, now, 10**9) is not None) == problem


def test_timeline_tells_a_restart_from_a_stale_sample():
    t = Timeline(restart_ns=10**9)
    assert t.classify(0) == "new"
    t.answered(50 * 10**9)
    assert t.classify(50 * 10**9) == "repeat"
    assert t.classify(49_600_000_000) == "stale"
    assert t.classify(0) == "restart"
    assert t.classify(50 * 10**9 + TS_NS) == "new"


def test_gain_store_round_trip_is_a_ros_parameter_file(tmp_path):
    store = GainStore(tmp_path / "state")
    assert store.load() is None
    store.save(0.31686, 0.11492)
    doc = yaml.safe_load(store.path.read_text())
    assert doc == {"controller": {"ros__parameters": {"kp": 0.31686, "ti": 0.11492}}}
    assert store.load() == (0.31686, 0.11492)
    store.path.write_text("controller: [1, 2")
    with pytest.raises(ValueError, match="not a gains file"):
        store.load()


# -- point 1: one message must not kill the controller ---------------------------------------------------------
@pytest.mark.parametrize("apply_at_s,why", [(1e300, "lies"), (math.inf, "not finite"), (-5.0, "negative"),
                                            (1e6, "lies")])
def test_a_gains_message_with_an_absurd_apply_time_is_refused_and_the_loop_goes_on(apply_at_s, why, capfd):
    cfg = GraphConfig(duration_s=3.0, tuner=None, log_level="warn")
    with Graph(cfg) as g:
        pub = hostile_publisher(g, TOPICS["gains"], type(named_vector(0, (), ())), QOS_COMMAND)
        c = g.nodes["controller"]
        before = c.pi.gains
        pub.publish(named_vector(0, GAIN_NAMES, (0.4, 0.2, 1.0, 0.0, apply_at_s)))
        g.run(wall_timeout_s=60)
        assert c.rejected == 1 and len(c.scheduled) == 0
        assert c.pi.gains == before and [src for *_, src in c.applied] == ["initial"]
        assert len(g.nodes["monitor"].arrays()["steer"]["stamp_ns"]) == 150     # every sample answered
    err = capfd.readouterr().err
    assert "gains from the tuner rejected: apply_at_s" in err and why in err


def test_the_queue_of_scheduled_swaps_is_bounded_and_applied_is_zero_or_one(capfd):
    cfg = GraphConfig(duration_s=1.0, tuner=None, log_level="error")
    with Graph(cfg) as g:
        pub = hostile_publisher(g, TOPICS["gains"], type(named_vector(0, (), ())), QOS_COMMAND)
        c = g.nodes["controller"]
        for i in range(MAX_SCHEDULED + 10):
            pub.publish(named_vector(0, GAIN_NAMES, (0.4, 0.2, 1.0, 0.0, 30.0 + i)))
        pub.publish(named_vector(0, GAIN_NAMES, (0.4, 0.2, 2.0, 0.0, 0.5)))
        short = named_vector(0, GAIN_NAMES[:2], (0.4, 0.2))
        short.name = list(GAIN_NAMES)
        pub.publish(short)
        spin_until(g, lambda: len(c.scheduled) + c.rejected >= MAX_SCHEDULED + 12)
        assert len(c.scheduled) == MAX_SCHEDULED and c.rejected == 12
    err = capfd.readouterr().err
    assert "swaps already wait" in err and "neither 0 nor 1" in err and "5 names" in err


# -- point 2: a sample stamped far ahead must not stop the loop -------------------------------------------------
@pytest.mark.parametrize("mode", ["lockstep", "realtime"])
def test_a_yaw_rate_stamped_far_in_the_future_is_refused_and_never_poisons_the_controller(mode, capfd):
    cfg = GraphConfig(duration_s=2.0 if mode == "lockstep" else 1.0, mode=mode, tuner=None, log_level="error")
    with Graph(cfg) as g:
        pub = hostile_publisher(g, TOPICS["yaw_rate"], Imu, QOS_SENSOR)
        c, plant = g.nodes["controller"], g.nodes["plant"]
        spin_until(g, lambda: c.timeline.last is not None)           # the loop runs, the clock is known
        bad = Imu()
        bad.header.stamp.sec = int(c.timeline.last * 1e-9) + 1_000_000
        for _ in range(3):
            pub.publish(bad)
            g.spin_for(0.01)
        g.run(wall_timeout_s=60)
        steer = g.nodes["monitor"].arrays()["steer"]["stamp_ns"]
        assert steer.max() < bad.header.stamp.sec * 10**9            # never answered
        if mode == "lockstep":
            assert len(steer) == 100 and plant.finished
        else:                                                         # the samples after it were answered
            assert len(steer) >= 0.8 * plant.k and steer.max() >= plant._stamp - 5 * TS_NS
    assert "yaw-rate sample rejected: stamped" in capfd.readouterr().err


# -- point 3 (in one process): a plant that starts again from sample 0 ------------------------------------------
def test_a_restarted_plant_is_followed_by_the_controller_the_reference_and_the_tuner(tmp_path):
    cfg = GraphConfig(duration_s=10.0, log_level="error", tuner={"hop": 250},
                      controller={"state_dir": str(tmp_path)})
    with Graph(cfg) as g:
        old = g.nodes["plant"]
        spin_until(g, lambda: old.k >= 300)
        g.executor.remove_node(old)                                   # the plant dies in the middle of a sample
        old.destroy_node()
        new = Plant(parameter_overrides=[Parameter("duration_s", value=6.0), Parameter("wait_subscribers", value=3),
                                         Parameter("wait_steer_subscribers", value=3)], context=g.context)
        g.nodes["plant"] = new
        g.executor.add_node(new)
        g.run(wall_timeout_s=60)
        assert new.finished and new.k == 300
        c, tuner = g.nodes["controller"], g.nodes["tuner"]
        assert c.timeline.restarts == 1
        assert tuner.core.stream.pairer.restarts == 1
        assert tuner.counts["windows"] >= 1                           # windows of the new drive came out
        assert g.nodes["reference"].next_k >= 300


def _speed(v: float) -> bytes:
    """A measured-speed message as the controller's raw subscription receives it."""
    from geometry_msgs.msg import TwistStamped
    from rclpy.serialization import serialize_message
    m = TwistStamped()
    m.twist.linear.x = v
    return serialize_message(m)


# -- point 5: the lateness warning is about when the gains arrived, not about the next sample's stamp -----------
def test_the_late_gains_warning_fires_only_for_gains_that_came_after_their_apply_time_and_stale_ones_are_refused(
        capfd):
    import rclpy
    from rclpy.context import Context
    from yaw_retuner.nodes.controller import Controller
    context = Context()
    # Log levels are process-wide: an earlier graph of the suite may have set them to "error".
    rclpy.init(args=["--ros-args", "--log-level", "info"], context=context, domain_id=199,
               signal_handler_options=rclpy.signals.SignalHandlerOptions.NO)
    try:
        c = Controller(parameter_overrides=[Parameter("state_dir", value="")], context=context)
        c.get_logger().set_level(rclpy.logging.LoggingSeverity.INFO)
        c._on_speed(_speed(20.0))                             # gains are judged at a measured speed
        c._answer(500_000_000, 0.0, 0.0)                      # the loop is at 0.5 s
        c._on_gains(named_vector(0, GAIN_NAMES, (0.4, 0.2, 1.0, 0.0, 1.0)))     # early: for 1.0 s
        c._answer(1_060_000_000, 0.0, 0.0)                    # samples 1.00-1.04 s lost: applied at 1.06 s
        assert c.applied[-1][0] == 1_060_000_000
        assert "after their apply time" not in capfd.readouterr().err
        c._answer(2_000_000_000, 0.0, 0.0)
        c._on_gains(named_vector(0, GAIN_NAMES, (0.5, 0.2, 1.0, 0.0, 1.5)))     # late: for 1.5 s, at 2.0 s
        c._answer(2_020_000_000, 0.0, 0.0)
        assert c.applied[-1][1] == 0.5
        assert "gains arrived 0.500 s after their apply time" in capfd.readouterr().err
        # an hour-old message (replayed, or held back by an attacker): refused, the gains in force kept
        c._answer(3_600_000_000_000, 0.0, 0.0)
        c._on_gains(named_vector(0, GAIN_NAMES, (0.9, 0.05, 1.0, 0.0, 1.0)))
        c._answer(3_600_020_000_000, 0.0, 0.0)
        assert c.applied[-1][1] == 0.5 and c.pi.gains == (0.5, 0.2) and c.rejected == 1
        err = capfd.readouterr().err
        assert "3599 s before the loop's time" in err and "stale or replayed (max_apply_late_s 5)" in err
        c.destroy_node()
    finally:
        rclpy.try_shutdown(context=context)


# -- point 5: real time across processes: the plant's stamps are its sample grid, whatever its timer does -------
def test_the_real_time_plant_stamps_a_perfect_grid_even_when_its_timer_fires_late():
    import time as _time
    cfg = GraphConfig(duration_s=1.5, mode="realtime", tuner=None, log_level="error")
    with Graph(cfg) as g:
        hog = Node("hog", context=g.context)          # a callback that holds the executor 15 ms, every 0.1 s
        hog.create_timer(0.1, lambda: _time.sleep(0.015))
        g.executor.add_node(hog)
        g.nodes["hog"] = hog
        g.run(wall_timeout_s=30)
        stamps = g.nodes["monitor"].arrays()["yaw_rate"]["stamp_ns"]
    steps = np.diff(stamps)
    assert len(stamps) >= 60 and g.nodes["plant"].resyncs == 0
    assert np.all(steps == TS_NS), np.unique(steps)


# -- a state file that is not a regular file: refused at start, and a keep that fails never ends the loop -------
@pytest.mark.parametrize("kind", ["directory", "symlink", "fifo"])
def test_a_state_file_that_is_not_a_regular_file_is_refused_at_start_and_the_loop_goes_on(tmp_path, capfd, kind):
    import os
    import rclpy
    from rclpy.context import Context
    from yaw_retuner.nodes.controller import Controller
    state = tmp_path / "state"
    state.mkdir()
    path = state / "controller.yaml"
    (tmp_path / "elsewhere").mkdir()
    target = GainStore(tmp_path / "elsewhere").save(0.9, 0.05)   # a valid gains file of a controller, far from R
    before = target.read_text()
    {"directory": lambda: path.mkdir(), "symlink": lambda: path.symlink_to(target),
     "fifo": lambda: os.mkfifo(path)}[kind]()
    context = Context()
    rclpy.init(args=["--ros-args", "--log-level", "info"], context=context, domain_id=198,
               signal_handler_options=rclpy.signals.SignalHandlerOptions.NO)
    try:
        c = Controller(parameter_overrides=[Parameter("state_dir", value=str(state))], context=context)
        err = capfd.readouterr().err
        names = {"directory": "directory", "symlink": "symbolic link", "fifo": "FIFO"}
        assert f"controller.yaml is a {names[kind]}, not a regular file: the gains are not restored" in err
        assert c.pi.gains != (0.9, 0.05) and c.applied[0][3] == "initial"
        c._answer(20_000_000, 0.0, 0.0)
        c.set_parameters([Parameter("kp", value=0.4)])          # a swap: it would keep the gains
        c._answer(40_000_000, 0.0, 0.0)
        assert c.pi.gains[0] == 0.4
        # a regular file at start, replaced by a directory while running: the keep fails, is logged, the loop goes on
        c.destroy_node()
        other = tmp_path / "other"
        other.mkdir()
        c = Controller(parameter_overrides=[Parameter("state_dir", value=str(other))], context=context)
        c._answer(20_000_000, 0.0, 0.0)
        (other / "controller.yaml").mkdir()
        c.set_parameters([Parameter("kp", value=0.45)])
        c._answer(40_000_000, 0.0, 0.0)
        c._answer(60_000_000, 0.0, 0.0)
        assert c.pi.gains[0] == 0.45
        assert "cannot keep the gains in" in capfd.readouterr().err
        c.destroy_node()
    finally:
        rclpy.try_shutdown(context=context)
    assert target.read_text() == before                          # nothing written through the link
    assert {"directory": path.is_dir, "symlink": path.is_symlink, "fifo": path.is_fifo}[kind]()


# -- restored gains pass the envelope as any others -----------------------------------------------------------
def test_restored_gains_outside_the_envelope_or_not_numbers_are_not_used(tmp_path, capfd):
    import rclpy
    from rclpy.context import Context
    from yaw_retuner.nodes.controller import Controller
    context = Context()
    rclpy.init(args=["--ros-args", "--log-level", "info"], context=context, domain_id=197,
               signal_handler_options=rclpy.signals.SignalHandlerOptions.NO)
    try:
        fresh = Controller(parameter_overrides=[Parameter("state_dir", value="")], context=context)
        start = fresh.pi.gains                                    # the kp and ti parameters: R on a dry road
        fresh.destroy_node()
        store = GainStore(tmp_path)
        store.save(9.9, 0.001)                                   # in the parameters' ranges, far outside R's image
        c = Controller(parameter_overrides=[Parameter("state_dir", value=str(tmp_path))], context=context)
        err = capfd.readouterr().err
        assert c.pi.gains == start and c.applied[0][3] == "initial"
        assert f"kept gains in {store.path} not used (kp = 9.9, Ti = 0.001 s): kp = 9.9 outside" in err
        assert "what the rule gives the family at any speed" in err
        c.destroy_node()
        store.path.write_text("controller:\n  ros__parameters:\n    kp: true\n    ti: 0.3\n")
        c = Controller(parameter_overrides=[Parameter("state_dir", value=str(tmp_path))], context=context)
        assert c.pi.gains == start and "kp is True, not a number" in capfd.readouterr().err
        c.destroy_node()
        store.save(start[0] * 1.1, start[1])                      # inside: restored
        c = Controller(parameter_overrides=[Parameter("state_dir", value=str(tmp_path))], context=context)
        assert c.pi.gains == (start[0] * 1.1, start[1]) and c.applied[0][3] == "restored"
        c.destroy_node()
    finally:
        rclpy.try_shutdown(context=context)


# -- gains judged as a pair, at a measured speed ----------------------------------------------------------------
def test_a_dangerous_pair_is_refused_and_without_a_measured_speed_the_gains_are_held(capfd):
    import rclpy
    from rclpy.context import Context
    from yaw_retuner.core.car import Plants
    from yaw_retuner.core.rule import tune_plants
    from yaw_retuner.nodes.controller import Controller
    context = Context()
    rclpy.init(args=["--ros-args", "--log-level", "info"], context=context, domain_id=196,
               signal_handler_options=rclpy.signals.SignalHandlerOptions.NO)
    try:
        c = Controller(parameter_overrides=[Parameter("state_dir", value="")], context=context)
        start = c.pi.gains
        c._on_speed(_speed(20.0))
        c._answer(1_000_000_000, 0.0, 0.0)
        for k in range(2):                                       # the attack: two messages, 60 ms ahead
            c._on_gains(named_vector(0, GAIN_NAMES, (1.043, 0.0501, 1.0, 0.0, 1.06 + 0.02 * k)))
        c._on_speed(_speed(math.nan))                            # and with the speed jammed
        c._on_gains(named_vector(0, GAIN_NAMES, (1.122, 0.02406, 1.0, 0.0, 1.1)))
        good = tune_plants(Plants.make(0.6, 100.0, 20.0, 0.01, 1))
        c._on_gains(named_vector(0, GAIN_NAMES, (float(good.kp[0]), float(good.ti[0]), 1.0, 0.0, 1.1)))
        for k in range(1, 10):
            c._answer(1_000_000_000 + k * 20_000_000, 0.0, 0.0)
        assert c.pi.gains == start and c.rejected == 4
        err = capfd.readouterr().err
        assert err.count("the best phase margin they give a plant of the family is") == 2
        assert err.count("no measured speed to judge the gains at: the gains in force are held") == 2
        c._on_speed(_speed(20.0))                                 # measured again: R's pair is taken
        c._on_gains(named_vector(0, GAIN_NAMES, (float(good.kp[0]), float(good.ti[0]), 1.0, 0.0, 1.3)))
        for k in range(10, 20):
            c._answer(1_000_000_000 + k * 20_000_000, 0.0, 0.0)
        want = (min(float(good.kp[0]), 4 * start[0]), min(float(good.ti[0]), 4 * start[1]))   # 4x per 5 s at most
        assert c.pi.gains == pytest.approx(want)
        c.destroy_node()
    finally:
        rclpy.try_shutdown(context=context)
