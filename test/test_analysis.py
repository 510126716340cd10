import numpy as np
import pytest
from numpy.testing import assert_allclose

from yaw_retuner.core import closed_loop_poles, discrete_matrices, loop_margins, tune

from reference import control_pi, control_plant


def _cases():
    rng = np.random.default_rng(11)
    mu, dm = rng.uniform(0.3, 1.1, 12), rng.uniform(0, 300, 12)
    g = tune(mu, dm)
    scale_kp, scale_ti = rng.uniform(0.5, 2.0, 12), rng.uniform(0.5, 2.0, 12)   # gains off the rule
    return list(zip(mu, dm, g.kp * scale_kp, g.ti * scale_ti))


@pytest.mark.parametrize("mu,dm,kp,ti", _cases())
def test_margins_match_python_control(mu, dm, kp, ti):
    import control
    a, b = discrete_matrices(mu, dm)
    ours = loop_margins(kp, ti, a, b, 0.02)
    gm, pm, wg, wp = control.margin(control_pi(kp, ti) * control_plant(mu, dm))
    assert ours.phase_margin_deg == pytest.approx(pm, abs=1e-6)
    assert ours.crossover_hz == pytest.approx(wp / (2 * np.pi), rel=1e-8)


@pytest.mark.parametrize("mu,dm,kp,ti", _cases()[:5] + [(0.7, 150.0, 40.0, 0.01)])
def test_poles_match_python_control(mu, dm, kp, ti):
    import control
    a, b = discrete_matrices(mu, dm)
    ours = np.sort_complex(closed_loop_poles(kp, ti, a, b, 0.02))
    ref = np.sort_complex(control.poles(control.feedback(control_pi(kp, ti) * control_plant(mu, dm), 1)))
    assert_allclose(ours, ref, atol=1e-9)
    assert loop_margins(kp, ti, a, b, 0.02).stable == (np.max(np.abs(ref)) < 1)


def test_huge_gain_destabilises_and_is_reported():
    a, b = discrete_matrices(0.7, 150.0)
    m = loop_margins(40.0, 0.01, a, b, 0.02)
    assert not m.stable
    assert np.isnan(m.phase_margin_deg) and np.isnan(m.crossover_hz)   # |L| > 1 up to Nyquist


def test_batch_shapes():
    mu = np.array([0.3, 0.7, 1.1])
    g = tune(mu, 0.0)
    a, b = discrete_matrices(mu, 0.0)
    m = loop_margins(g.kp, g.ti, a, b, 0.02)
    assert m.phase_margin_deg.shape == (3,) and m.stable.all()
    assert_allclose(m.phase_margin_deg, 80.0, atol=1e-8)
    assert_allclose(m.crossover_hz, 3.5, rtol=1e-10)
