"""How much of a cut-short bag each reader recovers: ours (record scan + mcap_ros2 decoding), the mcap
package's reader (make_reader + mcap_ros2's DecoderFactory) and rosbags' AnyReader.

    .venv/bin/python benchmarks/bag_recovery.py BAG_DIR [--cut 0.6]

BAG_DIR is a recorded bag (e.g. one a `yaw-retuner demo` wrote); the script copies it with its MCAP file cut
to the given share of its size and counts the messages each reader returns before it stops.
"""
from __future__ import annotations

import argparse
import shutil
import tempfile
from pathlib import Path

from yaw_retuner.bags import read_bag


def _mcap_reader(path: Path) -> tuple[int, str]:
    from mcap.reader import make_reader
    from mcap_ros2.decoder import DecoderFactory
    n = 0
    try:
        with open(path, "rb") as fh:
            for _ in make_reader(fh, decoder_factories=[DecoderFactory()]).iter_decoded_messages():
                n += 1
    except Exception as e:             # noqa: BLE001 — the point is where each reader gives up
        return n, f"{type(e).__name__}: {str(e)[:80]}"
    return n, "read to the end"


def _rosbags(bag_dir: Path) -> tuple[int, str]:
    from rosbags.highlevel import AnyReader
    n = 0
    try:
        with AnyReader([bag_dir]) as reader:
            for conn, _, raw in reader.messages():
                reader.deserialize(raw, conn.msgtype)
                n += 1
    except Exception as e:             # noqa: BLE001
        return n, f"{type(e).__name__}: {str(e)[:80]}"
    return n, "read to the end"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("bag", type=Path)
    ap.add_argument("--cut", type=float, default=0.6, help="share of the MCAP file kept (default 0.6)")
    a = ap.parse_args()
    if not 0 < a.cut <= 1:
        ap.error(f"--cut must lie in (0, 1], got {a.cut}")
    src = next(a.bag.glob("*.mcap"), None)
    if src is None:
        ap.error(f"{a.bag} holds no .mcap file")
    whole = sum(t.count for t in read_bag(a.bag).topics.values())
    with tempfile.TemporaryDirectory() as tmp:
        dst = Path(tmp) / a.bag.name
        dst.mkdir()
        shutil.copy(a.bag / "metadata.yaml", dst / "metadata.yaml")
        data = src.read_bytes()
        (dst / src.name).write_bytes(data[:int(a.cut * len(data))])
        ours = read_bag(dst)
        print(f"bag {a.bag.name}: {whole} messages; MCAP cut to {a.cut:.0%} of {len(data)} bytes")
        print(f"  ours (record scan):     {sum(t.count for t in ours.topics.values()):6d}  "
              f"({'; '.join(ours.problems)[:100]})")
        n, why = _mcap_reader(dst / src.name)
        print(f"  mcap make_reader:       {n:6d}  ({why})")
        n, why = _rosbags(dst)
        print(f"  rosbags AnyReader:      {n:6d}  ({why})")


if __name__ == "__main__":
    main()
