"""`yaw-retuner replay`: the tuner re-run offline over a recorded bag, scored."""
from __future__ import annotations

import json

from ..cli_common import CliError, check_hop, check_model, ensure_output_dir, positive_int
from ..core.scenario import NODE_DEFAULTS
from ..files import atomic_write_text
from ..resources import shipped_model

NAME = "replay"
HELP = 're-run the tuner offline over a recorded bag and score it'
DESCRIPTION = ("Feeds the recorded /steer and /yaw_rate into the tuner's window logic (the online model by default, or"
               ' --model) and reports per window the online gains, the replayed gains, R(Θ true) from /plant/theta and'
               ' the relative errors. Writes OUT/replay.json and OUT/replay.png. Exit 0: done; 1: done, but the bag '
               'had problems (listed); 2: nothing could be replayed.')


def add_arguments(r) -> None:
    r.add_argument("bag", help="bag directory (metadata.yaml + .mcap) or a .mcap file")
    r.add_argument("--model", help="model file to score instead of the one used online")
    r.add_argument("--out", help="output directory (default: BAG_replay next to the bag)")
    r.add_argument("--hop", type=positive_int, help="samples between windows (default: the online tuner's)")


def run(args) -> int:
    from pathlib import Path
    from ..replay import ReplayError, replay_bag
    bag = Path(args.bag)
    if not bag.exists():
        raise CliError(f"{bag} does not exist")
    check_hop(args.hop)
    if args.model:
        check_model(args.model, ("e2", "e3"), "the replay of a closed-loop session")
    out = ensure_output_dir(args.out or str(bag.with_name(bag.name.removesuffix(".mcap") + "_replay")))

    def predictor(path):
        from ..core.vehicle import NOMINAL
        from ..learning.predictor import Predictor
        # One thread, as the tuner node: identical arithmetic, identical gains.
        return Predictor(path or shipped_model(NODE_DEFAULTS.tuner_model), ts_s=NOMINAL.ts_s, threads=1)

    try:
        result = replay_bag(bag, predictor, model=args.model, hop=args.hop)
    except (ReplayError, ValueError, OSError) as e:
        raise CliError(str(e)) from None
    atomic_write_text(out / "replay.json", json.dumps(result, indent=1) + "\n", perm=0o666)
    from ..demo_report import plot_replay
    plot_replay(result, out / "replay.png")
    import sys
    for p in result["problems"]:
        print(f"yaw-retuner replay: warning: {p}", file=sys.stderr)
    s = result["summary"]
    print(f"{bag}: {s['windows']} windows replayed with {result['model']} ({s['rejected']} rejected); "
          f"{s['matched_online']} match an online estimate" + (
              f", identical: {'yes' if s['identical_to_online'] else 'NO'} (max |dkp| {s['max_abs_diff_kp']:.3g}, "
              f"|dTi| {s['max_abs_diff_ti']:.3g})" if s["matched_online"] else ""))
    if s["rms_kp_error_pct"] is not None:
        print(f"rms error vs R(Θ true) over {s['windows_theta_constant']} windows of constant Θ: replayed kp "
              f"{s['rms_kp_error_pct']:.2f} %, Ti {s['rms_ti_error_pct']:.2f} %" + (
                  f"; online kp {s['online_rms_kp_error_pct']:.2f} %, Ti {s['online_rms_ti_error_pct']:.2f} %"
                  if s["online_rms_kp_error_pct"] is not None else ""))
    print(f"wrote {out / 'replay.json'} and {out / 'replay.png'}")
    return 1 if result["problems"] else 0
