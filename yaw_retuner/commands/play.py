"""`yaw-retuner play`: a recorded bag published again, as ros2 bag play does."""
from __future__ import annotations

from ..cli_common import CliError, finite_number, nonneg_int

NAME = "play"
HELP = 'publish a recorded bag on its topics again, as ros2 bag play does'
DESCRIPTION = ("Publishes the bag's messages of the loop's topics (their recorded bytes, stamps included) in receive "
               'order, at --rate times the recorded pace, each topic with its QoS. Use it to feed a running tuner '
               '(ros2 run yaw_retuner tuner) from a recording.')


def add_arguments(p) -> None:
    p.add_argument("bag", help="bag directory (metadata.yaml + .mcap) or a .mcap file")
    p.add_argument("--rate", type=finite_number, default=1.0,
                   help="times the recorded pace (default 1; 0: as fast as it can)")
    p.add_argument("--topics", nargs="+", metavar="TOPIC",
                   help="only these topics (e.g. /yaw_rate /steer /speed /controller/gains; default: every loop topic)")
    p.add_argument("--wait-subscribers", type=nonneg_int, default=0, metavar="N",
                   help="start once every played topic has N subscribers (default 0: at once)")
    p.add_argument("--wait-timeout", type=finite_number, default=30.0, metavar="S",
                   help="how long to wait for them (default 30)")


def run(args) -> int:
    from pathlib import Path
    if not 0 <= args.rate <= 1000:
        raise CliError(f"--rate must lie in [0, 1000], got {args.rate:g}")
    if not 0 < args.wait_timeout <= 3600:
        raise CliError(f"--wait-timeout must lie in (0, 3600] s, got {args.wait_timeout:g}")
    bag = Path(args.bag)
    if not bag.exists():
        raise CliError(f"{bag} does not exist")
    import sys
    from ..bags.errors import BagError
    from ..nodes.player import play_bag
    try:
        res = play_bag(bag, rate=args.rate, topics=args.topics, wait_subscribers=args.wait_subscribers,
                       wait_timeout_s=args.wait_timeout,
                       warn=lambda p: print(f"yaw-retuner play: warning: {p}", file=sys.stderr))
    except (BagError, OSError, ValueError, TimeoutError) as e:
        raise CliError(str(e)) from None
    print(f"{bag}: {res['published']} messages on {res['topics']} topics in {res['wall_s']:.2f} s")
    return 0
