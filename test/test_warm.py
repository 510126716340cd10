"""The warm decision: one Gauss-Newton step from the last full decision's car and R's gains to first order, in
steady driving; every other window, and every refusal, the full decision's."""
import numpy as np
import pytest

from yaw_retuner.core.car import Plants
from yaw_retuner.core.e3 import E3Spec, generate_e3
from yaw_retuner.core.rule import tune_plants
from yaw_retuner.identification.graybox import car_lm, car_point, car_refine, car_residuals, car_step
from yaw_retuner.identification.intervals import calibrations_for
from yaw_retuner.learning.predictor import Predictor
from yaw_retuner.resources import shipped_model
from yaw_retuner.retuner import TunerSettings, WindowTuner

TS_NS = 20_000_000


def steady(n, mu, dm, speed, seed, lag=0.02, delay=1):
    return generate_e3(n, seed=seed, spec=E3Spec(mu_range=(mu, mu), mass_delta_range=(dm, dm),
                                                 speed_range=(speed, speed), actuator_lag_range=(lag, lag),
                                                 sensor_delays=(delay,), pacejka_fraction=0.0))


@pytest.fixture(scope="module")
def e3():
    model = shipped_model("e3_wavenet.pt")
    cals, _ = calibrations_for(str(model), "", ("known", "estimated"))
    return Predictor(model, threads=1), cals


def told(e3, **kw):
    predictor, cals = e3
    kw = {"apply_mode": "log_only", "actuator_lag": 0.02, "sensor_delay": 1, "tyres": "linear",
          "learn_actuator": False, **kw}
    return WindowTuner(predictor, TunerSettings(**kw), cals)


def decide(tuner, w, speeds=None):
    """Each window through the tuner's evaluate, its measured speed in the tuner's speed track first: the
    tuner's results, one per window."""
    n = w["u"].shape[1]
    out = []
    for i in range(len(w["u"])):
        stamps = (np.arange(n, dtype=np.int64) + i * 10 * n) * TS_NS
        speed = float(w["speed"][i]) if speeds is None else speeds[i]
        for s in stamps:
            tuner.stream.speeds.add(int(s), speed)
        out.append(tuner.evaluate(stamps, w["u"][i], w["y"][i]))
    return out


def is_warm(r):
    return bool(r.plant and "warm" in r.plant)


def test_a_point_evaluates_what_car_residuals_does_and_one_step_reaches_the_refined_car():
    w = steady(2, 0.7, 150.0, 22.0, seed=3)
    u, y = w["u"][0], w["y"][0]
    theta = np.array([0.72, 120.0, 0.02])
    p = car_point(theta, 22.0, 1, lag=0.02)
    pts = np.array([theta, theta + [1e-4, 0, 0], theta + [0, 0.05, 0]])
    np.testing.assert_array_equal(car_residuals(u, y, 22.0, 1, pts), np.vstack(
        [car_residuals(u, y, 22.0, 1, pts[k:k + 1]) for k in range(3)]))
    _, r0, *_ = car_lm(u, y, 22.0, 1, theta, lag=0.02, iterations=0)
    full = car_refine(u, y, 22.0, 1, theta, lag=0.02, iterations=6)
    f = car_step(u, y, p)
    direct = car_residuals(u, y, 22.0, 1, theta[None])[0]        # its own sampling and bases, nothing kept
    assert f.rms_residual == pytest.approx(np.sqrt(np.mean(direct ** 2)), rel=1e-12)   # the residual at the point
    np.testing.assert_allclose(r0, direct, rtol=0, atol=1e-14)
    assert f.mu == pytest.approx(full.mu, rel=2e-3) and f.mass_delta == pytest.approx(full.mass_delta, abs=5.0)
    assert f.evaluations == 3 and f.cov.shape == (3, 3) and f.cov[2, 2] == 0.0
    with pytest.raises(ValueError, match="tyre"):
        car_step(u, y, p, tyre="either")


def test_steady_windows_are_decided_warm_as_accurately_as_in_full(e3):
    w = steady(14, 0.8, 100.0, 20.0, seed=100)
    truth = tune_plants(Plants.make(0.8, 100.0, 20.0, 0.02, 1))
    full, warm = decide(told(e3, warm_windows=0), w), decide(told(e3, warm_windows=10), w)
    accepted = [i for i, r in enumerate(full) if r.reason is None]
    assert len(accepted) >= 12 and all(warm[i].reason is None for i in accepted)
    flags = [is_warm(warm[i]) for i in accepted]
    assert not flags[0] and sum(flags) >= 9 and not any(is_warm(r) for r in full)
    for i in accepted:
        if not is_warm(warm[i]):               # a full decision does not depend on the history
            assert (warm[i].kp, warm[i].ti) == (full[i].kp, full[i].ti)
        assert warm[i].kp == pytest.approx(full[i].kp, rel=3e-3) and warm[i].ti == pytest.approx(full[i].ti, rel=3e-3)

    def rms(rs, k, true):
        return np.sqrt(np.mean([(getattr(rs[i], k) / true - 1) ** 2 for i in accepted]))
    for k, true in (("kp", truth.kp[0]), ("ti", truth.ti[0])):
        assert rms(warm, k, true) < 1.25 * rms(full, k, true) + 5e-4
    p = warm[accepted[1]].plant                 # a warm window says what it refined, with its intervals
    assert p["warm"] == 1.0 and "mu_network" not in p and p["kp_low"] < warm[accepted[1]].kp < p["kp_high"]


def test_warm_windows_bounds_the_run_and_zero_switches_it_off(e3):
    w = steady(9, 0.6, 50.0, 25.0, seed=7)
    res = decide(told(e3, warm_windows=3), w)
    flags = [is_warm(r) for r in res if r.reason is None]
    assert len(flags) >= 8
    runs, k = [], 0
    for f in flags:
        k = k + 1 if f else 0
        runs.append(k)
    assert max(runs) == 3 and flags[:5] == [False, True, True, True, False]


def test_a_road_change_is_decided_in_full_and_refusals_are_the_full_decisions(e3):
    before, after = steady(5, 0.9, 100.0, 20.0, seed=11), steady(3, 0.45, 100.0, 20.0, seed=12)
    odd = steady(1, 0.9, 100.0, 20.0, seed=13, lag=0.07)                 # a lag the told actuator is not
    w = {k: np.concatenate([before[k], after[k], odd[k]]) for k in ("u", "y", "speed")}
    warm, full = decide(told(e3), w), decide(told(e3, warm_windows=0), w)
    assert is_warm(warm[4]) and not is_warm(warm[5])                     # the new road: a full decision
    assert (warm[5].kp, warm[5].ti, warm[5].reason) == (full[5].kp, full[5].ti, full[5].reason)
    assert warm[5].kp > 1.2 * warm[4].kp and is_warm(warm[6])            # the new gains, then warm again
    assert warm[8].reason is not None and (warm[8].kind, warm[8].reason) == (full[8].kind, full[8].reason)


def test_a_small_speed_change_moves_the_gains_by_rs_speed_gradient(e3):
    w = steady(6, 0.8, 100.0, 20.0, seed=21)
    speeds = [20.0, 20.0, 20.04, 20.04, 19.97, 19.97]
    warm, full = decide(told(e3), w, speeds), decide(told(e3, warm_windows=0), w, speeds)
    assert [is_warm(r) for r in warm] == [False] + [True] * 5
    for a, b in zip(warm, full):
        assert a.kp == pytest.approx(b.kp, rel=3e-3) and a.ti == pytest.approx(b.ti, rel=3e-3)


def test_no_warm_decision_while_the_actuator_is_being_learned_or_the_tyres_undecided(e3):
    w = steady(4, 0.8, 100.0, 20.0, seed=31)
    learning = told(e3, actuator_lag=-1.0, sensor_delay=-1, learn_actuator=True)
    undecided = told(e3, tyres="either")
    confirming = told(e3, learn_actuator=True)             # told values the windows have not yet confirmed
    for tuner in (learning, undecided):
        assert not any(is_warm(r) for r in decide(tuner, w)) and tuner.counts["warm"] == 0
    assert learning.learner.state(learning.settings) == "learned" and learning.learner.wants(learning.settings)
    # told values: full decisions while the windows confirm them (learn_min_windows), warm ones after
    assert [is_warm(r) for r in decide(confirming, w)] == [False, False, False, True]
    assert confirming.learner.verdict == "agrees"


def test_a_settings_change_or_a_restart_decides_the_next_window_in_full(e3):
    w = steady(4, 0.8, 100.0, 20.0, seed=41)
    tuner = told(e3)
    first = decide(tuner, {k: v[:2] for k, v in w.items()})
    assert is_warm(first[1])
    tuner.update(hysteresis=0.02)
    assert not is_warm(decide(tuner, {k: v[2:] for k, v in w.items()})[0])
    assert tuner.counts["warm"] == 2


def test_the_tuner_node_decides_steady_windows_warm_and_the_replay_makes_the_same_decisions(tmp_path):
    """The car in a lock-step graph, the tuner told its actuator and tyres: after the windows that confirm the
    told actuator, steady windows are decided warm; the recorded bag's replay decides every window the same,
    warm ones included, bit for bit."""
    from yaw_retuner.bags.reader import read_bag
    from yaw_retuner.core.scenario import CAR
    from yaw_retuner.nodes.graph import Graph, GraphConfig
    from yaw_retuner.replay import replay_bag
    bag = tmp_path / "bag"
    cfg = GraphConfig(duration_s=44.0, log_level="error", record=str(bag),
                      reference={"profile": "random", "seed": 3, "frequency_hz": 1.0, "max_lateral_accel": 0.4},
                      **CAR.graph(plant={"seed": 3},
                                  tuner={"actuator_lag": 0.02, "sensor_delay": 1, "tyres": "pacejka", "hop": 125,
                                         "apply_mode": "log_only"}))
    with Graph(cfg) as g:
        g.run(wall_timeout_s=180)
        counts = dict(g.nodes["tuner"].counts)
    assert counts["windows"] >= 12 and counts["warm"] >= 6 and counts["rejected"] <= 2
    r = replay_bag(bag, lambda path: Predictor(path or str(shipped_model("e3_wavenet.pt")), threads=1))
    assert r["summary"]["identical_to_online"] and r["summary"]["matched_online"] == counts["published"]
    warm = [w for w in r["windows"] if w["rejected"] is None and "warm" in w["plant_estimate"]]
    assert len(warm) == counts["warm"]
    online = read_bag(bag).topics["/tuner/plant"].arrays()
    assert [w["plant_estimate"]["mu"] for w in r["windows"] if w["rejected"] is None] == \
        online["position.mu"].tolist()
