"""The real-car family: sampling, actuator, latency, Pacejka tyres, and the rule on it."""
import numpy as np
import pytest
from numpy.testing import assert_allclose
from scipy.integrate import solve_ivp

from yaw_retuner.core.analysis import loop_margins_tf
from yaw_retuner.core.car import (ACTUATOR_LAG_RANGE, GRAVITY, SENSOR_DELAYS, SPEED_RANGE, Cars, Plants,
                                  pacejka_forces, pacejka_rates, sampled_matrices,
                                  transfer_functions)
from yaw_retuner.core.rule import tune_plants
from yaw_retuner.core.vehicle import NOMINAL, continuous_matrices, discrete_matrices

from reference import car_continuous, car_rule_via_control, control_car, control_pi

# The rule's reference table (docs/design.md): mu, dm, vx, tau [s], d -> kp, Ti [s], fc [Hz], reduced.
TABLE = [(0.7, 150, 20, 0.0, 0, 0.35341, 0.12127, 3.500, False),
         (0.3, 0, 20, 0.0, 0, 0.83455, 0.36401, 3.500, False),
         (1.1, 300, 20, 0.0, 0, 0.22633, 0.07294, 3.500, False),
         (0.4, 100, 20, 0.030, 0, 0.41060, 0.86522, 2.090, True),
         (0.4, 100, 20, 0.0, 1, 0.42848, 0.76246, 2.368, True),
         (0.4, 100, 35, 0.0, 0, 0.61752, 0.51104, 3.500, False),
         (1.1, 0, 10, 0.0, 0, 0.24744, 0.04198, 3.500, False),
         (0.9, 0, 28, 0.020, 1, 0.20737, 0.78574, 2.299, True),
         (0.3, 300, 35, 0.030, 2, 0.23249, 1.60296, 1.133, True)]

CORNERS = [(mu, dm, vx, tau, d) for mu in (0.3, 1.1) for dm in (0.0, 300.0) for vx in SPEED_RANGE
           for tau in ACTUATOR_LAG_RANGE for d in (0, 2)]


def _plants(rows, tyre="linear"):
    r = np.array(rows, dtype=float)
    return Plants.make(r[:, 0], r[:, 1], r[:, 2], r[:, 3], r[:, 4].astype(int), tyre)


def _random_plants(m, seed, tyre="linear"):
    rng = np.random.default_rng(seed)
    return Plants.make(rng.uniform(0.3, 1.1, m), rng.uniform(0, 300, m), rng.uniform(*SPEED_RANGE, m),
                       rng.uniform(*ACTUATOR_LAG_RANGE, m), rng.integers(0, 3, m), tyre)


def test_rule_reference_table():
    res = tune_plants(_plants([row[:5] for row in TABLE]))
    ref = np.array([row[5:8] for row in TABLE])
    assert np.all(res.feasible)
    assert_allclose(res.kp, ref[:, 0], rtol=2e-4)                   # the table has 5 significant digits
    assert_allclose(res.ti, ref[:, 1], rtol=2e-4)
    assert_allclose(res.crossover_hz, ref[:, 2], atol=6e-4)
    assert list(res.crossover_reduced) == [row[8] for row in TABLE]


def test_rule_agrees_with_an_independent_implementation_over_the_family():
    rows = CORNERS + [tuple(r) for r in np.array([
        np.random.default_rng(3).uniform(lo, hi, 40) for lo, hi in
        ((0.3, 1.1), (0, 300), SPEED_RANGE, ACTUATOR_LAG_RANGE, (0, 2.999))]).T]
    rows = [(mu, dm, vx, tau, int(d)) for mu, dm, vx, tau, d in rows]
    res = tune_plants(_plants(rows))
    assert np.all(res.feasible)
    assert res.crossover_reduced.any() and not res.crossover_reduced.all()
    for i, row in enumerate(rows):
        kp, ti, fc = car_rule_via_control(*row)
        assert_allclose([res.kp[i], res.ti[i], res.crossover_hz[i]], [kp, ti, fc], rtol=1e-4, err_msg=str(row))


def _bisected_crossover(tf, spec, rows):
    """The reduced crossover as the rule found it before its search was vectorised: the grid scan, then 60
    halvings of the bracket, one look-up each (a reference, not the product's code)."""
    import math
    from yaw_retuner.core.rule import MIN_CONTROLLER_LAG_DEG, MIN_CROSSOVER_HZ
    target, limit = math.radians(-180.0 + spec.phase_margin_deg), -math.radians(MIN_CONTROLLER_LAG_DEG)
    w_min = 2.0 * math.pi * min(MIN_CROSSOVER_HZ, spec.crossover_hz)
    ws = np.geomspace(w_min, spec.omega_c, 65)
    below = np.linspace(1e-3 * w_min, w_min, 17)[:-1]
    curve = tf.phase_curve(np.concatenate([below, ws]))
    ok = target - (curve.curve[rows][:, below.size:] - ws * tf.ts_s * tf.delay[rows, None]) <= limit
    j = ws.size - 1 - np.argmax(ok[:, ::-1], axis=1)
    lo, hi = np.log(ws[j]), np.log(ws[np.minimum(j + 1, ws.size - 1)])
    for _ in range(60):
        mid = 0.5 * (lo + hi)
        good = target - curve.at(np.exp(mid), rows) <= limit
        lo, hi = np.where(good, mid, lo), np.where(good, hi, mid)
    return np.exp(lo) / (2 * math.pi)


def test_the_reduced_crossovers_search_equals_sixty_halvings_on_the_table_and_1000_random_plants():
    from yaw_retuner.core.rule import DEFAULT_SPEC
    rng = np.random.default_rng(11)
    m = 1000
    plants = [_plants([row[:5] for row in TABLE]),
              Plants.make(rng.uniform(0.3, 1.1, m), rng.uniform(0, 300, m), rng.uniform(*SPEED_RANGE, m),
                          rng.uniform(*ACTUATOR_LAG_RANGE, m), rng.integers(0, 3, m), "linear")]
    for p in plants:
        res = tune_plants(p)
        rows = np.flatnonzero(res.crossover_reduced)
        assert rows.size > 0
        ref = _bisected_crossover(transfer_functions(p), DEFAULT_SPEC, rows)
        assert_allclose(res.crossover_hz[rows], ref, rtol=1e-9)


def test_gains_meet_the_margin_at_every_crossover_python_control():
    import control
    rows = CORNERS + [row[:5] for row in TABLE]
    plants = _plants(rows)
    res = tune_plants(plants)
    ours = loop_margins_tf(res.kp, res.ti, transfer_functions(plants))
    for i, row in enumerate(rows):
        loop = control_pi(float(res.kp[i]), float(res.ti[i])) * control_car(*row)
        _, pms, _, _, wcs, _ = control.stability_margins(loop, returnall=True)
        pms, wcs = np.atleast_1d(pms), np.atleast_1d(wcs)
        assert ours.crossovers[i] >= 1, row
        k = np.argmin(pms)
        assert ours.phase_margin_deg[i] == pytest.approx(pms[k], abs=1e-6), row
        assert ours.crossover_hz[i] == pytest.approx(wcs[k] / (2 * np.pi), rel=1e-6), row
        # The rule's own crossover carries exactly 80 deg; any other crossover has at least that.
        assert np.all(pms >= 80.0 - 1e-4), row
        j = np.argmin(np.abs(wcs / (2 * np.pi) - res.crossover_hz[i]))
        assert pms[j] == pytest.approx(80.0, abs=1e-4) and wcs[j] / (2 * np.pi) == pytest.approx(
            res.crossover_hz[i], rel=1e-6), row
        assert bool(ours.stable[i]) == bool(np.all(np.abs(control.poles(control.feedback(loop, 1))) < 1.0))
        assert ours.stable[i]


def test_transfer_function_matches_python_control():
    rows = CORNERS[::5] + [row[:5] for row in TABLE]
    tf = transfer_functions(_plants(rows))
    w = np.array([0.3, 5.0, 2 * np.pi * 3.5, 60.0])
    for i, row in enumerate(rows):
        ref = control_car(*row)(np.exp(1j * w * 0.02))
        assert_allclose(tf.response(w[None, :], index=np.array([[i]]))[0], np.ravel(ref), rtol=1e-9)


def test_exact_discretisation_matches_a_fine_step_integration():
    rng = np.random.default_rng(1)
    u = np.radians(1.0) * rng.standard_normal(60)
    for mu, dm, vx, tau in [(0.3, 0.0, 10.0, 0.03), (1.1, 300.0, 35.0, 0.0), (0.7, 150.0, 20.0, 0.012)]:
        cars = Cars(Plants.make(mu, dm, vx, tau))
        ours = []
        for uk in u:
            ours.append(cars.yaw_rate[0])
            cars.step(uk)
        a, b, c = car_continuous(mu, dm, vx, tau)
        x = np.zeros(len(a))
        ref = []
        for uk in u:
            ref.append(x[1])
            x = solve_ivp(lambda t, s: a @ s + b[:, 0] * uk, (0, 0.02), x, rtol=1e-12, atol=1e-14).y[:, -1]
        assert_allclose(ours, ref, rtol=1e-7, atol=1e-11)


def test_pacejka_linearisation_at_zero_slip_is_the_linear_car():
    plants = _random_plants(6, 2, "pacejka")
    ac, bc = continuous_matrices(plants.mu, plants.mass_delta, NOMINAL, speed=plants.speed)
    h = 1e-7
    zero = np.zeros(len(plants))
    for col, (db, dr, dd) in enumerate([(h, 0, 0), (0, h, 0), (0, 0, h)]):
        up = np.array(pacejka_rates(plants, zero + db, zero + dr, zero + dd))
        dn = np.array(pacejka_rates(plants, zero - db, zero - dr, zero - dd))
        jac = (up - dn).T / (2 * h)                                       # (M, 2)
        want = ac[:, :, col] if col < 2 else bc
        assert_allclose(jac, want, rtol=1e-7, atol=1e-9)
    # and a small-signal Pacejka run stays on the linear car (exact vs RK4 of the nearly linear car)
    u = np.radians(0.01) * np.sin(np.arange(100) * 0.3)
    lin, pac = Cars(Plants.make(0.7, 100.0, 20.0, 0.01, 1)), Cars(Plants.make(0.7, 100.0, 20.0, 0.01, 1, "pacejka"))
    y_lin, y_pac = [], []
    for uk in u:
        y_lin.append(lin.measured()[0])
        y_pac.append(pac.measured()[0])
        lin.step(uk)
        pac.step(uk)
    assert np.max(np.abs(np.subtract(y_pac, y_lin))) < 2e-5 * np.max(np.abs(y_lin))


def test_the_family_is_stable_over_its_range():
    grid = np.array(np.meshgrid(np.linspace(0.3, 1.1, 5), np.linspace(0, 300, 3), np.linspace(*SPEED_RANGE, 6),
                                np.linspace(*ACTUATOR_LAG_RANGE, 4))).reshape(4, -1)
    ad, _ = sampled_matrices(Plants.make(*grid))
    assert np.max(np.abs(np.linalg.eigvals(ad))) < 1.0


def test_batch_and_per_step_simulations_agree_sample_for_sample():
    plants = _random_plants(8, 4, np.array(["linear", "pacejka"] * 4))
    rng = np.random.default_rng(0)
    u = np.radians(2.0) * rng.standard_normal((8, 120))
    batch = Cars(plants)
    ys = np.empty((8, 120))
    for k in range(120):
        ys[:, k] = batch.measured()
        batch.step(u[:, k])
    for i in range(8):
        one, arrays = Cars(plants.subset([i])), Cars(plants.subset([i]))   # a float steer: the float path
        y1 = np.empty(120)
        for k in range(120):
            y1[k] = one.measured()[0]
            assert arrays.measured()[0] == y1[k]
            one.step(float(u[i, k]))
            arrays.step(u[i, k:k + 1])
            assert np.array_equal(one.x, arrays.x) and np.array_equal(one.history, arrays.history)
        if plants.pacejka[i]:      # one Pacejka plant runs on floats and math's sin/atan: NumPy's differ in a last bit
            assert_allclose(y1, ys[i], rtol=1e-12, atol=1e-15 * np.max(np.abs(ys[i])))
        else:
            assert np.array_equal(y1, ys[i])


@pytest.mark.parametrize("lag", [0.0, 0.001, 0.02])         # no actuator, one whose first substep is split, the demo's
def test_one_pacejka_plant_on_floats_follows_the_batch_over_a_long_drive(lag):
    # The plant node's one car runs RK4 on Python floats (5-10x faster than arrays of one); the batch path of the
    # data sets is the reference: the same stages, the same order, within rounding over 3,000 samples.
    one = Cars(Plants.make([0.6], [50.0], [20.0], [lag], [1], ["pacejka"]))
    two = Cars(Plants.make([0.6, 0.6], [50.0, 50.0], [20.0, 20.0], [lag, lag], [1, 1], ["pacejka", "pacejka"]))
    u = np.radians(1.5) * np.random.default_rng(4).standard_normal(3000)
    y1, y2 = np.empty(3000), np.empty(3000)
    for k in range(3000):
        y1[k], y2[k] = one.measured()[0], two.measured()[0]
        one.step(u[k])
        two.step(u[k])
    assert_allclose(y1, y2, rtol=0, atol=1e-13 * np.max(np.abs(y2)))
    assert_allclose(one.x[0], two.x[0], rtol=1e-12)
    assert np.max(np.abs(y2)) > 0.05                             # a drive that turns


def test_latency_delays_the_reading_by_whole_samples():
    u = np.radians(1.0) * np.random.default_rng(5).standard_normal(50)
    runs = {}
    for d in SENSOR_DELAYS:
        cars = Cars(Plants.make(0.6, 50.0, 25.0, 0.01, d))
        runs[d] = [cars.measured()[0] for _ in [0] for uk in u if cars.step(uk) is None]
    # reading k of delay d is reading k-d of delay 0 (the loop above steps before reading after the first)
    assert_allclose(runs[1][1:], runs[0][:-1], rtol=0, atol=0)
    assert_allclose(runs[2][2:], runs[0][:-2], rtol=0, atol=0)


def test_the_twin_transfer_function_is_python_controls_wherever_it_is_used():
    # One expansion of the twin's N/D (vehicle.twin_polynomials) serves the gray-box fit, the loop poles and
    # margins and the "paper" plants; checked against python-control's Euler sampling of the textbook car.
    import control
    from yaw_retuner.core.analysis import closed_loop_poles, closed_loop_poles_tf
    from yaw_retuner.core.car import twin_transfer_functions
    from yaw_retuner.core.vehicle import twin_polynomials
    from yaw_retuner.identification.graybox import twin_transfer_function
    rows = [(mu, dm, vx) for mu in (0.3, 1.1) for dm in (0.0, 300.0) for vx in (10.0, 20.0, 35.0)]
    rows.append((0.7, 150.0, 20.0))
    r = np.array(rows)
    a, b = discrete_matrices(r[:, 0], r[:, 1], speed=r[:, 2])
    num, den = twin_polynomials(a, b)
    paper = transfer_functions(Plants.make(r[:, 0], r[:, 1], r[:, 2], model="paper"))
    twin = twin_transfer_functions(a, b, NOMINAL.ts_s)
    for tf in (paper, twin):
        assert np.array_equal(tf.num[:, :3], num) and np.array_equal(tf.den[:, :3], den)
        assert not tf.num[:, 3].any() and not tf.den[:, 3].any() and not tf.delay.any()     # times z/z
    for i, (mu, dm, vx) in enumerate(rows):
        ac, bc, cc = car_continuous(mu, dm, vx)
        ref = control.ss2tf(control.sample_system(control.ss(ac, bc, cc, [[0.0]]), NOMINAL.ts_s, method="euler"))
        rn, rd = np.asarray(ref.num[0][0]), np.asarray(ref.den[0][0])
        assert_allclose(den[i], rd / rd[0], rtol=0, atol=1e-12)
        assert_allclose(num[i, 1:], rn[-2:] / rd[0], rtol=0, atol=1e-12)
        assert num[i, 0] == 0.0 and (rn.size == 2 or abs(rn[0]) < 1e-12)
        bz, az = twin_transfer_function(mu, dm, NOMINAL.with_speed(vx))
        assert np.array_equal(bz, num[i]) and np.array_equal(az, den[i])
    kp, ti = np.linspace(0.2, 0.8, len(rows)), np.linspace(0.05, 0.5, len(rows))
    poles = np.sort_complex(closed_loop_poles(kp, ti, a, b, NOMINAL.ts_s))
    poles_tf = closed_loop_poles_tf(kp, ti, paper)
    at_zero = np.argmin(np.abs(poles_tf), axis=1)                      # z/z: one more root, at 0
    assert_allclose(poles_tf[np.arange(len(rows)), at_zero], 0.0, atol=1e-12)
    rest = np.sort_complex(np.array([np.delete(p, j) for p, j in zip(poles_tf, at_zero)]))
    assert_allclose(poles, rest, atol=1e-12)


def test_paper_model_steps_exactly_like_the_euler_twin():
    from yaw_retuner.core.vehicle import advance
    a, b = discrete_matrices(0.55, 120.0)
    cars = Cars(Plants.make(0.55, 120.0, model="paper"))
    x = np.zeros(2)
    for uk in np.radians(1.0) * np.random.default_rng(2).standard_normal(200):
        assert cars.measured()[0] == x[1]
        cars.step(uk)
        x = advance(a, b, x, uk)


def _hold(plants, steer, seconds):
    cars = Cars(plants)
    x = []
    for _ in range(int(round(seconds / 0.02))):
        cars.step(steer)
        x.append(cars.x[:, :2].copy())
    return cars, np.array(x)                                         # (K, M, 2): β, r


def test_friction_limit_steady_lateral_acceleration_saturates_at_mu_g():
    # Near the limit the steady state is reached ever more slowly and then lost (the rear slides out):
    # the steady states approach μg (measured: 0.93 μg at μ 0.3, 0.975 μg at μ 1 on this grid).
    for mu in (0.3, 1.0):
        steer = np.radians(np.linspace(0.5, 12.0, 120)) * mu
        plants = Plants.make(np.full(steer.size, mu), 150.0, 20.0, 0.0, 0, "pacejka")
        cars, x = _hold(plants, steer, 30.0)
        settled = np.all(np.abs(x[-1] - x[-100]) < 1e-6 * np.abs(x[-1]), axis=-1)   # a steady state
        ay = plants.speed * x[-1, :, 1]
        assert settled[:20].all() and settled.mean() < 0.9           # past the limit the car mostly slides out
        assert np.all(ay[settled] <= mu * GRAVITY)                   # no steady state past μg ...
        assert ay[settled].max() > 0.9 * mu * GRAVITY                # ... and the steady states reach it
        # At any instant, sliding or not, the tyres give at most μ m g of lateral force.
        beta, rr, delta = cars.x.T
        ff, fr = pacejka_forces(delta - beta - 1.49 * rr / 20.0, 1.16 * rr / 20.0 - beta, plants)
        assert np.all(np.abs(ff + fr) <= mu * GRAVITY * (1729.0 + 150.0) * (1 + 1e-12))
        _, x_lin = _hold(Plants.make(np.full(steer.size, mu), 150.0, 20.0), steer, 30.0)
        assert plants.speed[-1] * x_lin[-1, -1, 1] > 1.4 * mu * GRAVITY   # the linear tyre has no limit
        assert ay[0] == pytest.approx(plants.speed[0] * x_lin[-1, 0, 1], rel=0.02)     # linear range: the same


def test_bad_plants_are_rejected():
    with pytest.raises(ValueError, match="mu"):
        Plants.make(-1.0, 0.0)
    with pytest.raises(ValueError, match="speed"):
        Plants.make(0.5, 0.0, float("nan"))
    with pytest.raises(ValueError, match="actuator_lag"):
        Plants.make(0.5, 0.0, 20.0, -0.01)
    with pytest.raises(ValueError, match="sensor_delay"):
        Plants.make(0.5, 0.0, 20.0, 0.0, 1.5)
    with pytest.raises(ValueError, match="tyre"):
        Plants.make(0.5, 0.0, tyre="slick")
    with pytest.raises(ValueError, match="paper"):
        Plants.make(0.5, 0.0, actuator_lag=0.01, model="paper")
    assert Plants.make(0.5, 0.0, 40.0).family_problem().endswith("m/s")
    assert Plants.make(0.5, 0.0, 20.0, 0.06).family_problem().startswith("plant 0: actuator")
    assert Plants.make(0.5, 0.0, 20.0, 0.0, 4).family_problem() is not None
    assert Plants.make(0.5, 0.0, 20.0, 0.03, 2).family_problem() is None
