"""Networks for the real-car family: the speed input (channel, FiLM), the ki target, the plant estimates."""
import numpy as np
import pytest
import torch

from yaw_retuner.core.datasets import save_npz
from yaw_retuner.core.e3 import E3Spec, generate_e3
from yaw_retuner.learning.models import CNNConfig, WaveNetConfig, build_model
from yaw_retuner.learning.normalise import NormalisationError, Normaliser
from yaw_retuner.learning.predictor import Predictor
from yaw_retuner.learning.train import TrainConfig, TrainingError, train

CONFIGS = [WaveNetConfig(channels=6, interleave=False, readout="mean", outputs=6),
           CNNConfig(filters=(8, 8, 8), readout="mean", outputs=6)]


@pytest.mark.parametrize("base", CONFIGS, ids=["wavenet", "cnn"])
@pytest.mark.parametrize("mode", ["channel", "film"])
def test_speed_input_shapes_and_effect(base, mode):
    from dataclasses import replace
    torch.manual_seed(0)
    model = build_model(replace(base, speed_input=mode)).eval()
    x = torch.randn(4, 2, 250)
    v = torch.tensor([-1.0, 0.0, 1.0, 2.0])
    out = model(x, v)
    assert out.shape == (4, 6)
    same_x = x[:1].expand(4, 2, 250)
    moved = model(same_x, v)
    if mode == "film":                          # zero-initialised: the untrained net ignores the speed
        assert torch.allclose(moved, moved[:1].expand(4, 6))
        with torch.no_grad():
            model.film.map.weight.fill_(0.1)
        moved = model(same_x, v)
    assert not torch.allclose(moved[0], moved[3])     # the speed reaches the output
    with pytest.raises(AssertionError, match="speed"):
        model(x)


def test_normaliser_ki_target_aux_and_speed_round_trip():
    rng = np.random.default_rng(0)
    kp, ti = rng.uniform(0.2, 0.8, 50), rng.uniform(0.05, 1.5, 50)
    aux = {"mu": rng.uniform(0.3, 1.1, 50), "sensor_delay": rng.integers(0, 3, 50)}
    n = Normaliser.fit(kp, ti, second="ki", aux=aux, speed=rng.uniform(10, 35, 50))
    z = n.targets(kp, ti, aux)
    assert z.shape == (50, 4) and abs(z[:, 1].mean()) < 1e-5 and abs(z[:, 1].std() - 1) < 1e-4
    k2, t2 = n.gains(z)
    np.testing.assert_allclose(k2, kp, rtol=1e-5)
    np.testing.assert_allclose(t2, ti, rtol=1e-5)
    np.testing.assert_allclose(n.plant(z)["mu"], aux["mu"], rtol=1e-5)
    assert Normaliser.from_dict(n.to_dict()) == n
    with pytest.raises(NormalisationError, match="speed"):
        n.speed([20.0, float("nan")])
    with pytest.raises(NormalisationError, match="plant"):
        n.targets(kp, ti)
    with pytest.raises(ValueError, match="second"):
        Normaliser(0, 1, 0, 1, second="td")


@pytest.fixture(scope="module")
def e3_data(tmp_path_factory):
    spec = E3Spec()
    d = generate_e3(400, 9, spec)
    path = tmp_path_factory.mktemp("e3") / "e3.npz"
    save_npz(path, {k: v for k, v in d.items() if k not in ("y_clean", "reference")},
             {"spec": spec.to_dict(), "seed": 9})
    return path, d


def test_train_a_speed_aware_model_with_plant_estimates_and_predict(e3_data, tmp_path):
    path, d = e3_data
    out = tmp_path / "m.pt"
    cfg = WaveNetConfig(channels=6, interleave=False, readout="mean", speed_input="film")
    metrics = train(str(path), str(out), cfg, TrainConfig(epochs=2, batch=64, threads=1, target="ki", aux=True),
                    progress=False, log=lambda s: None)
    assert {"val_ki_rms_pct", "val_mu_rms", "val_sensor_delay_rms"} <= set(metrics)
    p = Predictor(out, experiment="e3")
    assert p.takes_speed and p.normaliser.second == "ki" and p.normaliser.aux == (
        "mu", "mass_delta", "actuator_lag", "sensor_delay")
    est = p.predict_plant(d["u"][:5], d["y"][:5], speed=d["speed"][:5])
    assert set(est) == {"kp", "ti", "mu", "mass_delta", "actuator_lag", "sensor_delay"}
    assert all(v.shape == (5,) and np.all(np.isfinite(v)) for v in est.values())
    kp, ti = p.predict(d["u"][:5], d["y"][:5], speed=d["speed"][:5])
    np.testing.assert_array_equal(kp, est["kp"])
    one = p.predict(d["u"][:1], d["y"][:1], speed=d["speed"][0])         # a scalar speed for one window
    assert one[0][0] == pytest.approx(kp[0], rel=1e-6)
    with pytest.raises(NormalisationError, match="speed"):
        p.predict(d["u"][:5], d["y"][:5])


def test_speed_models_need_speed_data_and_speed_free_models_refuse_a_speed(e3_data, tmp_path):
    from yaw_retuner.core.experiments import E1Spec, generate_e1
    e1 = tmp_path / "e1.npz"
    save_npz(e1, {k: v for k, v in generate_e1(50, 1).items() if k not in ("mu", "mass_delta")},
             {"spec": E1Spec().to_dict()})
    with pytest.raises(TrainingError, match="speed"):
        train(str(e1), str(tmp_path / "x.pt"), WaveNetConfig(speed_input="channel"), TrainConfig(epochs=1, threads=1),
              progress=False, log=lambda s: None)
    with pytest.raises(TrainingError, match="--aux"):
        train(str(e1), str(tmp_path / "x.pt"), WaveNetConfig(), TrainConfig(epochs=1, threads=1, aux=True),
              progress=False, log=lambda s: None)
    path, d = e3_data
    train(str(path), str(tmp_path / "plain.pt"), WaveNetConfig(channels=4), TrainConfig(epochs=1, threads=1),
          progress=False, log=lambda s: None)
    p = Predictor(tmp_path / "plain.pt")
    with pytest.raises(NormalisationError, match="no speed"):
        p.predict(d["u"][:2], d["y"][:2], speed=d["speed"][:2])


def test_predict_checks_refines_an_e3_model_with_the_cars_actuator(tmp_path, capsys):
    """`predict --checks` on windows of one car: the tuner's refinement, told the car's lag and latency, gives
    gains nearer the rule than the network's; a lag outside the family's bounds is refused with exit 2."""
    import dataclasses
    import json

    from yaw_retuner.cli import main as cli
    from yaw_retuner.core.datasets import load_npz
    from yaw_retuner.resources import shipped_model
    spec = dataclasses.replace(E3Spec(), actuator_lag_range=(0.02, 0.02), sensor_delays=(1,))
    d = generate_e3(12, 515, spec)
    windows, out = tmp_path / "car.npz", tmp_path / "est.npz"
    save_npz(windows, {k: d[k] for k in ("u", "y", "speed", "kp", "ti")}, {"spec": spec.to_dict()})
    model = str(shipped_model("e3_wavenet.pt"))
    assert cli(["predict", "--model", model, "--windows", str(windows), "--out", str(out), "--checks",
                "--actuator-lag", "0.02", "--sensor-delay", "1"]) == 0
    json.loads(capsys.readouterr().out)
    res, _ = load_npz(out)
    assert np.all(res["accepted"] == (res["reason"] == ""))
    ok = res["accepted"]
    assert ok.sum() >= 6 and np.all(res["actuator_lag"][ok] == 0.02) and np.all(res["sensor_delay"][ok] == 1)
    err = np.abs(res["kp"][ok] / d["kp"][ok] - 1)
    err_net = np.abs(res["kp_network"][ok] / d["kp"][ok] - 1)
    assert np.sqrt(np.mean(err ** 2)) < 0.5 * np.sqrt(np.mean(err_net ** 2))
    assert cli(["predict", "--model", model, "--windows", str(windows), "--out", str(tmp_path / "x.npz"), "--checks",
                "--actuator-lag", "0.5"]) == 2
    assert "actuator_lag" in capsys.readouterr().err


def test_calibrate_an_e3_model_for_its_actuator_setting(tmp_path, capsys):
    """`calibrate` on E3 windows judges them with the tuner's code and records the actuator setting; the
    tuner uses a calibration with its own setting only; windows without the actuator columns → exit 2."""
    import json

    from yaw_retuner.cli import main as cli
    from yaw_retuner.identification.intervals import IntervalCalibration
    from yaw_retuner.resources import shipped_model
    from yaw_retuner.retuner import Actuator, TunerSettings, WindowTuner
    d = generate_e3(40, 6161)
    windows = tmp_path / "cal.npz"
    keys = ("u", "y", "speed", "kp", "ti", "mu", "mass_delta", "actuator_lag", "sensor_delay")
    save_npz(windows, {k: d[k] for k in keys}, {"spec": E3Spec().to_dict(), "seed": 6161})
    model = str(shipped_model("e3_wavenet.pt"))
    for setting in ("known", "estimated"):
        out = tmp_path / f"{setting}.json"
        assert cli(["calibrate", "--model", model, "--windows", str(windows), "--out", str(out),
                    "--actuator", setting]) == 0
        summary = json.loads(capsys.readouterr().out)
        cal = IntervalCalibration.load(out, model)
        assert cal.actuator == setting and summary["used"] >= 30 and f"actuator {setting}" in cal.source
        assert all(v > 0 for v in cal.q.values())
    p = Predictor(model, experiment="e3", threads=1)
    tuner = WindowTuner(p, TunerSettings(min_steer_frequency_hz=0.0), intervals=IntervalCalibration.load(
        tmp_path / "estimated.json", model))
    stamps = np.arange(250, dtype=np.int64) * 20_000_000
    v = tuner.judge(stamps, d["u"][0], d["y"][0], np.full(250, d["speed"][0]))
    assert "kp_low" in v.plant                                    # estimated, as the tuner's default
    v = tuner.judge(stamps, d["u"][0], d["y"][0], np.full(250, d["speed"][0]),
                    Actuator(float(d["actuator_lag"][0]), int(d["sensor_delay"][0])))
    assert "kp_low" not in v.plant                                # told the actuator: not this calibration's
    bare = tmp_path / "bare.npz"
    save_npz(bare, {k: d[k] for k in ("u", "y", "speed", "kp", "ti", "mu", "mass_delta")}, {"spec": E3Spec().to_dict()})
    assert cli(["calibrate", "--model", model, "--windows", str(bare), "--out", str(tmp_path / "x.json")]) == 2
    assert "actuator_lag" in capsys.readouterr().err


def test_a_family_models_tuner_takes_the_calibration_of_its_own_actuator_setting(tmp_path):
    """One calibration per actuator setting next to the model: MODEL.intervals.json (known) and
    MODEL.estimated.intervals.json; the tuner node loads both (it moves from one to the other as it learns its
    car) and uses the one of the actuator in force: estimated while learning, known once told or learned."""
    import os
    import shutil

    import rclpy
    from rclpy.context import Context
    from rclpy.parameter import Parameter

    from yaw_retuner.identification.intervals import calibration_for, sidecar_path
    from yaw_retuner.nodes.tuner import Tuner
    from yaw_retuner.resources import shipped_model
    from yaw_retuner.retuner import actuator_setting
    m = tmp_path / "e3.pt"
    assert sidecar_path(m).name == "e3.intervals.json" == sidecar_path(m, "known").name
    assert sidecar_path(m, "estimated").name == "e3.estimated.intervals.json"
    with pytest.raises(ValueError, match="actuator"):
        sidecar_path(m, "guessed")
    assert (actuator_setting("e3", -1.0, -1), actuator_setting("e3", 0.02, -1), actuator_setting("e3", 0.02, 1),
            actuator_setting("e2", -1.0, -1)) == ("estimated", "estimated", "known", None)
    shipped = shipped_model("e3_wavenet.pt")
    shutil.copy(shipped, m)
    assert calibration_for(m, "", "estimated") == (None, "")                  # none next to this copy
    for setting in ("known", "estimated"):
        shutil.copy(sidecar_path(shipped, setting), sidecar_path(m, setting))
        cal, path = calibration_for(m, "", setting)
        assert cal.actuator == setting and path == str(sidecar_path(m, setting))
    ctx = Context()
    rclpy.init(context=ctx, signal_handler_options=rclpy.signals.SignalHandlerOptions.NO)
    try:
        for extra, setting in (({}, "estimated"), ({"actuator_lag": 0.02, "sensor_delay": 1}, "known")):
            params = [Parameter("model", value=str(m))] + [Parameter(k, value=v) for k, v in extra.items()]
            t = Tuner(parameter_overrides=params, context=ctx)
            try:
                assert t.intervals_path.split(os.pathsep) == [str(sidecar_path(m, s)) for s in ("known", "estimated")]
                cals = t.core.family.calibrations
                assert {k: c.actuator for k, c in cals.items()} == {"known": "known", "estimated": "estimated"}
                assert t.core.actuator.mode == setting
            finally:
                t.destroy_node()
        sidecar_path(m, "estimated").unlink()
        t = Tuner(parameter_overrides=[Parameter("model", value=str(m))], context=ctx)
        try:
            assert set(t.core.family.calibrations) == {"known"} and t.intervals_path == str(sidecar_path(m))
        finally:
            t.destroy_node()
    finally:
        rclpy.try_shutdown(context=ctx)
