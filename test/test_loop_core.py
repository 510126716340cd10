"""The nodes' ROS-free logic in core: the controller's gain schedule, lock-step pairing and dither; the plant's
configuration and pending changes; the tuner's settings."""
import math

import numpy as np
import pytest

from yaw_retuner.core.car import Plants
from yaw_retuner.core.control_loop import (MAX_SCHEDULED, Dither, GainSchedule, LockstepPairs, Swap,
                                           apply_time_problem, gains_problem)
from yaw_retuner.core.plant_config import PlantChanges, PlantConfig, PlantEvent, parse_events, snr_to_std
from yaw_retuner.core.signals import prbs_sequence
from yaw_retuner.core.vehicle import NOMINAL
from yaw_retuner.retuner import TunerSettings

TS = 20_000_000


def test_swaps_come_due_in_apply_order_and_a_restart_keeps_only_next_sample_swaps():
    s = GainSchedule(limit=3)
    s.add(Swap(5 * TS, 0.3, 0.1, "tuner"))
    s.add(Swap(2 * TS, 0.2, 0.1, "tuner"))
    s.add(Swap(-1, 0.4, 0.2, "parameter"))
    assert s.full() and len(s) == 3
    assert [w.kp for w in s.due(0)] == [0.4]                       # "next sample" first
    assert s.due(TS) == [] and [w.kp for w in s.due(3 * TS)] == [0.2]
    s.add(Swap(-1, 0.5, 0.2, "parameter"))
    s.forget_timed()                                               # the 5·Ts swap belonged to the old time
    assert [(w.apply_at_ns, w.kp) for w in s.swaps] == [(-1, 0.5)]
    assert GainSchedule().limit == MAX_SCHEDULED


def test_a_swap_is_late_only_if_the_loop_had_passed_its_apply_time_by_a_sample():
    assert Swap(10 * TS, 0.2, 0.1, "tuner", arrived_ns=12 * TS).late_ns(TS) == 2 * TS
    assert Swap(10 * TS, 0.2, 0.1, "tuner", arrived_ns=10 * TS + TS // 2).late_ns(TS) is None
    assert Swap(10 * TS, 0.2, 0.1, "tuner", arrived_ns=None).late_ns(TS) is None
    assert Swap(-1, 0.2, 0.1, "parameter", arrived_ns=12 * TS).late_ns(TS) is None


@pytest.mark.parametrize("kp, ti, expect", [(0.2, 0.1, None), (math.nan, 0.1, "not finite"),
                                            (10.5, 0.1, "outside"), (0.2, 0.0, "outside"),
                                            (0.2, math.inf, "not finite")])
def test_gains_problem(kp, ti, expect):
    got = gains_problem(kp, ti)
    assert got is None if expect is None else expect in got


def test_apply_time_problem():
    assert apply_time_problem(10.0, 9_000_000_000, 60_000_000_000) is None
    assert "negative" in apply_time_problem(-0.1, 0, 60_000_000_000)
    assert "not finite" in apply_time_problem(math.nan, 0, 60_000_000_000)
    assert "after the loop's time" in apply_time_problem(100.0, 9_000_000_000, 60_000_000_000)
    # an hour-old (replayed) message: refused with a maximum age, taken without one
    assert apply_time_problem(1.0, 3_601_000_000_000, 60_000_000_000) is None
    assert "stale or replayed (max_apply_late_s 5)" in apply_time_problem(1.0, 3_601_000_000_000, 60_000_000_000,
                                                                          5_000_000_000)
    assert apply_time_problem(5.0, 9_900_000_000, 60_000_000_000, 5_000_000_000) is None   # 4.9 s: in time


def test_lockstep_pairs_match_either_order_and_forget_what_was_answered():
    p = LockstepPairs(limit=2)
    assert p.sample(0, 0.1) is None                               # the sample first: it waits
    assert p.request(0, 0.5) == (True, 0.1)                        # its request completes it
    assert p.request(TS, 0.6) == (True, None)                      # the request first
    assert p.sample(TS, 0.2) == 0.6
    assert p.request(2 * TS, 0.7) == (False, None)                 # 2 wait already: refused
    assert p.request(TS, 0.65) == (True, None)                     # one already held may be re-sent
    p.answered(TS)
    assert p.requests == {} and p.waiting == {}
    assert p.request(2 * TS, 0.7) == (True, None)
    p.sample(5 * TS, 0.3)
    p.restart(3 * TS)                                              # requests from before 3·Ts are the new time's
    assert sorted(p.requests) == [2 * TS] and p.waiting == {}


def test_dither_follows_the_prbs_at_its_offset():
    seq = prbs_sequence()
    d = Dither(0.01, offset=7)
    got = np.array([d(k) for k in range(600)])
    np.testing.assert_array_equal(got, np.where(seq[(7 + np.arange(600)) % 511] == 1, 0.01, -0.01))
    assert Dither(0.0)(3) == 0.0
    with pytest.raises(ValueError, match="dither"):
        Dither(-1.0)


def test_plant_config_carries_and_checks_the_plant():
    c = PlantConfig()
    assert (c.model, c.speed, c.ts_s) == ("paper", NOMINAL.speed_mps, NOMINAL.ts_s)
    car = PlantConfig(model="car", speed=25.0, actuator_lag=0.02, sensor_delay=1, tyre="pacejka").checked()
    p = car.plants()
    assert isinstance(p, Plants) and p.model == "car" and p.speed[0] == 25.0 and p.pacejka[0]
    assert car.params().speed_mps == 25.0 and car.params().ts_s == NOMINAL.ts_s
    names, values = car.truth()
    assert dict(zip(names, values))["sensor_delay"] == 1.0
    assert PlantConfig.from_dict(car.to_dict()) == car
    wet = c.changed(mu=0.5, noise_snr_db=30.0)
    assert wet.mu == 0.5 and wet.noise_std == pytest.approx(snr_to_std(30.0))
    for bad, match in (({"model": "boat"}, "plant model"), ({"mu": 5.0}, "mu must lie"),
                       ({"speed": 2.0}, "speed must lie"), ({"actuator_lag": 0.02}, "real car"),
                       ({"tyre": "slick"}, "tyre"), ({"ts_s": 0.0}, "ts_s"), ({"sensor_delay": 1.5}, "whole")):
        with pytest.raises(ValueError, match=match):
            PlantConfig(**bad).checked()
    with pytest.raises(ValueError, match="cannot change model"):
        c.changed(model="car")
    with pytest.raises(ValueError, match="unknown plant settings"):
        PlantConfig.from_dict({"mu": 1.0, "grip": 2.0})


def test_plant_changes_wait_for_their_sample():
    ch = PlantChanges(parse_events(["2 mass_delta 200", "1 mu 0.4", "3 noise_snr_db 20"]))
    assert [e.name for e in ch.events] == ["mu", "mass_delta", "noise_std"]     # the SNR is σ at once
    assert ch.events[2].value == pytest.approx(snr_to_std(20.0))
    assert ch.due(0.5) == [] and [e.name for e in ch.due(2.0)] == ["mu", "mass_delta"]
    ch.set("speed", 25.0)
    ch.set("noise_snr_db", 40.0)
    assert ch.take() == {"speed": 25.0, "noise_std": pytest.approx(snr_to_std(40.0))} and ch.take() == {}
    ch.schedule([PlantEvent(9.0, "mu", 0.8)])
    assert [e.time_s for e in ch.events] == [9.0]


def test_tuner_settings_are_checked():
    assert TunerSettings().hop == 250
    with pytest.raises(ValueError, match="apply_mode"):
        TunerSettings(apply_mode="sometimes")
    with pytest.raises(ValueError, match="hop"):
        TunerSettings(hop=3)
