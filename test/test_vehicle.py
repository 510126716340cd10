import numpy as np
import pytest
from numpy.testing import assert_allclose

from yaw_retuner.core import NOMINAL, Twin, discrete_matrices, frequency_response, simulate_open_loop
from yaw_retuner.core import steady_state_gain
from yaw_retuner.core.vehicle import VehicleParams, continuous_matrices

from reference import control_plant, paper_matrices

THETAS = [(0.3, 0.0), (0.3, 300.0), (1.1, 0.0), (1.1, 300.0), (0.7, 150.0), (1.0, 0.0), (0.45, 37.5)]


@pytest.mark.parametrize("mu,dm", THETAS)
@pytest.mark.parametrize("vx", [20.0, 12.0, 35.0])
def test_matrices_match_the_paper(mu, dm, vx):
    a, b = discrete_matrices(mu, dm, NOMINAL.with_speed(vx))
    a_ref, b_ref = paper_matrices(mu, dm, vx)
    assert_allclose(a, a_ref, rtol=1e-13, atol=1e-15)
    assert_allclose(b, b_ref, rtol=1e-13)


def test_nominal_matrices_reference_values():
    # Hand-computed from Table I (Cf = 1.42e5, Cr = 2.93e5 N/rad), vx = 20 m/s, Ts = 0.02 s.
    ac, bc = continuous_matrices(1.0, 0.0)
    assert_allclose(ac, [[-(4.35e5) / (1729 * 20), (1.16 * 2.93e5 - 1.49 * 1.42e5) / (1729 * 400) - 1],
                         [(1.16 * 2.93e5 - 1.49 * 1.42e5) / 2483,
                          -(1.49 ** 2 * 1.42e5 + 1.16 ** 2 * 2.93e5) / (2483 * 20)]])
    assert_allclose(ac[0, 0], -12.5795257, rtol=1e-7)
    assert_allclose(ac[1, 1], -14.2874547, rtol=1e-8)
    assert_allclose(bc, [1.42e5 / (1729 * 20), 1.42e5 * 1.49 / 2483])


def test_batch_broadcasts_like_scalars():
    mu = np.array([0.3, 0.8, 1.1])
    dm = np.array([10.0, 200.0, 300.0])
    a, b = discrete_matrices(mu, dm)
    assert a.shape == (3, 2, 2) and b.shape == (3, 2)
    for i in range(3):
        ai, bi = discrete_matrices(mu[i], dm[i])
        assert_allclose(a[i], ai, rtol=0, atol=0)
        assert_allclose(b[i], bi, rtol=0, atol=0)


@pytest.mark.parametrize("mu,dm", THETAS)
def test_frequency_response_matches_python_control(mu, dm):
    import control
    w = np.geomspace(0.05, np.pi / 0.02 * 0.99, 50)
    a, b = discrete_matrices(mu, dm)
    ours = frequency_response(a, b, w, 0.02)
    ref = control.frequency_response(control_plant(mu, dm), w).complex.ravel()
    assert_allclose(ours, ref, rtol=1e-10)


def test_steady_state_gain_is_the_single_track_formula():
    # r/delta = vx / (L (1 + K vx^2)), K = M (lr Cr - lf Cf) / (L^2 Cf Cr) (understeer gradient)
    for mu, dm in THETAS:
        cf, cr, m, L, vx = mu * 1.42e5, mu * 2.93e5, 1729 + dm, 2.65, 20.0
        k = m * (1.16 * cr - 1.49 * cf) / (L ** 2 * cf * cr)
        assert_allclose(steady_state_gain(mu, dm), vx / (L * (1 + k * vx ** 2)), rtol=1e-12)


def test_twin_steps_like_the_batch_simulator():
    rng = np.random.default_rng(0)
    u = rng.normal(0, 0.02, (1, 300))
    a, b = discrete_matrices(0.6, 120.0)
    y_batch = simulate_open_loop(a[None], b[None], u)[0]
    twin = Twin(0.6, 120.0)
    y_step = [twin.yaw_rate]
    for k in range(299):
        y_step.append(twin.step(u[0, k]))
    assert_allclose(y_step, y_batch, rtol=0, atol=0)   # the same arithmetic, bit for bit


def test_twin_against_python_control_simulation():
    import control
    rng = np.random.default_rng(1)
    u = rng.normal(0, 0.02, 250)
    a, b = discrete_matrices(0.9, 50.0)
    y = simulate_open_loop(a[None], b[None], u[None])[0]
    ref = control.forced_response(control_plant(0.9, 50.0), T=np.arange(250) * 0.02, U=u).outputs
    assert_allclose(y, ref, rtol=1e-9, atol=1e-14)


def test_twin_keeps_state_when_theta_changes():
    twin = Twin(1.0, 0.0)
    for _ in range(50):
        twin.step(0.01)
    x = twin.x.copy()
    twin.set_theta(0.4, 200.0)
    assert_allclose(twin.x, x)
    assert (twin.mu, twin.mass_delta) == (0.4, 200.0)


@pytest.mark.parametrize("mu,dm,match", [(0.0, 0.0, "mu"), (-0.1, 0.0, "mu"), (np.nan, 0.0, "mu"),
                                         (1.0, -1.0, "mass_delta"), (1.0, np.inf, "mass_delta")])
def test_bad_theta_is_rejected(mu, dm, match):
    with pytest.raises(ValueError, match=match):
        discrete_matrices(mu, dm)


def test_bad_params_and_steer_are_rejected():
    with pytest.raises(ValueError, match="speed"):
        VehicleParams(speed_mps=0.0)
    with pytest.raises(ValueError, match="steer"):
        Twin().step(float("nan"))
