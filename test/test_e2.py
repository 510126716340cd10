"""E2: closed-loop windows, checked against the plant and PI equations written independently."""
import math

import numpy as np
import pytest
from numpy.testing import assert_allclose

from yaw_retuner.core import tune
from yaw_retuner.core.driver import Driver, DriverProfile, PROFILES, nominal_yaw_gain
from yaw_retuner.core.e2 import E2Spec, generate_e2
from yaw_retuner.core.experiments import generator_for, spec_from_dict

from reference import paper_matrices


@pytest.fixture(scope="module")
def e2():
    return generate_e2(300, seed=8)


def test_shapes_labels_and_in_loop_gains(e2):
    assert e2["u"].shape == e2["y"].shape == (300, 250)
    g = tune(e2["mu"], e2["mass_delta"])
    assert_allclose(e2["kp"], g.kp, rtol=0)
    assert_allclose(e2["ti"], g.ti, rtol=0)
    assert not np.allclose(e2["kp_loop"], e2["kp"])            # mistuned: gains of another car


def test_windows_obey_the_plant_equation(e2):
    # The clean yaw rate of a 2nd-order plant satisfies its ARX relation exactly, whatever the state.
    for i in range(0, 300, 37):
        a, b = paper_matrices(e2["mu"][i], e2["mass_delta"][i])
        d1, d0 = -(a[0, 0] + a[1, 1]), a[0, 0] * a[1, 1] - a[0, 1] * a[1, 0]
        n1, n0 = b[1], a[1, 0] * b[0] - a[0, 0] * b[1]
        y, u = e2["y_clean"][i], e2["u"][i]
        lhs = y[2:] + d1 * y[1:-1] + d0 * y[:-2]
        assert_allclose(lhs, n1 * u[1:-1] + n0 * u[:-2], atol=1e-12)
        assert abs(y[0]) > 0 or abs(y[1]) > 0                   # a running loop, not a zero start


def test_steer_is_the_tustin_pi_of_the_measured_error(e2):
    ts = 0.02
    for i in range(0, 300, 41):
        e = e2["reference"][i] - e2["y"][i]
        u = e2["u"][i]
        kp, ti = e2["kp_loop"][i], e2["ti_loop"][i]
        du = np.diff(u)
        expected = kp * np.diff(e) + kp * ts / (2 * ti) * (e[1:] + e[:-1])
        free = (np.abs(u[1:]) < math.radians(10) - 1e-9) & (np.abs(u[:-1]) < math.radians(10) - 1e-9)
        assert free.mean() > 0.5
        assert_allclose(du[free], expected[free], atol=1e-12)


def test_noise_is_white_with_the_fixed_sigma(e2):
    r = e2["y"] - e2["y_clean"]
    assert np.std(r) == pytest.approx(0.0011, rel=0.02)
    assert abs(np.corrcoef(r[:, 1:].ravel(), r[:, :-1].ravel())[0, 1]) < 0.02


def test_reproducible_and_registered(e2):
    again = generate_e2(300, seed=8)
    for k in e2:
        assert np.array_equal(e2[k], again[k]), k
    spec = E2Spec()
    assert spec_from_dict(spec.to_dict()) == spec
    d = generator_for(spec.to_dict())(5, 1)
    assert d["u"].shape == (5, 250)


def test_low_mass_fraction_moves_that_share_of_the_scenarios_to_the_unloaded_car(e2):
    lo, hi = E2Spec().mass_delta_range
    edge = lo + 0.1 * (hi - lo)
    low = generate_e2(300, seed=8, low_mass_fraction=0.5)
    assert np.mean(e2["mass_delta"] <= edge) < 0.2 and 0.4 < np.mean(low["mass_delta"] <= edge) < 0.7
    moved = low["mass_delta"] != e2["mass_delta"]
    assert np.all(low["mass_delta"][moved] <= edge) and np.all(low["mass_delta"] >= lo)
    assert np.array_equal(low["mu"], e2["mu"]) and np.array_equal(low["kp_loop"], e2["kp_loop"])
    assert_allclose(low["kp"], tune(low["mu"], low["mass_delta"]).kp, rtol=0)   # labels follow the new ΔM
    assert np.array_equal(generate_e2(300, seed=8, low_mass_fraction=0.0)["u"], e2["u"])
    with pytest.raises(ValueError, match="low_mass_fraction"):
        generate_e2(3, seed=1, low_mass_fraction=1.5)
    from yaw_retuner.core.experiments import E1Spec
    with pytest.raises(ValueError, match="E2 option"):
        generator_for(E1Spec().to_dict(), low_mass_fraction=0.2)


def _dither_of(d: dict, ts: float = 0.02) -> np.ndarray:
    """The steer less the PI's output, recovered from the windows: Δd_k = Δu_k − kp Δe_k − kp Ts/(2 Ti) (e_k +
    e_{k−1}) (the PI's trapezoid; its integrator's start cancels), summed from d_0 = 0."""
    e = d["reference"] - d["y"]
    kp, ti = d["kp_loop"][:, None], d["ti_loop"][:, None]
    step = np.diff(d["u"], axis=1) - kp * np.diff(e, axis=1) - kp * ts / (2 * ti) * (e[:, 1:] + e[:, :-1])
    return np.concatenate([np.zeros((len(e), 1)), np.cumsum(step, axis=1)], axis=1)


def test_dither_adds_a_prbs_of_its_amplitude_to_the_steer():
    """Recovered through the loop's own equation, the dither of each window takes exactly the two values ±a
    (a PRBS), both about equally often, switching at random; without a dither nothing is added."""
    a = math.radians(0.5)
    plain = generate_e2(20, seed=3)
    dith = generate_e2(20, seed=3, spec=E2Spec(dither_amplitude_rad=a))
    limit = E2Spec().steer_limit_rad - 2 * a                       # windows where the PI saturates hold its output
    free = [i for i in range(20) if np.max(np.abs(plain["u"][i])) < limit and np.max(np.abs(dith["u"][i])) < limit]
    assert len(free) >= 15
    assert np.max(np.abs(_dither_of(plain)[free])) < 1e-12
    d = _dither_of(dith)[free]
    for row in d:
        levels = np.unique(np.round(row / a, 9))                   # d − d_0: {0, ±2} a, whichever d_0 was
        assert len(levels) == 2 and abs(levels[1] - levels[0]) == pytest.approx(2.0, abs=1e-6), levels
        x = np.where(np.isclose(row, row.max(), atol=1e-9 * a), 1.0, -1.0)   # the PRBS in ±1
        assert abs(x.mean()) < 0.25                                # balanced
        switches = np.count_nonzero(np.diff(x))
        assert 0.25 * len(x) < switches < 0.75 * len(x)            # about one switch every two samples


@pytest.mark.parametrize("kind", PROFILES)
def test_driver_profiles(kind):
    prof = DriverProfile(kind, amplitude_rad=math.radians(2))
    x = Driver(prof, 0.02, np.random.default_rng(0)).run(1500)
    assert x.shape == (1500,) and np.all(np.isfinite(x))
    if kind == "random":
        assert np.sqrt(np.mean(x ** 2)) == pytest.approx(math.radians(2), rel=0.35)
    else:
        assert np.max(np.abs(x)) == pytest.approx(math.radians(2), rel=1e-3)


def test_random_driver_is_stationary_and_band_limited():
    x = Driver(DriverProfile("random", amplitude_rad=0.03, frequency_hz=0.5), 0.02, np.random.default_rng(1),
               batch=4000).run(400)
    assert x[:, 0].std() == pytest.approx(0.03, rel=0.05) and x[:, -1].std() == pytest.approx(0.03, rel=0.05)
    spec = np.abs(np.fft.rfft(x, axis=1)) ** 2
    f = np.fft.rfftfreq(400, 0.02)
    assert spec[:, f > 5].mean() < 1e-3 * spec[:, f < 0.5].mean()


def test_bad_profiles():
    with pytest.raises(ValueError, match="profile"):
        DriverProfile("zigzag")
    with pytest.raises(ValueError, match="amplitude"):
        DriverProfile("sine", amplitude_rad=1.0)
    with pytest.raises(ValueError, match="random generator"):
        Driver(DriverProfile("random"), 0.02)


def test_nominal_gain():
    assert nominal_yaw_gain() == pytest.approx(5.789, rel=1e-3)
