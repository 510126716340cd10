"""Probation: gains applied to the loop are judged by the windows under them. A window that agrees passes
them; one that contradicts them supersedes them with its own gains (never the older ones: a new road is not
a revert); the last good gains come back only when the loop oscillates, or when two windows in a row under
them are inconsistent on a steady plant; gains the controller limited are a step on the way.

The node test injects, as a test hook, a gain set that is bad for the true plant (kp 0.75, Ti 0.06 s on μ 1,
ΔM 0: 39° of phase margin where the spec is 80°; inside the controller's envelope, so it is applied) and
checks that the very next window replaces it with R of the true plant, and that the tracking recovers.
"""
import math

import numpy as np
import pytest

from yaw_retuner.core.analysis import twin_loop_margin
from yaw_retuner.core.rule import tune
from yaw_retuner.core.vehicle import discrete_matrices
from yaw_retuner.nodes.common import QOS_COMMAND, TOPICS, named_vector
from yaw_retuner.core.scenario import PAPER_TWIN
from yaw_retuner.nodes.graph import Graph, GraphConfig
from yaw_retuner.nodes.tuner import PUBLISHED_GAIN_NAMES
from yaw_retuner.retuner import TunerSettings, Verdict, WindowTuner, oscillation_share

from graph_helpers import hostile_publisher

BAD = (0.75, 0.06)
INJECT_AT_S = 12.0


class _Fixed:
    """A stand-in model whose verdicts the test sets (the decision logic, not the network, is under test)."""

    window, ts_s, experiment, takes_speed, trained_speed = 250, 0.02, "e1", False, None
    label_bounds = {"kp": (0.01, 10.0), "ti": (0.001, 10.0)}
    spec = {}
    path = "fixed"

    def __init__(self):
        self.gains = (0.3, 0.1)

    def predict(self, u, y):
        return np.array([self.gains[0]]), np.array([self.gains[1]])


def _window(tuner, t0_s, n=250):
    rng = np.random.default_rng(int(t0_s * 10))
    res = None
    for k in range(n):
        s = round((t0_s + k * 0.02) * 1e9)
        tuner.add(s, "u", 0.03 * math.sin(0.2 * k) + 0.01 * rng.standard_normal())
        res = tuner.add(s, "y", 0.01 * rng.standard_normal()) or res
    return res


def test_any_new_gain_set_is_on_probation_and_a_revert_publishes_the_last_good_one(monkeypatch):
    model = _Fixed()
    tuner = WindowTuner(model, TunerSettings(min_steer_frequency_hz=0.0, hysteresis=0.01))
    tuner.controller_changed(0, (0.3, 0.1))                      # the loop's first gains: good
    assert tuner.good == (0.3, 0.1) and tuner.trial is None
    tuner.controller_changed(round(1e9), (0.6, 0.05))            # someone applied other gains
    assert tuner.trial.gains == (0.6, 0.05)
    verdicts = iter([Verdict(0.6, 0.05, "1 % of the steer's power ...", "oscillation", None, 0.0)])
    monkeypatch.setattr(tuner, "judge", lambda *a, **k: next(verdicts))
    res = _window(tuner, 1.0)
    assert res.reverted and res.applied and (res.kp, res.ti) == (0.3, 0.1) and res.reason is None
    assert res.why.startswith("reverted kp 0.6, Ti 0.05 to the last good gains") and tuner.counts["reverted"] == 1
    tuner.controller_changed(round(7e9), (0.3, 0.1))             # the revert lands: nothing on probation
    assert tuner.trial is None


def test_a_window_that_says_nothing_keeps_the_probation_and_a_consistent_one_passes_it(monkeypatch):
    tuner = WindowTuner(_Fixed(), TunerSettings(min_steer_frequency_hz=0.0))
    tuner.controller_changed(0, (0.3, 0.1))
    tuner.controller_changed(round(1e9), (0.33, 0.11))
    plant = {"kp_halfwidth": 0.02, "ti_halfwidth": 0.02}
    verdicts = iter([Verdict(math.nan, math.nan, "steer rms 0.1 deg below 0.5", "window", None, 0.0),
                     Verdict(0.331, 0.1101, None, None, plant, 0.0)])
    monkeypatch.setattr(tuner, "judge", lambda *a, **k: next(verdicts))
    assert _window(tuner, 1.0).reason is not None and tuner.trial is not None     # low excitation: wait
    res = _window(tuner, 6.0)
    assert not res.reverted and tuner.trial is None and tuner.good == (0.33, 0.11)


def test_an_estimate_outside_the_applied_gains_interval_supersedes_them_and_never_goes_back(monkeypatch):
    """A consistent, accepted window is the tuner's best knowledge: its own gains are applied (on probation in
    their turn), not the older good ones: a road that changed is not a revert."""
    tuner = WindowTuner(_Fixed(), TunerSettings(min_steer_frequency_hz=0.0))
    tuner.controller_changed(0, (0.3, 0.1))
    tuner.controller_changed(round(1e9), (0.6, 0.1))
    plant = {"kp_halfwidth": 0.02, "ti_halfwidth": 0.02}
    monkeypatch.setattr(tuner, "judge", lambda *a, **k: Verdict(0.45, 0.1, None, None, plant, 0.0))
    res = _window(tuner, 1.0)
    assert not res.reverted and res.applied and (res.kp, res.ti) == (0.45, 0.1) and tuner.counts["reverted"] == 0
    assert res.why.startswith("applied in place of kp 0.6, Ti 0.1 on probation: the window under them estimates kp "
                              "0.45, outside the interval of the applied 0.6")
    assert tuner.good == (0.3, 0.1)                                # contradicted: not good, but not reverted
    tuner.controller_changed(res.apply_at_ns, (0.45, 0.1))
    assert tuner.trial.gains == (0.45, 0.1)                        # the window's own gains, on probation
    off = WindowTuner(_Fixed(), TunerSettings(min_steer_frequency_hz=0.0, probation=False))
    off.controller_changed(0, (0.3, 0.1))
    off.controller_changed(round(1e9), (0.6, 0.1))
    monkeypatch.setattr(off, "judge", lambda *a, **k: Verdict(0.45, 0.1, None, None, plant, 0.0))
    assert _window(off, 1.0).why == "applied"                      # probation off: no judgement at all


@pytest.mark.parametrize("mu_second, reverted", [(0.52, True), (0.9, False)])
def test_inconsistency_reverts_only_twice_in_a_row_on_a_steady_plant(monkeypatch, mu_second, reverted):
    """One inconsistent window is what a change of the plant within it looks like: wait. Two in a row under the
    same gains, while the plant estimate stays (μ̂ within 10 %): the loop under them is worse, revert."""
    tuner = WindowTuner(_Fixed(), TunerSettings(min_steer_frequency_hz=0.0))
    tuner.controller_changed(0, (0.3, 0.1))
    tuner.controller_changed(round(1e9), (0.6, 0.05))
    why = "the car at mu 0.5 leaves 2.10 sigma of residual (limit 1.25): not a car of the model's family"
    verdicts = iter([Verdict(0.6, 0.05, why, "consistency", {"mu": 0.5}, 0.0),
                     Verdict(0.6, 0.05, why, "consistency", {"mu": mu_second}, 0.0)])
    monkeypatch.setattr(tuner, "judge", lambda *a, **k: next(verdicts))
    first = _window(tuner, 1.0)
    assert not first.reverted and first.kind == "consistency" and tuner.trial is not None
    second = _window(tuner, 6.0)
    assert second.reverted == reverted
    if reverted:
        assert (second.kp, second.ti) == (0.3, 0.1) and "twice in a row under them, on a steady plant (mu 0.5, " \
            "then 0.52)" in second.why
    else:
        assert tuner.trial is not None                             # a moving plant: still undecided


def test_gains_the_controller_limited_are_a_step_on_the_way_not_bad_gains(monkeypatch):
    """The tuner asked for Ti 0.4 from 0.1; the controller's step limit applied 0.3. The windows under 0.3
    estimate about 0.4 (the request): no revert, even when two are inconsistent; the next swap continues."""
    tuner = WindowTuner(_Fixed(), TunerSettings(min_steer_frequency_hz=0.0))
    tuner.controller_changed(0, (0.3, 0.1))
    plant = {"kp_halfwidth": 0.01, "ti_halfwidth": 0.01, "mu": 0.5}
    verdicts = iter([Verdict(0.3, 0.4, None, None, plant, 0.0),
                     Verdict(0.3, 0.4, "2 sigma", "consistency", plant, 0.0),
                     Verdict(0.3, 0.4, "2 sigma", "consistency", plant, 0.0),
                     Verdict(0.3, 0.401, None, None, plant, 0.0)])
    monkeypatch.setattr(tuner, "judge", lambda *a, **k: next(verdicts))
    asked = _window(tuner, 0.0)
    assert asked.applied and (asked.kp, asked.ti) == (0.3, 0.4)
    tuner.controller_changed(asked.apply_at_ns, (0.3, 0.3))         # limited by the controller
    assert tuner.trial.limited and tuner.trial.widths == (0.01, 0.01)
    assert not _window(tuner, 6.0).reverted and not _window(tuner, 11.0).reverted
    last = _window(tuner, 16.0)
    assert not last.reverted and last.applied and last.ti == 0.401  # the step continues
    assert tuner.counts["reverted"] == 0 and tuner.good == (0.3, 0.1)


@pytest.mark.parametrize("speed", [28.0, 20.3])
def test_gains_estimated_at_another_speed_are_not_judged_by_their_interval(monkeypatch, speed):
    # The tuner's own gains, estimated at 20 m/s and applied; the first window under them runs at `speed`.
    # At 28 m/s the car is another plant: its estimate can neither contradict nor confirm the gains of 20 m/s,
    # so the probation closes without a judgement; at 20.3 m/s it contradicts them, and supersedes them.
    tuner = WindowTuner(_Fixed(), TunerSettings(min_steer_frequency_hz=0.0))
    tuner.controller_changed(0, (0.3, 0.1))
    plant = {"kp_halfwidth": 0.02, "ti_halfwidth": 0.02}
    verdicts = iter([Verdict(0.6, 0.1, None, None, plant, 0.0, speed=20.0),
                     Verdict(0.31, 0.1, None, None, plant, 0.0, speed=speed)])
    monkeypatch.setattr(tuner, "judge", lambda *a, **k: next(verdicts))
    first = _window(tuner, 0.0)
    assert first.applied and (first.kp, first.ti) == (0.6, 0.1)
    tuner.controller_changed(first.apply_at_ns, (0.6, 0.1))
    assert tuner.trial.speed == 20.0
    res = _window(tuner, 6.0)
    assert not res.reverted and tuner.trial is None and (res.kp, res.ti) == (0.31, 0.1)
    assert res.why.startswith("applied in place of") == (speed == 20.3)
    assert tuner.good == (0.3, 0.1)                                  # passed nothing: the last good stay


def test_the_oscillation_detector_fires_on_a_swinging_steer_and_not_on_driving():
    k = np.arange(250)
    assert oscillation_share(0.17 * (-1.0) ** k, 3.5, 0.02) > 0.99               # ±10° every sample
    assert oscillation_share(0.03 * np.sin(2 * np.pi * 0.5 * k * 0.02), 3.5, 0.02) < 0.01
    assert oscillation_share(np.zeros(250), 3.5, 0.02) == 0.0


def test_the_injected_gains_are_bad_for_the_plant():
    pm, _ = twin_loop_margin(*BAD, *discrete_matrices(1.0, 0.0), 0.02)
    assert pm < 45.0                                                # the spec is 80°
    # The controller's pair check refuses them itself (55° at best on the family at 20 m/s): the graph below
    # turns it off, so that what it tests is the tuner's probation, the second net behind the controller.
    from yaw_retuner.core.envelope import PairCheck
    assert "the best phase margin they give a plant of the family is 55.0 deg" in PairCheck().problem(*BAD, 20.0)


@pytest.fixture(scope="module")
def injected(tmp_path_factory):
    bag = tmp_path_factory.mktemp("probation") / "bag"
    cfg = GraphConfig(duration_s=30.0, reference={"profile": "random", "seed": 3, "amplitude_deg": 2.0,
                                                  "frequency_hz": 1.0}, log_level="warn", record=str(bag),
                      **PAPER_TWIN.graph(controller={"pair_min_margin_deg": 0.0}, tuner={"apply_mode": "live"}))
    with Graph(cfg) as g:
        pub = hostile_publisher(g, TOPICS["gains"], type(named_vector(0, (), ())), QOS_COMMAND)
        # The test hook: a gain set as a tuner would publish it, applied at INJECT_AT_S.
        pub.publish(named_vector(0, PUBLISHED_GAIN_NAMES, (*BAD, 1.0, 0.0, INJECT_AT_S, 0.0)))
        g.run(wall_timeout_s=300)
        out = {"arrays": g.nodes["monitor"].arrays(), "applied": list(g.nodes["controller"].applied),
               "counts": dict(g.nodes["tuner"].counts),
               "decisions": [(r.end_ns, r.why) for r in g.nodes["tuner"].decisions], "bag": bag}
    return out


def _replacement(injected) -> int:
    """Index on /tuner/gains of the first gains applied from a window under the bad gains."""
    gains = injected["arrays"]["gains"]
    under = np.flatnonzero((gains["window_start_s"] >= INJECT_AT_S) & (gains["applied"] == 1.0))
    return int(under[0])


def test_the_bad_gains_are_replaced_within_one_window_by_the_windows_own_estimate(injected):
    """The window under the hostile gains is consistent (the plant did not change) and contradicts them: its
    own gains, R of the true plant, replace them (not a revert: the tuner's estimate wins)."""
    applied = [(t * 1e-9, kp, ti, src) for t, kp, ti, src in injected["applied"]]
    at_bad = [t for t, kp, ti, _ in applied if (kp, ti) == BAD]
    assert len(at_bad) == 1 and abs(at_bad[0] - INJECT_AT_S) < 0.05, applied
    gains = injected["arrays"]["gains"]
    i = _replacement(injected)
    assert gains["stamp_ns"][i] * 1e-9 <= INJECT_AT_S + 250 * 0.02 + 0.1   # the first one: within one window
    good = tune(1.0, 0.0)
    assert gains["kp"][i] == pytest.approx(float(good.kp), rel=0.03)
    assert gains["ti"][i] == pytest.approx(float(good.ti), rel=0.03)
    assert injected["counts"]["reverted"] == 0 and gains["reverted"][i] == 0.0
    assert any(why.startswith("applied in place of kp 0.75, Ti 0.06 on probation") for _, why in injected["decisions"])
    after = [(t, kp, ti) for t, kp, ti, _ in applied if t > INJECT_AT_S + 0.05]
    assert after[0][1:] == (gains["kp"][i], gains["ti"][i])          # and the controller runs them


def test_the_tracking_recovers_after_the_replacement(injected):
    a = injected["arrays"]
    t = a["yaw_rate"]["stamp_ns"] * 1e-9
    n = len(t)
    e = a["reference"]["reference"][:n] - a["yaw_rate"]["yaw_rate"]
    steer = a["steer"]["steer"][:n]
    revert_s = a["gains"]["apply_at_s"][_replacement(injected)]

    def rms(x, lo, hi):
        sel = (t >= lo) & (t < hi)
        return float(np.sqrt(np.mean(x[sel] ** 2)))

    before, bad, after = rms(e, 6.0, INJECT_AT_S), rms(e, INJECT_AT_S + 0.5, revert_s), rms(e, revert_s + 1.0, 30.0)
    assert after <= 1.3 * before, (before, bad, after)
    # under the bad gains the steer works harder at high frequency; after the replacement it calms down again
    hf_bad = rms(np.diff(steer, prepend=steer[0]), INJECT_AT_S + 0.5, revert_s)
    hf_after = rms(np.diff(steer, prepend=steer[0]), revert_s + 1.0, 30.0)
    assert hf_after < hf_bad


def test_the_replay_of_the_bag_makes_the_same_decisions_and_the_same_replacement(injected):
    from yaw_retuner.bags import read_bag
    from yaw_retuner.learning.predictor import Predictor
    from yaw_retuner.replay import replay_bag
    from yaw_retuner.core.scenario import PAPER_TWIN
    from yaw_retuner.resources import shipped_model
    r = replay_bag(injected["bag"], lambda path: Predictor(path or shipped_model(PAPER_TWIN.tuner_model), threads=1))
    replayed = [(round(w["stamp_s"] * 1e9), w["decision"]) for w in r["windows"]]
    assert replayed == injected["decisions"] and r["summary"]["reverted"] == 0
    status = read_bag(injected["bag"]).topics["/tuner/status"].messages
    assert [m.status[0].message for m in status] == [why[:200] for _, why in injected["decisions"]]
    assert sum(m.status[0].message.startswith("applied in place of kp 0.75, Ti 0.06") for m in status) == 1
    est = read_bag(injected["bag"]).topics["/tuner/plant"].arrays()          # with each accepted window
    assert {"position.mu_low", "position.mu_high", "position.kp_low", "position.ti_high"} <= set(est)
    accepted = [w["plant_estimate"] for w in r["windows"] if w["kind"] is None]
    assert [p["kp_low"] for p in accepted] == est["position.kp_low"].tolist()
    assert all(p["mu_low"] <= p["mu"] <= p["mu_high"] for p in accepted)


def test_forged_controller_gains_faster_than_a_window_are_one_source_and_leave_the_hop_schedule_alone():
    """Alternating gains on /controller/gains every 5 ms for 12 s (as a forger would publish them) and one
    stamped 20 s in the past: no revert, one probation at most, the windows every hop (250 samples), those the
    storm overlaps refused as one oscillating source; before the fix the tuner reverted ~50 times in 0.65 s and
    judged a window every sample."""
    tuner = WindowTuner(_Fixed(), TunerSettings(min_steer_frequency_hz=0.0, hop=250))
    tuner.controller_changed(0, (0.3, 0.1))
    results, ts = [], 20_000_000
    rng = np.random.default_rng(5)
    for k in range(2500):                                        # 50 s of samples
        s = k * ts
        if 1000 <= k < 1600:                                      # 12 s of forged changes, 4 per sample
            for j in range(4):
                bad = (0.9, 0.05) if (4 * k + j) % 2 else (0.2, 0.3)
                r = tuner.controller_changed(s + j * 5_000_000, bad)
                assert r is None
        if k == 1800:
            assert tuner.controller_changed(s - 20_000_000_000, (0.7, 0.04)) is None      # 20 s old: stale
        tuner.add(s, "u", 0.03 * math.sin(0.2 * k) + 0.01 * rng.standard_normal())
        r = tuner.add(s, "y", 0.01 * rng.standard_normal())
        if r is not None:
            results.append(r)
    ends = np.array([r.end_ns for r in results]) // ts
    assert not any(r.reverted for r in results) and tuner.counts["reverted"] == 0
    assert len(results) <= 10 and np.all(np.diff(ends) >= 250), ends          # every hop, never every sample
    storm = [r for r in results if r.kind == "source"]
    assert storm and all("changed" in r.reason and "one oscillating source" in r.reason for r in storm)
    assert all(r.end_ns // ts < 1000 or r.start_ns // ts > 1850 for r in results if r.kind != "source")
    assert sum(c.open for c in tuner.probation.changes) <= 1 and tuner.counts["stale_changes"] == 1


def test_a_yaw_rate_sample_sent_twice_with_another_value_is_named_as_a_second_source():
    tuner = WindowTuner(_Fixed(), TunerSettings(min_steer_frequency_hz=0.0, hop=250))
    tuner.controller_changed(0, (0.3, 0.1))
    rng = np.random.default_rng(6)
    results = []
    for k in range(750):
        s = k * 20_000_000
        y = 0.01 * rng.standard_normal()
        if k == 100:
            tuner.add(s, "y", y + 0.05)                  # a second source's sample, overwritten by the plant's
        tuner.add(s, "y", y)
        if k == 400:
            tuner.add(s, "y", y)                         # a watchdog's re-send: the same value, nothing to say
        r = tuner.add(s, "u", 0.03 * math.sin(0.2 * k) + 0.01 * rng.standard_normal())
        if k == 600:
            tuner.add(s, "y", y - 0.05)                  # after the sample was paired: still the same stamp
        results.append(r) if r is not None else None
    kinds = [(r.start_ns // 20_000_000, r.kind, r.reason) for r in results]
    assert [k[1] for k in kinds] == ["source", None, "source"], kinds
    assert "1 of the window's samples came twice with different values" in kinds[0][2]
