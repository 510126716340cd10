"""The `yaw-retuner` command as a user runs it: a subprocess, its stdout, stderr and exit code."""
import json
import signal
import subprocess
import sys
import time

import numpy as np
import pytest

from reference import paper_matrices, rule_via_control

pytestmark = pytest.mark.slow       # multi-process, command-line or long-graph: scripts/test.sh --fast leaves it out

CLI = [sys.executable, "-m", "yaw_retuner.cli"]


def run(*args, **kw):
    return subprocess.run(CLI + [str(a) for a in args], capture_output=True, text=True, timeout=120, **kw)


def assert_clean_error(proc, code=2, *words):
    assert proc.returncode == code, proc.stderr
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1, proc.stderr                     # one clear line
    assert "Traceback" not in proc.stderr
    for w in words:
        assert w in lines[0]


@pytest.mark.parametrize("mu,dm,vx", [(0.7, 150, 20), (0.3, 0, 20), (1.1, 300, 20), (0.42, 260, 15)])
def test_rule_json_agrees_with_an_independent_implementation(mu, dm, vx):
    proc = run("rule", "--mu", mu, "--mass-delta", dm, "--speed", vx)
    assert proc.returncode == 0, proc.stderr
    out = json.loads(proc.stdout)
    kp, ti, _ = rule_via_control(mu, dm, vx)
    assert out["feasible"] is True and out["closed_loop_stable"] is True
    assert out["kp"] == pytest.approx(kp, rel=1e-6) and out["ti"] == pytest.approx(ti, rel=1e-6)
    assert out["phase_margin_deg"] == pytest.approx(80.0, abs=1e-6)
    assert out["crossover_hz"] == pytest.approx(3.5, abs=1e-6)
    assert (out["mu"], out["mass_delta"], out["speed"]) == (mu, dm, vx)


def test_rule_infeasible_is_reported():
    proc = run("rule", "--mu", 0.05, "--mass-delta", 0, "--compact")    # the lowest friction of the plant's range
    assert proc.returncode == 1
    out = json.loads(proc.stdout)
    assert out["feasible"] is False and out["kp"] is None and out["ti"] is None
    assert "infeasible" in proc.stderr


@pytest.mark.parametrize("args,words", [
    (["--mu", "nan", "--mass-delta", "0"], ["--mu", "finite"]),
    (["--mu", "0", "--mass-delta", "0"], ["mu"]),
    (["--mu", "-0.5", "--mass-delta", "0"], ["mu"]),
    (["--mu", "1", "--mass-delta", "-1"], ["mass_delta"]),
    (["--mu", "1", "--mass-delta", "inf"], ["--mass-delta"]),
    (["--mu", "1", "--mass-delta", "0", "--speed", "0"], ["--speed"]),
    (["--mu", "1", "--mass-delta", "0", "--speed", "-20"], ["--speed"]),
    (["--mu", "abc", "--mass-delta", "0"], ["--mu"]),
    (["--mass-delta", "0"], ["--mu"]),
])
def test_rule_bad_input(args, words):
    assert_clean_error(run("rule", *args), 2, *words)


def test_dataset_is_reproducible_and_reproduced_by_an_independent_simulator(tmp_path):
    a, b = tmp_path / "a.npz", tmp_path / "b.npz"
    for f in (a, b):
        proc = run("dataset", "--experiment", "e1", "--scenarios", 300, "--seed", 9, "--out", f)
        assert proc.returncode == 0, proc.stderr
    assert a.read_bytes() == b.read_bytes()                                       # same seed, same file
    with np.load(a, allow_pickle=False) as z:
        d = {k: z[k] for k in z.files}
    meta = json.loads(str(d["meta"]))
    assert meta["seed"] == 9 and meta["spec"]["experiment"] == "e1" and meta["spec"]["spec_version"] == 1
    assert meta["spec"]["snr_db"] == 30.0 and meta["spec"]["window"] == 250
    assert meta["spec"]["vehicle"]["cf_n_per_rad"] == 1.42e5 and meta["spec"]["vehicle"]["ts_s"] == 0.02
    assert d["u"].shape == d["y"].shape == (300, 250)
    res = []
    for i in range(300):
        am, bm = paper_matrices(d["mu"][i], d["mass_delta"][i])
        x, y = np.zeros(2), np.empty(250)
        for k in range(250):
            y[k] = x[1]
            x = am @ x + bm * d["u"][i, k]
        res.append(np.std(d["y"][i] - y) / (np.sqrt(np.mean(y ** 2)) * 10 ** -1.5))
        kp, ti, _ = rule_via_control(d["mu"][i], d["mass_delta"][i]) if i % 50 == 0 else (d["kp"][i], d["ti"][i], 0)
        assert d["kp"][i] == pytest.approx(kp, rel=1e-9) and d["ti"][i] == pytest.approx(ti, rel=1e-9)
    assert np.mean(res) == pytest.approx(1.0, abs=0.02)
    c = tmp_path / "c.npz"
    run("dataset", "--experiment", "e1", "--scenarios", 300, "--seed", 10, "--out", c)
    assert c.read_bytes() != a.read_bytes()


@pytest.mark.parametrize("args,words", [
    (["--experiment", "e9", "--scenarios", "5", "--seed", "1"], ["--experiment", "e9"]),
    (["--experiment", "e1", "--scenarios", "0", "--seed", "1"], ["--scenarios"]),
    (["--experiment", "e1", "--scenarios", "-4", "--seed", "1"], ["--scenarios"]),
    (["--experiment", "e1", "--scenarios", "x", "--seed", "1"], ["--scenarios"]),
    (["--experiment", "e1", "--scenarios", "5", "--seed", "-1"], ["--seed"]),
    (["--experiment", "e1", "--scenarios", "5", "--seed", "1", "--speed", "0"], ["--speed"]),
])
def test_dataset_bad_arguments_write_nothing(tmp_path, args, words):
    out = tmp_path / "d.npz"
    assert_clean_error(run("dataset", *args, "--out", out), 2, *words)
    assert list(tmp_path.iterdir()) == []


def test_dataset_unwritable_paths(tmp_path):
    blocker = tmp_path / "file"
    blocker.write_text("x")
    for out in (tmp_path / "missing" / "d.npz", blocker / "d.npz", tmp_path):
        assert_clean_error(run("dataset", "--experiment", "e1", "--scenarios", 5, "--seed", 1, "--out", out),
                           2, "--out")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["file"]


def test_interrupted_dataset_leaves_no_file_and_keeps_an_old_one(tmp_path):
    import threading
    out = tmp_path / "big.npz"
    out.write_bytes(b"previous result")
    # SIGINT as a terminal delivers it, whatever this suite inherited (a background job ignores it).
    proc = subprocess.Popen(CLI + ["dataset", "--experiment", "e1", "--scenarios", "400000", "--seed", "1",
                                   "--out", str(out), "--force"], stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            text=True, preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))
    err_parts = []
    reader = threading.Thread(target=lambda: err_parts.extend(iter(lambda: proc.stderr.read(64), "")), daemon=True)
    reader.start()
    t0 = time.monotonic()
    while "scenarios" not in "".join(err_parts):        # the progress bar: the generation is under way
        assert proc.poll() is None and time.monotonic() - t0 < 60, "".join(err_parts)
        time.sleep(0.05)
    proc.send_signal(signal.SIGINT)
    proc.wait(timeout=60)
    reader.join(timeout=10)
    err = "".join(err_parts)
    assert proc.returncode == 130, err
    assert "interrupted" in err and "Traceback" not in err
    assert out.read_bytes() == b"previous result"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["big.npz"]


def test_inspect(tmp_path):
    f = tmp_path / "d.npz"
    run("dataset", "--experiment", "e1", "--scenarios", 20, "--seed", 2, "--out", f)
    proc = run("inspect", f)
    assert proc.returncode == 0 and "kp" in proc.stdout and "seed 2" in proc.stdout
    proc = run("inspect", f, "--json")
    assert proc.returncode == 0
    s = json.loads(proc.stdout)
    assert s["arrays"]["u"] == [20, 250] and s["meta"]["seed"] == 2
    assert_clean_error(run("inspect", tmp_path / "nope.npz"), 2, "no such file")
    (tmp_path / "junk.npz").write_bytes(b"not a zip")
    assert_clean_error(run("inspect", tmp_path / "junk.npz"), 2, "not a readable")


def test_help_and_version():
    assert run("--help").returncode == 0
    for cmd in ("rule", "dataset", "inspect"):
        proc = run(cmd, "--help")
        assert proc.returncode == 0 and "usage" in proc.stdout
    assert run("--version").stdout.startswith("yaw-retuner ")
    assert_clean_error(run(), 2)


@pytest.mark.parametrize("row", [(0.4, 100, 20, 0.03, 0), (0.9, 0, 28, 0.02, 1), (0.3, 300, 35, 0.03, 2),
                                 (1.1, 0, 10, 0.0, 0)])
def test_rule_on_the_car_agrees_with_an_independent_implementation(row):
    from reference import car_rule_via_control
    mu, dm, vx, tau, d = row
    proc = run("rule", "--plant", "car", "--mu", mu, "--mass-delta", dm, "--speed", vx, "--actuator-lag", tau,
               "--sensor-delay", d, "--tyre", "pacejka", "--compact")
    assert proc.returncode == 0, proc.stderr
    out = json.loads(proc.stdout)
    kp, ti, fc = car_rule_via_control(*row)
    assert out["kp"] == pytest.approx(kp, rel=1e-4) and out["ti"] == pytest.approx(ti, rel=1e-4)
    assert out["crossover_hz"] == pytest.approx(fc, rel=1e-4)            # what the gains achieve
    assert out["phase_margin_deg"] == pytest.approx(80.0, abs=1e-4)
    assert out["crossover_reduced"] is (fc < 3.4999)
    assert (out["plant"], out["tyre"], out["sensor_delay"]) == ("car", "pacejka", d)


@pytest.mark.parametrize("args,words", [
    (["--mu", "1", "--mass-delta", "0", "--actuator-lag", "0.01"], ["--plant car"]),
    (["--mu", "1", "--mass-delta", "0", "--plant", "car", "--actuator-lag", "-0.01"], ["actuator_lag"]),
    (["--mu", "1", "--mass-delta", "0", "--plant", "car", "--sensor-delay", "-1"], ["--sensor-delay"]),
    (["--mu", "1", "--mass-delta", "0", "--plant", "car", "--tyre", "slick"], ["--tyre"]),
    (["--mu", "1", "--mass-delta", "0", "--plant", "boat"], ["--plant"]),
])
def test_rule_car_bad_input(args, words):
    assert_clean_error(run("rule", *args), 2, *words)


def test_dataset_e3_fields_and_metadata(tmp_path):
    f = tmp_path / "e3.npz"
    proc = run("dataset", "--experiment", "e3", "--scenarios", 40, "--seed", 4, "--out", f, "--workers", 1)
    assert proc.returncode == 0, proc.stderr
    with np.load(f) as z:
        assert {"u", "y", "kp", "ti", "speed", "actuator_lag", "sensor_delay", "pacejka"} <= set(z.files)
        assert z["u"].shape == (40, 250) and z["speed"].shape == (40,)
        meta = json.loads(str(z["meta"]))
    assert meta["spec"]["experiment"] == "e3" and meta["spec"]["tyres"] == {"linear": 0.5, "pacejka": 0.5}
    assert_clean_error(run("dataset", "--experiment", "e3", "--scenarios", 5, "--seed", 1, "--speed", 20,
                           "--out", tmp_path / "x.npz"), 2, "--speed")
    assert not (tmp_path / "x.npz").exists()
