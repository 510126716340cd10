"""The tuner learns its car's actuator: the windows' evidence on the lag τ and latency d pooled (profile
likelihood, μ and ΔM free per window), checked against the information bound and the truth, kept across a
restart, a wrongly told actuator named at WARN and overruled, and a changed one learned again; and its tyre
model from the windows' log-likelihood ratios."""
import json
import math

import numpy as np
import pytest

from yaw_retuner.core.e3 import E3Spec, generate_e3
from yaw_retuner.identification.actuator import Z95, LagProfile, PooledActuator, lag_profiles
from yaw_retuner.identification.information import car_information
from yaw_retuner.identification.intervals import calibrations_for
from yaw_retuner.learning.predictor import Predictor
from yaw_retuner.resources import shipped_model
from yaw_retuner.retuner import TunerSettings, WindowTuner
from yaw_retuner.retuner.actuator import RELEARN_AFTER, ActuatorStore, TyreEvidence

MODEL = str(shipped_model("e3_wavenet.pt"))
TS_NS = 20_000_000


@pytest.fixture(scope="module")
def predictor():
    return Predictor(MODEL, experiment="e3", threads=1)


@pytest.fixture(scope="module")
def calibrations():
    return calibrations_for(MODEL, "", ("known", "estimated"))[0]


def _car(m, seed, lag, delay, pacejka=0.0):
    return generate_e3(m, seed=seed, spec=E3Spec(actuator_lag_range=(lag, lag), sensor_delays=(delay,),
                                                 pacejka_fraction=pacejka, bandwidth_hz_range=(0.8, 1.5)))


def _feed(tuner, w, first=0):
    """Each window of `w` through `evaluate` with its measured speed; the results."""
    out = []
    n = w["u"].shape[1]
    for i in range(len(w["u"])):
        stamps = (np.arange(n, dtype=np.int64) + (first + i) * (n + 50)) * TS_NS
        for s in stamps:
            tuner.stream.speeds.add(int(s), float(w["speed"][i]))
        out.append(tuner.evaluate(stamps, w["u"][i], w["y"][i]))
    return out


def test_one_windows_profile_carries_the_fisher_information_of_the_lag_with_mu_and_mass_free():
    """h/σ² of a window's profile is 1/(I⁻¹)_ττ, the information on τ with μ, ΔM unknown (information.py's
    Fisher matrix at the true car, an independent computation with central differences)."""
    w = _car(4, 515, 0.015, 1)
    for i in range(4):
        theta = (w["mu"][i], w["mass_delta"][i], w["actuator_lag"][i])
        p = lag_profiles(w["u"][i], w["y"][i], float(w["speed"][i]), theta, 1.0, delays=(1,))[0]
        info = car_information(w["u"][i], w["y_clean"][i], float(w["speed"][i]), 1, theta, 1.0)
        assert p.h == pytest.approx(1.0 / np.linalg.inv(info)[2, 2], rel=0.1)
        assert abs(p.tau - 0.015) < 4 * math.sqrt(E3Spec().noise_std ** 2 / p.h)     # the fit: within 4 sigma


def test_the_pooled_lag_and_latency_converge_on_the_truth_and_the_interval_shrinks_as_one_over_root_n(predictor):
    for lag, delay, pacejka, seed in ((0.0, 0, 0.0, 11), (0.02, 1, 1.0, 12), (0.03, 2, 0.0, 13)):
        w = _car(8, seed, lag, delay, pacejka)
        est = predictor.predict_plant(w["u"], w["y"], speed=w["speed"])
        pool, widths = PooledActuator(), []
        for i in range(8):
            pool.add(lag_profiles(w["u"][i], w["y"][i], float(w["speed"][i]),
                                  (est["mu"][i], est["mass_delta"][i], est["actuator_lag"][i]),
                                  float(est["sensor_delay"][i])))
            widths.append(pool.estimate().lag_halfwidth)
        e = pool.estimate()
        assert e.delay == delay and e.delay_probability[delay] > 0.99
        assert abs(e.lag - lag) < 0.002 and abs(e.lag - lag) < 2 * e.lag_halfwidth
        assert all(b < a for a, b in zip(widths, widths[1:]))
        assert widths[7] / widths[1] == pytest.approx(math.sqrt(2 / 8), rel=0.35)
    state = PooledActuator.from_dict(json.loads(json.dumps(pool.to_dict())))
    assert state.estimate() == pool.estimate()
    kept_before = {k: v for k, v in pool.to_dict().items() if k != "minima"}     # a pool kept before the scatter
    assert PooledActuator.from_dict(kept_before).scatter_factor(delay) == 1.0
    for bad in ({"sums": {}}, {**pool.to_dict(), "sums": {"7": [1.0, 2.0, 3.0]}},
                {**pool.to_dict(), "sums": {"0": [math.nan, 1.0, 1.0]}}):
        with pytest.raises(ValueError, match="pooled actuator state"):
            PooledActuator.from_dict(bad)


def test_the_tuner_learns_an_unmeasured_car_then_uses_it_as_told(predictor, calibrations):
    w = _car(8, 21, 0.02, 1)
    tuner = WindowTuner(predictor, TunerSettings(apply_mode="log_only"), calibrations)
    said = []
    tuner.learner.warn = said.append
    assert tuner.learner.state(tuner.settings) == "learning" and tuner.actuator.mode == "estimated"
    res = _feed(tuner, w)
    learner = tuner.learner
    assert learner.state(tuner.settings) == "learned"
    assert [s for s in said if "actuator" in s] == [said[0]] and "learned the car's actuator" in said[0]
    assert abs(learner.learned.lag - 0.02) < 0.002 and learner.learned.delay == 1
    assert tuner.actuator.lag == learner.learned.lag and tuner.actuator.mode == "known"
    assert tuner.actuator.lag_std == pytest.approx(learner.learned.lag_halfwidth / 1.959964)
    last = res[-1]
    assert last.reason is None and last.plant["actuator_state"] == 1.0 and last.plant["sensor_delay"] == 1.0
    # the window fits the lag too, with the learned one as its prior
    assert abs(last.plant["actuator_lag"] - learner.learned.lag) < 3 * tuner.actuator.lag_std
    # off: never learns
    off = WindowTuner(predictor, TunerSettings(apply_mode="log_only", learn_actuator=False), calibrations)
    _feed(off, w)
    assert off.learner.state(off.settings) == "learning" and off.learner.pool.windows == 0


@pytest.mark.parametrize("truth, told", [((0.02, 1), (0.0, 0)), ((0.0, 0), (0.02, 1))])
def test_a_wrongly_told_actuator_is_named_once_at_warn_and_overruled_by_the_windows(
        predictor, calibrations, truth, told):
    w = _car(12, 31 + int(100 * truth[0]), *truth)
    tuner = WindowTuner(predictor, TunerSettings(apply_mode="log_only", actuator_lag=told[0], sensor_delay=told[1]),
                        calibrations)
    said = []
    tuner.learner.warn = said.append
    res = _feed(tuner, w)
    disagree = [i for i, s in enumerate(said) if "disagrees" in s]
    assert len(disagree) == 1 and f"actuator_lag {told[0]:g} s, sensor_delay {told[1]}" in said[disagree[0]]
    assert tuner.learner.state(tuner.settings) == "learned"
    assert abs(tuner.actuator.lag - truth[0]) < 0.002 and tuner.actuator.delay == truth[1]
    took = next(i + 1 for i, r in enumerate(res) if r.plant and r.plant.get("actuator_state") == 1.0)
    assert took <= 8
    after = res[took:]
    assert sum(r.reason is None for r in after) >= 0.75 * len(after), [r.reason for r in after]
    # trust_told keeps the told values after the same warning
    kept = WindowTuner(predictor, TunerSettings(apply_mode="log_only", actuator_lag=told[0], sensor_delay=told[1],
                                                trust_told=True), calibrations)
    _feed(kept, {k: v[:8] for k, v in w.items()})
    assert kept.learner.verdict == "disagrees" and kept.learner.state(kept.settings) == "told"
    assert (kept.actuator.lag, kept.actuator.delay) == told


def test_tyre_evidence_is_a_log_likelihood_ratio_with_equal_priors():
    s = TunerSettings()
    e = TyreEvidence()
    assert e.probability() == 0.5 and e.decided(s) is None
    for r in (3.0, 1.0, 0.9):
        e.add(r)
    assert e.probability() == pytest.approx(1 / (1 + math.exp(-4.9)))      # 0.9926
    assert e.decided(s) == "pacejka" and e.decided(TunerSettings(learned_tyre_probability=0.999)) is None
    e.add(math.nan)                                                        # no evidence, not counted
    assert e.windows == 3
    lin = TyreEvidence(-800.0, 2)                                          # overwhelming, too few windows
    assert lin.probability() == 0.0 and lin.decided(s) is None
    lin.add(-1.0)
    assert lin.decided(s) == "linear"
    for bad in ((math.inf, 1), (0.0, -1), (0.0, 1.5), (0.0, True)):
        with pytest.raises(ValueError, match="tyre evidence"):
            TyreEvidence(*bad)


@pytest.mark.parametrize("pacejka", [1.0, 0.0])
def test_the_tuner_names_its_cars_tyres_once_it_knows_the_actuator_and_keeps_them(
        predictor, calibrations, pacejka):
    w = _car(14, 61 + int(pacejka), 0.02, 1, pacejka)
    tuner = WindowTuner(predictor, TunerSettings(apply_mode="log_only"), calibrations)
    said = []
    tuner.learner.warn = said.append
    res = _feed(tuner, w)
    learner, tyre = tuner.learner, "pacejka" if pacejka else "linear"
    assert learner.tyres.decided(tuner.settings) == tyre and tuner.actuator.tyres == tyre
    assert [t for t in said if "tyres" in t] == [next(t for t in said if "tyres" in t)]
    assert f"learned the car's tyres from {learner.tyres.windows} windows: {tyre}" in " ".join(said)
    # no evidence before the actuator was known: the windows judged with the lag fitted per window
    known_at = next(i for i, r in enumerate(res) if r.plant and r.plant.get("actuator_state") == 1.0)
    assert all(r.plant["tyres_windows"] == 0 for r in res[:known_at + 1] if r.plant and "tyres_windows" in r.plant)
    named = next(i for i, r in enumerate(res) if r.plant and r.plant.get("tyres_state", 0) > 0)
    assert res[named].plant["tyres_state"] == (2.0 if pacejka else 1.0)
    later = [r for r in res[named + 1:] if r.plant and "pacejka" in r.plant]
    assert later and all(r.plant["pacejka"] == pacejka for r in later) and \
        all("tyre_log_ratio" not in r.plant for r in later if not pacejka)       # a linear car: one fit only
    # kept with the actuator's state, and a state kept before the tyres were learned reads as no evidence
    again = WindowTuner(predictor, TunerSettings(apply_mode="log_only"), calibrations)
    again.learner.restore(json.loads(json.dumps(learner.to_dict())), again.settings)
    assert again.actuator.tyres == tyre and again.learner.tyres.windows == learner.tyres.windows
    old = {k: v for k, v in learner.to_dict().items() if k != "tyres"}
    with pytest.raises(ValueError, match="tyres"):
        again.learner.restore({**old, "tyres": {"log_ratio": "x", "windows": 1}}, again.settings)
    assert again.learner.tyres.windows == learner.tyres.windows      # a refused state changes nothing
    again.learner.restore(old, again.settings)
    assert again.learner.tyres.windows == 0 and again.actuator.tyres is None
    # a fixed choice is not learned
    fixed = WindowTuner(predictor, TunerSettings(apply_mode="log_only", tyres="either"), calibrations)
    _feed(fixed, {k: v[:8] for k, v in w.items()})
    assert fixed.learner.tyres.windows == 0 and fixed.actuator.tyres is None


def test_a_told_actuator_the_windows_confirm_is_kept_and_no_longer_checked(predictor, calibrations):
    w = _car(8, 41, 0.01, 2)
    tuner = WindowTuner(predictor, TunerSettings(apply_mode="log_only", actuator_lag=0.01, sensor_delay=2),
                        calibrations)
    _feed(tuner, w)
    assert tuner.learner.verdict == "agrees" and tuner.learner.state(tuner.settings) == "told"
    assert not tuner.learner.wants(tuner.settings) and tuner.learner.pool.windows <= 6


def test_a_changed_actuator_shows_as_persistent_misfits_and_is_learned_again(predictor, calibrations):
    tuner = WindowTuner(predictor, TunerSettings(apply_mode="log_only"), calibrations)
    said = []
    tuner.learner.warn = said.append
    _feed(tuner, _car(6, 51, 0.0, 0))
    assert tuner.learner.state(tuner.settings) == "learned" and tuner.learner.learned.delay == 0
    _feed(tuner, _car(10, 52, 0.03, 2), first=10)
    assert any("the hardware changed, learning again" in s for s in said)
    assert tuner.learner.state(tuner.settings) == "learned" and tuner.learner.learned.delay == 2
    assert abs(tuner.learner.learned.lag - 0.03) < 0.002 and RELEARN_AFTER == 3


def test_the_learned_state_is_kept_atomically_and_a_bad_file_is_set_aside(tmp_path, predictor, calibrations):
    store = ActuatorStore(tmp_path)
    assert store.load() is None
    tuner = WindowTuner(predictor, TunerSettings(apply_mode="log_only"), calibrations)
    _feed(tuner, _car(5, 61, 0.02, 1))
    store.save(tuner.learner.to_dict())
    again = WindowTuner(predictor, TunerSettings(apply_mode="log_only"), calibrations)
    again.learner.restore(store.load(), again.settings)
    assert again.learner.learned == tuner.learner.learned and again.learner.state(again.settings) == "learned"
    store.path.write_text("{not json")
    with pytest.raises(ValueError, match="not an actuator state"):
        store.load()
    assert store.set_aside().read_text() == "{not json" and not store.path.exists()
    with pytest.raises(ValueError, match="version"):
        again.learner.restore({"version": 99}, again.settings)


def test_the_tuner_node_restores_what_it_learned_and_reports_it(tmp_path, predictor):
    """Real rclpy: a tuner node keeps its learned actuator in state_dir; a new one starts learned; an
    unreadable file is set aside with a WARN and the node starts learning."""
    import rclpy
    from rclpy.context import Context
    from rclpy.parameter import Parameter

    from yaw_retuner.nodes.tuner import Tuner
    w = _car(5, 71, 0.02, 1)
    ctx = Context()
    rclpy.init(context=ctx, signal_handler_options=rclpy.signals.SignalHandlerOptions.NO)
    try:
        params = [Parameter("state_dir", value=str(tmp_path)), Parameter("apply_mode", value="log_only")]
        t = Tuner(parameter_overrides=params, context=ctx)
        try:
            for r in _feed(t.core, w):
                t._emit(r)
            assert t.core.learner.state(t.core.settings) == "learned"
            kept = json.loads((tmp_path / "tuner_actuator.json").read_text())
        finally:
            t.destroy_node()
        t = Tuner(parameter_overrides=params, context=ctx)
        try:
            assert t.core.learner.state(t.core.settings) == "learned" and json.loads(t.actuator_start) == kept
            assert abs(t.core.actuator.lag - 0.02) < 0.002 and t.core.actuator.delay == 1
        finally:
            t.destroy_node()
        (tmp_path / "tuner_actuator.json").write_text("[]")
        t = Tuner(parameter_overrides=params, context=ctx)
        try:
            assert t.core.learner.state(t.core.settings) == "learning" and t.actuator_start == ""
            assert (tmp_path / "tuner_actuator.json.unreadable").read_text() == "[]"
        finally:
            t.destroy_node()
    finally:
        rclpy.try_shutdown(context=ctx)


def test_identify_reads_a_recorded_drive_and_a_windows_file_and_refuses_bad_input(tmp_path, capfd):
    """`yaw-retuner identify` on a bag the nodes recorded (the car with 20 ms, 1 sample, told nothing) and on
    a windows file; the same numbers as the tuner's own pool; a missing file, a twin model → exit 2."""
    from yaw_retuner.cli import main as cli
    from yaw_retuner.core.datasets import save_npz
    from yaw_retuner.nodes.graph import Graph, GraphConfig
    bag = tmp_path / "bag"
    cfg = GraphConfig(duration_s=32.0, plant={"actuator_lag": 0.02, "sensor_delay": 1},
                      reference={"profile": "random", "seed": 5, "amplitude_deg": 2.0, "frequency_hz": 1.0},
                      tuner={"apply_mode": "log_only"}, record=str(bag), log_level="warn")
    with Graph(cfg) as g:
        g.run(wall_timeout_s=300)
        online = g.nodes["tuner"].core.learner.pool.estimate()
    assert cli(["identify", str(bag), "--json", str(tmp_path / "id.json")]) == 0
    out = json.loads(capfd.readouterr().out)
    assert out == json.loads((tmp_path / "id.json").read_text())
    assert out["windows"] >= 6 and out["used"] >= 3 and out["sensor_delay"] == 1
    assert abs(out["actuator_lag_s"] - 0.02) < 0.003 and out["ros_args"].endswith("-p sensor_delay:=1")
    assert out["used"] >= online.windows > 0                    # the node stops pooling once it knows
    w = _car(6, 81, 0.01, 2)
    save_npz(tmp_path / "w.npz", {k: w[k] for k in ("u", "y", "speed")}, {"seed": 81})
    assert cli(["identify", str(tmp_path / "w.npz")]) == 0
    out = json.loads(capfd.readouterr().out)
    assert out["sensor_delay"] == 2 and abs(out["actuator_lag_s"] - 0.01) < 0.002 and out["known"]
    assert out["state"]["pool"]["windows"] == out["used"]
    assert cli(["identify", str(tmp_path / "none.npz")]) == 2
    assert "no such file" in capfd.readouterr().err
    assert cli(["identify", str(tmp_path / "w.npz"), "--model", str(shipped_model("e2_wavenet.pt"))]) == 2
    assert "only a model of the real-car family" in capfd.readouterr().err


def _profile(delay, tau, h, cost=1e-3):
    """A window's profile with its own minimum at `tau` (g = 0 there)."""
    return LagProfile(delay, tau, cost, 0.0, h, 0.7, 100.0, 250)


def test_windows_that_disagree_more_than_their_curvature_says_widen_the_pooled_interval():
    """The Birge ratio: windows whose own minima scatter as their curvature says keep the Fisher half-width;
    minima scattered 3x wider widen it by about 3; the latency's probability is untouched by the factor."""
    rng = np.random.default_rng(3)
    h = 1e-3 / (250 - 3) / 1e-3 ** 2         # with the window's residual variance (cost / (n − 3)): σ_τ = 1 ms
    for spread, factor in ((1.0, 1.0), (3.0, 3.0)):
        pool = PooledActuator(delays=(0, 1), noise_std=1.1e-3)
        for _ in range(400):
            tau = 0.02 + spread * 1e-3 * rng.standard_normal()
            pool.add([_profile(0, tau, h), _profile(1, tau - 0.02, h, cost=2e-3)])
        e = pool.estimate()
        fisher = Z95 / math.sqrt(pool.sums[0][0])
        assert e.delay == 0 and e.lag_halfwidth / fisher == pytest.approx(max(factor, 1.0), rel=0.1)
        assert pool.scatter_factor(0) >= 1.0
    one = PooledActuator(delays=(0,))
    one.add([_profile(0, 0.01, h)])
    assert one.scatter_factor(0) == 1.0                      # one window: no scatter to speak of


def test_a_learned_lag_is_the_refinements_prior_unless_switched_off(predictor, calibrations):
    w = _car(6, 21, 0.02, 1)
    on = WindowTuner(predictor, TunerSettings(apply_mode="log_only"), calibrations)
    _feed(on, w)
    assert on.learner.state(on.settings) == "learned" and on.actuator.lag_std > 0
    off = WindowTuner(predictor, TunerSettings(apply_mode="log_only", learned_lag_prior=False), calibrations)
    _feed(off, {k: v[:-1] for k, v in w.items()})
    assert off.learner.state(off.settings) == "learned" and off.actuator.lag_std is None
    held = off.learner.learned.lag                                       # the pool before the last window
    last = _feed(off, {k: v[-1:] for k, v in w.items()}, first=len(w["u"]) - 1)[-1]
    assert last.plant["actuator_lag"] == held                            # held at the learned value
    assert TunerSettings.from_status({}).learned_lag_prior is False      # a session recorded before the setting


def test_a_learned_lag_near_zero_carries_its_one_sided_spread(monkeypatch):
    """A lag is never negative: the refinement's covariance with a learned lag's prior takes the variance of the
    posterior truncated at 0 (scipy's truncated normal as the independent check), 1 − 2/π of the two-sided one
    at the bound and the whole of it far from it; the lag's covariances scale with its deviation."""
    from scipy.stats import truncnorm
    from yaw_retuner.identification import graybox
    for mean, std in ((0.0, 1e-3), (2e-4, 2.5e-4), (1e-3, 2.5e-4), (0.01, 2.5e-4), (-1e-4, 5e-4)):
        want = truncnorm((0.0 - mean) / std, np.inf, loc=mean, scale=std).var() / std ** 2
        assert graybox._truncated_variance_ratio(mean, std) == pytest.approx(want, rel=1e-9, abs=1e-12)
    assert graybox._truncated_variance_ratio(0.0, 1.0) == pytest.approx(1 - 2 / math.pi, rel=1e-12)
    for lag in (0.0001, 0.01):
        w = _car(1, 44, lag, 0)
        args = (w["u"][0], w["y"][0], float(w["speed"][0]), 0, (w["mu"][0], w["mass_delta"][0], lag))
        kept = graybox.car_refine(*args, lag_prior=(lag, 2.5e-4, 1.1e-3))
        with monkeypatch.context() as m:
            m.setattr(graybox, "_truncated_variance_ratio", lambda mean, std: 1.0)
            two_sided = graybox.car_refine(*args, lag_prior=(lag, 2.5e-4, 1.1e-3))
        assert kept.actuator_lag == two_sided.actuator_lag and kept.cov[2, 2] > 0
        r = graybox._truncated_variance_ratio(two_sided.actuator_lag, math.sqrt(two_sided.cov[2, 2]))
        assert kept.cov[2, 2] == pytest.approx(r * two_sided.cov[2, 2], rel=1e-12)
        assert kept.cov[0, 2] == pytest.approx(math.sqrt(r) * two_sided.cov[0, 2], rel=1e-12)
        assert kept.cov[0, 0] == two_sided.cov[0, 0]
        assert (r < 0.95) == (lag < 0.001)               # near the bound only


def test_the_interval_check_judges_the_window_with_a_learned_lag_held(predictor, calibrations):
    """The published interval keeps a learned lag's spread; the `interval` check judges the window's own, the lag
    held (its covariance conditioned on τ): a window of a car whose R moves fast with the lag (d = 0, τ 10 ms,
    μ 0.83) has Ti ±6 % published but ±2 % with the lag held, and is accepted; told the lag, its interval is the
    held one. The conditioning is the Gaussian one: the inverse of the precision's (μ, ΔM) block."""
    from yaw_retuner.retuner.families import Actuator, lag_held
    w = generate_e3(12, seed=11, spec=E3Spec(actuator_lag_range=(0.01, 0.01), sensor_delays=(0,),
                                             mu_range=(0.8, 1.0), bandwidth_hz_range=(0.8, 1.5)))
    tuner = WindowTuner(predictor, TunerSettings(apply_mode="log_only"), calibrations)
    n = w["u"].shape[1]
    stamps, args = np.arange(n, dtype=np.int64) * TS_NS, (w["u"][7], w["y"][7], np.full(n, w["speed"][7]))
    learned = tuner.judge(stamps, *args, actuator=Actuator(0.01, 0, "linear", 5e-4))
    p = learned.plant
    assert learned.reason is None and p["ti_halfwidth"] > 0.05 >= 2 * p["ti_halfwidth_own"]
    assert p["ti_high"] / learned.ti == pytest.approx(math.exp(p["ti_halfwidth"]), rel=1e-12)   # published: full
    told = tuner.judge(stamps, *args, actuator=Actuator(0.01, 0, "linear"))
    assert told.plant["ti_halfwidth"] == pytest.approx(p["ti_halfwidth_own"], rel=0.15)
    assert "ti_halfwidth_own" not in told.plant
    a = np.random.default_rng(3).standard_normal((3, 3))
    cov = a @ a.T + 0.1 * np.eye(3)
    held = lag_held(cov)
    np.testing.assert_allclose(held[:2, :2], np.linalg.inv(np.linalg.inv(cov)[:2, :2]), rtol=1e-12)
    assert np.all(held[2] == 0) and np.all(held[:, 2] == 0)
    assert lag_held(cov[:2, :2]).shape == (2, 2)                   # the lag told: nothing to condition on
