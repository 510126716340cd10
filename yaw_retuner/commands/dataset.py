"""`yaw-retuner dataset`: windows of (steer, yaw rate) with the rule's gains."""
from __future__ import annotations

import math
import sys
import time

from .. import __version__
from ..cli_common import PROG, CliError, add_vehicle, check_memory, check_output_file, finite_number, nonneg_int, \
    plant_config, positive_int
from ..core import E1Spec, generate_e1
from ..core.datasets import DatasetError, save_npz

NAME = "dataset"
HELP = 'generate a dataset of (steer, yaw rate) windows and rule gains'
DESCRIPTION = ('E1: open-loop PRBS windows of the perturbed twin; E2: closed-loop windows of the loop the nodes run; '
               'E3: closed-loop windows of the real-car family (speed, actuator lag, latency, linear and Pacejka '
               'tyres, plausible driving). Labels R on the true plant. Same seed, same file.')


def add_arguments(d) -> None:
    d.add_argument("--experiment", choices=EXPERIMENTS, required=True, help="experiment (docs/design.md §3)")
    d.add_argument("--scenarios", type=positive_int, required=True, help="number of windows M")
    d.add_argument("--seed", type=nonneg_int, required=True, help="seed of the random generator")
    d.add_argument("--out", required=True, help="output .npz file (written atomically)")
    d.add_argument("--speed", type=finite_number, help="e1, e2: longitudinal speed [m/s] (default 20)")
    d.add_argument("--dither-deg", type=finite_number, default=0.0,
                   help="e2, e3: amplitude of a PRBS dither added to the steer [deg] (default 0: none)")
    d.add_argument("--workers", type=positive_int, default=2,
                   help="e3: processes that simulate (default 2; the file is the same for any number)")
    add_vehicle(d, plant=False)
    d.add_argument("--force", action="store_true", help="replace OUT if it exists")


# Arrays of 8-byte samples per window sample while a data set is generated (u, y, the clean y, the reference,
# the simulator's states and the workers' copies): measured peak ≈ 7 for E3, so 10 leaves room.
BYTES_PER_SAMPLE = 10


EXPERIMENTS = ("e1", "e2", "e3")


def _progress(total: int, desc: str):
    from tqdm import tqdm
    return tqdm(total=total, desc=desc, unit="scn", unit_scale=True, delay=1.0, file=sys.stderr, leave=False)


def run(args) -> int:
    if args.experiment == "e3" and args.speed is not None:
        raise CliError("--speed: e3 draws each window's speed from the family's range (10-35 m/s)")
    if args.vehicle is not None and args.experiment != "e3":
        raise CliError("--vehicle: e1 and e2 are the paper's twin, the paper's car; another car needs --experiment e3")
    cfg = plant_config(args, model="car" if args.experiment == "e3" else "paper")
    params = cfg.params()                           # the vehicle at the data set's speed and Ts
    if not 0.0 <= args.dither_deg <= 5.0:
        raise CliError(f"--dither-deg must lie in [0, 5], got {args.dither_deg}")
    if args.dither_deg and args.experiment == "e1":
        raise CliError("--dither-deg applies to the closed-loop experiments e2 and e3 only")
    out = check_output_file(args.out, force=args.force)
    window = 250
    check_memory(args.scenarios * window * 8 * BYTES_PER_SAMPLE, f"--scenarios {args.scenarios}")
    t0 = time.perf_counter()
    if args.experiment == "e1":
        spec, gen = E1Spec(vehicle=params), generate_e1
    elif args.experiment == "e2":
        from ..core.e2 import E2Spec, generate_e2
        spec, gen = E2Spec(vehicle=params, dither_amplitude_rad=math.radians(args.dither_deg)), generate_e2
    else:
        from functools import partial

        from ..core.e3 import E3Spec, generate_e3
        from ..core.plant_config import plant_vehicle
        vehicle = plant_vehicle(cfg)
        spec = E3Spec(dither_amplitude_rad=math.radians(args.dither_deg), speed_range=vehicle.speed_range,
                      vehicle=vehicle.params)
        gen = partial(generate_e3, workers=args.workers)
    with _progress(args.scenarios, f"{args.experiment.upper()} {args.scenarios} scenarios") as bar:
        data = gen(args.scenarios, args.seed, spec, progress=bar.update)
    for derivable in ("y_clean", "reference"):   # from u, Θ and the seed; keeps files at the documented size
        data.pop(derivable, None)
    meta = {"spec": spec.to_dict(), "seed": args.seed, "scenarios": args.scenarios,
            "generator": f"{PROG} {__version__}", "units": {"u": "rad", "y": "rad/s", "ti": "s",
                                                            "mass_delta": "kg"}}
    try:
        save_npz(out, data, meta)
    except (DatasetError, OSError) as e:
        raise CliError(f"--out: cannot write {out}: {e}") from None
    dt = time.perf_counter() - t0
    print(f"wrote {out}: experiment {spec.experiment}, {args.scenarios} windows x {spec.window} samples, "
          f"seed {args.seed}, {out.stat().st_size / 1e6:.1f} MB in {dt:.2f} s")
    print(f"  labels: kp in [{data['kp'].min():.4f}, {data['kp'].max():.4f}], "
          f"Ti in [{data['ti'].min():.4f}, {data['ti'].max():.4f}] s")
    if "crossover_reduced" in data:
        print(f"  {100 * data['crossover_reduced'].mean():.1f} % of the windows with a reduced crossover; peak "
              f"lateral acceleration at most {data['lateral_accel_peak'].max():.3f} μg")
    return 0
