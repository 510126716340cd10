"""The sim-to-real evaluation: the extended gray-box and the table on a few windows."""
import json

import numpy as np
import pytest

from yaw_retuner.core.car import Cars, Plants
from yaw_retuner.core.closed_loop import run_closed_loop
from yaw_retuner.identification.graybox import car_graybox_fit, car_refine
from yaw_retuner.sim2real import GROUPS, run_sim2real, write_sim2real


@pytest.mark.parametrize("mu, dm, vx, tau, d", [(0.55, 120.0, 25.0, 0.018, 1), (0.9, 30.0, 12.0, 0.0, 2),
                                                (0.35, 260.0, 33.0, 0.027, 0)])
def test_extended_graybox_recovers_a_noise_free_car_from_a_running_loop(mu, dm, vx, tau, d):
    rng = np.random.default_rng(1)
    ref = 0.05 * np.convolve(rng.standard_normal(500), np.ones(15) / 15, mode="same")[None]
    run = run_closed_loop(Cars(Plants.make(mu, dm, vx, tau, d)), ref, 0.3, 0.3, 0.02)
    f = car_graybox_fit(run.u[0, 250:], run.y[0, 250:], vx)              # the window starts mid-run
    assert f.sensor_delay == d
    assert [f.mu, f.mass_delta, f.actuator_lag] == pytest.approx([mu, dm, tau], rel=1e-4, abs=1e-6)


@pytest.mark.parametrize("lag_known", [False, True])
def test_refinement_from_a_rough_start_reaches_the_car(lag_known):
    mu, dm, vx, tau, d = 0.55, 120.0, 25.0, 0.018, 1
    rng = np.random.default_rng(2)
    ref = 0.05 * np.convolve(rng.standard_normal(500), np.ones(15) / 15, mode="same")[None]
    run = run_closed_loop(Cars(Plants.make(mu, dm, vx, tau, d)), ref, 0.3, 0.3, 0.02)
    start = (0.6, 180.0, 0.012)                       # a network's estimate: 9 % on mu, 60 kg, 6 ms off
    f = car_refine(run.u[0, 250:], run.y[0, 250:], vx, d, start, lag=tau if lag_known else None, iterations=6)
    assert [f.mu, f.mass_delta, f.actuator_lag] == pytest.approx([mu, dm, tau], rel=1e-3, abs=1e-5)
    assert f.converged and f.rms_residual < 1e-6 and f.sensor_delay == d
    none = car_refine(run.u[0, 250:], run.y[0, 250:], vx, d, start, iterations=0)
    assert (none.mu, none.mass_delta, none.actuator_lag) == start and none.rms_residual > 1e-4


def test_refinement_refuses_nonsense():
    u = np.zeros(250)
    with pytest.raises(ValueError, match="iterations"):
        car_refine(u, u, 20.0, 0, (0.7, 0.0, 0.01), iterations=-1)
    with pytest.raises(ValueError, match="lag"):
        car_refine(u, u, 20.0, 0, (0.7, 0.0, 0.01), lag=0.5)


def test_table_on_a_few_windows(tmp_path):
    groups = tuple(g for g in GROUPS if g.name in ("twin 20 m/s", "latency 2", "Pacejka 1.3 μg"))
    from yaw_retuner.resources import shipped_model
    res = run_sim2real(4, 3, {"WN-E2": str(shipped_model("e2_wavenet.pt"))}, ("GB", "GB-ext", "BB", "VRFT"),
                       bb_windows=1, groups=groups)
    twin = res["groups"]["twin 20 m/s"]["methods"]
    assert twin["GB"]["kp_rms_pct"] < 2 and twin["GB"]["within_3deg_share"] == 1.0   # the paper's GB at home
    lat = res["groups"]["latency 2"]["methods"]
    assert lat["GB-ext"]["pm_worst_deg"] > 75 > lat["WN-E2"]["pm_median_deg"]        # latency needs its model
    assert lat["BB"]["windows"] == 1
    assert not res["groups"]["Pacejka 1.3 μg"]["in_family"]
    files = write_sim2real(res, tmp_path)
    assert {"table.md", "results.json", "errors_kp.png", "errors_ki.png", "phase_margin.png"} <= set(files)
    text = (tmp_path / "table.md").read_text()
    assert "Pacejka 1.3 μg (outside the family)" in text and "| latency 2 | GB-ext |" in text
    saved = json.loads((tmp_path / "results.json").read_text())
    assert saved["groups"]["latency 2"]["methods"]["GB-ext"]["windows"] == 4


@pytest.mark.parametrize("seed", [3, 4, 5])
def test_refinement_reaches_a_car_at_the_corner_of_the_family(seed):
    """No actuator lag and no load, both at their bounds (the plant node's default car), and sensor noise that
    puts the unbounded optimum past them: the step must hold the parameters the bounds stop and move the
    others by their own step, not by a clipped joint one (which left 1.3-1.5 sigma of residual in the graph)."""
    rng = np.random.default_rng(seed)
    sigma = 0.0011
    ref = 0.05 * np.convolve(rng.standard_normal(500), np.ones(15) / 15, mode="same")[None]
    run = run_closed_loop(Cars(Plants.make(1.0, 0.0, 20.0, 0.0, 0)), ref, 0.25, 0.08, 0.02,
                          noise=sigma * rng.standard_normal((1, 500)))
    u, y = run.u[0, 250:], run.y[0, 250:]
    f = car_refine(u, y, 20.0, 0, (0.96, 0.0, 0.0), iterations=2)          # the tuner's steps
    best = car_graybox_fit(u, y, 20.0, delays=(0,))                        # the bounded optimum (scipy's trf)
    assert f.rms_residual <= 1.001 * best.rms_residual
    assert f.mu == pytest.approx(best.mu, abs=2e-3)


def test_a_shipped_cars_group():
    """A group per shipped car: its windows are that car's, the gray-box and the tuner (told the car) are scored
    against R of that car, and the network of the paper's car alone is not."""
    from yaw_retuner.resources import shipped_model
    groups = tuple(g for g in GROUPS if g.name == "car bmw_320i")
    assert len(groups) == 1 and groups[0].spec.vehicle.mass_kg == 1093.0
    e3 = str(shipped_model("e3_wavenet.pt"))
    res = run_sim2real(6, 3, {"WN-E3": e3}, ("GB-ext",), groups=groups, tuners={"tuner": (e3, True)})
    m = res["groups"]["car bmw_320i"]["methods"]
    assert m["GB-ext"]["kp_rms_pct"] < 1.5 and m["GB-ext"]["within_3deg_share"] == 1.0
    assert m["tuner"]["windows"] >= 5 and m["tuner"]["kp_rms_pct"] < 1.5 and m["tuner"]["within_3deg_share"] == 1.0
    assert m["WN-E3"]["kp_rms_pct"] > 3 * m["tuner"]["kp_rms_pct"]
