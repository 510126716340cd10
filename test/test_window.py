"""The tuner's bookkeeping without ROS: pairing, ring buffer, window and estimate checks, hysteresis; and
the plant's run-time configuration (events, noise, allowed Θ)."""
import math

import numpy as np
import pytest

from yaw_retuner.core.plant_config import parse_events, snr_to_std, std_to_snr, theta_problem
from yaw_retuner.core.window import (SampleBuffer, SamplePairer, WindowChecks, check_estimate, check_window,
                                     relative_change, should_apply, steer_frequency_hz)

TS = 20_000_000


def _window(n=250, seed=0):
    rng = np.random.default_rng(seed)
    return np.arange(n, dtype=np.int64) * TS, np.radians(2.0) * rng.standard_normal(n), 0.01 * rng.standard_normal(n)


def test_pairer_joins_halves_in_either_order_and_ignores_repeats():
    p = SamplePairer()
    assert p.add(0, "y", 0.5) is None
    assert p.add(0, "u", 0.1) == (0, 0.1, 0.5)
    assert p.add(TS, "u", 0.2) is None
    assert p.add(TS, "y", 0.6) == (TS, 0.2, 0.6)
    assert p.add(TS, "y", 0.6) is None and p.add(0, "u", 9.0) is None      # re-sent / stale
    assert p.dropped == 0


def test_pairer_drops_a_half_whose_partner_never_comes():
    p = SamplePairer()
    p.add(0, "y", 0.5)                       # its steer is lost
    p.add(TS, "y", 0.6)
    assert p.add(TS, "u", 0.2) == (TS, 0.2, 0.6)
    assert p.dropped == 1


def test_pairer_waits_for_a_stalled_topic_up_to_its_horizon():
    # A reliable steer held back (a resend) while the yaw rate runs 1,000 samples ahead: nothing is lost.
    p = SamplePairer()
    for k in range(1000):
        assert p.add(k * TS, "y", float(k)) is None
    got = [p.add(k * TS, "u", -float(k)) for k in range(1000)]
    assert got == [(k * TS, -float(k), float(k)) for k in range(1000)] and p.dropped == 0
    # Past the horizon the oldest halves go, counted.
    q = SamplePairer(horizon=10)
    for k in range(15):
        q.add(k * TS, "y", 0.0)
    assert q.dropped == 5 and q.add(5 * TS, "u", 0.0) == (5 * TS, 0.0, 0.0)


def test_buffer_windows_are_in_time_order_every_hop():
    b = SampleBuffer(5)
    got = []
    for k in range(17):
        b.push(k * TS, float(k), -float(k))
        if b.due(hop=3):
            got.append(b.take())
    starts = [int(s[0] // TS) for s, _, _ in got]
    assert starts == [0, 3, 6, 9, 12]
    s, u, y = got[-1]
    np.testing.assert_array_equal(u, np.arange(12, 17))
    np.testing.assert_array_equal(y, -np.arange(12, 17))
    np.testing.assert_array_equal(s, np.arange(12, 17) * TS)


def test_buffer_hop_longer_than_window():
    b = SampleBuffer(4)
    starts = []
    for k in range(20):
        b.push(k * TS, 0.0, 0.0)
        if b.due(hop=6):
            starts.append(int(b.take()[0][0] // TS))
    assert starts == [0, 6, 12]


def test_good_window_passes():
    assert check_window(*_window(), WindowChecks()) is None


@pytest.mark.parametrize("spoil, expect", [
    (lambda s, u, y: y.__setitem__(10, np.nan), "non-finite samples: 1 yaw rate"),
    (lambda s, u, y: y.__setitem__(10, np.inf), "non-finite samples: 1 yaw rate"),
    (lambda s, u, y: u.__setitem__(3, np.nan), "0 yaw rate, 1 steer"),
    (lambda s, u, y: s.__setitem__(slice(100, None), s[100:] + TS), "stamp gap: 1 step"),
    (lambda s, u, y: u.__imul__(1e-3), "too little excitation"),
    (lambda s, u, y: u.__setitem__(slice(0, 5), math.radians(10)), "saturated in 2.0 %"),
])
def test_bad_windows_are_rejected_with_the_reason(spoil, expect):
    s, u, y = _window()
    spoil(s, u, y)
    reason = check_window(s, u, y, WindowChecks())
    assert reason is not None and expect in reason, reason


def test_steer_frequency_of_sines_and_the_slow_steering_check():
    t = np.arange(250) * 0.02
    for f in (0.3, 1.0, 3.5):
        assert steer_frequency_hz(np.sin(2 * np.pi * f * t), 0.02) == pytest.approx(f, rel=0.02)
    assert steer_frequency_hz(np.zeros(250), 0.02) == 0.0
    s, _, y = _window()
    slow = np.radians(2.0) * np.sin(2 * np.pi * 0.3 * t)
    reason = check_window(s, slow, y, WindowChecks())
    assert reason is not None and "steer rms frequency 0.299 Hz < 0.5 Hz" in reason, reason
    assert check_window(s, slow, y, WindowChecks(min_steer_frequency_hz=0.2)) is None
    assert check_window(s, np.radians(2.0) * np.sin(2 * np.pi * 0.8 * t), y, WindowChecks()) is None


def test_wrong_length_window():
    s, u, y = _window(100)
    assert "expected 250" in check_window(s, u, y, WindowChecks())


def test_window_checks_refuse_nonsense_settings():
    for kw in ({"window": 1}, {"ts_s": 0.0}, {"gap_tolerance": math.nan}, {"max_saturated_fraction": 2.0},
               {"min_steer_rms_rad": -1.0}, {"min_steer_frequency_hz": math.nan}):
        with pytest.raises(ValueError):
            WindowChecks(**kw)


BOUNDS = {"kp": [0.19, 0.80], "ti": [0.063, 0.386]}


@pytest.mark.parametrize("kp, ti, ok", [
    (0.3, 0.1, True), (0.19, 0.386, True), (0.18, 0.1, False), (0.3, 0.4, False),
    (math.nan, 0.1, False), (0.3, math.inf, False), (-1.0, 0.1, False),
])
def test_estimate_check(kp, ti, ok):
    assert (check_estimate(kp, ti, BOUNDS) is None) == ok


def test_estimate_tolerance_widens_the_bounds():
    assert check_estimate(0.185, 0.1, BOUNDS) is not None
    assert check_estimate(0.185, 0.1, BOUNDS, tolerance=0.05) is None


def test_hysteresis():
    assert relative_change((0.2, 0.1), (0.21, 0.1)) == pytest.approx(0.05)
    assert not should_apply((0.2, 0.1), (0.201, 0.1005), 0.01)
    assert should_apply((0.2, 0.1), (0.2, 0.102), 0.01)


def test_events_are_parsed_and_sorted():
    ev = parse_events(["40 mass_delta 200", "20 mu 0.4"])
    assert [(e.time_s, e.name, e.value) for e in ev] == [(20.0, "mu", 0.4), (40.0, "mass_delta", 200.0)]


@pytest.mark.parametrize("text", ["20 mu", "x mu 0.4", "20 grip 0.4", "-1 mu 0.4", "nan mu 0.4", "20 mu inf"])
def test_bad_events_are_refused(text):
    with pytest.raises(ValueError, match="event"):
        parse_events([text])


def test_noise_level_conversions():
    assert snr_to_std(30.0) == pytest.approx(0.0345 * 10 ** -1.5)
    assert std_to_snr(snr_to_std(17.0)) == pytest.approx(17.0)
    assert std_to_snr(0.0) == math.inf


def test_theta_problem_refuses_a_diverging_twin():
    assert theta_problem(1.0, 0.0, 20.0) is None
    assert "unstable" in theta_problem(10.0, 0.0, 20.0)
    assert "unstable" in theta_problem(1.0, 0.0, 2.0)
    assert "finite" in theta_problem(math.nan, 0.0, 20.0)
    assert theta_problem(1.0, -5.0, 20.0) is not None


def test_buffer_drop_before_keeps_the_newer_samples_and_waits_for_a_full_window():
    b = SampleBuffer(5)
    for k in range(7):
        b.push(k * TS, float(k), 0.0)
    b.take()
    b.drop_before(5 * TS)                       # a controller change from sample 5 on
    assert not b.full and b.count == 2
    starts = []
    for k in range(7, 15):
        b.push(k * TS, float(k), 0.0)
        if b.due(hop=5):
            s, u, _ = b.take()
            starts.append(int(s[0] // TS))
            np.testing.assert_array_equal(u, np.arange(starts[-1], starts[-1] + 5))
    assert starts == [5, 10]


class _SpeedModel:
    """A stand-in predictor of the real-car family: records the speed it was given."""

    window, ts_s, takes_speed = 250, 0.02, True
    label_bounds = {"kp": [0.1, 1.0], "ti": [0.01, 2.0], "speed": [10.0, 35.0]}

    def __init__(self):
        self.speeds = []

    def predict_plant(self, u, y, speed=None, mirror=True):
        self.speeds.append(speed)
        return {"kp": np.array([0.3]), "ti": np.array([0.2]), "mu": np.array([0.5])}


def _feed(tuner, speeds, start=0):
    rng = np.random.default_rng(1)
    res = None
    for k, v in enumerate(speeds):
        stamp = (start + k) * 20_000_000
        if v is not None:
            tuner.add(stamp, "v", v)
        tuner.add(stamp, "y", 0.01 * rng.standard_normal())
        res = tuner.add(stamp, "u", 0.02 * np.sin(0.09 * (start + k)))
    return res


@pytest.mark.parametrize("speeds, reason", [
    ([20.0] * 250, None),
    ([20.0] * 240 + [None] * 10, None),                       # a few speed messages lost: the mean of the rest
    ([20.0] * 200 + [None] * 50, "no measured speed for 50"),
    (list(np.linspace(20.0, 21.5, 250)), "speed changes by 7.2 %"),
    ([40.0] * 250, "outside the model's trained range"),
])
def test_tuner_takes_the_windows_mean_speed_and_refuses_a_varying_or_unknown_one(speeds, reason):
    from yaw_retuner.retuner import TunerSettings, WindowTuner
    model = _SpeedModel()
    tuner = WindowTuner(model, TunerSettings(min_steer_frequency_hz=0.0))
    res = _feed(tuner, speeds)
    assert res is not None
    if reason is None:
        assert res.reason is None and model.speeds == [pytest.approx(20.0)] and res.plant == {"mu": 0.5}
    else:
        assert res.reason is not None and reason in res.reason and model.speeds == []
    tuner.update(max_speed_change=0.1)
    if reason and reason.startswith("speed changes"):
        assert _feed(tuner, list(np.linspace(20.0, 21.5, 250)), start=250).reason is None
