"""`yaw-retuner train | predict | evaluate` as a user runs them, bad input included."""
import json
import subprocess
import sys

import numpy as np
import pytest

from yaw_retuner.core import generate_e1
from yaw_retuner.core.datasets import save_npz
from yaw_retuner.core.experiments import E1Spec

pytestmark = pytest.mark.slow       # multi-process, command-line or long-graph: scripts/test.sh --fast leaves it out

CLI = [sys.executable, "-m", "yaw_retuner.cli"]


def run(*args):
    return subprocess.run(CLI + [str(a) for a in args], capture_output=True, text=True, timeout=600)


def assert_clean_error(proc, *words):
    assert proc.returncode == 2, (proc.stdout, proc.stderr)
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and "Traceback" not in proc.stderr, proc.stderr
    for w in words:
        assert w in lines[0], lines[0]


@pytest.fixture(scope="module")
def ws(tmp_path_factory):
    d = tmp_path_factory.mktemp("ws")
    assert run("dataset", "--experiment", "e1", "--scenarios", 400, "--seed", 3,
               "--out", d / "train.npz").returncode == 0
    assert run("dataset", "--experiment", "e1", "--scenarios", 50, "--seed", 4, "--out", d / "test.npz").returncode == 0
    proc = run("train", "--arch", "wavenet", "--data", d / "train.npz", "--out", d / "m.pt", "--epochs", 1,
               "--two-channel", "--channels", 4, "--readout", "mean", "--threads", 1, "--quiet")
    assert proc.returncode == 0, proc.stderr
    return d


def test_train_reports_metrics_and_resumes(ws):
    out = json.loads(run("train", "--arch", "wavenet", "--data", ws / "train.npz", "--out", ws / "m.pt",
                         "--epochs", 2, "--two-channel", "--channels", 4, "--readout", "mean", "--threads", 1,
                         "--quiet", "--resume").stdout)
    assert out["epochs"] == 2 and out["val_kp_rms_pct"] > 0 and out["parameters"] > 0


def test_predict_writes_gains_and_scores_labelled_windows(ws):
    proc = run("predict", "--model", ws / "m.pt", "--windows", ws / "test.npz", "--out", ws / "pred.npz")
    assert proc.returncode == 0, proc.stderr
    s = json.loads(proc.stdout)
    assert s["windows"] == 50 and s["kp_rms_pct"] > 0
    with np.load(ws / "pred.npz") as z:
        assert z["kp"].shape == (50,) and np.all(z["ti"] > 0)


def test_predict_bad_input(ws, tmp_path):
    short = tmp_path / "short.npz"
    save_npz(short, {"u": np.ones((3, 100)), "y": np.ones((3, 100))}, {})
    assert_clean_error(run("predict", "--model", ws / "m.pt", "--windows", short, "--out", tmp_path / "o.npz"),
                       "250 samples")
    nan = tmp_path / "nan.npz"
    u = np.ones((3, 250))
    y = np.ones((3, 250))
    y[1, 7] = np.nan
    save_npz(nan, {"u": u, "y": y}, {})
    assert_clean_error(run("predict", "--model", ws / "m.pt", "--windows", nan, "--out", tmp_path / "o.npz"), "NaN")
    assert_clean_error(run("predict", "--model", tmp_path / "none.pt", "--windows", nan, "--out", tmp_path / "o.npz"),
                       "no such model")
    corrupt = tmp_path / "corrupt.pt"
    corrupt.write_bytes((ws / "m.pt").read_bytes()[:500])
    assert_clean_error(run("predict", "--model", corrupt, "--windows", ws / "test.npz", "--out", tmp_path / "o.npz"),
                       "not a readable model")
    other = tmp_path / "other_ts.npz"
    d = generate_e1(5, seed=1)
    spec = E1Spec().to_dict()
    spec["vehicle"]["ts_s"] = 0.01
    save_npz(other, {"u": d["u"], "y": d["y"]}, {"spec": spec})
    assert_clean_error(run("predict", "--model", ws / "m.pt", "--windows", other, "--out", tmp_path / "o.npz"), "Ts")
    e2 = tmp_path / "e2.npz"
    spec = E1Spec().to_dict()
    spec["experiment"] = "e2"
    save_npz(e2, {"u": d["u"], "y": d["y"]}, {"spec": spec})
    assert_clean_error(run("predict", "--model", ws / "m.pt", "--windows", e2, "--out", tmp_path / "o.npz"),
                       "experiment")
    assert not (tmp_path / "o.npz").exists()


def test_train_bad_input(ws, tmp_path):
    assert_clean_error(run("train", "--arch", "wavenet", "--data", tmp_path / "none.npz", "--out", tmp_path / "m.pt"),
                       "no such file")
    raw = tmp_path / "raw.npz"
    np.savez(raw, u=np.ones((4, 250)), y=np.ones((4, 250)), kp=np.ones(4), ti=np.ones(4))
    assert_clean_error(run("train", "--arch", "cnn", "--data", raw, "--out", tmp_path / "m.pt"), "metadata")
    assert_clean_error(run("train", "--arch", "cnn", "--data", ws / "train.npz", "--out", tmp_path / "x" / "m.pt"),
                       "--out")
    assert_clean_error(run("train", "--arch", "cnn", "--data", ws / "train.npz", "--out", tmp_path / "new.pt",
                           "--resume"), "no checkpoint")
    assert_clean_error(run("train", "--arch", "rnn", "--data", ws / "train.npz", "--out", tmp_path / "m.pt"), "--arch")
    before = (ws / "m.pt").read_bytes()
    assert_clean_error(run("train", "--arch", "wavenet", "--data", ws / "train.npz", "--out", ws / "m.pt"),
                       "exists")
    assert (ws / "m.pt").read_bytes() == before                  # nothing recorded is lost


def test_evaluate_writes_the_table_figures_and_json(ws, tmp_path):
    out = tmp_path / "res"
    proc = run("evaluate", "--test", ws / "test.npz", "--limit", 6, "--wavenet", ws / "m.pt", "--out", out)
    assert proc.returncode == 0, proc.stderr
    assert "| GB |" in proc.stdout and "| WN |" in proc.stdout
    res = json.loads((out / "results.json").read_text())
    assert set(res["methods"]) == {"GB", "BB", "VRFT", "WN"}
    assert res["methods"]["GB"]["kp_rms_pct"] < 2.0
    assert res["methods"]["VRFT"]["paper_ti_rms_pct"] == 22.79
    for f in ("table.md", "fig5a_errors_kp.png", "fig5b_errors_ti.png", "fig6_phase_margin.png", "fig7_time.png",
              "fig5a_errors_kp.json", "fig6_phase_margin.json", "fig7_time.json"):
        assert (out / f).stat().st_size > 0, f
    pm = json.loads((out / "fig6_phase_margin.json").read_text())["values"]
    assert len(pm["GB"]) == 6 and all(abs(v - 80) < 2 for v in pm["GB"])
    assert_clean_error(run("evaluate", "--wavenet", tmp_path / "none.pt", "--out", out), "no such model")
