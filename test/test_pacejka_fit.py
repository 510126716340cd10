"""The Pacejka car's output error (identification.pacejka) against the RK4 simulator, and the refinement that
chooses the tyre model by its residual."""
import numpy as np
import pytest
from scipy.linalg import expm

from yaw_retuner.core.car import Cars, Plants
from yaw_retuner.core.closed_loop import run_closed_loop
from yaw_retuner.core.e3 import E3Spec, generate_e3
from yaw_retuner.core.vehicle import continuous_matrices
from yaw_retuner.identification.graybox import car_refine, car_residual
from yaw_retuner.identification.pacejka import hold_inputs, pacejka_residual
from yaw_retuner.retuner import TunerSettings

SIGMA = 0.0011          # rad/s: the sensor noise the family's windows carry


def _drive(mu, dm, vx, tau, d, tyre, lateral, seed=1, noise=0.0, substeps=16):
    """A closed-loop drive of 500 samples whose yaw-rate request peaks at `lateral` of the grip (vx r = lateral
    μ g); the window is its second half (it starts from a moving car)."""
    rng = np.random.default_rng(seed)
    ref = np.convolve(rng.standard_normal(500), np.ones(15) / 15, mode="same")[None]
    ref *= lateral * mu * 9.81 / vx / np.max(np.abs(ref))
    run = run_closed_loop(Cars(Plants.make(mu, dm, vx, tau, d, tyre), substeps=substeps), ref, 0.3, 0.3, 0.02,
                          noise=None if noise == 0 else noise * rng.standard_normal((1, 500)))
    lateral = np.max(np.abs(run.yaw_rate[0, 250:])) * vx / (mu * 9.81)
    return run.u[0, 250:], run.y[0, 250:], lateral


def _rms(r):
    return float(np.sqrt(np.mean(r ** 2)))


def test_hold_inputs_equal_the_augmented_matrix_exponential():
    ac, _ = continuous_matrices(0.6, 250.0, speed=27.0)
    ac = np.asarray(ac).reshape(2, 2)
    g = np.array([[0.8, 1.3], [21.0, -17.0]])
    ts = 0.02
    m = np.zeros((6, 6))
    m[:2, :2], m[:2, 2:4], m[2:4, 4:6] = ac * ts, g * ts, np.eye(2)
    e = expm(m)                                     # the first-order hold's blocks, computed independently
    g0, g1 = hold_inputs(ac, expm(ac * ts), g, ts)
    assert np.allclose(g0, e[:2, 2:4], rtol=1e-10, atol=1e-14)
    assert np.allclose(g1, e[:2, 4:6], rtol=1e-10, atol=1e-14)


@pytest.mark.parametrize("mu, dm, vx, tau, d", [(0.8, 200.0, 20.0, 0.0, 0), (0.5, 50.0, 30.0, 0.02, 2),
                                                (1.0, 400.0, 14.0, 0.011, 1)])
def test_the_pacejka_model_explains_the_simulated_pacejka_car(mu, dm, vx, tau, d):
    """Noise-free windows at 0.3-0.4 of the grip under a harsh PI (steer steps of half the steer's rms per
    sample): the model leaves under 0.25 sigma where the linear car leaves 5-30 times as much, a residual that
    the refinement takes for a lower mu. What is left comes from the actuator's transient within a sample,
    which the tyre forces' first-order hold does not follow."""
    u, y, lateral = _drive(mu, dm, vx, tau, d, "pacejka", lateral=0.4)
    assert 0.2 < lateral < 0.55
    theta = (mu, dm, tau)
    pac, lin = _rms(pacejka_residual(u, y, vx, d, theta)), _rms(car_residual(u, y, vx, d, theta))
    assert pac < 0.25 * SIGMA
    assert lin > 5 * pac


def test_the_pacejka_model_explains_the_familys_windows():
    """The family's own Pacejka windows (plausible driving, every lag and latency), noise-free: the median
    window is explained to 1 % of the noise, 25 times better than by the linear car."""
    w = generate_e3(40, 21, E3Spec(pacejka_fraction=1.0, noise_std=0.0))
    pac, lin = (np.array([_rms(f(w["u"][i], w["y"][i], w["speed"][i], int(w["sensor_delay"][i]),
                                 (w["mu"][i], w["mass_delta"][i], w["actuator_lag"][i]))) / SIGMA
                          for i in range(40)]) for f in (pacejka_residual, car_residual))
    assert np.median(pac) < 0.01 and pac.max() < 0.5
    assert np.median(lin / pac) > 10


def test_the_pacejka_model_is_the_linear_car_at_small_slip():
    u, y, lateral = _drive(0.7, 100.0, 20.0, 0.01, 1, "linear", lateral=1e-4)
    assert lateral < 1e-3
    theta = (0.7, 100.0, 0.01)
    noisy = y + SIGMA * np.random.default_rng(3).standard_normal(len(y))
    assert np.allclose(pacejka_residual(u, noisy, 20.0, 1, theta), car_residual(u, noisy, 20.0, 1, theta),
                       atol=1e-3 * SIGMA)


@pytest.mark.parametrize("tyre", ["pacejka", "linear"])
def test_the_windows_evidence_names_the_tyres(tyre):
    """Four noisy windows at about 0.4 of the grip: each keeps the fit its log-likelihood ratio favours, the
    ratios summed name the car's tyres beyond 99:1, and the fit of the right tyre model has the better mu (the
    linear car's fit of Pacejka windows is 2-3 % low, the Pacejka car's of linear windows 1-3 % high)."""
    mu, dm, vx, tau, d = 0.7, 150.0, 22.0, 0.015, 1
    start = (0.66, 220.0, tau)                          # a network's estimate
    ratios, errors = [], {"linear": [], "pacejka": []}
    for seed in range(4):
        u, y, lateral = _drive(mu, dm, vx, tau, d, tyre, lateral=0.45, seed=seed, noise=SIGMA)
        assert 0.3 < lateral < 0.5
        either = car_refine(u, y, vx, d, start, lag=tau, tyres="either")
        assert either.tyre == ("pacejka" if either.tyre_log_ratio > 0 else "linear")
        ratios.append(either.tyre_log_ratio)
        for model in errors:
            f = car_refine(u, y, vx, d, start, lag=tau, tyres=model)
            assert f.tyre == model and (f.tyre_log_ratio is None) == (model == "linear")
            errors[model].append(f.mu / mu - 1)
    assert (sum(ratios) if tyre == "pacejka" else -sum(ratios)) > np.log(99)
    rms = {k: float(np.sqrt(np.mean(np.square(v)))) for k, v in errors.items()}
    other = "linear" if tyre == "pacejka" else "pacejka"
    assert rms[tyre] < 0.5 * rms[other] and rms[other] > 0.01


def test_tyre_choices_are_validated():
    u = np.zeros(250)
    with pytest.raises(ValueError, match="tyres must be one of linear, pacejka, either"):
        car_refine(u, u, 20.0, 0, (0.7, 0.0, 0.01), tyres="slick")
    with pytest.raises(ValueError, match="tyres must be one of"):
        TunerSettings(tyres="slick")
    assert TunerSettings.from_status({}).tyres == "linear"          # a session recorded before the choice
