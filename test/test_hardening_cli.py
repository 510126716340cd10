"""Files and commands against careless or hostile input: every case exits 2 with one line,
leaves no output behind and never touches what is already there."""
import io
import json
import os
import signal
import subprocess
import sys
import time
import zipfile

import numpy as np
import pytest
import torch

from yaw_retuner.core.datasets import load_npz, save_npz
from yaw_retuner.resources import shipped_model

pytestmark = pytest.mark.slow       # multi-process, command-line or long-graph: scripts/test.sh --fast leaves it out

CLI = [sys.executable, "-m", "yaw_retuner.cli"]


def run(*args, env=None):
    return subprocess.run(CLI + [str(a) for a in args], capture_output=True, text=True, timeout=600,
                          env=None if env is None else {**os.environ, **env})


def clean_error(proc, *words):
    assert proc.returncode == 2, (proc.returncode, proc.stdout, proc.stderr)
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and "Traceback" not in proc.stderr, proc.stderr
    for w in words:
        assert w in lines[0], lines[0]
    return lines[0]


@pytest.fixture(scope="module")
def ws(tmp_path_factory):
    d = tmp_path_factory.mktemp("ws")
    assert run("dataset", "--experiment", "e1", "--scenarios", 300, "--seed", 3, "--out",
               d / "train.npz").returncode == 0
    assert run("dataset", "--experiment", "e1", "--scenarios", 20, "--seed", 4, "--out", d / "w.npz").returncode == 0
    proc = run("train", "--arch", "wavenet", "--data", d / "train.npz", "--out", d / "m.pt", "--epochs", 1,
               "--two-channel", "--channels", 4, "--readout", "mean", "--threads", 1, "--quiet")
    assert proc.returncode == 0, proc.stderr
    return d


def windows(path, **arrays):
    base = {"u": np.zeros((3, 250)), "y": np.zeros((3, 250))}
    base.update(arrays)
    meta = base.pop("meta", None)
    np.savez(path, **base, **({} if meta is None else {"meta": np.array(meta)}))
    return path


# -- 7: output over a non-regular file ------------------------------------------------------------------------
@pytest.mark.parametrize("kind", ["fifo", "symlink"])
def test_an_output_that_is_not_a_regular_file_is_refused_and_left_as_it_is(tmp_path, kind):
    target = tmp_path / "out.npz"
    if kind == "fifo":
        os.mkfifo(target)
    else:
        (tmp_path / "real.npz").write_bytes(b"keep")
        target.symlink_to(tmp_path / "real.npz")
    clean_error(run("dataset", "--experiment", "e1", "--scenarios", 5, "--seed", 1, "--out", target, "--force"),
                "not a regular file")
    if kind == "fifo":
        assert target.is_fifo()
    else:
        assert target.is_symlink() and (tmp_path / "real.npz").read_bytes() == b"keep"


# -- 8: an output that is an input ------------------------------------------------------------------------------
def test_an_output_that_is_one_of_the_inputs_is_refused(ws):
    before = (ws / "train.npz").read_bytes()
    clean_error(run("train", "--arch", "wavenet", "--data", ws / "train.npz", "--out", ws / "train.npz", "--force",
                    "--epochs", 1),
                "also the input --data")
    assert (ws / "train.npz").read_bytes() == before
    clean_error(run("predict", "--model", ws / "m.pt", "--windows", ws / "w.npz", "--out", ws / "w.npz", "--force"),
                "also the input --windows")
    clean_error(run("predict", "--model", ws / "m.pt", "--windows", ws / "w.npz", "--out", ws / "m.pt", "--force"),
                "also the input --model")


# -- 9: resource limits -----------------------------------------------------------------------------------------
def test_sizes_are_checked_up_front_from_the_arguments_and_the_npz_headers(tmp_path, ws):
    clean_error(run("train", "--arch", "wavenet", "--data", ws / "train.npz", "--out", tmp_path / "m.pt",
                    "--threads", 100000), "--threads")
    t0 = time.monotonic()
    clean_error(run("dataset", "--experiment", "e1", "--scenarios", 100_000_000, "--seed", 1,
                    "--out", tmp_path / "d.npz"),
                "GB of memory")
    assert time.monotonic() - t0 < 30 and not (tmp_path / "d.npz").exists()
    forged = io.BytesIO()
    np.lib.format.write_array_header_1_0(forged, {"descr": "<f8", "fortran_order": False, "shape": (10**12, 250)})
    with zipfile.ZipFile(tmp_path / "forged.npz", "w") as z:
        z.writestr("u.npy", forged.getvalue() + b"\0" * 64)
        z.writestr("y.npy", forged.getvalue() + b"\0" * 64)
    clean_error(run("predict", "--model", ws / "m.pt", "--windows", tmp_path / "forged.npz",
                    "--out", tmp_path / "o.npz"),
                "truncated or forged")
    n = 200_000_000 // 8                                          # 200 MB of zeros, deflated to ~0.2 MB
    with zipfile.ZipFile(tmp_path / "bomb.npz", "w", compression=zipfile.ZIP_DEFLATED) as z:
        with z.open("u.npy", "w", force_zip64=True) as m:
            h = io.BytesIO()
            np.lib.format.write_array_header_1_0(h, {"descr": "<f8", "fortran_order": False, "shape": (n // 250, 250)})
            m.write(h.getvalue())
            for _ in range(n * 8 // (1 << 22)):
                m.write(bytes(1 << 22))
            m.write(bytes(n * 8 % (1 << 22)))
    assert (tmp_path / "bomb.npz").stat().st_size < 2e6
    clean_error(run("inspect", tmp_path / "bomb.npz", env={"YAW_RETUNER_MEMORY_LIMIT_GB": "0.1"}), "0.2 GB in memory")
    assert not (tmp_path / "o.npz").exists()


# -- 10: tracebacks and partial output --------------------------------------------------------------------------
@pytest.mark.parametrize("arrays,words", [
    ({"kp": np.array(["a", "b", "c"]), "ti": np.array(["a", "b", "c"])}, "kp must hold real numbers"),
    ({"u": np.zeros((0, 250)), "y": np.zeros((0, 250))}, "no windows"),
    ({"u": np.full((3, 250), "x")}, "u must hold real numbers"),
    ({"meta": json.dumps([1, 2])}, "metadata is a JSON list"),
    ({"meta": json.dumps(3)}, "metadata is a JSON int"),
    ({"u": np.full((3, 250), 1e300)}, "beyond any car"),
    ({"u": np.zeros((3, 250), complex)}, "real numbers"),
    ({"y": np.zeros((3, 250), bool)}, "real numbers"),
])
def test_predict_refuses_bad_windows_before_writing_anything(tmp_path, ws, arrays, words):
    w = windows(tmp_path / "w.npz", **arrays)
    clean_error(run("predict", "--model", ws / "m.pt", "--windows", w, "--out", tmp_path / "o.npz"), words)
    assert not (tmp_path / "o.npz").exists()


def test_bad_arguments_of_every_command_are_one_line(tmp_path, ws):
    clean_error(run("train", "--arch", "wavenet", "--data", ws / "train.npz", "--out", tmp_path / "m.pt",
                    "--lr", -1), "--lr")
    clean_error(run("train", "--arch", "wavenet", "--data", ws / "train.npz", "--out", tmp_path / "m.pt",
                    "--lr", 1e10), "--lr")
    clean_error(run("train", "--arch", "wavenet", "--data", ws / "train.npz", "--out", tmp_path / "m.pt",
                    "--channels", 100000), "--channels")
    clean_error(run("dataset", "--experiment", "e2", "--scenarios", 3, "--seed", 1, "--out", tmp_path / "d.npz",
                    "--speed", 1e300), "--speed")
    clean_error(run("dataset", "--experiment", "e2", "--scenarios", 3, "--seed", 1, "--out", tmp_path / "d.npz",
                    "--speed", 2), "[10, 35]")
    clean_error(run("rule", "--mu", 1e300, "--mass-delta", 0), "--mu")
    clean_error(run("rule", "--mu", 0.7, "--mass-delta", 1e300), "--mass-delta")
    (tmp_path / "torch.npz").write_bytes((ws / "m.pt").read_bytes())
    clean_error(run("inspect", tmp_path / "torch.npz"), "PyTorch file")
    assert not list(tmp_path.glob("*.pt")) and not (tmp_path / "d.npz").exists()


def test_inspect_names_arrays_that_are_not_numbers(tmp_path):
    proc = run("inspect", windows(tmp_path / "s.npz", kp=np.array(["a", "b", "c"])))
    assert proc.returncode == 0 and "not numbers" in proc.stdout and "kp" in proc.stdout, proc.stderr


@pytest.mark.parametrize("change,words", [
    (lambda ck: ck.update(experiment="e1"), "experiment is a str"),
    (lambda ck: ck["experiment"].pop("window"), "experiment lacks window"),
    (lambda ck: ck.update(metrics="good"), "metrics is a str"),
])
def test_hand_made_model_files_are_refused_in_one_line(tmp_path, ws, change, words):
    ck = torch.load(ws / "m.pt", weights_only=True)
    change(ck)
    torch.save(ck, tmp_path / "bad.pt")
    clean_error(run("predict", "--model", tmp_path / "bad.pt", "--windows", ws / "w.npz", "--out", tmp_path / "o.npz"),
                words)
    clean_error(run("inspect", tmp_path / "bad.pt"), words)


def test_a_model_load_error_never_suggests_switching_the_protection_off(tmp_path, ws):
    torch.save({"format": "yaw_retuner-model", "payload": np.random.default_rng(0)}, tmp_path / "pickled.pt")
    line = clean_error(run("inspect", tmp_path / "pickled.pt"), "never loaded")
    assert "weights_only" not in line


def test_evaluate_with_nothing_to_evaluate_or_a_wrong_model_writes_nothing(tmp_path):
    out = tmp_path / "res"
    clean_error(run("evaluate", "--skip", "gb", "bb", "vrft", "--out", out, "--scenarios", 5), "nothing to evaluate")
    clean_error(run("evaluate", "--wavenet", shipped_model("e2_wavenet.pt"), "--out", out, "--scenarios", 5),
                "trained on e2")
    clean_error(run("evaluate", "--experiment", "e3", "--wavenet", shipped_model("e1_wavenet.pt"), "--out", out),
                "trained on e1")
    clean_error(run("demo", "--model", shipped_model("e1_wavenet.pt"), "--out", out), "closed-loop")
    assert not out.exists()


# -- 11: bad output accepted ------------------------------------------------------------------------------------
def test_demo_events_are_validated_before_any_node_starts(tmp_path):
    """No node logs a line (every node logs its start), and nothing is written: the refusal comes first."""
    for args, words in ((("--event", "10 mu -1"), "mu must lie in"), (("--hop", 1), "--hop")):
        proc = run("demo", "--out", tmp_path / "d", *args)
        clean_error(proc, words)
        out = proc.stdout + proc.stderr
        assert not any(f"[{node}]" in out for node in ("plant", "reference", "controller", "tuner", "recorder"))
        assert not (tmp_path / "d").exists() or not any((tmp_path / "d").iterdir())


def test_resume_refuses_a_checkpoint_of_another_architecture(tmp_path, ws):
    out = tmp_path / "m.pt"
    assert run("train", "--arch", "wavenet", "--data", ws / "train.npz", "--out", out, "--epochs", 1, "--two-channel",
               "--channels", 4, "--readout", "mean", "--threads", 1, "--quiet").returncode == 0
    clean_error(run("train", "--arch", "cnn", "--data", ws / "train.npz", "--out", out, "--epochs", 2, "--resume",
                    "--threads", 1, "--quiet"), "holds a wavenet, not the cnn")


# -- 12: messages that mislead ----------------------------------------------------------------------------------
def test_ctrl_c_during_training_says_what_the_files_hold(tmp_path, ws):
    out = tmp_path / "m.pt"
    proc = subprocess.Popen(CLI + ["train", "--arch", "wavenet", "--data", str(ws / "train.npz"), "--out", str(out),
                                   "--epochs", "500", "--channels", "4", "--threads", "1", "--quiet"],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))
    t0 = time.monotonic()
    while not out.exists() and time.monotonic() - t0 < 120:
        time.sleep(0.1)
    assert out.exists()
    proc.send_signal(signal.SIGINT)
    _, err = proc.communicate(timeout=60)
    assert proc.returncode == 130
    assert "nothing was written" not in err and "hold the last finished epoch" in err, err


@pytest.mark.parametrize("content,words", [(b"", "is empty"), (b"\x89MCAP0\r", "truncated to 7 bytes")])
def test_replay_of_an_empty_or_truncated_file_says_so(tmp_path, content, words):
    (tmp_path / "s.mcap").write_bytes(content)
    clean_error(run("replay", tmp_path / "s.mcap", "--out", tmp_path / "r"), words)


# -- 13: one policy for existing outputs ------------------------------------------------------------------------
def test_dataset_and_predict_refuse_an_existing_output_without_force(tmp_path, ws):
    out = tmp_path / "d.npz"
    assert run("dataset", "--experiment", "e1", "--scenarios", 3, "--seed", 1, "--out", out).returncode == 0
    before = out.read_bytes()
    clean_error(run("dataset", "--experiment", "e1", "--scenarios", 3, "--seed", 2, "--out", out), "--force")
    assert out.read_bytes() == before
    assert run("dataset", "--experiment", "e1", "--scenarios", 3, "--seed", 2, "--out", out, "--force").returncode == 0
    assert load_npz(out)[1]["seed"] == 2
    p = tmp_path / "p.npz"
    save_npz(p, {"kp": np.ones(1)}, {})
    clean_error(run("predict", "--model", ws / "m.pt", "--windows", ws / "w.npz", "--out", p), "--force")


@pytest.mark.parametrize("node, ros_args, message", [
    ("controller", ["-p", "state_dir:="], "-p 'state_dir:=': an empty value is not a value"),
    ("plant", ["-p", "mu:="], "-p 'mu:=': an empty value is not a value"),
    ("tuner", ["--params-file", "MISSING"], "not a readable file"),
    ("reference", ["-p", "profile"], "not NAME:=VALUE"),
    ("recorder", ["-r", "__ns:=bad//ns"], "Couldn't parse remap rule"),     # rcl refuses it; its own lines held
])
def test_every_node_refuses_malformed_ros_args_in_one_line_with_exit_2(tmp_path, node, ros_args, message):
    args = [str(tmp_path / "missing.yaml") if a == "MISSING" else a for a in ros_args]
    env = dict(os.environ, ROS_DOMAIN_ID="131", ROS_AUTOMATIC_DISCOVERY_RANGE="LOCALHOST", ROS_HOME=str(tmp_path))
    proc = subprocess.run([sys.executable, "-m", f"yaw_retuner.nodes.{node}", "--ros-args", *args],
                          capture_output=True, text=True, timeout=60, env=env)
    ours = [line for line in proc.stderr.splitlines() if line.startswith(f"yaw_retuner {node}: error: ")]
    assert proc.returncode == 2 and len(ours) == 1 and message in ours[0], proc.stderr
    assert "Traceback" not in proc.stderr and proc.stdout == ""
    assert proc.stderr.splitlines() == ours                   # nothing else: rcl's own lines are held back
