import numpy as np
import pytest
from numpy.testing import assert_allclose

from yaw_retuner.core import NOMINAL, LoopShapingSpec, discrete_matrices, loop_margins, tune
from yaw_retuner.core.rule import tune_from_response

from reference import control_pi, control_plant, rule_via_control

# (mu, mass_delta, speed): the corners and centre of the E1 range, the nominal car, other speeds.
TABLE = [(0.3, 0.0, 20), (0.3, 300.0, 20), (1.1, 0.0, 20), (1.1, 300.0, 20), (0.7, 150.0, 20), (1.0, 0.0, 20),
         (0.55, 75.0, 20), (0.3, 0.0, 12), (1.1, 300.0, 12), (0.7, 150.0, 30), (1.1, 0.0, 35)]

# Regression table: docs/design.md §4 evaluated with python-control (reference.rule_via_control), 10 digits.
REFERENCE = {(0.3, 0.0): (0.8016703138, 0.3872693840), (0.3, 300.0): (0.8016938501, 0.3729776010),
             (1.1, 0.0): (0.1887344102, 0.0636815657), (1.1, 300.0): (0.1884314810, 0.0625566961),
             (0.7, 150.0): (0.3168629745, 0.1149247852)}


@pytest.mark.parametrize("mu,dm,vx", TABLE)
def test_rule_matches_independent_implementation(mu, dm, vx):
    res = tune(mu, dm, NOMINAL.with_speed(vx))
    kp_ref, ti_ref, phi_ref = rule_via_control(mu, dm, vx)
    assert res.feasible
    assert_allclose([res.kp, res.ti], [kp_ref, ti_ref], rtol=1e-9)
    assert_allclose(res.controller_phase_deg, phi_ref, rtol=1e-9)


@pytest.mark.parametrize("mu,dm,vx", TABLE)
def test_rule_gains_give_80_deg_at_3p5_hz_and_a_stable_loop(mu, dm, vx):
    import control
    res = tune(mu, dm, NOMINAL.with_speed(vx))
    loop = control_pi(float(res.kp), float(res.ti)) * control_plant(mu, dm, vx)
    gm, pm, wg, wp = control.margin(loop)
    assert pm == pytest.approx(80.0, abs=1e-6)
    assert wp / (2 * np.pi) == pytest.approx(3.5, abs=1e-6)
    closed = control.feedback(loop, 1)
    assert np.max(np.abs(control.poles(closed))) < 1.0


@pytest.mark.parametrize("theta,gains", sorted(REFERENCE.items()))
def test_reference_values(theta, gains):
    res = tune(*theta)
    assert_allclose([res.kp, res.ti], gains, rtol=1e-9)


def test_rule_over_the_whole_range_is_feasible_with_the_documented_bounds():
    mu, dm = np.meshgrid(np.linspace(0.3, 1.1, 41), np.linspace(0, 300, 31))
    res = tune(mu, dm)
    assert res.kp.shape == mu.shape and np.all(res.feasible)
    assert 0.18 < res.kp.min() < 0.19 and 0.80 < res.kp.max() < 0.81
    assert 0.062 < res.ti.min() < 0.063 and 0.386 < res.ti.max() < 0.388


def test_vectorised_equals_scalar():
    rng = np.random.default_rng(5)
    mu, dm = rng.uniform(0.3, 1.1, 200), rng.uniform(0, 300, 200)
    batch = tune(mu, dm)
    for i in range(0, 200, 37):
        one = tune(mu[i], dm[i])
        assert np.ndim(one.kp) == 0
        assert one.kp == batch.kp[i] and one.ti == batch.ti[i]


def test_infeasible_target_is_flagged_never_silent():
    res = tune(0.01, 0.0)                       # almost no grip: the plant lags too little at 3.5 Hz
    assert not res.feasible and np.isnan(res.kp) and np.isnan(res.ti)
    res = tune(np.array([0.01, 0.7]), np.array([0.0, 150.0]))
    assert list(res.feasible) == [False, True] and np.isnan(res.kp[0]) and np.isfinite(res.kp[1])
    # A target that needs phase lead from a PI: 80 deg at 20 Hz.
    assert not tune(0.7, 150.0, spec=LoopShapingSpec(crossover_hz=20.0)).feasible


def test_other_targets_are_met():
    spec = LoopShapingSpec(crossover_hz=2.0, phase_margin_deg=60.0)
    res = tune(0.8, 100.0, spec=spec)
    a, b = discrete_matrices(0.8, 100.0)
    m = loop_margins(res.kp, res.ti, a, b, 0.02)
    assert m.phase_margin_deg == pytest.approx(60.0, abs=1e-6)
    assert m.crossover_hz == pytest.approx(2.0, abs=1e-6)


def test_bad_specs_are_rejected():
    with pytest.raises(ValueError, match="phase margin"):
        LoopShapingSpec(phase_margin_deg=0.0)
    with pytest.raises(ValueError, match="crossover"):
        LoopShapingSpec(crossover_hz=float("nan"))
    with pytest.raises(ValueError, match="Nyquist"):
        tune_from_response(1 + 0j, 0.02, LoopShapingSpec(crossover_hz=30.0))


def test_the_family_path_on_the_paper_twin_is_the_twins_closed_form():
    """`tune_plants` on "paper" plants (the family's representation) gives `tune`'s gains (the paper's closed form
    on the twin's state-space response, which the E1/E2 labels come from) within 1e-12, at the twin's speed and
    at others."""
    from yaw_retuner.core.car import Plants
    from yaw_retuner.core.rule import tune_plants
    rng = np.random.default_rng(2)
    m = 1000
    mu, dm, vx = rng.uniform(0.3, 1.1, m), rng.uniform(0, 300, m), rng.uniform(10, 35, m)
    family = tune_plants(Plants.make(mu, dm, np.full(m, NOMINAL.speed_mps), model="paper"))
    twin = tune(mu, dm, NOMINAL)
    assert np.array_equal(family.feasible, twin.feasible) and family.feasible.all()
    assert_allclose(family.kp, twin.kp, rtol=1e-12)
    assert_allclose(family.ti, twin.ti, rtol=1e-12)
    moving = tune_plants(Plants.make(mu[:50], dm[:50], vx[:50], model="paper"))
    at_speed = [tune(a, b, NOMINAL.with_speed(v)) for a, b, v in zip(mu[:50], dm[:50], vx[:50])]
    assert_allclose(moving.kp, [r.kp for r in at_speed], rtol=1e-12)
    assert_allclose(moving.ti, [r.ti for r in at_speed], rtol=1e-12)
