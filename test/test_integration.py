"""Closed loop, all nodes in one executor, lock-step: the demo scenario re-tunes to the rule's gains.

First the paper's twin (`PAPER_TWIN`): μ 1.0 → 0.4 at 20 s, ΔM 0 → 200 kg at 40 s, random steering (2° rms,
1 Hz), seed 0, the E2 WaveNet, live; then the default demo (the real car's drive) and the nodes' own defaults.
"""
import math

import control
import numpy as np
import pytest

from yaw_retuner.core import NOMINAL, PIController, Twin, discrete_matrices, tune
from yaw_retuner.core.e2 import DEFAULT_NOISE_STD
from yaw_retuner.demo_report import summarise
from yaw_retuner.nodes.controller import gains_problem
from yaw_retuner.commands.demo import BANDWIDTH_HZ
from yaw_retuner.core.scenario import PAPER_TWIN
from yaw_retuner.nodes.graph import Graph, GraphConfig

pytestmark = pytest.mark.slow       # multi-process, command-line or long-graph: scripts/test.sh --fast leaves it out

EVENTS = ["20 mu 0.4", "40 mass_delta 200"]
SEED = 0


def _config(duration=60.0):
    return GraphConfig(duration_s=duration, reference={"profile": "random", "seed": SEED, "amplitude_deg": 2.0,
                                                       "frequency_hz": BANDWIDTH_HZ},
                       **PAPER_TWIN.graph(plant={"events": EVENTS, "seed": SEED}, tuner={"apply_mode": "live"}))


@pytest.fixture(scope="module")
def run():
    with Graph(_config()) as g:
        g.run(wall_timeout_s=300)
        arrays = g.nodes["monitor"].arrays()
        out = {"arrays": arrays, "summary": summarise(arrays, dict(g.nodes["tuner"].counts)),
               "applied": list(g.nodes["controller"].applied), "rejected": g.nodes["controller"].rejected,
               "bounds": g.nodes["tuner"].predictor.label_bounds, "tol": g.nodes["tuner"].core.settings.bound_tolerance}
    return out


def _margins(kp, ti, mu, md):
    a, b = discrete_matrices(mu, md, NOMINAL)
    plant = control.ss(a, b.reshape(2, 1), [[0.0, 1.0]], [[0.0]], NOMINAL.ts_s)
    ts = NOMINAL.ts_s
    pi = control.tf([kp * (1 + ts / (2 * ti)), kp * (ts / (2 * ti) - 1)], [1.0, -1.0], ts)
    _, pm, _, wc = control.margin(control.series(pi, plant))
    return pm, wc / (2 * math.pi)


def test_first_window_after_the_friction_drop_gives_the_rules_gains(run):
    change = run["summary"]["changes"][0]
    assert (change["time_s"], change["mu"]) == (20.0, 0.4)
    w = change["first_window"]
    assert w is not None and w["window_start_s"] >= 20.0 and w["theta_constant"]
    assert abs(w["kp_error_pct"]) <= 2.0, w
    assert abs(w["ti_error_pct"]) <= 2.0, w
    pm, fc = _margins(w["kp"], w["ti"], 0.4, 0.0)
    assert 78.0 <= pm <= 82.0, pm
    assert 3.4 <= fc <= 3.6, fc


def test_no_invalid_gain_reaches_the_controller(run):
    assert run["rejected"] == 0
    assert len(run["applied"]) >= 3 and run["applied"][0][3] == "initial"
    for stamp, kp, ti, source in run["applied"][1:]:
        assert source == "tuner" and gains_problem(kp, ti) is None
        for name, v in (("kp", kp), ("ti", ti)):
            lo, hi = run["bounds"][name]
            assert lo * (1 - run["tol"]) <= v <= hi * (1 + run["tol"])


def _ideal_loop(reference: np.ndarray) -> np.ndarray:
    """The same drive with a PI tuned by R(Θ true) throughout: measured yaw rate per sample."""
    n = len(reference)
    noise = DEFAULT_NOISE_STD * np.random.default_rng(SEED).standard_normal(n)
    twin = Twin(1.0, 0.0, NOMINAL)
    g = tune(1.0, 0.0)
    pi = PIController(float(g.kp), float(g.ti), NOMINAL.ts_s)
    y = np.empty(n)
    for k in range(n):
        t = k * NOMINAL.ts_s
        theta = (0.4, 0.0) if 20.0 <= t + 1e-9 < 40.0 else (0.4, 200.0) if t + 1e-9 >= 40.0 else None
        if theta and (twin.mu, twin.mass_delta) != theta:
            twin.set_theta(*theta)
            r = tune(*theta)
            pi.set_gains(float(r.kp), float(r.ti))
        y[k] = twin.yaw_rate + noise[k]
        twin.step(pi.step(reference[k] - y[k]))
    return y


def test_tracking_after_retuning_is_within_5_percent_of_the_rules_pi(run):
    a = run["arrays"]
    y = a["yaw_rate"]["yaw_rate"]
    assert len(y) == 3000
    np.testing.assert_array_equal(a["reference"]["stamp_ns"][:3000], a["yaw_rate"]["stamp_ns"])
    r = a["reference"]["reference"][:3000]            # the reference runs ahead of the loop
    ideal = _ideal_loop(r)
    t = a["yaw_rate"]["stamp_ns"] * 1e-9
    retuned = [w["apply_at_s"] for w in run["summary"]["windows"] if w["applied"] and w["window_start_s"] >= 20.0]
    start = retuned[0]                       # the first swap after the friction drop
    for lo, hi in ((start, 40.0), (start + 20.0, 60.0)):
        sel = (t >= lo) & (t < hi)
        ours = float(np.sqrt(np.mean((r[sel] - y[sel]) ** 2)))
        best = float(np.sqrt(np.mean((r[sel] - ideal[sel]) ** 2)))
        assert ours <= 1.05 * best, (lo, hi, ours, best)


def test_lockstep_is_deterministic(run):
    with Graph(_config(duration=30.0)) as g:
        g.run(wall_timeout_s=300)
        again = g.nodes["monitor"].arrays()
    first = run["arrays"]
    n = len(again["yaw_rate"]["yaw_rate"])
    np.testing.assert_array_equal(again["yaw_rate"]["yaw_rate"], first["yaw_rate"]["yaw_rate"][:n])
    k = len(again["gains"]["kp"])
    assert k >= 4
    np.testing.assert_array_equal(again["gains"]["kp"], first["gains"]["kp"][:k])
    np.testing.assert_array_equal(again["gains"]["ti"], first["gains"]["ti"][:k])


def test_windows_of_constant_plant_stay_within_half_the_grip(run):
    """The driver's plausible driving keeps every window of constant plant within half the grip, but the one
    right after the friction drop: the loop there still runs the dry road's gains on the wet road (the tuner's
    first window on it ends the window), and the yaw rate overshoots the request (0.54 μg measured)."""
    s = run["summary"]
    assert s["windows_theta_constant"] >= 8
    changes = [float(e.split()[0]) for e in EVENTS]
    settled = [w for w in s["windows"] if w["theta_constant"]
               and not any(0 <= w["window_start_s"] - t < 250 * 0.02 for t in changes)]
    assert len(settled) >= 7 and 0.2 < max(w["peak_lateral_accel_mu_g"] for w in settled) <= 0.5
    assert all(w["peak_lateral_accel_mu_g"] <= 0.5 for w in settled)
    assert s["peak_lateral_accel_mu_g_max"] <= 0.6


def test_a_speed_change_is_scored_at_the_new_speed_and_a_one_speed_model_refuses_it(tmp_path):
    import json
    import subprocess
    import sys
    from yaw_retuner.core.car import Plants
    from yaw_retuner.core.rule import tune_plants
    demo = [sys.executable, "-m", "yaw_retuner.cli", "demo", "--duration", "12", "--event", "0 speed 25", "--no-record"]
    # The paper's twin with the E2 model, trained at 20 m/s only: every window at 25 m/s is refused.
    proc = subprocess.run(demo + ["--scenario", "paper", "--out", str(tmp_path / "e2")], capture_output=True,
                          text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr
    s = json.loads((tmp_path / "e2" / "summary.json").read_text())
    assert s["windows"] == [] and "the model knows the plant at 20 m/s only" in proc.stderr
    # The car with the family model: scored against R of the car at 25 m/s.
    proc = subprocess.run(demo + ["--scenario", "car", "--out", str(tmp_path / "car")], capture_output=True, text=True,
                          timeout=300)
    assert proc.returncode == 0, proc.stderr
    s = json.loads((tmp_path / "car" / "summary.json").read_text())
    c = s["config"]
    at25 = tune_plants(Plants.make(1.0, 0.0, 25.0, c["actuator_lag"], c["sensor_delay"], model="car"))
    assert s["windows"] and all(w["speed"] == 25.0 for w in s["windows"])
    w = s["windows"][-1]
    assert w["kp_rule"] == pytest.approx(float(at25.kp[0]), rel=1e-12)
    assert w["ti_rule"] == pytest.approx(float(at25.ti[0]), rel=1e-12)
    assert w["kp_error_pct"] == pytest.approx((w["kp"] / w["kp_rule"] - 1) * 100, rel=1e-9)


def test_the_default_demo_is_the_real_cars_drive_and_meets_its_criterion(tmp_path):
    """`demo` with no flags: the real car's drive — Pacejka tyres, 20 ms of actuator lag, one sample of latency,
    the E3 model refined on each window, learning the actuator over its windows (told nothing) — a friction
    drop, a load change and a speed change; the window across the speed change is refused; the first window
    fully after each change is within 2 % of R on the true car, at 80 ± 2° of phase margin there, and none of
    the changes is reverted."""
    import json
    import subprocess
    import sys
    proc = subprocess.run([sys.executable, "-m", "yaw_retuner.cli", "demo", "--no-record", "--out", str(tmp_path)],
                          capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stderr
    s = json.loads((tmp_path / "summary.json").read_text())
    c = s["config"]
    assert (c["scenario"], c["plant"], c["tyre"], c["actuator_lag"], c["sensor_delay"], c["actuator"]) == (
        "car", "car", "pacejka", 0.02, 1, "learned")
    assert c["model"].endswith("e3_wavenet.pt") and c["events"] == ["15 mu 0.4", "30 mass_delta 200", "45 speed 28"]
    assert [ch["speed"] for ch in s["changes"]][-1] == 28
    assert "speed changes by" in proc.stderr            # the window over the speed change is refused, and said so
    for ch in s["changes"]:
        f = ch["first_window"]
        assert abs(f["kp_error_pct"]) <= 2 and abs(f["ti_error_pct"]) <= 2 and abs(f["phase_margin_deg"] - 80) <= 2, f
    assert "phase margin" in proc.stdout
    assert "learned the car's actuator" in proc.stderr and s["tuner"].get("reverted", 0) == 0


def test_the_nodes_defaults_are_the_real_cars_loop_with_the_family_model():
    """The nodes with their own defaults, as the README's `ros2 run` lines start them: the plant is the car of
    the real-car family, the controller starts at R of that car, the tuner runs the E3 WaveNet and estimates
    the actuator itself; every window is accepted and within 2 % of R on the true car."""
    from yaw_retuner.core.plant_config import PlantConfig
    from yaw_retuner.core.rule import tune_plants
    cfg = GraphConfig(duration_s=20.0, reference={"frequency_hz": BANDWIDTH_HZ}, tuner={"apply_mode": "live"},
                      log_level="warn")
    with Graph(cfg) as g:
        g.run(wall_timeout_s=300)
        plant, tuner, controller = g.nodes["plant"], g.nodes["tuner"], g.nodes["controller"]
        s = summarise(g.nodes["monitor"].arrays(), dict(tuner.counts))
        assert plant.config.model == "car" and (plant.config.actuator_lag, plant.config.sensor_delay) == (0.0, 0)
        assert tuner.predictor.experiment == "e3" and tuner.predictor.path.endswith("e3_wavenet.pt")
        car = PlantConfig(model="car")
        r = tune_plants(car.plants(), car.params())
        assert controller.applied[0][1:] == (float(r.kp[0]), float(r.ti[0]), "initial")
        assert (tuner.core.settings.actuator_lag, tuner.core.settings.sensor_delay) == (-1.0, -1)       # not told
        assert tuner.core.learner.state(tuner.core.settings) == "learned"                            # learned
        assert abs(tuner.core.actuator.lag) < 0.002 and tuner.core.actuator.delay == 0
    assert len(s["windows"]) >= 3 and tuner.counts["rejected"] == 0
    for w in s["windows"]:
        assert abs(w["kp_error_pct"]) <= 2 and abs(w["ti_error_pct"]) <= 2, w


def test_the_loop_starts_once_its_latched_values_are_delivered():
    # Matched is not delivered: the plant joins the executor only once the driver has the road and the tuner
    # the controller's gains (a fast machine ran 250 lock-step samples before they came; the drive then differed
    # from its repeat in whether the first window's gains were applied).
    with Graph(_config(duration=1.0)) as g:
        assert g.nodes["plant"].k == 0 and g.nodes["tuner"].core.probation.current is not None
        assert g.nodes["reference"].theta_messages >= 1
        g.run(wall_timeout_s=60)
        assert g.nodes["plant"].k == 50


def test_a_loop_past_its_wall_timeout_stops_promptly_and_says_where():
    # Graph.run spins in the executor's own loop; a busy loop must still stop at its wall timeout (the
    # executor's own timeout is honoured only while idle), and an idle one must still run its timers (the start).
    import time
    with Graph(_config(duration=3600.0)) as g:
        t0 = time.perf_counter()
        with pytest.raises(TimeoutError, match=r"within 0.5 s of wall time \(at sample \d+\)"):
            g.run(wall_timeout_s=0.5)
        assert time.perf_counter() - t0 < 5.0 and g.nodes["plant"].k > 10
