"""Experiment E3: closed-loop windows of the real-car family, plausible driving, labels on the true plant."""
import dataclasses

import numpy as np
import pytest
from numpy.testing import assert_allclose, assert_array_equal

from yaw_retuner.core import e3 as e3_module
from yaw_retuner.core.car import Cars, Plants
from yaw_retuner.core.e3 import E3Spec, generate_e3
from yaw_retuner.core.experiments import spec_from_dict
from yaw_retuner.core.pi import PIController
from yaw_retuner.core.rule import tune_plants


@pytest.fixture(scope="module")
def small():
    return generate_e3(300, 7)


def _true_plants(d):
    return Plants.make(d["mu"], d["mass_delta"], d["speed"], d["actuator_lag"], d["sensor_delay"], d["pacejka"])


def test_fields_ranges_and_labels(small):
    d, spec = small, E3Spec()
    assert d["u"].shape == d["y"].shape == (300, 250)
    for key, (lo, hi) in (("speed", spec.speed_range), ("actuator_lag", spec.actuator_lag_range),
                          ("mu", spec.mu_range), ("mass_delta", spec.mass_delta_range)):
        assert lo <= d[key].min() and d[key].max() <= hi
    assert set(np.unique(d["sensor_delay"])) == {0, 1, 2}
    assert 0.4 < d["pacejka"].mean() < 0.6
    rule = tune_plants(_true_plants(d))                              # labels: R on the true plant
    assert_array_equal(d["kp"], rule.kp)
    assert_array_equal(d["ti"], rule.ti)
    assert_array_equal(d["crossover_reduced"], rule.crossover_reduced)
    loop = tune_plants(Plants.make(d["mu_loop"], d["mass_delta_loop"], d["speed"], d["actuator_lag"],
                                   d["sensor_delay"]))              # in the loop: the same car, another road
    assert_array_equal(d["kp_loop"], loop.kp)
    assert np.all(d["lateral_accel_peak"] <= spec.max_lateral_fraction)
    assert d["lateral_accel_peak"].max() > 0.25                      # ... and it is used


def test_same_seed_same_windows_with_any_number_of_workers(monkeypatch, small):
    assert_array_equal(generate_e3(300, 7)["y"], small["y"])
    monkeypatch.setattr(e3_module, "_CHUNK", 64)                       # several chunks from few scenarios
    one, two = generate_e3(150, 3, workers=1), generate_e3(150, 3, workers=2)
    for key in one:
        assert_array_equal(one[key], two[key], err_msg=key)


def test_a_window_is_the_loop_stepped_sample_by_sample():
    """The batch generator equals one car stepped with the PI controller, as the plant node steps it."""
    spec = dataclasses.replace(E3Spec(), window=40, warmup=20)
    d = generate_e3(6, 11, spec)
    reference, noise = _signals(spec, d, seed=11, samples=60)
    for i in range(6):
        car = Cars(_true_plants(d).subset([i]))
        pi = PIController(d["kp_loop"][i], d["ti_loop"][i])
        ys, us = [], []
        for k in range(60):
            y = car.measured()[0] + noise[i, k]
            u = pi.step(reference[i, k] - y)
            ys.append(y)
            us.append(u)
            car.step(u)
        assert_array_equal(np.array(ys[20:]), d["y"][i])
        assert_array_equal(np.array(us[20:]), d["u"][i])
        assert_allclose(d["reference"][i], reference[i, 20:], rtol=0)


def _signals(spec, d, seed, samples):
    """The request and the noise of a one-chunk data set, drawn again from its seed (the first child)."""
    from yaw_retuner.core.driver import Driver, DriverProfile, nominal_yaw_gain, plausible_request
    rng = np.random.default_rng(np.random.SeedSequence(seed).spawn(1)[0])
    drv = Driver(DriverProfile("random"), 0.02, rng, batch=len(d["mu"]), amplitude=d["amplitude_rad"],
                 bandwidth=d["bandwidth_hz"])
    col = (slice(None), None)
    reference = plausible_request(nominal_yaw_gain(spec.vehicle, d["speed"])[col] * drv.run(samples), d["mu"][col],
                                  d["speed"][col], d["request_fraction"][col])
    return reference, spec.noise_std * rng.standard_normal((len(d["mu"]), samples))


def test_doubling_the_rk4_substeps_changes_plausible_windows_by_less_than_1e4():
    base = dataclasses.replace(E3Spec(), pacejka_fraction=1.0, noise_std=0.0)
    four = generate_e3(200, 5, base)
    eight = generate_e3(200, 5, dataclasses.replace(base, substeps=8))
    rel = np.sqrt(np.mean((four["y_clean"] - eight["y_clean"]) ** 2, axis=1)) / np.sqrt(
        np.mean(eight["y_clean"] ** 2, axis=1))
    assert np.mean(rel < 1e-4) >= 0.99, np.sort(rel)[-5:]


def test_spec_round_trips_through_metadata():
    spec = dataclasses.replace(E3Spec(), pacejka_fraction=0.25, dither_amplitude_rad=0.001)
    d = spec.to_dict()
    assert d["tyres"] == {"linear": 0.75, "pacejka": 0.25}
    assert spec_from_dict(d) == spec


def test_bad_specs_are_refused():
    with pytest.raises(ValueError, match="pacejka_fraction"):
        generate_e3(5, 1, dataclasses.replace(E3Spec(), pacejka_fraction=1.5))
    with pytest.raises(ValueError, match="share"):
        generate_e3(5, 1, dataclasses.replace(E3Spec(), request_fraction_range=(0.2, 0.9)))
    with pytest.raises(ValueError, match="scenarios"):
        generate_e3(0, 1)
