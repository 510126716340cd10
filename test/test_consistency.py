"""The consistency check: Θ̂ from the gains (R⁻¹ on the twin), Gauss-Newton refinement of the output error with
the initial state fitted as the gray-box does, and the residual in units of σ; the tuner refuses what the twin
cannot explain."""
from dataclasses import replace

import numpy as np
import pytest

from yaw_retuner.core.e2 import E2Spec, generate_e2
from yaw_retuner.core.e3 import E3Spec, generate_e3
from yaw_retuner.core.rule import tune
from yaw_retuner.identification.consistency import TwinInverse, check_consistency, twin_inverse
from yaw_retuner.identification.graybox import output_error
from yaw_retuner.learning.predictor import Predictor
from yaw_retuner.core.scenario import PAPER_TWIN
from yaw_retuner.resources import shipped_model
from yaw_retuner.retuner import TunerSettings, WindowTuner

SIGMA = E2Spec().noise_std


@pytest.fixture(scope="module")
def family():
    return generate_e2(40, 777)


@pytest.fixture(scope="module")
def lagged():
    return generate_e3(30, 8, E3Spec(speed_range=(20.0, 20.0), pacejka_fraction=0.0,
                                     actuator_lag_range=(0.06, 0.06), sensor_delays=(0,)))


def test_the_true_plant_explains_a_clean_closed_loop_window_exactly(family):
    # Windows are cut from a running loop: without the fitted initial state the twin would not fit.
    for i in range(5):
        r = output_error(family["u"][i], family["y_clean"][i], family["mu"][i], family["mass_delta"][i])
        assert np.sqrt(np.mean(r ** 2)) < 1e-9
        r0 = output_error(family["u"][i], family["y_clean"][i], family["mu"][i], family["mass_delta"][i],
                          estimate_x0=False)
        assert np.sqrt(np.mean(r0 ** 2)) > 1e-4


def test_the_inverse_of_the_rule_recovers_friction():
    inv = TwinInverse(points=(161, 61))
    for mu, dm in ((0.35, 40.0), (0.7, 150.0), (1.05, 280.0)):
        g = tune(mu, dm)
        mu_h, _ = inv(float(g.kp), float(g.ti))
        assert abs(mu_h - mu) <= 0.006            # the grid's spacing in μ is 0.005
    assert twin_inverse() is twin_inverse()       # built once


def test_in_family_windows_pass_with_an_accurate_plant_estimate(family):
    cs = [check_consistency(family["u"][i], family["y"][i], family["kp"][i], family["ti"][i], SIGMA, steps=1)
          for i in range(40)]
    ratio = np.array([c.ratio for c in cs])
    assert np.mean(ratio <= TunerSettings.consistency_limit) >= 0.95
    assert np.median(np.abs(np.array([c.mu for c in cs]) - family["mu"])) < 0.01
    before = np.abs(np.array([c.mass_delta_gains for c in cs]) - family["mass_delta"])
    after = np.abs(np.array([c.mass_delta for c in cs]) - family["mass_delta"])
    assert np.median(after) < np.median(before)   # the refinement pays for ΔM, which the gains barely show


def test_a_car_with_60_ms_of_actuator_lag_is_not_the_twin(lagged):
    ratio = np.array([check_consistency(lagged["u"][i], lagged["y"][i], lagged["kp"][i], lagged["ti"][i], SIGMA,
                                        steps=1).ratio for i in range(30)])
    assert np.mean(ratio > TunerSettings.consistency_limit) >= 0.9


def test_bad_noise_level_is_refused():
    with pytest.raises(ValueError, match="σ must be > 0"):
        check_consistency(np.zeros(250), np.zeros(250), 0.2, 0.07, 0.0)
    with pytest.raises(ValueError, match="consistency_limit"):
        TunerSettings(consistency_limit=-1.0)


def _feed(tuner, u, y, t0=0):
    res = None
    for k in range(len(u)):
        s = t0 + k * 20_000_000
        tuner.add(s, "u", float(u[k]))
        res = tuner.add(s, "y", float(y[k])) or res
    return res


def test_the_tuner_refuses_the_lagged_car_and_publishes_the_twins_estimate_otherwise(family, lagged):
    p = Predictor(shipped_model(PAPER_TWIN.tuner_model), experiment="e2", threads=1)
    checks = TunerSettings(min_steer_frequency_hz=0.0)
    ok = _feed(WindowTuner(p, checks), family["u"][0], family["y"][0])
    assert ok.reason is None and set(ok.plant) == {"mu", "mass_delta", "residual_ratio", "kp_network",
                                                   "ti_network", "lateral_fraction", "phase_margin_deg",
                                                   "crossover_hz"}
    assert abs(ok.plant["mu"] - family["mu"][0]) < 0.05
    assert abs(ok.plant["phase_margin_deg"] - 80) < 3 and abs(ok.plant["crossover_hz"] / 3.5 - 1) < 0.1
    assert (ok.kp, ok.ti) == (ok.plant["kp_network"], ok.plant["ti_network"])        # the default: the network's
    refined = _feed(WindowTuner(p, replace(checks, refined_gains=True)), family["u"][0], family["y"][0])
    g = tune(refined.plant["mu"], refined.plant["mass_delta"])
    assert (refined.kp, refined.ti) == (refined.plant["kp_refined"], refined.plant["ti_refined"]) \
        == (float(g.kp), float(g.ti))
    bad = [_feed(WindowTuner(p, checks), lagged["u"][i], lagged["y"][i]) for i in range(5)]
    assert sum("not a plant of the model's family" in (r.reason or "") for r in bad) >= 4
    off = _feed(WindowTuner(p, replace(checks, consistency_limit=0.0)), lagged["u"][0], lagged["y"][0])
    assert "family" not in (off.reason or "")     # 0 switches the check off


@pytest.mark.parametrize("mu, md", [(0.7, 150.0), (0.3, 300.0), (1.1, 0.0), (0.05, 2000.0), (3.0, 0.0)])
def test_the_fast_twin_matrices_and_batched_residuals_equal_the_plain_ones(family, mu, md):
    from yaw_retuner.core.vehicle import TwinMatrices, discrete_matrices
    from yaw_retuner.identification.graybox import output_errors
    a, b = discrete_matrices(np.array([mu]), np.array([md]))
    a2, b2 = TwinMatrices()(np.array([mu]), np.array([md]))
    np.testing.assert_allclose(a2, a, rtol=1e-12, atol=1e-15)
    np.testing.assert_allclose(b2, b, rtol=1e-12, atol=1e-15)
    u, y = family["u"][0], family["y"][0]
    both = output_errors(u, y, np.array([mu, 0.7]), np.array([md, 150.0]), matrices=TwinMatrices())
    np.testing.assert_allclose(both[0], output_error(u, y, mu, md), rtol=0, atol=1e-12)
