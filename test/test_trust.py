"""The trust layer's parts: conformal intervals and their calibration file, the fast margin check against
python-control, and `predict --checks` / `calibrate` deciding with the tuner's own code."""
import json
import re
import math

import control
import numpy as np
import pytest

from yaw_retuner.cli import main as cli
from yaw_retuner.core.analysis import twin_loop_margin
from yaw_retuner.core.datasets import load_npz
from yaw_retuner.core.rule import tune
from yaw_retuner.core.vehicle import NOMINAL, discrete_matrices
from yaw_retuner.identification.intervals import (IntervalCalibration, IntervalError, calibrate,
                                                  conformal_quantile, sidecar_path)
from yaw_retuner.learning.predictor import Predictor
from yaw_retuner.core.scenario import PAPER_TWIN
from yaw_retuner.resources import shipped_model
from yaw_retuner.retuner import TunerSettings, WindowTuner

MODEL = shipped_model(PAPER_TWIN.tuner_model)


def test_the_conformal_quantile_is_the_ceil_n_plus_1_level_th_score():
    assert conformal_quantile(np.arange(1.0, 20.0), 0.95) == 19.0          # ⌈20 · 0.95⌉ = 19th of 19
    assert conformal_quantile(np.arange(1.0, 40.0), 0.95) == 38.0          # ⌈40 · 0.95⌉ = 38th of 39
    assert conformal_quantile(np.arange(1.0, 10.0), 0.95) == math.inf      # too few for 95 %


def test_a_calibration_covers_fresh_windows_of_the_same_kind(tmp_path):
    rng = np.random.default_rng(4)

    def draw(n):
        s = rng.uniform(0.001, 0.02, n)                # per-window scale of log kp
        truth = {"kp": np.full(n, 0.3), "ti": np.full(n, 0.1), "mu": np.full(n, 0.7), "mass_delta": np.full(n, 100.)}
        est = {"kp": 0.3 * np.exp(rng.standard_normal(n) * np.sqrt(s ** 2 + 0.005 ** 2)),
               "ti": 0.1 * np.exp(rng.standard_normal(n) * 0.01), "mu": 0.7 + s * rng.standard_normal(n),
               "mass_delta": 100 + 5 * rng.standard_normal(n)}
        return est, truth, {"kp": s, "ti": np.full(n, 0.001), "mu": s, "mass_delta": np.full(n, 5.0)}

    model = tmp_path / "m.pt"
    model.write_bytes(b"weights")
    cal = calibrate(*draw(4000), model, "synthetic")
    est, truth, scales = draw(4000)
    for name in ("kp", "ti"):
        lo, hi, _ = np.vectorize(lambda v, s: cal.gain_interval(name, v, s))(est[name], scales[name])
        assert 0.93 <= np.mean((truth[name] >= lo) & (truth[name] <= hi)) <= 0.97
    lo, hi = cal.plant_interval("mu", est["mu"], scales["mu"])
    assert 0.93 <= np.mean((truth["mu"] >= lo) & (truth["mu"] <= hi)) <= 0.97
    cal.save(tmp_path / "c.json")
    assert IntervalCalibration.load(tmp_path / "c.json", model) == cal
    with pytest.raises(ValueError, match="too few"):
        calibrate(*[{k: v[:10] for k, v in d.items()} for d in draw(10)], model, "x")


def test_a_calibration_per_tyre_model_covers_each_group_where_one_for_both_does_not(tmp_path):
    """Two groups of windows whose errors are 1 and 1.5 of their scale: one quantile for both over-covers the
    first and under-covers the second; the per-tyre ones cover each, and a window takes its fit's."""
    rng = np.random.default_rng(9)

    def draw(n):
        tyres = np.where(np.arange(n) % 2 == 0, "linear", "pacejka")
        k = np.where(tyres == "pacejka", 1.5, 1.0)
        s = rng.uniform(0.002, 0.02, n)
        truth = {"kp": np.full(n, 0.3), "ti": np.full(n, 0.1), "mu": np.full(n, 0.7), "mass_delta": np.full(n, 100.)}
        est = {"kp": 0.3 * np.exp(k * s * rng.standard_normal(n)), "ti": 0.1 * np.exp(k * s * rng.standard_normal(n)),
               "mu": 0.7 + k * s * rng.standard_normal(n), "mass_delta": 100 + k * 5 * rng.standard_normal(n)}
        return (est, truth, {"kp": s, "ti": s, "mu": s, "mass_delta": np.full(n, 5.0)}), tyres

    model = tmp_path / "m.pt"
    model.write_bytes(b"weights")
    data, tyres = draw(4000)
    cal = calibrate(*data, model, "synthetic", tyres=tyres)
    assert set(cal.by_tyre) == {"linear", "pacejka"} and cal.by_tyre["linear"]["windows"] == 2000
    assert cal.for_tyre("pacejka").q["kp"] > 1.15 * cal.for_tyre("linear").q["kp"]
    assert cal.for_tyre(None) is cal and cal.for_tyre("linear").by_tyre == {}
    assert "; pacejka tyres (2000 windows): q kp" in cal.describe()
    (est, truth, scales), tyres = draw(4000)

    def cover(c, sel):
        lo, hi, _ = np.vectorize(lambda v, s: c.gain_interval("kp", v, s))(est["kp"][sel], scales["kp"][sel])
        return np.mean((truth["kp"][sel] >= lo) & (truth["kp"][sel] <= hi))

    for t in ("linear", "pacejka"):
        assert 0.93 <= cover(cal.for_tyre(t), tyres == t) <= 0.97
    assert cover(cal, tyres == "linear") > 0.97 and cover(cal, tyres == "pacejka") < 0.93
    cal.save(tmp_path / "c.json")
    assert IntervalCalibration.load(tmp_path / "c.json", model) == cal
    d = json.loads((tmp_path / "c.json").read_text())
    (tmp_path / "slick.json").write_text(json.dumps({**d, "by_tyre": {"slick": d["by_tyre"]["linear"]}}))
    with pytest.raises(IntervalError, match="by_tyre names \\['slick'\\]"):
        IntervalCalibration.load(tmp_path / "slick.json", model)
    bad = {**d, "by_tyre": {"pacejka": {**d["by_tyre"]["pacejka"], "q": {**d["by_tyre"]["pacejka"]["q"], "ti": 1e-9}}}}
    (tmp_path / "tiny.json").write_text(json.dumps(bad))
    with pytest.raises(IntervalError, match="tyres pacejka: quantile ti"):
        IntervalCalibration.load(tmp_path / "tiny.json", model)
    old = {k: v for k, v in d.items() if k != "by_tyre"}              # a calibration made before the groups
    (tmp_path / "old.json").write_text(json.dumps(old))
    assert IntervalCalibration.load(tmp_path / "old.json", model).for_tyre("pacejka").q == cal.q
    with pytest.raises(ValueError, match="tyres must be"):
        calibrate(*data, model, "synthetic", tyres=tyres[:10])


def test_a_broken_or_foreign_calibration_is_refused_with_its_name(tmp_path):
    with pytest.raises(IntervalError, match="cannot read the interval calibration .*nope.json"):
        IntervalCalibration.load(tmp_path / "nope.json")
    (tmp_path / "bad.json").write_text("{")
    with pytest.raises(IntervalError, match="bad.json is not JSON"):
        IntervalCalibration.load(tmp_path / "bad.json")
    shipped = json.loads(sidecar_path(MODEL).read_text())
    (tmp_path / "old.json").write_text(json.dumps({**shipped, "version": 0}))
    with pytest.raises(IntervalError, match="calibration version 0"):
        IntervalCalibration.load(tmp_path / "old.json")
    (tmp_path / "neg.json").write_text(json.dumps({**shipped, "q": {**shipped["q"], "kp": -1}}))
    with pytest.raises(IntervalError, match="finite and > 0"):
        IntervalCalibration.load(tmp_path / "neg.json")
    with pytest.raises(IntervalError, match="calibrated for another model"):
        IntervalCalibration.load(sidecar_path(MODEL), shipped_model("e2_cnn.pt"))
    # values no calibration produces, with the model's own sha256 (q 1e-12 turned the width check off in silence)
    for name, bad, why in (("tiny", {"q": {**shipped["q"], "ti": 1e-12}}, "quantile ti = 1e-12 outside [0.5, 50]"),
                           ("huge", {"q": {**shipped["q"], "mu": 1e6}}, "quantile mu = 1e+06 outside"),
                           ("floor", {"floor": {**shipped["floor"], "kp": 3.0}}, "floor kp = 3 above 0.5"),
                           ("few", {"windows": 5}, "5 windows are too few for a 95% interval"),
                           ("level", {"level": 0.2}, "level 0.2 outside [0.5, 1)")):
        (tmp_path / f"{name}.json").write_text(json.dumps({**shipped, **bad}))
        with pytest.raises(IntervalError, match=f"{name}.json: {re.escape(why)}.*not what a calibration"):
            IntervalCalibration.load(tmp_path / f"{name}.json")
    e3 = shipped_model("e3_wavenet.pt")
    for path in (sidecar_path(MODEL), sidecar_path(e3, "known"), sidecar_path(e3, "estimated")):
        cal = IntervalCalibration.load(path)                      # the shipped ones are plausible
        assert cal.implausible() is None and f"from {cal.windows} windows" in cal.describe()


@pytest.mark.parametrize("mu, md, fk, ft", [(0.7, 150, 1, 1), (0.3, 0, 1.5, 0.7), (1.1, 300, 3, 0.5),
                                            (0.5, 50, 0.5, 2)])
def test_the_fast_margin_check_equals_python_control(mu, md, fk, ft):
    a, b = discrete_matrices(mu, md)
    g = tune(mu, md)
    kp, ti = float(g.kp) * fk, float(g.ti) * ft
    pm, fc = twin_loop_margin(kp, ti, a, b, NOMINAL.ts_s)
    ts = NOMINAL.ts_s
    plant = control.ss(a, b.reshape(2, 1), [[0.0, 1.0]], [[0.0]], ts)
    pi = control.tf([kp * (1 + ts / (2 * ti)), kp * (ts / (2 * ti) - 1)], [1.0, -1.0], ts)
    _, pm_c, _, wc = control.margin(control.series(pi, plant))
    assert pm == pytest.approx(pm_c, abs=1e-3) and fc == pytest.approx(wc / (2 * math.pi), rel=1e-4)


@pytest.fixture(scope="module")
def fresh(tmp_path_factory):
    path = tmp_path_factory.mktemp("trust") / "e2.npz"
    assert cli(["dataset", "--experiment", "e2", "--scenarios", "120", "--seed", "31337", "--out", str(path)]) == 0
    return path


def test_predict_checks_decides_with_the_tuners_code(fresh, tmp_path, capsys):
    out = tmp_path / "judged.npz"
    assert cli(["predict", "--model", str(MODEL), "--windows", str(fresh), "--out", str(out), "--checks"]) == 0
    summary = json.loads(capsys.readouterr().out)
    res, _ = load_npz(out)
    assert summary["accepted"] == int(res["accepted"].sum()) >= 100
    d, _ = load_npz(fresh)
    p = Predictor(MODEL, experiment="e2", threads=1)
    from yaw_retuner.identification.intervals import IntervalCalibration as Cal
    tuner = WindowTuner(p, TunerSettings(apply_mode="log_only"), intervals=Cal.load(sidecar_path(MODEL), MODEL))
    stamps = np.arange(250, dtype=np.int64) * 20_000_000
    for i in range(0, 120, 7):
        v = tuner.judge(stamps, d["u"][i], d["y"][i])
        assert bool(res["accepted"][i]) == (v.reason is None) and res["reason"][i] == (v.reason or "")
        if v.reason is None:
            assert res["kp_low"][i] == v.plant["kp_low"] and res["mu"][i] == v.plant["mu"]
    ok = res["accepted"]
    inside = (d["kp"][ok] >= res["kp_low"][ok]) & (d["kp"][ok] <= res["kp_high"][ok])
    assert inside.mean() >= 0.88                         # 95 % nominal; ~110 windows
    assert np.all(res["phase_margin_deg"][ok] > 77)


def test_calibrate_writes_what_the_tuner_loads_and_refuses_an_open_loop_model(fresh, tmp_path, capsys):
    out = tmp_path / "c.json"
    assert cli(["calibrate", "--model", str(MODEL), "--windows", str(fresh), "--out", str(out)]) == 0
    cal = IntervalCalibration.load(out, MODEL)
    assert cal.windows >= 100 and "seed 31337" in cal.source
    assert cli(["calibrate", "--model", str(MODEL), "--windows", str(fresh), "--out", str(out)]) == 2   # exists
    assert cli(["calibrate", "--model", str(shipped_model("e1_wavenet.pt")), "--windows", str(fresh),
                "--out", str(tmp_path / "d.json")]) == 2
    assert cli(["calibrate", "--model", str(MODEL), "--windows", str(fresh), "--out", str(tmp_path / "e.json"),
                "--level", "1.5"]) == 2
    assert "expected e2" in capsys.readouterr().err


def test_the_scalar_pi_response_equals_the_array_one():
    from yaw_retuner.core.pi import pi_frequency_response, pi_frequency_response_scalar
    w = np.geomspace(0.01, 150.0, 9)
    np.testing.assert_allclose([pi_frequency_response_scalar(0.3, 0.11, v, 0.02) for v in w],
                               pi_frequency_response(0.3, 0.11, w, 0.02), rtol=1e-14)
