"""`yaw-retuner replay`: the tuner re-run offline over a recorded bag, scored."""
from __future__ import annotations

import json

from ..cli_common import CliError, add_scheduler, check_hop, check_model, ensure_output_dir, positive_int
from ..files import atomic_write_text

NAME = "replay"
HELP = 're-run the tuner offline over recorded bags and score it'
DESCRIPTION = ("Feeds the recorded /steer and /yaw_rate into the tuner's window logic (the online model by default, or"
               ' --model) and reports per window the online gains, the replayed gains, R(Θ true) from /plant/theta and'
               ' the relative errors. One bag: writes OUT/replay.json and OUT/replay.png. Several bags (or a directory'
               ' of bags, or a glob): one replay per bag, on --scheduler if given, and a fleet report, OUT/fleet.csv,'
               ' fleet.json, fleet.png and bags/*/replay.json; a bag that cannot be read is a row with its reason. '
               'Exit 0: done; 1: done, but a bag had problems or could not be read (listed); 2: nothing could be '
               'replayed.')


def add_arguments(r) -> None:
    r.add_argument("bags", nargs="+", metavar="BAG",
                   help="bag directory (metadata.yaml + .mcap), .mcap file, directory of bags or glob ('drives/*')")
    r.add_argument("--model", help="model file to score instead of the one used online")
    r.add_argument("--out", help="output directory (default: BAG_replay next to one bag; fleet_replay for several)")
    r.add_argument("--hop", type=positive_int, help="samples between windows (default: the online tuner's)")
    add_scheduler(r, "one replay per bag")


def run(args) -> int:
    from pathlib import Path
    from ..fleet import FleetError, is_bag
    check_hop(args.hop)
    if args.model:
        check_model(args.model, ("e2", "e3"), "the replay of a closed-loop session")
    one = Path(args.bags[0])
    if len(args.bags) == 1 and one.exists() and (one.is_file() or is_bag(one)):
        return _replay_one(args, one)
    try:
        from ..fleet import find_bags
        bags = find_bags(args.bags)
    except FleetError as e:
        if len(args.bags) == 1 and one.is_dir():     # a folder that holds no bag: the reader says what it lacks
            return _replay_one(args, one)
        raise CliError(str(e)) from None
    return _replay_fleet(args, bags)


def _replay_fleet(args, bags) -> int:
    import sys
    from ..fleet import replay_task, write_fleet
    from ..parallel import SchedulerError, Tasks
    out = ensure_output_dir(args.out or "fleet_replay")
    try:
        with Tasks(args.scheduler) as tasks:
            outcomes = tasks.map(replay_task, [(str(b), args.model, args.hop) for b in bags], desc="bags", unit="bag")
    except SchedulerError as e:
        raise CliError(str(e)) from None
    rows, s, files = write_fleet(outcomes, out)
    for r in rows:
        if r["status"] != "ok":
            print(f"yaw-retuner replay: warning: {r['bag']}: {r['status']}: {r['reason']}", file=sys.stderr)
    err = (f"; rms error vs R(Θ true) over {s['scored_windows']} windows of constant Θ: kp {s['kp_rms_error_pct']:.2f} "
           f"%, Ti {s['ti_rms_error_pct']:.2f} %" if s["scored_windows"] else "")
    print(f"{s['replayed']} of {s['bags']} bags replayed ({s['with_problems']} with problems, {s['unreadable']} "
          f"unreadable): {s['windows']} windows, {s['accepted']} accepted, {s['reverted']} reverted{err}")
    print(f"wrote {out / 'fleet.csv'}, fleet.json, fleet.png and {len(files) - 3} replays under {out / 'bags'}")
    if not s["replayed"]:
        return 2
    return 1 if s["with_problems"] or s["unreadable"] else 0


def _replay_one(args, bag) -> int:
    from ..fleet import replay_predictor
    from ..replay import ReplayError, replay_bag
    out = ensure_output_dir(args.out or str(bag.with_name(bag.name.removesuffix(".mcap") + "_replay")))
    try:
        result = replay_bag(bag, replay_predictor, model=args.model, hop=args.hop)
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
