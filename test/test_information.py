"""The information bound of a window (identification.information) against the spread of the gray-box's own
estimates over fresh noise: the Cramér-Rao bound is what an efficient estimator reaches."""
import dataclasses

import numpy as np
import pytest

from yaw_retuner.core.car import Plants
from yaw_retuner.core.e3 import E3Spec, generate_e3
from yaw_retuner.core.rule import tune_plants
from yaw_retuner.identification.graybox import car_graybox_fit
from yaw_retuner.identification.information import car_information, gain_bound, log_gain_gradient


@pytest.fixture(scope="module")
def window():
    spec = dataclasses.replace(E3Spec(), pacejka_fraction=0.0)
    d = generate_e3(6, 77, spec)
    grad = log_gain_gradient(d["mu"], d["mass_delta"], d["speed"], d["actuator_lag"], d["sensor_delay"])
    best = None
    for i in range(6):
        theta = np.array([d["mu"][i], d["mass_delta"][i], d["actuator_lag"][i]])
        info = car_information(d["u"][i], d["y_clean"][i], float(d["speed"][i]), int(d["sensor_delay"][i]), theta,
                               spec.noise_std)
        b = gain_bound(info, grad[i])
        if best is None or b.kp < best[3].kp:              # the best-identified window: the estimator is linear there
            best = (i, theta, info, b, grad[i])
    return d, spec.noise_std, best


def test_the_bound_is_the_gray_box_spread_over_fresh_noise(window):
    d, sigma, (i, theta, _, bound, _) = window
    rng = np.random.default_rng(5)
    speed, delay = float(d["speed"][i]), int(d["sensor_delay"][i])
    fits, kps = [], []
    for _ in range(60):
        f = car_graybox_fit(d["u"][i], d["y_clean"][i] + sigma * rng.standard_normal(d["u"].shape[1]), speed,
                            delays=(delay,), theta0=tuple(theta))
        fits.append((f.mu, f.mass_delta, f.actuator_lag))
        kps.append(tune_plants(Plants.make(f.mu, f.mass_delta, speed, f.actuator_lag, delay)).kp[0])
    fits = np.array(fits)
    spread_mu = np.std(fits[:, 0]) / bound.theta[0]
    spread_kp = np.std(np.log(kps)) / bound.kp
    # 60 draws estimate a standard deviation to ±9 % (one sigma): the band is about three of those.
    assert 0.7 < spread_mu < 1.4, (spread_mu, bound)
    assert 0.7 < spread_kp < 1.4, (spread_kp, bound)


def test_knowing_more_never_widens_the_bound(window):
    _, _, (_, _, info, free, grad) = window
    lag = gain_bound(info, grad, known=("actuator_lag",))
    both = gain_bound(info, grad, known=("actuator_lag", "mass_delta"))
    prior = gain_bound(info, grad, prior_info=np.array([1.0, 1e-4, 1e4]))
    for a, b in ((free, lag), (lag, both), (free, prior)):
        assert b.kp <= a.kp + 1e-12 and b.ki <= a.ki + 1e-12 and b.ti <= a.ti + 1e-12
    assert np.isnan(both.theta[1:]).all() and np.isfinite(free.theta).all()


def test_bad_inputs_are_refused(window):
    d, _, (i, theta, info, _, grad) = window
    with pytest.raises(ValueError, match="known parameters"):
        gain_bound(info, grad, known=("speed",))
    with pytest.raises(ValueError, match="noise_std"):
        car_information(d["u"][i], d["y_clean"][i], float(d["speed"][i]), 0, theta, 0.0)
