"""The models shipped in models/ still meet the metrics recorded in them, on fresh windows.

Fresh seed (neither the training seed 1 nor the test seed 2), so this checks generalisation over PRBS
phases and noise, not memory. Tolerance: the rms of 2,000 windows has a sampling spread of a few %;
1.15 x the recorded validation figure leaves room for that and for heavy tails, while any broken
normalisation, weights or architecture gives many times the figure.
"""
from pathlib import Path

import numpy as np
import pytest

from yaw_retuner.core import generate_e1
from yaw_retuner.core.vehicle import VehicleParams
from yaw_retuner.core.e2 import generate_e2
from yaw_retuner.learning.predictor import Predictor
from yaw_retuner.learning.train import relative_rms_pct

MODELS = Path(__file__).resolve().parents[1] / "models"
SHIPPED = ["e1_wavenet.pt", "e1_wavenet_paper.pt", "e1_cnn.pt", "e2_wavenet.pt", "e2_cnn.pt"]
_FRESH: dict = {}


def _fresh(experiment: str):
    if experiment not in _FRESH:
        gen = generate_e1 if experiment == "e1" else generate_e2
        _FRESH[experiment] = gen(2000, seed=424_242)
    return _FRESH[experiment]


@pytest.mark.parametrize("name", SHIPPED)
def test_shipped_model_meets_its_recorded_metric(name):
    import torch
    torch.set_num_threads(2)
    path = MODELS / name
    assert path.is_file(), f"{path} is not in the repository"
    experiment = name.split("_")[0]
    fresh = _fresh(experiment)
    p = Predictor(path, experiment=experiment, ts_s=0.02, window=250)
    kp, ti = p.predict(fresh["u"], fresh["y"])
    rec = p.metrics
    assert rec["epochs"] >= 1 and rec["train_seconds"] > 0
    assert relative_rms_pct(fresh["kp"], kp) <= 1.15 * rec["val_kp_rms_pct"]
    assert relative_rms_pct(fresh["ti"], ti) <= 1.15 * rec["val_ti_rms_pct"]
    # Estimates stay inside the range of the training labels (give or take the error).
    lo, hi = rec_bounds = p.label_bounds["kp"]
    assert np.all(kp > 0.9 * lo) and np.all(kp < 1.1 * hi), rec_bounds


def test_e2_estimates_are_mirror_invariant_and_e1_ones_are_not_averaged():
    # E2 windows are as likely as their mirror images, so the predictor averages over both (exactly
    # symmetric); E1's PRBS is not, so E1 models see the window only as it is.
    d = _fresh("e2")
    p2 = Predictor(MODELS / "e2_wavenet.pt")
    assert p2.sign_average
    a, b = p2.predict(d["u"][:50], d["y"][:50]), p2.predict(-d["u"][:50], -d["y"][:50])
    np.testing.assert_allclose(a[0], b[0], rtol=1e-12)
    np.testing.assert_allclose(a[1], b[1], rtol=1e-12)
    p1 = Predictor(MODELS / "e1_wavenet.pt")
    assert not p1.sign_average


@pytest.mark.parametrize("name", [n for n in SHIPPED if "wavenet" in n])
def test_small_batches_of_a_shipped_wavenet_match_the_pytorch_model(name):
    # The tuner's one-window calls run the NumPy forward pass (learning/fastpath.py); PyTorch is the reference.
    fast, eager = Predictor(MODELS / name), Predictor(MODELS / name, optimise=False)
    assert fast._numpy is not None
    d = _fresh(name.split("_")[0])
    for i in range(0, 40, 4):
        a, b = fast.predict(d["u"][i], d["y"][i]), eager.predict(d["u"][i], d["y"][i])
        np.testing.assert_allclose(a[0], b[0], rtol=1e-6)
        np.testing.assert_allclose(a[1], b[1], rtol=1e-6)


def test_shipped_e3_wavenet_meets_its_recorded_metric_on_fresh_family_windows():
    """The work-in-progress model of the real-car family (not the tuner's default yet)."""
    from yaw_retuner.core.e3 import generate_e3
    p = Predictor(MODELS / "e3_wavenet.pt", experiment="e3", ts_s=0.02, window=250, threads=2)
    fresh = generate_e3(1000, seed=424_243)
    est = p.predict_plant(fresh["u"], fresh["y"], speed=fresh["speed"])
    rec = p.metrics
    assert p.takes_speed and rec["epochs"] >= 1
    assert relative_rms_pct(fresh["kp"], est["kp"]) <= 1.15 * rec["val_kp_rms_pct"]
    assert relative_rms_pct(fresh["kp"] / fresh["ti"], est["kp"] / est["ti"]) <= 1.15 * rec["val_ki_rms_pct"]
    assert np.sqrt(np.mean((est["mu"] - fresh["mu"]) ** 2)) <= 1.15 * rec["val_mu_rms"]


def test_the_numpy_forward_pass_of_the_e3_wavenet_takes_the_speed_channel():
    """The fast path of a model with a speed channel: the speed is one more, constant input row."""
    from yaw_retuner.core.e3 import generate_e3
    fast, eager = Predictor(MODELS / "e3_wavenet.pt"), Predictor(MODELS / "e3_wavenet.pt", optimise=False)
    assert fast._numpy is not None and fast.takes_speed
    d = generate_e3(24, seed=424_244)
    # 1e-6 relative (float32 sums in another order); the lag [s] and latency [samples] may lie near 0: plus an
    # absolute 1e-8 s and 1e-6 samples
    atol = {"actuator_lag": 1e-8, "sensor_delay": 1e-6}
    for mirror in (True, False):                     # the network alone, and the tuner's start (one pass)
        for i in range(0, 24, 3):
            a = fast.predict_plant(d["u"][i], d["y"][i], speed=d["speed"][i], mirror=mirror)
            b = eager.predict_plant(d["u"][i], d["y"][i], speed=d["speed"][i], mirror=mirror)
            for k in a:
                np.testing.assert_allclose(a[k], b[k], rtol=1e-6, atol=atol.get(k, 0.0), err_msg=k)
    a = fast.predict_plant(d["u"], d["y"], speed=d["speed"])            # batched, chunked
    b = eager.predict_plant(d["u"], d["y"], speed=d["speed"])
    for k in a:
        np.testing.assert_allclose(a[k], b[k], rtol=1e-6, atol=atol.get(k, 0.0), err_msg=k)


def test_the_e3_start_of_a_refinement_is_one_pass_and_the_network_alone_the_mirror_average():
    """E3 windows are as likely as their mirror images: the network alone averages both; where its estimate
    only starts the refinement (car_refine_steps > 0) the tuner runs one pass, on either path."""
    from yaw_retuner.core.e3 import generate_e3
    from yaw_retuner.retuner import TunerSettings, WindowTuner
    d = generate_e3(4, seed=424_246)
    for p in (Predictor(MODELS / "e3_wavenet.pt"), Predictor(MODELS / "e3_wavenet.pt", optimise=False)):
        assert p.sign_average
        one = p.outputs(d["u"], d["y"], speed=d["speed"], mirror=False)
        other = p.outputs(-d["u"], -d["y"], speed=d["speed"], mirror=False)
        np.testing.assert_allclose(p.outputs(d["u"], d["y"], speed=d["speed"]), 0.5 * (one + other), rtol=1e-6,
                                   atol=1e-7)
        assert np.max(np.abs(one - other)) > 1e-3                     # the two passes differ: the test can tell
    p = Predictor(MODELS / "e3_wavenet.pt")
    n = d["u"].shape[1]
    stamps = np.arange(n, dtype=np.int64) * 20_000_000
    for steps, mirror in ((2, False), (0, True)):
        tuner = WindowTuner(p, TunerSettings(apply_mode="log_only", car_refine_steps=steps, actuator_lag=0.02,
                                             sensor_delay=1))
        v = tuner.judge(stamps, d["u"][0], d["y"][0], np.full(n, d["speed"][0]))
        assert v.plant is not None, v.reason
        est = p.predict_plant(d["u"][0], d["y"][0], speed=d["speed"][0], mirror=mirror)
        mu = v.plant.get("mu_network", v.plant["mu"])
        assert mu == pytest.approx(float(est["mu"][0]), rel=1e-12), (steps, mirror)


LATER_VEHICLE_FIELDS = ("pacejka_shape", "steering_ratio")    # VehicleParams fields newer than the models


def test_the_specs_in_the_shipped_model_files_read_back_as_stored():
    """The one spec reader (core.specs) takes the metadata of every shipped model and writes it back unchanged."""
    from yaw_retuner.core.experiments import spec_from_dict
    files = sorted(MODELS.glob("*.pt"))
    assert len(files) >= len(SHIPPED)
    for f in files:
        stored = Predictor(f).spec
        spec = spec_from_dict(stored)
        written = spec.to_dict()
        for key in LATER_VEHICLE_FIELDS:           # fields added since a model was written: their defaults
            if key not in stored["vehicle"]:
                assert written["vehicle"].pop(key) == getattr(VehicleParams(), key), (f.name, key)
        assert spec.experiment == stored["experiment"] and written == stored, f.name


@pytest.mark.parametrize("known", [False, True])
def test_the_tuner_refines_the_e3_wavenet_on_the_window(known):
    """The tuner on a model of the family: the network's plant estimate refined on the window by the car's
    output error, gains R of the refined car — better than the network's own, far better with the car's
    actuator lag and latency set (benchmarks/e3_accuracy.py measures it on 1,000 windows per tyre)."""
    from yaw_retuner.core.e3 import generate_e3
    from yaw_retuner.retuner import Actuator, TunerSettings, WindowTuner
    p = Predictor(MODELS / "e3_wavenet.pt", experiment="e3", ts_s=0.02, window=250, threads=1)
    d = generate_e3(60, seed=424_245)
    checks = TunerSettings(min_steer_rms_deg=0.0, min_steer_frequency_hz=0.0, max_saturated_fraction=1.0,
                           oscillation_limit=0.0)
    from yaw_retuner.identification.intervals import calibration_for
    cal, _ = calibration_for(MODELS / "e3_wavenet.pt", "")           # the shipped one: for the actuator known
    assert cal is not None and cal.actuator == "known"
    tuner = WindowTuner(p, checks, intervals=cal)
    stamps = np.arange(250, dtype=np.int64) * 20_000_000
    kp, ti, kp_net, ti_net, took = [], [], [], [], []
    for i in range(60):
        actuator = Actuator(float(d["actuator_lag"][i]), int(d["sensor_delay"][i])) if known else None
        v = tuner.judge(stamps, d["u"][i], d["y"][i], np.full(250, d["speed"][i]), actuator)
        if v.kind == "interval":                                       # too wide: a refusal, not an estimate
            continue
        assert v.reason is None, v.reason
        kp.append(v.kp), ti.append(v.ti), kp_net.append(v.plant["kp_network"]), ti_net.append(v.plant["ti_network"])
        took.append(i)
        assert ("kp_low" in v.plant) == known                          # the calibration's setting only
        if known:
            assert v.plant["actuator_lag"] == d["actuator_lag"][i] and v.plant["sensor_delay"] == d["sensor_delay"][i]
            assert v.plant["kp_low"] < v.kp < v.plant["kp_high"]
            assert v.plant["kp_halfwidth"] <= tuner.settings.max_interval
    took = np.array(took)
    assert len(took) >= 55
    kp, ti, kp_net, ti_net = map(np.array, (kp, ti, kp_net, ti_net))
    kp_true, ki_true = d["kp"][took], (d["kp"] / d["ti"])[took]
    errs = [(relative_rms_pct(kp_true, a), relative_rms_pct(ki_true, a / b)) for a, b in ((kp, ti), (kp_net, ti_net))]
    (kp_ref, ki_ref), (kp_n, ki_n) = errs
    assert kp_ref < 0.8 * kp_n and ki_ref < 0.8 * ki_n   # measured 0.54x and 0.48x with lag and latency estimated
    if known:
        assert kp_ref < 1.2 and ki_ref < 1.2            # measured 0.77 % and 0.71 % on these windows
