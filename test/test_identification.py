"""Baselines: gray-box PEM, black-box ARX/ARMAX/OE/BJ (cross-checked with SIPPY), VRFT."""
import math

import numpy as np
import pytest
from numpy.testing import assert_allclose
from scipy.signal import lfilter

from yaw_retuner.core import discrete_matrices, frequency_response, generate_e1, tune
from yaw_retuner.identification.blackbox import _innovations, arx, blackbox_fit, pem
from yaw_retuner.identification.graybox import graybox_fit, twin_transfer_function
from yaw_retuner.identification.vrft import vrft_pi

from reference import control_plant

WC = 2 * math.pi * 3.5


@pytest.fixture(scope="module")
def e1():
    return generate_e1(40, seed=21)


def test_twin_transfer_function_is_the_state_space_model():
    import control
    b, a = twin_transfer_function(0.8, 120.0)
    tf = control.ss2tf(control_plant(0.8, 120.0))
    assert_allclose(a, tf.den[0][0] / tf.den[0][0][0], rtol=1e-10)
    assert_allclose(b[1:], tf.num[0][0] / tf.den[0][0][0], rtol=1e-8)


def test_graybox_recovers_theta_exactly_without_noise(e1):
    for i in range(5):
        f = graybox_fit(e1["u"][i], e1["y_clean"][i])
        assert f.converged
        assert f.mu == pytest.approx(e1["mu"][i], rel=1e-6)
        assert f.mass_delta == pytest.approx(e1["mass_delta"][i], rel=1e-5, abs=1e-3)


def test_graybox_with_noise_is_close(e1):
    err = []
    for i in range(40):
        f = graybox_fit(e1["u"][i], e1["y"][i])
        g = tune(f.mu, f.mass_delta)
        err.append(1 - e1["kp"][i] / g.kp)
    assert np.sqrt(np.mean(np.square(err))) < 0.01            # the paper's GB: 0.14 %; ours ~0.3 %


def test_arx_and_oe_recover_a_known_second_order_system():
    a, b = discrete_matrices(0.6, 80.0)
    rng = np.random.default_rng(0)
    u = rng.choice([-1.0, 1.0], 400) * 0.0175
    bt, at = twin_transfer_function(0.6, 80.0)
    y = lfilter(bt, at, u)
    m = arx(u, y, 2)
    assert_allclose(m.a, at, atol=1e-10)
    assert_allclose(m.b, bt, atol=1e-10)
    assert m.frequency_response(WC, 0.02) == pytest.approx(complex(frequency_response(a, b, WC, 0.02)), rel=1e-8)
    oe = pem(u, y, "oe", 2, arx(u, y + rng.normal(0, 1e-4, 400), 2))
    assert_allclose(oe.f, at, atol=1e-6)


def test_blackbox_workflow_on_noisy_windows(e1):
    rng = np.random.default_rng(1)
    err = []
    for i in range(8):
        u_val = rng.choice([-1.0, 1.0], 250) * 0.0175
        bt, at = twin_transfer_function(e1["mu"][i], e1["mass_delta"][i])
        y_val = lfilter(bt, at, u_val)
        y_val = y_val + rng.normal(0, np.sqrt(np.mean(y_val ** 2)) * 10 ** -1.5, 250)
        fit = blackbox_fit(e1["u"][i], e1["y"][i], u_val, y_val)
        assert fit.order in range(1, 6) and fit.model.structure in ("arx", "armax", "oe", "bj")
        assert set(fit.validation_losses) == {"arx", "armax", "oe", "bj"}
        from yaw_retuner.core import tune_from_response
        g = tune_from_response(fit.model.frequency_response(WC, 0.02), 0.02)
        err.append(1 - e1["kp"][i] / g.kp)
    assert np.sqrt(np.mean(np.square(err))) < 0.03


def _sippy_poly(tf):
    num, den = np.asarray(tf.num[0][0], float), np.asarray(tf.den[0][0], float)
    num = np.concatenate([np.zeros(len(den) - len(num)), num])
    return num / den[0], den / den[0]


@pytest.mark.parametrize("structure,orders_key,orders", [("oe", "OE_orders", [2, 2, 0]),
                                                         ("armax", "ARMAX_orders", [2, 2, 2, 0]),
                                                         ("bj", "BJ_orders", [2, 2, 2, 2, 0])])
def test_cross_check_with_sippy(e1, structure, orders_key, orders):
    """SIPPY (independent) fits the same structures: ARX must agree exactly, and our prediction-error
    minimum must be at least as low as SIPPY's on the same criterion."""
    sippy = pytest.importorskip("sippy_unipi")
    compared = 0
    for i in range(6):
        u, y = e1["u"][i], e1["y"][i]
        s_arx = sippy.system_identification(y, u, "ARX", tsample=0.02, ARX_orders=[2, 2, 0])
        ours = arx(u, y, 2)
        assert complex(ours.frequency_response(WC, 0.02)) == pytest.approx(
            complex(s_arx.G(np.exp(1j * WC * 0.02))), rel=1e-9)
        s = sippy.system_identification(y, u, structure.upper(), tsample=0.02, ARMAX_mod="ILLS",
                                        **{orders_key: orders})
        bg, ag = _sippy_poly(s.G)
        ch, dh = _sippy_poly(s.H)
        e_sippy = lfilter(dh, ch, y - lfilter(bg, ag, u))
        mine = pem(u, y, structure, 2, ours)
        e_mine = _innovations(mine, u, y)
        assert np.all(np.isfinite(e_mine))
        if np.all(np.isfinite(e_sippy)):        # SIPPY may return a noise model with unstable inverse
            assert np.mean(e_mine ** 2) <= np.mean(e_sippy ** 2) * (1 + 1e-6)
            compared += 1
        a, b = discrete_matrices(e1["mu"][i], e1["mass_delta"][i])
        g_true = complex(frequency_response(a, b, WC, 0.02))
        assert abs(mine.frequency_response(WC, 0.02) - g_true) / abs(g_true) < 0.03
    assert compared >= 2


def test_vrft_recovers_the_ideal_pi_exactly():
    # A plant for which the reference model is reachable by a PI: P = M / (C0 (1 - M)).
    kp0, ti0, ts = 0.4, 0.15, 0.02
    p = 1 - WC * ts
    al = ts / (2 * ti0)
    b_p, a_p = [0.0, (1 - p) / (kp0 * (1 + al))], [1.0, (al - 1) / (1 + al)]
    rng = np.random.default_rng(3)
    u = rng.choice([-1.0, 1.0], 250) * 0.0175
    y = lfilter(b_p, a_p, u)
    f = vrft_pi(u, y, ts)
    assert f.feasible
    assert f.kp == pytest.approx(kp0, rel=1e-6) and f.ti == pytest.approx(ti0, rel=1e-6)


def test_vrft_on_the_twin_is_biased_like_the_paper(e1):
    ek, et = [], []
    for i in range(40):
        f = vrft_pi(e1["u"][i], e1["y"][i])
        ek.append(1 - e1["kp"][i] / f.kp)
        et.append(1 - e1["ti"][i] / f.ti)
    rk, rt = np.sqrt(np.mean(np.square(ek))) * 100, np.sqrt(np.mean(np.square(et))) * 100
    assert 1 < rk < 8 and 12 < rt < 35                        # paper: 3.80 % and 22.79 %


def test_graybox_with_initial_state_on_closed_loop_windows():
    from yaw_retuner.core.e2 import generate_e2
    d = generate_e2(4, seed=2)
    for i in range(4):
        f = graybox_fit(d["u"][i], d["y_clean"][i], estimate_x0=True)     # a running loop: x0 != 0
        assert f.mu == pytest.approx(d["mu"][i], rel=1e-6)
        assert f.mass_delta == pytest.approx(d["mass_delta"][i], rel=1e-4, abs=1e-2)
        assert f.rms_residual < 1e-9
        assert graybox_fit(d["u"][i], d["y_clean"][i]).rms_residual > 1e-4   # x0 = 0 cannot explain it


def test_vrft_agrees_with_pyvrft_with_the_same_reference_model_and_basis():
    """pyvrft (Eckhard, Boeira) is an independent VRFT: same M(z), PI basis and prefilter L = M(1 − M)."""
    import math

    import scipy.signal as signal
    import vrft

    from yaw_retuner.core.e3 import generate_e3
    from yaw_retuner.core.experiments import generate_e1
    from yaw_retuner.identification.vrft import vrft_pi
    ts = 0.02
    p = 1 - 2 * math.pi * 3.5 * ts
    td = signal.TransferFunction([1 - p], [1, -p], dt=ts)
    lf = signal.TransferFunction([1 - p, -(1 - p)], np.convolve([1, -p], [1, -p]), dt=ts)
    basis = [[signal.TransferFunction([1], [1], dt=ts)], [signal.TransferFunction([ts / 2, ts / 2], [1, -1], dt=ts)]]
    e1, e3 = generate_e1(3, 5), generate_e3(3, 5)
    for u, y in list(zip(e1["u"], e1["y"])) + list(zip(e3["u"], e3["y"])):
        theirs = vrft.design(u[:, None], y[:, None], y[:, None], td, basis, lf).ravel()
        ours = vrft_pi(u, y, ts)
        np.testing.assert_allclose([ours.kp, ours.ki], theirs, rtol=1e-8)


def test_the_fits_of_several_latencies_at_once_are_each_latencys_own_fit_bit_for_bit():
    """`car_lm_latencies` samples the cars of all latencies in one call per iteration; each fit is the one
    `car_lm` makes alone: the same steps, accepted or refused, the same numbers."""
    from yaw_retuner.core.e3 import generate_e3
    from yaw_retuner.identification.graybox import car_lm, car_lm_latencies
    w = generate_e3(4, seed=23)
    for i in range(4):
        u, y, v = w["u"][i], w["y"][i], float(w["speed"][i])
        starts = [(0.6, 50.0, 0.03), (0.9, 200.0, 0.01), (0.75, 0.0, 0.0)]
        for lag in (None, 0.02):
            together = car_lm_latencies(u, y, v, [0, 1, 2], starts, lag, 3)
            for d, start, fit in zip((0, 1, 2), starts, together):
                alone = car_lm(u, y, v, d, start, lag, 3)
                for a, b in zip(fit, alone):
                    np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    with pytest.raises(ValueError, match="iterations"):
        car_lm_latencies(u, y, v, [1], [starts[0]], None, -1)
