"""The controller's own check on tuner gains: the envelope of what rule R gives the family at the measured speed,
and the limit on one swap's step. The hostile message (kp = 10, Ti = 0.001, applied) is refused with its reason."""
import json
import math

import numpy as np
import pytest
from geometry_msgs.msg import TwistStamped

from yaw_retuner.core.car import ACTUATOR_LAG_RANGE, SENSOR_DELAYS, Plants
from yaw_retuner.core.envelope import ENVELOPE_FILE, GainEnvelope, compute_envelope, limit_step
from yaw_retuner.core.rule import tune_plants
from yaw_retuner.core.vehicle import MASS_DELTA_RANGE, MU_RANGE
from yaw_retuner.nodes.common import QOS_COMMAND, QOS_SENSOR, TOPICS, named_vector
from yaw_retuner.nodes.graph import Graph, GraphConfig
from yaw_retuner.nodes.tuner import GAIN_NAMES
from yaw_retuner.resources import shipped_model

from graph_helpers import hostile_publisher, spin_until

SHIPPED = GainEnvelope.load(shipped_model(ENVELOPE_FILE))


def test_the_shipped_envelope_is_what_the_rule_gives_now():
    fresh = compute_envelope(speeds=(10.0, 20.0, 35.0))
    for i, v in enumerate(fresh.speed):
        j = int(np.flatnonzero(SHIPPED.speed == v)[0])
        for k in ("kp_lo", "kp_hi", "ti_lo", "ti_hi"):
            assert getattr(SHIPPED, k)[j] == pytest.approx(getattr(fresh, k)[i], rel=1e-9), (v, k)


def test_random_plants_of_the_family_get_gains_inside_the_envelope():
    rng = np.random.default_rng(3)
    m = 300
    speed = rng.uniform(10.0, 35.0, m)
    for model in ("paper", "car"):
        p = Plants.make(rng.uniform(*MU_RANGE, m), rng.uniform(*MASS_DELTA_RANGE, m), speed,
                        rng.uniform(*ACTUATOR_LAG_RANGE, m) if model == "car" else 0.0,
                        rng.choice(SENSOR_DELAYS, m) if model == "car" else 0, model=model)
        g = tune_plants(p)
        refused = [i for i in range(m) if SHIPPED.problem(g.kp[i], g.ti[i], speed[i], 0.05) is not None]
        assert refused == [], (model, refused[:5])


def test_bounds_take_the_wider_of_the_bracketing_speeds_and_the_margin():
    env = GainEnvelope(np.array([10.0, 20.0]), np.array([0.2, 0.3]), np.array([0.5, 0.4]),
                       np.array([0.05, 0.1]), np.array([0.2, 0.3]))
    assert env.bounds(20.0, 0.0) == (0.3, 0.4, 0.1, 0.3)
    assert env.bounds(15.0, 0.0) == (0.2, 0.5, 0.05, 0.3)
    assert env.bounds(40.0, 0.0) == (0.3, 0.4, 0.1, 0.3)              # beyond the table: its last row
    assert env.bounds(None, 1.0) == (0.1, 1.0, 0.025, 0.6)             # no speed yet: all rows, margin x2
    assert env.problem(0.35, 0.2, 20.0, 0.0) is None
    assert "kp = 10 outside" in env.problem(10.0, 0.2, 20.0, 0.25)
    assert "Ti = 0.001 s outside" in env.problem(0.35, 0.001, 20.0, 0.25)


def test_a_broken_envelope_file_is_refused_with_its_name(tmp_path):
    bad = tmp_path / "env.json"
    bad.write_text("{")
    with pytest.raises(ValueError, match="env.json"):
        GainEnvelope.load(bad)
    bad.write_text(json.dumps({"format": "something else"}))
    with pytest.raises(ValueError, match="not a gain envelope"):
        GainEnvelope.load(bad)
    d = SHIPPED.to_dict()
    d["kp_lo"] = d["kp_hi"][::-1]
    bad.write_text(json.dumps(d))
    with pytest.raises(ValueError, match="lower bounds"):
        GainEnvelope.load(bad)
    with pytest.raises(ValueError, match="no such file|No such file"):
        GainEnvelope.load(tmp_path / "missing.json")


def test_limit_step_moves_each_gain_by_at_most_the_factor():
    assert limit_step((0.2, 0.1), (1.0, 0.01), 4.0) == (0.8, 0.025, True)
    assert limit_step((0.2, 0.1), (0.3, 0.2), 4.0) == (0.3, 0.2, False)
    assert limit_step((0.2, 0.1), (1.0, 0.01), 0.0) == (1.0, 0.01, False)


def _speed(node, v):
    pub = node.create_publisher(TwistStamped, TOPICS["speed"], QOS_SENSOR)
    msg = TwistStamped()
    msg.twist.linear.x = v
    return pub, msg


def test_the_hostile_gains_message_is_refused_with_its_reason_and_the_steer_stays_calm(capfd):
    with Graph(GraphConfig(duration_s=4.0, tuner=None, log_level="warn")) as g:
        pub = hostile_publisher(g, TOPICS["gains"], type(named_vector(0, (), ())), QOS_COMMAND)
        c = g.nodes["controller"]
        before = c.pi.gains
        spin_until(g, lambda: c._speed is not None)                  # the plant's /speed is heard
        pub.publish(named_vector(0, GAIN_NAMES, (10.0, 0.001, 1.0, 0.0, 1.0)))
        g.run(wall_timeout_s=60)
        steer = g.nodes["monitor"].arrays()["steer"]["steer"]
    assert c.rejected == 1 and c.pi.gains == before
    assert [src for *_, src in c.applied] == ["initial"]
    assert np.max(np.abs(steer)) < math.radians(5)                    # no ±10° swing
    err = capfd.readouterr().err
    assert "gains from the tuner rejected: kp = 10 outside" in err and "at 20 m/s" in err


def test_a_large_tuner_step_is_applied_in_part_and_logged(capfd):
    cfg = GraphConfig(duration_s=30.0, tuner=None, log_level="warn", controller={"max_gain_ratio": 2.0})
    with Graph(cfg) as g:
        pub = hostile_publisher(g, TOPICS["gains"], type(named_vector(0, (), ())), QOS_COMMAND)
        c = g.nodes["controller"]
        kp0, ti0 = c.pi.gains
        # the loop runs while the publisher is matched (seconds of sim time on a fast machine): apply ahead of it
        apply_at = 1e-9 * (c.timeline.last or 0) + 0.5
        pub.publish(named_vector(0, GAIN_NAMES, (0.8, 0.3, 1.0, 0.0, apply_at)))
        g.run(wall_timeout_s=60)
    assert c.limited == 1 and c.pi.gains == pytest.approx((2 * kp0, 2 * ti0), rel=1e-12)
    assert "limited to" in capfd.readouterr().err


def test_the_envelope_can_be_switched_off_and_a_missing_file_stops_the_start(tmp_path):
    from yaw_retuner.nodes.runner import StartupError
    with Graph(GraphConfig(duration_s=1.0, tuner=None, controller={"gain_envelope": "none"})) as g:
        assert g.nodes["controller"].envelope is None
    with pytest.raises(StartupError, match="gain_envelope"):
        with Graph(GraphConfig(duration_s=1.0, tuner=None, controller={"gain_envelope": str(tmp_path / "x.json")})):
            pass


def test_the_pair_check_refuses_pairs_r_never_gives_and_admits_every_pair_it_gives():
    from yaw_retuner.core.car import Plants
    from yaw_retuner.core.envelope import PairCheck, StepBudget
    from yaw_retuner.core.rule import tune_plants
    check = PairCheck()
    for kp, ti in ((1.043, 0.0501), (1.122, 0.02406)):          # inside the kp and Ti ranges one by one
        why = check.problem(kp, ti, 20.0)
        assert why and "the best phase margin they give a plant of the family is" in why and "at least 70" in why
    for speed in (None, math.nan, -1.0):
        assert "no measured speed" in check.problem(0.3, 0.3, speed)
    rng = np.random.default_rng(3)
    m = 40
    for plants in (Plants.make(rng.uniform(0.3, 1.1, m), rng.uniform(0, 300, m), rng.uniform(10, 35, m),
                               rng.uniform(0, 0.03, m), rng.integers(0, 3, m)),
                   Plants.make(rng.uniform(0.3, 1.1, m), rng.uniform(0, 300, m), rng.uniform(10, 35, m),
                               model="paper")):
        g = tune_plants(plants)
        for i in range(m):
            assert check.problem(float(g.kp[i]), float(g.ti[i]), float(plants.speed[i])) is None, i
    # the plant remembered from the last pair decides as the whole grid does: pairs R gives and pairs moved off
    # them, some refused, judged in turn by one check and each by a fresh one
    kp, ti = g.kp[:12], g.ti[:12]
    moved = [(k * f, t * h) for k, t in zip(kp, ti) for f, h in ((1.0, 1.0), (1.6, 0.4), (0.7, 3.0), (2.5, 0.2))]
    verdicts = [check.problem(float(k), float(t), 20.0) for k, t in moved]
    assert verdicts == [PairCheck().problem(float(k), float(t), 20.0) for k, t in moved]
    assert 0 < sum(v is not None for v in verdicts) < len(verdicts)
    # ... and at a new speed each time, where the remembered plant is sampled alone, not its grid
    speeds = rng.uniform(12.0, 32.0, len(moved))
    verdicts = [check.problem(float(k), float(t), float(v)) for (k, t), v in zip(moved, speeds)]
    assert verdicts == [PairCheck().problem(float(k), float(t), float(v)) for (k, t), v in zip(moved, speeds)]
    assert 0 < sum(v is not None for v in verdicts) < len(verdicts)
    # the step limit holds over a window of time, however many swaps come in it
    budget = StepBudget(4.0, 5_000_000_000)
    first = budget.limit(0, (0.2, 0.1), (1.0, 0.01))
    assert first == (0.8, 0.025, True)
    budget.applied(0, (0.2, 0.1))
    again = budget.limit(60_000_000, first[:2], (1.0, 0.01))       # 60 ms later: still 4x of (0.2, 0.1)
    assert again == (0.8, 0.025, True)
    budget.applied(60_000_000, first[:2])
    later = budget.limit(5_100_000_000, again[:2], (1.0, 0.01))    # past the window: from the gains then
    assert later == (1.0, 0.01, False)
