"""`yaw-retuner envelope`: the gains R gives the plant family at each speed."""
from __future__ import annotations

import json
import time

from ..cli_common import CliError, check_output_file, positive_int

NAME = "envelope"
HELP = "the gains rule R gives the plant family at each speed (the controller's check on what it is sent; JSON)"
DESCRIPTION = ("R over a grid of the family — the paper's twin (mu, mass) and the real car (mu, mass, actuator lag "
               '0-0.03 s, 0-2 samples of latency) — at 10-35 m/s in steps of 1 m/s: the range of kp and Ti per speed. '
               'The controller refuses tuner gains outside it (widened by its envelope_margin). Ships as '
               'models/gain_envelope.json.')


def add_arguments(e) -> None:
    e.add_argument("--out", required=True, help="JSON file to write (e.g. models/gain_envelope.json)")
    e.add_argument("--points", type=positive_int, default=9, help="grid points of mu (default 9; mass: half)")
    e.add_argument("--force", action="store_true", help="overwrite an existing --out")


def run(args) -> int:
    from ..core.datasets import atomic_write_text
    from ..core.envelope import compute_envelope
    if args.points < 3:
        raise CliError(f"--points must be at least 3, got {args.points}")
    out = check_output_file(args.out, force=args.force)
    t0 = time.perf_counter()
    env = compute_envelope(points=args.points)
    atomic_write_text(out, json.dumps(env.to_dict(), indent=1) + "\n")
    print(f"{out}: kp {env.kp_lo.min():.4g}-{env.kp_hi.max():.4g}, Ti {env.ti_lo.min():.4g}-{env.ti_hi.max():.4g} s "
          f"over {env.speed[0]:g}-{env.speed[-1]:g} m/s ({len(env.speed)} speeds, {time.perf_counter() - t0:.1f} s)")
    return 0
