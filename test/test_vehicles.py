"""Vehicle descriptions: the files, their checks, the physics that takes them, and the tuner on another car."""
import json
import math
import subprocess
import sys
from dataclasses import replace

import numpy as np
import pytest
import yaml
from numpy.testing import assert_allclose

from reference import car_rule_via_control
from yaw_retuner.core.car import Cars, Plants, pacejka_rates
from yaw_retuner.core.e3 import E3Spec, generate_e3
from yaw_retuner.core.rule import tune_plants
from yaw_retuner.core.scoring import score_gains
from yaw_retuner.core.vehicle import NOMINAL, VehicleParams, continuous_matrices
from yaw_retuner.core.vehicle_file import (DEFAULT_VEHICLE, VehicleFileError, load_vehicle, parse_vehicle,
                                           shipped_vehicles, vehicle_of, write_vehicle)

CLI = [sys.executable, "-m", "yaw_retuner.cli"]

GOOD = {"name": "test_car", "mass_kg": 1450.0, "yaw_inertia_kgm2": 2100.0, "lf_m": 1.25, "lr_m": 1.45,
        "cornering_stiffness_front_n_per_rad": 150000.0, "cornering_stiffness_rear_n_per_rad": 170000.0}


def test_the_default_file_is_the_paper_car_and_every_shipped_file_loads():
    shipped = shipped_vehicles()
    assert {"paper_sports_car", "bmw_320i", "bmw_5_series", "cadillac_srx"} <= set(shipped)
    assert load_vehicle(shipped["paper_sports_car"]).params == NOMINAL
    assert vehicle_of(None) is DEFAULT_VEHICLE and vehicle_of("").params == NOMINAL
    assert vehicle_of("paper_sports_car").is_default
    for name, path in shipped.items():
        v = load_vehicle(path)
        assert v.name == name and v.source, name            # each names where its figures come from
        assert v.is_default == (name == "paper_sports_car")


def test_a_written_file_reads_back_to_the_same_car(tmp_path):
    v = parse_vehicle(GOOD)
    back = load_vehicle(write_vehicle(v, tmp_path / "car.yaml"))
    assert back.params == v.params and back.speed_range == v.speed_range and back.name == v.name


def test_the_pacejka_stiffness_factor_gives_the_axle_stiffness():
    d = {**GOOD, "pacejka_b_rear_per_rad": 9.0, "pacejka_shape": 1.4}
    del d["cornering_stiffness_rear_n_per_rad"]
    v = parse_vehicle(d)
    fz_rear = GOOD["mass_kg"] * 9.81 * GOOD["lf_m"] / (GOOD["lf_m"] + GOOD["lr_m"])
    assert v.params.cr_n_per_rad == pytest.approx(9.0 * 1.4 * fz_rear, rel=1e-12)
    assert v.params.pacejka_shape == 1.4


@pytest.mark.parametrize("change, words", [
    ({"mass_kg": None}, ["mass_kg: missing"]),
    ({"mass_kg": -1500.0}, ["mass_kg: must be > 0 kg"]),
    ({"mass_kg": 1.45}, ["mass_kg", "kg", "in t is 1000 times too small"]),
    ({"lf_m": 1250.0}, ["lf_m", "in mm is 1000 times too large"]),
    ({"lf_m": 0.0, "lr_m": 0.0}, ["lf_m: must be > 0 m", "lr_m: must be > 0 m"]),
    ({"cornering_stiffness_front_n_per_rad": 150.0}, ["kN/rad is 1000 times too small"]),
    ({"cornering_stiffness_rear_n_per_rad": math.nan}, ["cornering_stiffness_rear_n_per_rad: must be finite"]),
    ({"yaw_inertia_kgm2": "heavy"}, ["yaw_inertia_kgm2: must be a number in kg m^2"]),
    ({"yaw_inertia_kgm2": 21000.0}, ["dynamic index"]),
    ({"pacejka_b_front_per_rad": 10.0}, ["front axle's cornering stiffness", "not both"]),
    ({"speed_range_mps": [5, 50]}, ["speed_range_mps", "within the family's [10, 35] m/s"]),
    ({"colour": "red"}, ["colour: not a field"]),
    ({"name": "my car!"}, ["name:"]),
])
def test_bad_fields_are_named_with_their_units(change, words):
    d = {**GOOD, **change}
    d = {k: v for k, v in d.items() if v is not None}
    with pytest.raises(VehicleFileError) as e:
        parse_vehicle(d, "car.yaml")
    for w in words:
        assert w in str(e.value), str(e.value)


def test_bad_files(tmp_path):
    with pytest.raises(VehicleFileError, match="no such vehicle file"):
        load_vehicle(tmp_path / "none.yaml")
    (tmp_path / "bad.yaml").write_text("mass_kg: [1, 2\n")
    with pytest.raises(VehicleFileError, match="not a readable YAML file"):
        load_vehicle(tmp_path / "bad.yaml")
    (tmp_path / "list.yaml").write_text("- 1\n- 2\n")
    with pytest.raises(VehicleFileError, match="a mapping of fields"):
        load_vehicle(tmp_path / "list.yaml")
    with pytest.raises(VehicleFileError, match="neither a vehicle file nor a shipped car"):
        vehicle_of("no_such_car")


@pytest.mark.slow
@pytest.mark.parametrize("change", [{"mass_kg": None}, {"mass_kg": -1500.0}, {"lf_m": 0.0, "lr_m": 0.0},
                                    {"lr_m": math.nan}, {"mass_kg": 1.45}])
def test_the_commands_refuse_a_bad_file_with_one_line_and_exit_2(tmp_path, change):
    d = {k: v for k, v in {**GOOD, **change}.items() if v is not None}
    path = tmp_path / "car.yaml"
    path.write_text(yaml.safe_dump(d))
    for args in (["rule", "--plant", "car", "--mu", "0.7", "--mass-delta", "100", "--vehicle", path],
                 ["dataset", "--experiment", "e3", "--scenarios", "4", "--seed", "1", "--out",
                  tmp_path / "d.npz", "--vehicle", path]):
        p = subprocess.run(CLI + [str(a) for a in args], capture_output=True, text=True, timeout=120)
        assert p.returncode == 2, p.stderr
        lines = p.stderr.strip().splitlines()
        assert len(lines) == 1 and "Traceback" not in p.stderr and str(path) in lines[0], p.stderr
    assert not (tmp_path / "d.npz").exists()


def test_the_steering_ratio_scales_the_input_only():
    """A car whose steer is read at the steering wheel (ratio 13) is the same car driven by steer / 13."""
    car = replace(NOMINAL, steering_ratio=13.0)
    plants = Plants.make([0.5, 0.9], [50.0, 250.0], [15.0, 30.0], [0.0, 0.02], [0, 1], ["linear", "pacejka"])
    u = np.radians(1.0) * np.sin(np.arange(200) * 0.15)
    a, b = Cars(plants, car), Cars(plants, NOMINAL)
    for uk in u:
        assert_allclose(a.measured(), b.measured(), rtol=1e-12, atol=1e-15)
        a.step(13.0 * uk)
        b.step(uk)
    ac, bc = continuous_matrices(0.7, 100.0, car)
    ac0, bc0 = continuous_matrices(0.7, 100.0, NOMINAL)
    assert_allclose(ac, ac0, rtol=0, atol=0)
    assert_allclose(bc, bc0 / 13.0, rtol=1e-15)
    # the rule's kp is in the measured steer's units: 13 times the road wheel's, Ti unchanged
    g, g0 = tune_plants(plants, car), tune_plants(plants, NOMINAL)
    assert_allclose(g.kp, 13.0 * g0.kp, rtol=1e-9)
    assert_allclose(g.ti, g0.ti, rtol=1e-9)


def test_pacejka_shape_and_the_linearisation_on_another_car():
    car = parse_vehicle({**GOOD, "pacejka_shape": 1.6}).params
    plants = Plants.make([0.4, 1.0], [0.0, 200.0], [12.0, 33.0], tyre="pacejka")
    ac, bc = continuous_matrices(plants.mu, plants.mass_delta, car, speed=plants.speed)
    h, zero = 1e-7, np.zeros(2)
    for col, (db, dr, dd) in enumerate([(h, 0, 0), (0, h, 0), (0, 0, h)]):
        up = np.array(pacejka_rates(plants, zero + db, zero + dr, zero + dd, car))
        dn = np.array(pacejka_rates(plants, zero - db, zero - dr, zero - dd, car))
        assert_allclose((up - dn).T / (2 * h), ac[:, :, col] if col < 2 else bc, rtol=1e-7, atol=1e-9)
    # at a large slip the force saturates at mu Fz sin(C_s pi / 2)
    big = np.array(pacejka_rates(plants, zero, zero, zero + 1e6, car))[1]
    fzf = (car.mass_kg + plants.mass_delta) * 9.81 * car.lr_m / (car.lf_m + car.lr_m)
    assert_allclose(big, car.lf_m * plants.mu * fzf * math.sin(1.6 * math.pi / 2) / car.jz_kgm2, rtol=1e-6)


@pytest.mark.parametrize("name", ["bmw_320i", "bmw_5_series", "cadillac_srx"])
def test_the_rule_on_a_shipped_car_agrees_with_python_control(name):
    p = vehicle_of(name).params
    rows = [(0.4, 100.0, 20.0, 0.0, 0), (0.9, 0.0, 28.0, 0.02, 1), (1.1, 300.0, 12.0, 0.0, 0)]
    plants = Plants.make(*(np.array(c) for c in zip(*rows)))
    g = tune_plants(plants, p)
    for i, row in enumerate(rows):
        kp, ti, fc = car_rule_via_control(*row, car=(p.mass_kg, p.lf_m, p.lr_m, p.jz_kgm2, p.cf_n_per_rad,
                                                     p.cr_n_per_rad))
        assert g.kp[i] == pytest.approx(kp, rel=1e-6) and g.ti[i] == pytest.approx(ti, rel=1e-6), row
        assert g.crossover_hz[i] == pytest.approx(fc, rel=1e-6), row


def _judge_told(tuner, w, i):
    """Window i of `w` through `tuner` as a drive feeds it: the car's actuator told, its speed measured."""
    tuner.update(actuator_lag=float(w["actuator_lag"][i]), sensor_delay=int(w["sensor_delay"][i]))
    n = w["u"].shape[1]
    stamps = (np.arange(n, dtype=np.int64) + i * (n + 50)) * 20_000_000
    for s in stamps:
        tuner.stream.speeds.add(int(s), float(w["speed"][i]))
    return tuner.evaluate(stamps, w["u"][i], w["y"][i])


def test_the_tuner_refines_on_a_described_car(tmp_path):
    """Told the car's file and its actuator, the shipped E3 tuner gives R of that car within the issue's 1.5 %."""
    import torch
    from yaw_retuner.identification.intervals import calibrations_for
    from yaw_retuner.learning.predictor import Predictor
    from yaw_retuner.resources import shipped_model
    from yaw_retuner.retuner import TunerSettings, WindowTuner
    torch.set_num_threads(1)
    vehicle = vehicle_of("bmw_320i")
    w = generate_e3(12, seed=31, spec=E3Spec(vehicle=vehicle.params))
    model = str(shipped_model("e3_wavenet.pt"))
    p = Predictor(model, experiment="e3", threads=1)
    cals, _ = calibrations_for(model, "", ("known", "estimated"))
    tuner = WindowTuner(p, TunerSettings(apply_mode="log_only", learn_actuator=False, probation=False,
                                         vehicle=str(vehicle.path)), cals)
    with pytest.raises(ValueError, match="vehicle: fixed at start-up"):
        tuner.update(vehicle="cadillac_srx")
    kp, ti, ok = [], [], []
    for i in range(len(w["u"])):
        r = _judge_told(tuner, w, i)
        kp.append(r.kp)
        ti.append(r.ti)
        ok.append(r.reason is None)
    ok = np.array(ok)
    assert ok.sum() >= 10
    kp, ti = np.array(kp)[ok], np.array(ti)[ok]
    assert np.max(np.abs(kp / w["kp"][ok] - 1)) < 0.03
    assert np.sqrt(np.mean((kp / w["kp"][ok] - 1) ** 2)) < 0.015
    plants = Plants.make(w["mu"], w["mass_delta"], w["speed"], w["actuator_lag"], w["sensor_delay"],
                         np.where(w["pacejka"], "pacejka", "linear")).subset(ok)
    assert np.all(score_gains(kp, ti, plants, params=vehicle.params).meets_spec)
    # the same windows judged as the paper's car: the model's car is not this one, and the tuner says so
    plain = WindowTuner(p, TunerSettings(apply_mode="log_only", learn_actuator=False, probation=False), cals)
    wrong = 0
    for i in range(len(w["u"])):
        r = _judge_told(plain, w, i)
        wrong += r.reason is None and abs(r.kp / w["kp"][i] - 1) > 0.03
    assert wrong == 0        # never a wrong gain accepted: refused, or (on a window that says little) close


def test_a_model_of_the_twin_refuses_another_car():
    from yaw_retuner.learning.predictor import Predictor
    from yaw_retuner.resources import shipped_model
    from yaw_retuner.retuner import TunerSettings, WindowTuner
    p = Predictor(str(shipped_model("e2_wavenet.pt")), experiment="e2", threads=1)
    with pytest.raises(ValueError, match="only a model of the real-car family"):
        WindowTuner(p, TunerSettings(vehicle="bmw_320i"))
    WindowTuner(p, TunerSettings(vehicle="paper_sports_car"))          # the twin's own car is fine


def test_other_cars_mean_other_gains():
    """The physics takes the file: the same (mu, dM, v) gives other gains on each shipped car."""
    plants = Plants.make(0.7, 150.0, 20.0)
    gains = {name: float(tune_plants(plants, vehicle_of(name).params).kp[0]) for name in shipped_vehicles()}
    assert gains["paper_sports_car"] == pytest.approx(0.35341, abs=5e-6)        # design §13's table
    assert len({round(v, 4) for v in gains.values()}) == len(gains)
    assert isinstance(VehicleParams().steering_ratio, float)


def test_another_cars_envelope_and_pair_check_take_its_gains():
    """The controller's guards on a described car (its `vehicle` parameter): R of that car passes them, where the
    paper car's envelope may refuse it."""
    from yaw_retuner.core.envelope import GainEnvelope, PairCheck, compute_envelope
    from yaw_retuner.resources import shipped_model
    params = vehicle_of("cadillac_srx").params
    plants = Plants.make([0.3, 0.6, 1.1], [300.0, 0.0, 100.0], [33.0, 20.0, 11.0], [0.03, 0.0, 0.01], [2, 0, 1])
    g = tune_plants(plants, params)
    own = compute_envelope(params=params, points=5)
    paper = GainEnvelope.load(shipped_model("gain_envelope.json"))
    check = PairCheck(params=params)
    refused_by_paper = 0
    for i in range(len(plants)):
        assert own.problem(g.kp[i], g.ti[i], plants.speed[i], 0.25) is None, i
        assert check.problem(g.kp[i], g.ti[i], plants.speed[i]) is None, i
        refused_by_paper += paper.problem(g.kp[i], g.ti[i], plants.speed[i], 0.25) is not None
    assert refused_by_paper >= 1            # why the controller needs the car too


def _car_windows(vehicle, m, seed, lag, delay):
    spec = E3Spec(vehicle=vehicle.params, actuator_lag_range=(lag, lag), sensor_delays=(delay,), pacejka_fraction=0.0)
    return generate_e3(m, seed=seed, spec=spec)


@pytest.mark.slow
def test_identify_learns_another_cars_actuator(tmp_path, capfd):
    """`identify --vehicle`: the actuator of a described car's windows, pooled on that car's physics."""
    from yaw_retuner.cli import main as cli
    from yaw_retuner.core.datasets import save_npz
    w = _car_windows(vehicle_of("cadillac_srx"), 8, 17, 0.02, 1)
    save_npz(tmp_path / "w.npz", {k: w[k] for k in ("u", "y", "speed")}, {"seed": 17})
    assert cli(["identify", str(tmp_path / "w.npz"), "--vehicle", "cadillac_srx"]) == 0
    out = json.loads(capfd.readouterr().out)
    assert out["vehicle"] == "cadillac_srx" and out["sensor_delay"] == 1 and out["known"]
    assert abs(out["actuator_lag_s"] - 0.02) < 0.002 and out["ros_args"].endswith("-p vehicle:=cadillac_srx")
    bad = tmp_path / "bad.yaml"
    bad.write_text(yaml.safe_dump({**GOOD, "lf_m": 0.0, "lr_m": 0.0}))
    assert cli(["identify", str(tmp_path / "w.npz"), "--vehicle", str(bad)]) == 2
    assert "lf_m: must be > 0 m" in capfd.readouterr().err


@pytest.mark.slow
def test_the_demo_on_another_car_is_scored_against_that_car(tmp_path):
    """`demo --vehicle`: the plant, the controller and the tuner take the car; every window is scored against R
    of that car, and the tuner's gains after the friction drop are within 2 % of it."""
    p = subprocess.run(CLI + ["demo", "--vehicle", "bmw_5_series", "--actuator", "known", "--duration", "40",
                              "--event", "15 mu 0.5", "--out", str(tmp_path)],
                       capture_output=True, text=True, timeout=600)
    assert p.returncode == 0, p.stderr
    s = json.loads((tmp_path / "summary.json").read_text())
    assert s["config"]["vehicle"] == "bmw_5_series"
    c = s["config"]
    params = vehicle_of("bmw_5_series").params
    wet = tune_plants(Plants.make(0.5, 0.0, 20.0, c["actuator_lag"], c["sensor_delay"], c["tyre"]), params)
    last = s["windows"][-1]
    assert last["kp_rule"] == pytest.approx(float(wet.kp[0]), rel=1e-9)
    assert abs(last["kp_error_pct"]) < 2 and abs(last["ti_error_pct"]) < 2
    assert s["controller_rejected_gains"] == 0
    # the replay of its bag scores against the same car (the tuner's recorded vehicle setting)
    from yaw_retuner.learning.predictor import Predictor
    from yaw_retuner.replay import replay_bag
    r = replay_bag(s["bag"], lambda path: Predictor(path, threads=1))
    scored = [w for w in r["windows"] if w.get("kp_rule") is not None]
    assert scored and scored[-1]["kp_rule"] == pytest.approx(last["kp_rule"], rel=1e-12)


@pytest.mark.slow
def test_adapt_goes_from_a_vehicle_file_to_a_working_tuner(tmp_path):
    """`yaw-retuner adapt` on a car the test describes (between the shipped ones): data, fine-tuning, both
    calibrations; the model it writes is of that car, and its tuner (no vehicle setting: the model's own car)
    refines on windows of that car to R of it. Small sizes here; docs/vehicles.md times the defaults."""
    import torch
    from yaw_retuner.identification.intervals import calibrations_for
    from yaw_retuner.learning.predictor import Predictor
    from yaw_retuner.retuner import TunerSettings, WindowTuner
    car = tmp_path / "my_car.yaml"
    car.write_text(yaml.safe_dump(GOOD))
    out = tmp_path / "adapted"
    p = subprocess.run(CLI + ["adapt", "--vehicle", str(car), "--out", str(out), "--scenarios", "300", "--epochs", "1",
                              "--calibration-windows", "150"], capture_output=True, text=True, timeout=900)
    assert p.returncode == 0, p.stderr
    summary = json.loads((out / "adapt.json").read_text())
    model = out / "e3_wavenet_test_car.pt"
    assert summary["model"] == str(model) and model.is_file()
    assert (out / "e3_wavenet_test_car.intervals.json").is_file()
    assert (out / "e3_wavenet_test_car.estimated.intervals.json").is_file()
    assert load_vehicle(out / "vehicle.yaml").params == parse_vehicle(GOOD).params
    assert set(summary["seconds"]) == {"training windows", "calibration windows", "fine-tuning",
                                       "calibration (known)", "calibration (estimated)"}
    torch.set_num_threads(1)
    pred = Predictor(str(model), experiment="e3", threads=1)
    assert pred.spec["vehicle"]["mass_kg"] == GOOD["mass_kg"]
    cals, _ = calibrations_for(str(model), "", ("known", "estimated"))
    tuner = WindowTuner(pred, TunerSettings(apply_mode="log_only", learn_actuator=False, probation=False), cals)
    assert not tuner.family.described and tuner.family.spec.vehicle.mass_kg == GOOD["mass_kg"]
    w = _car_windows(parse_vehicle(GOOD), 10, 77, 0.01, 0)
    ok, err = 0, []
    for i in range(10):
        r = _judge_told(tuner, w, i)
        if r.reason is None:
            ok += 1
            err.append(r.kp / w["kp"][i] - 1)
    assert ok >= 8 and np.max(np.abs(err)) < 0.03
    # a second run resumes: the data are kept, the training continues from its checkpoint
    p = subprocess.run(CLI + ["adapt", "--vehicle", str(car), "--out", str(out), "--scenarios", "300", "--epochs", "1",
                              "--calibration-windows", "150"], capture_output=True, text=True, timeout=900)
    assert p.returncode == 0, p.stderr
    assert "training windows" not in json.loads((out / "adapt.json").read_text())["seconds"]
    bad = tmp_path / "bad.yaml"
    bad.write_text(yaml.safe_dump({**GOOD, "mass_kg": 1.45}))
    p = subprocess.run(CLI + ["adapt", "--vehicle", str(bad), "--out", str(tmp_path / "x")], capture_output=True,
                       text=True, timeout=120)
    assert p.returncode == 2 and len(p.stderr.strip().splitlines()) == 1 and "in t is 1000 times" in p.stderr
    assert not (tmp_path / "x").exists()
