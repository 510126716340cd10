"""Sessions as bags: the demo graph records a bag that rosbags and mcap_ros2 read like our reader;
`yaw-retuner replay` reproduces the online gains exactly and survives damaged bags; the recorder leaves a
complete bag on SIGINT/SIGTERM; an unwritable output stops the demo before any node starts."""
import json
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from yaw_retuner.bags import read_bag
from yaw_retuner.cli import main as cli

pytestmark = pytest.mark.slow       # multi-process, command-line or long-graph: scripts/test.sh --fast leaves it out

MODELS = Path(__file__).resolve().parents[1] / "models"


@pytest.fixture(scope="module")
def session(tmp_path_factory):
    """The demo command's own bag, the paper's twin (30 s, friction drop at 10 s, extra load at 20 s)."""
    out = tmp_path_factory.mktemp("session")
    assert cli(["demo", "--scenario", "paper", "--out", str(out), "--duration", "30", "--seed", "3"]) == 0
    summary = json.loads((out / "summary.json").read_text())
    bag = Path(summary["bag"])
    online = {"kp": np.array([w["kp"] for w in summary["windows"]]),
              "ti": np.array([w["ti"] for w in summary["windows"]])}
    return bag, online, summary["tuner"]


def test_demo_bag_is_read_by_rosbags_and_mcap_ros2_with_the_counts_our_reader_reports(session):
    from mcap_ros2.reader import read_ros2_messages
    from rosbags.highlevel import AnyReader
    bag, _, _ = session
    ours = read_bag(bag)
    assert ours.problems == []
    mine = {name: (t.type, t.count) for name, t in ours.topics.items()}
    assert {"/yaw_rate", "/steer", "/yaw_rate_ref", "/plant/theta", "/tuner/gains", "/controller/gains",
            "/tuner/status"} <= set(mine)
    assert mine["/yaw_rate"][1] >= 1500 and mine["/steer"][1] >= 1500
    with AnyReader([bag]) as reader:
        theirs = {c.topic: (c.msgtype, c.msgcount) for c in reader.connections}
        n = sum(1 for _ in reader.messages())
    assert theirs == mine
    assert n == sum(c for _, c in mine.values())
    by_mcap = {}
    for m in read_ros2_messages(str(next(bag.glob("*.mcap")))):
        by_mcap[m.channel.topic] = by_mcap.get(m.channel.topic, 0) + 1
    assert by_mcap == {k: v[1] for k, v in mine.items() if v[1]}      # mcap_ros2 sees no empty channel


def test_replay_with_the_online_model_reproduces_the_online_gains_exactly(session, tmp_path):
    bag, online, counts = session
    assert cli(["replay", str(bag), "--out", str(tmp_path)]) == 0
    r = json.loads((tmp_path / "replay.json").read_text())
    assert (tmp_path / "replay.png").stat().st_size > 10_000
    s = r["summary"]
    assert s["windows"] == counts["windows"] and s["matched_online"] == len(online["kp"]) >= 4
    assert s["identical_to_online"] and s["max_abs_diff_kp"] == 0.0 and s["max_abs_diff_ti"] == 0.0
    replayed = [(w["kp"], w["ti"]) for w in r["windows"] if w["rejected"] is None]
    assert replayed == list(zip(online["kp"].tolist(), online["ti"].tolist()))
    w = next(w for w in r["windows"] if w["window_start_s"] >= 10.0)     # the first one after the friction drop
    assert w["mu"] == 0.4 and w["theta_constant"] and "kp_rule" in w and "kp_error_pct" in w


def test_replay_makes_the_online_decisions_under_non_default_tuner_settings(tmp_path):
    # The tuner publishes its checks and hysteresis in /tuner/status; the replay reads them back, so a
    # stricter excitation check, a wider hysteresis and merging give the same rejections, estimates and
    # applications offline.
    from yaw_retuner.core.scenario import PAPER_TWIN
    from yaw_retuner.nodes.graph import Graph, GraphConfig
    from yaw_retuner.replay import replay_bag
    from yaw_retuner.learning.predictor import Predictor
    bag = tmp_path / "bag"
    cfg = GraphConfig(duration_s=30.0, log_level="error", record=str(bag),
                      reference={"profile": "random", "seed": 5, "frequency_hz": 1.0},
                      **PAPER_TWIN.graph(plant={"events": PAPER_TWIN.event_lines(30.0), "seed": 5},
                                         tuner={"min_steer_frequency_hz": 1.3, "hysteresis": 0.05, "hop": 125,
                                                "merge_tolerance": 0.03}))
    with Graph(cfg) as g:
        g.run(wall_timeout_s=120)
        counts = dict(g.nodes["tuner"].counts)
    assert counts["rejected"] >= 1 and counts["published"] >= 1                 # both kinds happen
    r = replay_bag(bag, lambda path: Predictor(path or MODELS / "e2_wavenet.pt"))
    w = r["windows"]
    assert len(w) == counts["windows"]
    assert sum(x["rejected"] is not None for x in w) == counts["rejected"]
    assert any("steer rms frequency" in x["rejected"] for x in w if x["rejected"])
    assert sum(x["applied"] for x in w) == counts["applied"] == r["summary"]["applied"]
    assert all(x["applied"] == x["online_applied"] for x in w if x["rejected"] is None)
    assert r["summary"]["identical_to_online"]


def test_merging_publishes_the_geometric_mean_of_consecutive_agreeing_estimates():
    from yaw_retuner.core.e2 import E2Spec, generate_e2
    from yaw_retuner.learning.predictor import Predictor
    from yaw_retuner.retuner import TunerSettings, WindowTuner
    p = Predictor(MODELS / "e2_wavenet.pt")
    d = generate_e2(5, seed=31, spec=E2Spec(bandwidth_hz_range=(1.0, 1.5)))
    stamps = np.arange(250, dtype=np.int64) * 20_000_000
    windows = [(stamps + 10**10 * k, d["u"][k], d["y"][k]) for k in range(5)]
    windows[2] = (windows[2][0], np.full(250, np.nan), windows[2][2])            # rejected: not finite

    def run(tol):
        t = WindowTuner(p, TunerSettings(merge_tolerance=tol))
        return [t.evaluate(*w) for w in windows]
    alone, always, never = run(0.0), run(10.0), run(1e-9)
    assert alone[2].reason and always[2].reason                                  # the NaN window
    own = [(r.kp, r.ti) for r in alone]
    assert [(r.kp, r.ti) for r in never] == own                                  # no pair agrees that closely
    assert (always[0].kp, always[0].ti) == own[0]                                # nothing before it
    for k in (1, 4):                                                             # merged with the window before
        assert always[k].kp == pytest.approx(np.sqrt(own[k][0] * own[k - 1][0]), rel=1e-12)
        assert always[k].ti == pytest.approx(np.sqrt(own[k][1] * own[k - 1][1]), rel=1e-12)
    assert (always[3].kp, always[3].ti) == own[3]                                # after a rejection: alone
    tight = 0.5 * max(abs(own[4][0] / own[3][0] - 1), abs(own[4][1] / own[3][1] - 1))
    assert (run(tight)[4].kp, run(tight)[4].ti) == own[4]                        # disagree: alone


def test_replay_with_another_model_scores_it_on_the_recorded_drive(session, tmp_path):
    bag, _, _ = session
    other = MODELS / "e2_cnn.pt"
    assert cli(["replay", str(bag), "--model", str(other), "--out", str(tmp_path)]) == 0
    r = json.loads((tmp_path / "replay.json").read_text())
    assert r["model"] == str(other) and r["summary"]["rms_kp_error_pct"] is not None
    assert not r["summary"]["identical_to_online"]


def _copy(bag: Path, dest: Path) -> Path:
    shutil.copytree(bag, dest)
    return dest


def test_replay_of_a_truncated_mcap_processes_what_is_readable_and_exits_1(session, tmp_path, capsys):
    bag, _, _ = session
    cut = _copy(bag, tmp_path / "cut")
    mcap = next(cut.glob("*.mcap"))
    data = mcap.read_bytes()
    mcap.write_bytes(data[: len(data) * 6 // 10])
    assert cli(["replay", str(cut), "--out", str(tmp_path / "out")]) == 1
    err = capsys.readouterr().err
    assert "truncated" in err
    r = json.loads((tmp_path / "out" / "replay.json").read_text())
    assert 1 <= r["summary"]["windows"] < 6 and r["summary"]["identical_to_online"]


def test_replay_without_metadata_yaml_reads_the_mcap_and_says_so(session, tmp_path, capsys):
    bag, _, _ = session
    b = _copy(bag, tmp_path / "nometa")
    (b / "metadata.yaml").unlink()
    assert cli(["replay", str(b), "--out", str(tmp_path / "out")]) == 1
    assert "metadata.yaml" in capsys.readouterr().err


@pytest.mark.parametrize("make, message", [
    (lambda d: None, "does not exist"),
    (lambda d: (d.mkdir(), (d / "x_0.mcap").write_bytes(b"not an mcap file at all")), "MCAP"),
    (lambda d: d.mkdir(), "neither"),
])
def test_replay_of_unreadable_bags_exits_2_with_the_reason(tmp_path, capsys, make, message):
    d = tmp_path / "bad"
    make(d)
    assert cli(["replay", str(d), "--out", str(tmp_path / "out")]) == 2
    err = capsys.readouterr().err
    assert message.lower() in err.lower() and "Traceback" not in err, err


def test_replay_of_a_bag_without_the_needed_topics_names_them(tmp_path, capsys):
    from yaw_retuner.bags import BagWriter
    from rclpy.serialization import serialize_message
    from sensor_msgs.msg import JointState
    d = tmp_path / "theta_only"
    with BagWriter(d) as w:
        w.add_topic("/plant/theta", "sensor_msgs/msg/JointState")
        m = JointState(name=["mu"], position=[1.0])
        w.write("/plant/theta", serialize_message(m), 1)
    assert cli(["replay", str(d), "--out", str(tmp_path / "out")]) == 2
    err = capsys.readouterr().err
    assert "/yaw_rate" in err and "/steer" in err


@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM])
def test_recorder_stopped_by_a_signal_leaves_a_complete_bag(tmp_path, sig):
    import rclpy
    from rclpy.context import Context
    from sensor_msgs.msg import JointState
    from yaw_retuner.nodes.common import QOS_COMMAND, named_vector
    bag = tmp_path / "rec"
    proc = subprocess.Popen([sys.executable, "-m", "yaw_retuner.nodes.recorder", "--ros-args", "-p", f"path:={bag}"],
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    ctx = Context()
    rclpy.init(context=ctx, signal_handler_options=rclpy.signals.SignalHandlerOptions.NO)
    node = rclpy.create_node("pub", context=ctx)
    pub = node.create_publisher(JointState, "/steer", QOS_COMMAND)
    try:
        t0 = time.monotonic()
        while pub.get_subscription_count() < 1:
            time.sleep(0.05)
            assert time.monotonic() - t0 < 30 and proc.poll() is None, "recorder did not subscribe"
        time.sleep(1.0)                                   # both ends matched (discovery is not symmetric)
        for k in range(300):
            pub.publish(named_vector(k * 20_000_000, ("steer",), (k * 1e-3,)))
            time.sleep(0.001)
        time.sleep(1.0)                                   # let the recorder take what is in flight
        proc.send_signal(sig)
        out, _ = proc.communicate(timeout=30)
    finally:
        node.destroy_node()
        rclpy.try_shutdown(context=ctx)
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 0, out
    b = read_bag(bag)
    assert b.problems == [], b.problems
    steer = b.topics["/steer"]
    assert steer.count == 300
    assert steer.arrays()["position.steer"].tolist() == [k * 1e-3 for k in range(300)]


def test_recorder_refuses_an_existing_bag(tmp_path):
    bag = tmp_path / "exists"
    bag.mkdir()
    (bag / "keep.txt").write_text("recorded before")
    proc = subprocess.run([sys.executable, "-m", "yaw_retuner.nodes.recorder", "--ros-args", "-p", f"path:={bag}"],
                          capture_output=True, text=True, timeout=60)
    assert proc.returncode == 2 and "cannot record" in proc.stderr
    assert (bag / "keep.txt").read_text() == "recorded before"


def _read_only_place() -> Path | None:
    for p in (Path("/proc/yaw_retuner_out"), Path("/sys/yaw_retuner_out")):
        try:
            p.mkdir()
        except OSError:
            return p
        p.rmdir()
    return None


def test_demo_with_an_unwritable_output_fails_before_any_node_starts(tmp_path, capsys, monkeypatch):
    import yaw_retuner.nodes.graph as graph
    started = []                                   # every graph the demo would build: none may be
    monkeypatch.setattr(graph, "Graph", lambda cfg: started.append(cfg))
    target = _read_only_place()
    assert target is not None
    assert cli(["demo", "--out", str(target), "--duration", "5"]) == 2
    assert started == []
    err = capsys.readouterr().err
    assert "not writable" in err and "Traceback" not in err
    f = tmp_path / "a_file"
    f.write_text("x")
    assert cli(["demo", "--out", str(f), "--duration", "5"]) == 2
    assert "not a directory" in capsys.readouterr().err and started == []


@pytest.fixture
def full_filesystem(tmp_path):
    """A 64 KiB tmpfs filled to the last byte (needs the right to mount, as root in a container)."""
    mnt = tmp_path / "full"
    mnt.mkdir()
    if subprocess.run(["mount", "-t", "tmpfs", "-o", "size=64k", "tmpfs", str(mnt)], capture_output=True).returncode:
        pytest.skip("cannot mount a tmpfs here to fill it")
    try:
        with open(mnt / "filler", "wb", buffering=0) as f:
            try:
                while True:
                    f.write(b"\0" * 4096)
            except OSError:
                pass
        yield mnt
    finally:
        subprocess.run(["umount", str(mnt)], capture_output=True)


def test_demo_with_a_full_output_disk_fails_before_any_node_starts(full_filesystem, capsys):
    t0 = time.perf_counter()
    assert cli(["demo", "--out", str(full_filesystem / "out"), "--duration", "5"]) == 2
    assert time.perf_counter() - t0 < 5
    err = capsys.readouterr().err
    assert "not writable" in err and "No space left" in err and "Traceback" not in err, err
    assert not list((full_filesystem / "out").glob("rosbag2_*"))


def test_a_speed_model_on_the_car_uses_the_measured_speed_and_is_replayed_exactly(tmp_path):
    """A model of the real-car family in a graph of the car: the tuner takes /speed, refuses the window in
    which the speed changes, and the replay of the recorded bag makes the same decisions, bit for bit."""
    from yaw_retuner.core.car import Plants
    from yaw_retuner.core.datasets import save_npz
    from yaw_retuner.core.e3 import E3Spec, generate_e3
    from yaw_retuner.core.rule import tune_plants
    from yaw_retuner.learning.models import WaveNetConfig
    from yaw_retuner.learning.predictor import Predictor
    from yaw_retuner.learning.train import TrainConfig, train
    from yaw_retuner.nodes.graph import Graph, GraphConfig
    from yaw_retuner.replay import replay_bag
    data, model = tmp_path / "e3.npz", tmp_path / "e3.pt"
    d = generate_e3(300, 4)
    save_npz(data, {k: v for k, v in d.items() if k not in ("y_clean", "reference")}, {"spec": E3Spec().to_dict()})
    train(str(data), str(model), WaveNetConfig(channels=4, interleave=False, readout="mean", speed_input="channel"),
          TrainConfig(epochs=1, threads=1, target="ki", aux=True), progress=False, log=lambda s: None)
    g0 = tune_plants(Plants.make(1.0, 0.0, 25.0, 0.01, 1))
    bag = tmp_path / "bag"
    cfg = GraphConfig(duration_s=16.0, log_level="error", record=str(bag),
                      plant={"plant": "car", "speed": 25.0, "actuator_lag": 0.01, "sensor_delay": 1, "tyre": "pacejka",
                             "seed": 2, "events": ["7 speed 28"]},
                      reference={"profile": "random", "seed": 2, "frequency_hz": 1.0},
                      controller={"kp": float(g0.kp[0]), "ti": float(g0.ti[0])},
                      tuner={"model": str(model), "experiment": "e3", "hop": 125, "min_steer_frequency_hz": 0.0,
                             "apply_mode": "log_only"})
    with Graph(cfg) as g:
        g.run(wall_timeout_s=120)
        counts = dict(g.nodes["tuner"].counts)
    assert counts["windows"] >= 5 and counts["published"] >= 2 and counts["rejected"] >= 1
    r = replay_bag(bag, lambda path: Predictor(path or str(model), threads=1))
    reasons = [w["rejected"] for w in r["windows"]]
    assert any(x and "speed changes" in x for x in reasons)               # the window across 25 → 28 m/s
    assert r["summary"]["identical_to_online"] and r["summary"]["matched_online"] == counts["published"]
    speeds = {w["speed"] for w in r["windows"]}
    assert speeds == {25.0, 28.0}                                          # scored at the speed that ran
    est = read_bag(bag).topics["/tuner/plant"]                             # μ̂ (road friction), ΔM̂, τ̂, d̂
    assert est.count == counts["published"]
    online = est.arrays()
    replayed = [w["plant_estimate"] for w in r["windows"] if w["rejected"] is None]
    assert [p["mu"] for p in replayed] == online["position.mu"].tolist()
    # the network's estimate refined on the window (car_refine_steps): the car's residual and the network's gains
    assert set(replayed[0]) == {"mu", "mass_delta", "actuator_lag", "sensor_delay", "residual_ratio", "kp_network",
                                "ti_network", "log_kp_std", "log_ti_std", "mu_std", "mass_delta_std", "mu_network",
                                "mass_delta_network", "actuator_lag_network", "sensor_delay_network",
                                "actuator_state", "actuator_windows", "actuator_lag_pooled", "actuator_lag_halfwidth",
                                "sensor_delay_pooled", "sensor_delay_probability", "pacejka", "tyre_log_ratio",
                                "tyres_state", "tyres_windows", "tyres_pacejka_probability"}
