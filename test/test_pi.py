import math

import numpy as np
import pytest
from numpy.testing import assert_allclose

from yaw_retuner.core import PIController, run_closed_loop, tune, Twin
from yaw_retuner.core.car import Cars, Plants
from yaw_retuner.core.pi import pi_frequency_response

from reference import control_pi

LIMIT = math.radians(10)


def test_unsaturated_pi_is_the_tustin_transfer_function():
    import control
    rng = np.random.default_rng(2)
    e = rng.normal(0, 0.01, 400)
    pi = PIController(0.35, 0.12)
    u = [pi.step(x) for x in e]
    ref = control.forced_response(control_pi(0.35, 0.12), T=np.arange(400) * 0.02, U=e).outputs
    assert_allclose(u, ref, rtol=1e-10, atol=1e-15)


def test_frequency_response_matches_python_control():
    import control
    w = np.geomspace(0.1, 150, 40)
    assert_allclose(pi_frequency_response(0.4, 0.2, w, 0.02),
                    control.frequency_response(control_pi(0.4, 0.2), w).complex.ravel(), rtol=1e-10)


def test_not_the_papers_lag():
    # A PI integrates: a constant error makes the output grow without bound (until saturation).
    pi = PIController(0.3, 0.1)
    u = [pi.step(0.001) for _ in range(2000)]
    assert u[0] == pytest.approx(0.3 * 0.001 * (1 + 0.02 / 0.2))
    assert u[-1] > 20 * u[0]


def test_saturation_and_anti_windup():
    pi = PIController(0.5, 0.1)
    u = [pi.step(1.0) for _ in range(500)]               # huge error: saturates at +10 deg
    assert max(u) == pytest.approx(LIMIT) and pi.saturated
    # Without anti-windup the integrator would hold ~500 * 0.5 * 0.02/0.1 = 50 rad; clamped it stays small.
    assert pi.integrator < LIMIT
    # Reversing the error leaves saturation within a few samples rather than after an unwinding.
    u2 = [pi.step(-0.05) for _ in range(5)]
    assert u2[-1] < LIMIT


def test_bumpless_swap():
    rng = np.random.default_rng(3)
    e = rng.normal(0, 0.02, 60)
    a, b = PIController(0.3, 0.1), PIController(0.3, 0.1)
    for x in e[:40]:
        a.step(x)
        b.step(x)
    b.set_gains(0.6, 0.25)
    assert b.gains == (0.6, 0.25)
    assert b.step(e[40]) == a.step(e[40])           # the swap step outputs what the old gains give
    assert (b.kp, b.ti) == (0.6, 0.25)
    # After the swap the controller integrates with the new gains from where the output was.
    u_prev = b.step(e[41])
    kp, ti = 0.6, 0.25
    # u_41 = kp e_41 + I_40' + kp Ts/(2Ti)(e_41 + e_40), with kp e_40 + I_40' = u_40
    b2 = PIController(0.3, 0.1)
    for x in e[:40]:
        b2.step(x)
    u40 = b2.step(e[40])
    i40 = u40 - kp * e[40]
    assert u_prev == pytest.approx(kp * e[41] + i40 + kp * 0.02 / (2 * ti) * (e[41] + e[40]), rel=1e-12)


@pytest.mark.parametrize("kp,ti", [(0.0, 0.1), (-1.0, 0.1), (float("nan"), 0.1), (0.3, 0.0),
                                   (0.3, float("inf")), (0.3, -2.0)])
def test_invalid_gains_are_rejected_and_the_old_ones_stay(kp, ti):
    pi = PIController(0.3, 0.1)
    with pytest.raises(ValueError):
        pi.set_gains(kp, ti)
    assert pi.gains == (0.3, 0.1)
    with pytest.raises(ValueError):
        PIController(kp, ti)


def test_closed_loop_batch_equals_per_step_nodes():
    rng = np.random.default_rng(4)
    mu, dm = np.array([0.4, 1.0]), np.array([250.0, 0.0])
    g = tune(mu, dm)
    n = 300
    ref = np.repeat(0.2 * np.sin(np.arange(n) * 0.02 * 2 * np.pi * 0.5)[None], 2, axis=0)
    noise = rng.normal(0, 0.0011, (2, n))
    run = run_closed_loop(Cars(Plants.make(mu, dm, model="paper")), ref, g.kp, g.ti, 0.02, noise=noise)
    for i in range(2):
        twin, pi = Twin(mu[i], dm[i]), PIController(g.kp[i], g.ti[i])
        u, y = [], []
        for k in range(n):
            y.append(twin.yaw_rate + noise[i, k])
            u.append(pi.step(ref[i, k] - y[-1]))
            twin.step(u[-1])
        assert_allclose(u, run.u[i], rtol=0, atol=0)
        assert_allclose(y, run.y[i], rtol=0, atol=0)


def test_closed_loop_tracks_with_the_rule_gains():
    mu, dm = np.array([0.7]), np.array([150.0])
    g = tune(mu, dm)
    ref = np.full((1, 200), 0.1)
    run = run_closed_loop(Cars(Plants.make(mu, dm, model="paper")), ref, g.kp, g.ti, 0.02)
    assert run.y_clean[0, -1] == pytest.approx(0.1, rel=1e-3)    # integral action: no steady-state error
    assert run.y_clean[0].max() < 0.1 * 1.05                       # 80 deg margin: almost no overshoot


def test_pi_update_on_floats_equals_the_array_path_bit_for_bit():
    """The controller node's PI steps floats, the batch simulations arrays: the same numbers, saturated or not,
    integrating or held, NaN passed on."""
    from yaw_retuner.core.pi import pi_update
    rng = np.random.default_rng(5)
    n = 4000
    args = [rng.normal(0, 0.2, n), rng.normal(0, 0.3, n), rng.normal(0, 0.3, n), rng.uniform(0.05, 3.0, n),
            rng.uniform(0.01, 1.0, n)]
    args[0][:5] = [0.3, -0.3, math.nan, 0.0, 0.17]                   # saturating both ways, NaN, the limit itself
    u_arr, i_arr = pi_update(*args, 0.02, 0.175)
    held = 0
    for k in range(n):
        u, i = pi_update(*(float(a[k]) for a in args), 0.02, 0.175)
        assert isinstance(u, float) and isinstance(i, float)
        assert (u == u_arr[k] or (math.isnan(u) and math.isnan(u_arr[k]))), k
        assert (i == i_arr[k] or (math.isnan(i) and math.isnan(i_arr[k]))), k
        held += i == float(args[0][k])
    assert np.sum(np.abs(u_arr) >= 0.175) > 100 and held > 50          # both branches taken often
