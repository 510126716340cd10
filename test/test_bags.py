"""Bags (docs/design.md §8): our writer's bags are read by our reader, rosbags and mcap_ros2 alike,
and our reader survives what a killed recorder or a cut-short copy leaves behind."""
import array
import dataclasses
import json
import shutil
import signal
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import yaml
from builtin_interfaces.msg import Time
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
from geometry_msgs.msg import TwistStamped
from mcap.reader import make_reader
from rclpy.serialization import serialize_message
from rosgraph_msgs.msg import Clock
from sensor_msgs.msg import Imu, JointState
from std_msgs.msg import String

from yaw_retuner.bags import (BagError, BagNotFound, BagWriteError, BagWriter, MessageTypeNotFound,
                              MissingTopics, NotAnMcapFile, message_definition, qos_yaml, read_bag,
                              require_topics, type_hash)

T0 = 1_700_000_000_000_000_000
DT = 10_000_000
N = 120
GAINS = ["kp", "ti", "applied"]
ROOT = Path(__file__).resolve().parents[1]


def _stamp(i: int) -> Time:
    return Time(sec=1_700_000_000 + i // 100, nanosec=(i % 100) * DT)


def _imu(i: int, rng: np.random.Generator) -> Imu:
    m = Imu()
    m.header.stamp, m.header.frame_id = _stamp(i), "base_link"
    m.orientation.z, m.orientation.w = float(np.sin(i * 1e-3)), float(np.cos(i * 1e-3))
    m.angular_velocity.z = float(rng.normal())
    m.linear_acceleration.y = float(rng.normal())
    m.angular_velocity_covariance = [float(v) for v in rng.random(9)]
    return m


def _gains(i: int, rng: np.random.Generator) -> JointState:
    m = JointState()
    m.header.stamp = _stamp(i)
    m.name = GAINS if i % 7 else GAINS[:2]          # some messages lack "applied"
    m.position = [float(v) for v in rng.random(len(m.name))]
    return m


def _twist(i: int, rng: np.random.Generator) -> TwistStamped:
    m = TwistStamped()
    m.header.stamp, m.header.frame_id = _stamp(i), "base_link"
    m.twist.linear.x, m.twist.angular.z = 20.0 + i, float(rng.normal())
    return m


def _clock(i: int, rng: np.random.Generator) -> Clock:
    return Clock(clock=_stamp(i))


def _diagnostics(i: int, rng: np.random.Generator) -> DiagnosticArray:
    m = DiagnosticArray()
    m.header.stamp = _stamp(i)
    m.status = [DiagnosticStatus(level=bytes([k % 4]), name=f"tuner/{k}", message="ok ✓" if k else "",
                                 hardware_id="twin", values=[KeyValue(key="i", value=str(i))] * k)
                for k in range(i % 3)]
    return m


def _note(i: int, rng: np.random.Generator) -> String:
    return String(data=f"step {i} — Θ")


TOPICS = {"/imu": ("sensor_msgs/msg/Imu", _imu), "/tuner/gains": ("sensor_msgs/msg/JointState", _gains),
          "/cmd": ("geometry_msgs/msg/TwistStamped", _twist), "/clock": ("rosgraph_msgs/msg/Clock", _clock),
          "/diagnostics": ("diagnostic_msgs/msg/DiagnosticArray", _diagnostics),
          "/note": ("std_msgs/msg/String", _note)}


def wire_bytes(type_name: str, msg) -> bytes:
    """What a raw subscription hands the recorder: serialize_message minus its estimate padding.

    The message's end is the one length that rosbags (which refuses any size mismatch) accepts.
    """
    from rosbags.serde import SerdeError
    from rosbags.typesys import Stores, get_typestore
    store = get_typestore(Stores.ROS2_JAZZY)
    data = serialize_message(msg)
    for end in range(len(data), max(0, len(data) - 16), -1):
        try:
            store.deserialize_cdr(data[:end], type_name)
        except SerdeError:
            continue
        return data[:end]
    raise AssertionError(f"no prefix of serialize_message's {len(data)} bytes is one {type_name}")


def plain(value):
    """rclpy / rosbags / mcap_ros2 message (or a list of them) -> nested dicts and lists."""
    if hasattr(value, "get_fields_and_field_types"):
        return {k: plain(getattr(value, k)) for k in value.get_fields_and_field_types()}
    if dataclasses.is_dataclass(value):
        return {f.name: plain(getattr(value, f.name)) for f in dataclasses.fields(value)
                if not f.name.startswith("__") and not f.name.isupper()}  # rosbags: type, constants
    if hasattr(value, "__slots__") and hasattr(value, "_type"):                 # mcap_ros2
        return {k: plain(getattr(value, k)) for k in value.__slots__}
    if isinstance(value, bytes) and len(value) == 1:                           # rclpy `byte`
        return value[0]
    if isinstance(value, (list, tuple, array.array, np.ndarray, bytes)):
        return [plain(v) for v in value]
    return value.item() if isinstance(value, np.generic) else value


@pytest.fixture(scope="module")
def recorded(tmp_path_factory):
    """A closed bag with every topic, and the original messages per topic."""
    rng = np.random.default_rng(7)
    path = tmp_path_factory.mktemp("bags") / "session"
    originals = {topic: [] for topic in TOPICS}
    with BagWriter(path, chunk_size=4096, custom_data={"theta": "K=1.5 T=0.2"}) as writer:
        for topic, (type_name, _) in TOPICS.items():
            writer.add_topic(topic, type_name, qos_yaml("best_effort" if topic == "/imu" else "reliable",
                                                        "transient_local" if topic == "/note" else "volatile",
                                                        5, "keep_last"))
        for i in range(N):
            for k, (topic, (type_name, make)) in enumerate(TOPICS.items()):
                msg = make(i, rng)
                originals[topic].append(msg)
                writer.write(topic, wire_bytes(type_name, msg), T0 + i * DT + k, T0 + i * DT)
    return path, originals


def test_our_reader_round_trips_every_field(recorded):
    path, originals = recorded
    bag = read_bag(path)
    assert bag.problems == []
    assert list(bag.topics) == list(TOPICS)
    for topic, msgs in originals.items():
        data = bag.topics[topic]
        assert (data.type, data.count) == (TOPICS[topic][0], N)
        assert plain(data.messages) == [plain(m) for m in msgs]
        np.testing.assert_array_equal(data.log_time_ns, T0 + np.arange(N) * DT + list(TOPICS).index(topic))
        np.testing.assert_array_equal(data.publish_time_ns, T0 + np.arange(N) * DT)


def test_arrays_flatten_leaves_stamps_and_named_vectors(recorded):
    path, originals = recorded
    bag = read_bag(path)
    imu = bag.topics["/imu"].arrays()
    np.testing.assert_array_equal(imu["angular_velocity.z"], [m.angular_velocity.z for m in originals["/imu"]])
    assert imu["angular_velocity_covariance"].shape == (N, 9)
    assert imu["stamp_ns"].dtype == np.int64
    np.testing.assert_array_equal(imu["stamp_ns"], [(1_700_000_000 + i // 100) * 10**9 + (i % 100) * DT
                                                    for i in range(N)])
    gains = bag.topics["/tuner/gains"].arrays()
    for j, name in enumerate(GAINS):
        expected = [m.position[j] if len(m.name) > j else np.nan for m in originals["/tuner/gains"]]
        np.testing.assert_array_equal(gains[f"position.{name}"], expected)
    assert np.isnan(gains["position.applied"][0]) and "velocity.kp" not in gains


def test_rosbags_reads_our_bag_with_its_own_definitions(recorded):
    from rosbags.highlevel import AnyReader
    path, originals = recorded
    # No default typestore: rosbags parses our schemas and checks each RIHS01 hash against them.
    with AnyReader([path]) as reader:
        assert {c.topic: (c.msgtype, c.msgcount) for c in reader.connections} == \
            {t: (ty, N) for t, (ty, _) in TOPICS.items()}
        for conn in reader.connections:
            got = [plain(reader.deserialize(raw, conn.msgtype)) for _, _, raw in reader.messages([conn])]
            assert got == [plain(m) for m in originals[conn.topic]], conn.topic


def test_rosbags_reads_our_bag_with_the_jazzy_typestore(recorded):
    from rosbags.highlevel import AnyReader
    from rosbags.typesys import Stores, get_typestore
    path, originals = recorded
    store = get_typestore(Stores.ROS2_JAZZY)
    with AnyReader([path], default_typestore=store) as reader:     # the bag's definitions win, so
        for conn in reader.connections:                              # deserialise with Jazzy's own
            assert conn.digest == store.hash_rihs01(conn.msgtype)
            got = [plain(store.deserialize_cdr(raw, conn.msgtype)) for _, _, raw in reader.messages([conn])]
            assert got == [plain(m) for m in originals[conn.topic]], conn.topic


def test_mcap_ros2_reads_our_bag(recorded):
    from mcap_ros2.reader import read_ros2_messages
    path, originals = recorded
    got = {topic: [] for topic in TOPICS}
    for item in read_ros2_messages(str(path / "session_0.mcap")):
        got[item.channel.topic].append(plain(item.ros_msg))
    assert got == {topic: [plain(m) for m in msgs] for topic, msgs in originals.items()}


def test_metadata_and_mcap_records_follow_rosbag2_jazzy(recorded):
    path, _ = recorded
    assert sorted(p.name for p in path.iterdir()) == ["metadata.yaml", "session_0.mcap"]
    info = yaml.safe_load((path / "metadata.yaml").read_text())["rosbag2_bagfile_information"]
    assert (info["version"], info["storage_identifier"], info["ros_distro"]) == (9, "mcap", "jazzy")
    assert info["message_count"] == N * len(TOPICS)
    assert info["starting_time"]["nanoseconds_since_epoch"] == T0
    assert info["duration"]["nanoseconds"] == (N - 1) * DT + len(TOPICS) - 1
    assert info["relative_file_paths"] == ["session_0.mcap"] and info["files"][0]["path"] == "session_0.mcap"
    assert info["files"][0]["message_count"] == N * len(TOPICS)
    assert (info["compression_format"], info["compression_mode"]) == ("", "")
    assert info["custom_data"] == {"theta": "K=1.5 T=0.2"}
    for entry in info["topics_with_message_count"]:
        meta = entry["topic_metadata"]
        assert entry["message_count"] == N and meta["serialization_format"] == "cdr"
        assert meta["type"] == TOPICS[meta["name"]][0]
        assert meta["type_description_hash"] == type_hash(meta["type"])
        (qos,) = meta["offered_qos_profiles"]
        assert qos["reliability"] == ("best_effort" if meta["name"] == "/imu" else "reliable")
        assert qos["deadline"] == {"sec": 9223372036, "nsec": 854775807}
    with open(path / "session_0.mcap", "rb") as fh:
        reader = make_reader(fh)
        assert reader.get_header().profile == "ros2"
        summary = reader.get_summary()
        assert len(summary.chunk_indexes) > 5
        for schema in summary.schemas.values():
            assert schema.encoding == "ros2msg" and schema.data.decode() == message_definition(schema.name)
        for channel in summary.channels.values():
            assert channel.message_encoding == "cdr"
            assert set(channel.metadata) == {"offered_qos_profiles", "topic_type_hash"}
            assert yaml.safe_load(channel.metadata["offered_qos_profiles"])[0]["depth"] == 5
        (record,) = list(reader.iter_metadata())
        assert record.name == "rosbag2" and yaml.safe_load(record.metadata["serialized_metadata"]) == info


def test_reads_a_bag_written_by_rosbags(tmp_path):
    from rosbags.rosbag2 import StoragePlugin, Writer
    from rosbags.typesys import Stores, get_typestore
    store = get_typestore(Stores.ROS2_JAZZY)
    t = store.types
    Header, Stamp = t["std_msgs/msg/Header"], t["builtin_interfaces/msg/Time"]
    imus, joints = [], []
    with Writer(tmp_path / "rb", version=9, storage_plugin=StoragePlugin.MCAP) as writer:
        ci = writer.add_connection("/imu", "sensor_msgs/msg/Imu", typestore=store)
        cj = writer.add_connection("/tuner/gains", "sensor_msgs/msg/JointState", typestore=store)
        for i in range(40):
            header = Header(stamp=Stamp(sec=i, nanosec=7 * i), frame_id="imu")
            imu = t["sensor_msgs/msg/Imu"](
                header=header, orientation=t["geometry_msgs/msg/Quaternion"](x=0.0, y=0.0, z=0.1 * i, w=1.0),
                orientation_covariance=np.arange(9.0), angular_velocity=t["geometry_msgs/msg/Vector3"](
                    x=0.0, y=0.0, z=-0.5 * i), angular_velocity_covariance=np.zeros(9),
                linear_acceleration=t["geometry_msgs/msg/Vector3"](x=1.0, y=2.0, z=3.0),
                linear_acceleration_covariance=np.ones(9))
            joint = t["sensor_msgs/msg/JointState"](header=header, name=GAINS, position=np.array([i, 2.0, 0.5]),
                                                    velocity=np.zeros(0), effort=np.zeros(0))
            writer.write(ci, T0 + i, store.serialize_cdr(imu, "sensor_msgs/msg/Imu"))
            writer.write(cj, T0 + i, store.serialize_cdr(joint, "sensor_msgs/msg/JointState"))
            imus.append(imu)
            joints.append(joint)
    bag = read_bag(tmp_path / "rb")
    assert bag.problems == []
    assert plain(bag.topics["/imu"].messages) == [plain(m) for m in imus]
    assert plain(bag.topics["/tuner/gains"].messages) == [plain(m) for m in joints]
    np.testing.assert_array_equal(bag.topics["/tuner/gains"].arrays()["position.kp"], np.arange(40.0))


def _copy_bag(src: Path, dst: Path, size: int | None = None) -> Path:
    dst.mkdir()
    shutil.copy(src / "metadata.yaml", dst / "metadata.yaml")
    data = (src / f"{src.name}_0.mcap").read_bytes()
    (dst / f"{src.name}_0.mcap").write_bytes(data if size is None else data[:size])
    return dst


def _assert_prefix_of_originals(bag, originals):
    for topic, msgs in originals.items():
        data = bag.topics[topic]
        assert data.count <= N
        assert plain(data.messages) == [plain(m) for m in msgs[:data.count]], topic


def test_truncated_mcap_reads_up_to_the_cut(recorded, tmp_path):
    path, originals = recorded
    mcap = path / "session_0.mcap"
    with open(mcap, "rb") as fh:
        chunks = make_reader(fh).get_summary().chunk_indexes
    middle = chunks[len(chunks) // 2]
    size = mcap.stat().st_size
    for k, cut in enumerate([int(0.6 * size), middle.chunk_start_offset + middle.chunk_length // 2,
                             chunks[3].chunk_start_offset + 5, size - 3]):
        bag = read_bag(_copy_bag(path, tmp_path / f"cut{k}", cut))
        _assert_prefix_of_originals(bag, originals)
        assert any("truncated" in p or "without a summary" in p for p in bag.problems), bag.problems
        if cut < size - 100:
            assert sum(t.count for t in bag.topics.values()) < N * len(TOPICS)
            assert any("metadata says" in p for p in bag.problems)
    bag = read_bag(_copy_bag(path, tmp_path / "mid", middle.chunk_start_offset + middle.chunk_length // 2))
    assert any("truncated after" in p for p in bag.problems)


def test_damaged_chunk_is_skipped_and_the_rest_read(recorded, tmp_path):
    path, originals = recorded
    with open(path / "session_0.mcap", "rb") as fh:
        chunk = make_reader(fh).get_summary().chunk_indexes[2]
    bad = _copy_bag(path, tmp_path / "bad")
    data = bytearray((bad / "session_0.mcap").read_bytes())
    data[chunk.chunk_start_offset + chunk.chunk_length - 50] ^= 0xFF
    (bad / "session_0.mcap").write_bytes(bytes(data))
    bag = read_bag(bad)
    assert any("damaged" in p for p in bag.problems)
    assert N * len(TOPICS) - 100 < sum(t.count for t in bag.topics.values()) < N * len(TOPICS)


def test_missing_metadata_yaml_reads_the_mcap(recorded, tmp_path):
    path, originals = recorded
    copy = _copy_bag(path, tmp_path / "nometa")
    (copy / "metadata.yaml").unlink()
    bag = read_bag(copy)
    assert bag.problems == ["metadata.yaml missing: read session_0.mcap directly"]
    assert {t: d.count for t, d in bag.topics.items()} == {t: N for t in TOPICS}
    assert bag.metadata["rosbag2_bagfile_information"]["message_count"] == N * len(TOPICS)  # from the MCAP
    assert read_bag(copy / "session_0.mcap").topics["/imu"].count == N


def test_unreadable_bags_raise_clear_errors(recorded, tmp_path):
    path, _ = recorded
    with pytest.raises(BagNotFound, match="does not exist"):
        read_bag(tmp_path / "nowhere")
    (tmp_path / "empty").mkdir()
    with pytest.raises(BagNotFound, match="neither a usable metadata.yaml nor any .mcap"):
        read_bag(tmp_path / "empty")
    garbage = tmp_path / "garbage"
    garbage.mkdir()
    (garbage / "garbage_0.mcap").write_bytes(b"this is not an mcap file at all" * 10)
    with pytest.raises(NotAnMcapFile, match="not an MCAP file"):
        read_bag(garbage)
    lost = _copy_bag(path, tmp_path / "lost")
    (lost / "session_0.mcap").unlink()
    with pytest.raises(BagNotFound, match="names session_0.mcap, which is missing"):
        read_bag(lost)
    with pytest.raises(MissingTopics, match=r"lacks /yaw_rate \(absent\); it has /imu \(120\)"):
        require_topics(read_bag(path), ["/imu", "/yaw_rate"])
    assert require_topics(read_bag(path), ["/imu"])["/imu"].count == N


def test_flushed_but_never_closed_bag_reads_up_to_the_flush(tmp_path):
    rng = np.random.default_rng(1)
    writer = BagWriter(tmp_path / "live", chunk_size=1 << 20)
    provisional = yaml.safe_load((tmp_path / "live" / "metadata.yaml").read_text())
    assert provisional["rosbag2_bagfile_information"]["message_count"] == 0
    writer.add_topic("/imu", "sensor_msgs/msg/Imu", qos_yaml("best_effort", "volatile", 10, "keep_last"))
    msgs = [_imu(i, rng) for i in range(30)]
    for i, m in enumerate(msgs[:20]):
        writer.write("/imu", wire_bytes("sensor_msgs/msg/Imu", m), T0 + i)
    writer.flush()
    for i, m in enumerate(msgs[20:], start=20):
        writer.write("/imu", wire_bytes("sensor_msgs/msg/Imu", m), T0 + i)     # still in the open chunk
    snapshot = tmp_path / "killed"
    shutil.copytree(tmp_path / "live", snapshot)                         # what a SIGKILL would leave
    writer.close()
    bag = read_bag(snapshot)
    assert plain(bag.topics["/imu"].messages) == [plain(m) for m in msgs[:20]]
    assert len(bag.problems) == 1 and "without a summary and footer" in bag.problems[0]
    assert read_bag(tmp_path / "live").topics["/imu"].count == 30


def test_sigkilled_writer_leaves_everything_up_to_the_last_flush(tmp_path):
    data = wire_bytes("sensor_msgs/msg/Imu", _imu(0, np.random.default_rng(0)))
    code = (f"import os, signal\nfrom yaw_retuner.bags import BagWriter\n"
            f"w = BagWriter({str(tmp_path / 'killed')!r})\nw.add_topic('/imu', 'sensor_msgs/msg/Imu')\n"
            f"for i in range(25): w.write('/imu', {data!r}, i)\nw.flush()\n"
            f"for i in range(25, 40): w.write('/imu', {data!r}, i)\nos.kill(os.getpid(), signal.SIGKILL)\n")
    done = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, timeout=60)
    assert done.returncode == -signal.SIGKILL, done.stderr.decode()
    bag = read_bag(tmp_path / "killed")
    first, last = bag.topics["/imu"].messages[0], bag.topics["/imu"].messages[-1]
    assert bag.topics["/imu"].count == 25 and plain(first) == plain(last)
    assert len(bag.problems) == 1 and "not closed cleanly" in bag.problems[0]


def test_trailing_bytes_of_serialize_message_are_ignored(tmp_path):
    msg = _gains(1, np.random.default_rng(2))
    data = serialize_message(msg)
    assert len(data) > len(wire_bytes("sensor_msgs/msg/JointState", msg))     # Fast-CDR's estimate
    with BagWriter(tmp_path / "padded") as writer:
        writer.add_topic("/tuner/gains", "sensor_msgs/msg/JointState")
        writer.write("/tuner/gains", data, T0)
    assert plain(read_bag(tmp_path / "padded").topics["/tuner/gains"].messages) == [plain(msg)]


def test_writer_refuses_what_it_cannot_honour(tmp_path):
    (tmp_path / "used").mkdir()
    (tmp_path / "used" / "x").write_text("")
    with pytest.raises(BagWriteError, match="not empty"):
        BagWriter(tmp_path / "used")
    (tmp_path / "fresh").mkdir()
    with BagWriter(tmp_path / "fresh") as writer:                         # an empty directory is fine
        writer.add_topic("/note", "std_msgs/msg/String")
        with pytest.raises(BagWriteError, match="not added"):
            writer.write("/other", b"\x00\x01\x00\x00", T0)
        with pytest.raises(BagWriteError, match="CDR bytes"):
            writer.write("/note", String(data="x"), T0)
        with pytest.raises(BagWriteError, match="already registered"):
            writer.add_topic("/note", "sensor_msgs/msg/Imu")
        with pytest.raises(MessageTypeNotFound):
            writer.add_topic("/odd", "no_such_msgs/msg/Thing")
    with pytest.raises(BagWriteError, match="closed"):
        writer.write("/note", serialize_message(String(data="x")), T0)
    with pytest.raises(BagError, match="QoS reliability"):
        qos_yaml("sometimes", "volatile", 1, "keep_last")
    assert read_bag(tmp_path / "fresh").topics["/note"].count == 0


def test_message_definition_matches_rosbag2_layout_and_hash_matches_json():
    text = message_definition("sensor_msgs/msg/Imu")
    share = Path(sys.prefix, "share")
    assert text.startswith((share / "sensor_msgs/msg/Imu.msg").read_text())
    assert "\n" + "=" * 80 + "\nMSG: std_msgs/Header\n" in text
    assert [line for line in text.splitlines() if line.startswith("MSG: ")] == [
        "MSG: geometry_msgs/Quaternion", "MSG: geometry_msgs/Vector3", "MSG: std_msgs/Header",
        "MSG: builtin_interfaces/Time"]
    hashes = json.loads((share / "sensor_msgs/msg/Imu.json").read_text())["type_hashes"]
    assert type_hash("sensor_msgs/msg/Imu") == next(h["hash_string"] for h in hashes
                                                    if h["type_name"] == "sensor_msgs/msg/Imu")


def test_definitions_are_found_through_ament_prefix_path(tmp_path, monkeypatch):
    (tmp_path / "share/my_msgs/msg").mkdir(parents=True)
    (tmp_path / "share/my_msgs/msg/Gains.msg").write_text("std_msgs/Header header\nfloat64 kp\n")
    monkeypatch.setenv("AMENT_PREFIX_PATH", str(tmp_path))
    assert "MSG: builtin_interfaces/Time" in message_definition("my_msgs/msg/Gains")
    with pytest.raises(MessageTypeNotFound, match=str(tmp_path / "share/my_msgs/msg/Gains.json")):
        type_hash("my_msgs/msg/Gains")


def test_metadata_paths_that_leave_the_bag_are_refused_and_no_foreign_bytes_are_quoted(recorded, tmp_path):
    import yaml
    path, _ = recorded
    secret = tmp_path / "etc" / "passwd"
    secret.parent.mkdir()
    secret.write_text("root:x:0:0:root:/root:/bin/bash\n")
    other = _copy_bag(path, tmp_path / "other")                  # a real MCAP, of another bag
    for name in ("../etc/passwd", str(secret), "../other/session_0.mcap", str(other / "session_0.mcap")):
        bag = _copy_bag(path, tmp_path / f"bag_{abs(hash(name))}")
        meta = yaml.safe_load((bag / "metadata.yaml").read_text())
        info = meta["rosbag2_bagfile_information"]
        info["relative_file_paths"] = [name]
        info["files"][0]["path"] = name
        (bag / "metadata.yaml").write_text(yaml.safe_dump(meta))
        with pytest.raises(BagError, match="lies outside the bag directory: refused") as e:
            read_bag(bag)
        assert "root:x" not in str(e.value)
    link = _copy_bag(path, tmp_path / "linked")                  # a link in the bag that points out of it
    (link / "session_0.mcap").unlink()
    (link / "session_0.mcap").symlink_to(other / "session_0.mcap")
    with pytest.raises(BagError, match="outside the bag directory"):
        read_bag(link)
    garbage = tmp_path / "garbage"
    garbage.mkdir()
    (garbage / "garbage_0.mcap").write_text("root:x:0:0:root:/root:/bin/bash\n")
    with pytest.raises(NotAnMcapFile, match="does not start with the MCAP magic") as e:
        read_bag(garbage)
    assert "root:x" not in str(e.value)
