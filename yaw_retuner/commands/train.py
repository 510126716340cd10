"""`yaw-retuner train`: a WaveNet or CNN on an E1, E2 or E3 data set (torch inside)."""
from __future__ import annotations

import json

from ..cli_common import CliError, check_output_file, check_threads, finite_number, nonneg_int, positive_int
from ..core.datasets import DatasetError

NAME = "train"
HELP = 'train a WaveNet or CNN on an E1, E2 or E3 dataset (90/10 split)'
DESCRIPTION = 'Adam, checkpoint every epoch to OUT and OUT.ckpt; --resume continues.'


def add_arguments(t) -> None:
    t.add_argument("--arch", choices=("wavenet", "cnn"), required=True)
    t.add_argument("--data", required=True, help="dataset .npz from `yaw-retuner dataset`")
    t.add_argument("--out", required=True, help="model file to write (e.g. models/e1_wavenet.pt)")
    t.add_argument("--epochs", type=positive_int, default=50)
    t.add_argument("--batch", type=positive_int, default=128)
    t.add_argument("--lr", type=finite_number, default=1e-3)
    t.add_argument("--schedule", choices=("cosine", "constant"), default="cosine")
    t.add_argument("--seed", type=nonneg_int, default=0)
    t.add_argument("--threads", type=positive_int, default=2)
    t.add_argument("--precision", choices=("fp32", "bf16"),
                   help="arithmetic of the forward/backward pass: fp32 (default) or bf16 autocast (CPUs with "
                   "AVX512-BF16/AMX; ~7x faster for the CNN here); weights and validation stay fp32; "
                   "--resume keeps the run's own unless given")
    t.add_argument("--channels", type=positive_int, help="WaveNet channels (paper: 4)")
    t.add_argument("--two-channel", action="store_true",
                   help="WaveNet input as 2 channels of length N instead of the paper's interleaved 2N")
    t.add_argument("--readout", choices=("last", "mean"), default="last",
                   help="WaveNet: last entry of the output sequence (paper) or its mean; CNN: 'mean' feeds the "
                   "fully connected layer the time average of the last feature map instead of all of it (paper)")
    t.add_argument("--separate", action="store_true",
                   help="two single-output WaveNets, one per gain, as in the paper (default: one net, two outputs)")
    t.add_argument("--fresh-windows", action="store_true",
                   help="draw new training windows from the twin every epoch (validation stays fixed)")
    t.add_argument("--low-mass-fraction", type=finite_number, default=0.0, metavar="F",
                   help="E2 with --fresh-windows: share F of the windows with ΔM from the lowest tenth of its range "
                   "(the unloaded car, an edge of the range; default 0: uniform as the spec)")
    t.add_argument("--device", choices=("cpu", "cuda"), default="cpu",
                   help="where to train (default cpu); under torchrun each process uses its local GPU (NCCL) or the "
                   "CPU (gloo) and takes its share of every batch")
    t.add_argument("--speed-input", choices=("none", "channel", "film"), default="none",
                   help="models of the real-car family (e3): how the network takes the window's speed — a constant "
                   "input channel, or FiLM scaling of every layer (default none)")
    t.add_argument("--target", choices=("ti", "ki"), default="ti",
                   help="the second gain the network outputs: log Ti (default) or log ki = log(kp/Ti)")
    t.add_argument("--aux", action="store_true",
                   help="also estimate the plant: mu, mass_delta, actuator_lag, sensor_delay (those the data has)")
    t.add_argument("--aux-weight", type=finite_number, default=0.5, help="weight of the plant estimates in the loss")
    t.add_argument("--init", metavar="MODEL", help="continue training from this model file's weights and "
                   "normalisation (same experiment); epochs are numbered after its own")
    t.add_argument("--resume", action="store_true", help="continue from OUT.ckpt")
    t.add_argument("--force", action="store_true", help="start over even if OUT or OUT.ckpt exists")
    t.add_argument("--stop-after", type=positive_int, help="stop after this many epochs of this run (resume later)")
    t.add_argument("--quiet", action="store_true", help="no progress bar")


def run(args) -> int:
    from ..learning.checkpoint import CheckpointError
    from ..learning.models import CNNConfig, WaveNetConfig
    from ..learning.train import TrainConfig, TrainingError, train
    from ..learning.checkpoint import resume_path
    inputs = {"--data": args.data, "--init": args.init}
    out = check_output_file(args.out, inputs)
    check_output_file(resume_path(out), inputs, flag="--out's checkpoint")
    if not (args.resume or args.force) and (out.exists() or resume_path(out).exists()):
        raise CliError(f"--out: {out} (or its checkpoint) exists; --resume continues it, --force starts over")
    check_threads(args.threads)
    for flag, value, lo, hi in (("--lr", args.lr, 1e-7, 1.0), ("--epochs", args.epochs, 1, 100_000),
                                ("--batch", args.batch, 1, 65_536), ("--channels", args.channels or 4, 1, 256)):
        if not lo <= value <= hi:
            raise CliError(f"{flag} must lie in [{lo:g}, {hi:g}], got {value:g}")
    # Ctrl-C from here on: the files hold the last finished epoch (see the message in cli.main).
    args.interrupt_note = (f"{out} and {resume_path(out)} hold the last finished epoch, if any (--resume continues)")
    if args.arch == "wavenet":
        model_cfg = WaveNetConfig(channels=args.channels or 4, interleave=not args.two_channel,
                                  readout=args.readout, separate=args.separate, speed_input=args.speed_input)
    else:
        model_cfg = CNNConfig(readout="mean" if args.readout == "mean" else "flatten", speed_input=args.speed_input)
    if not 0.0 <= args.aux_weight <= 100.0:
        raise CliError(f"--aux-weight must lie in [0, 100], got {args.aux_weight:g}")
    cfg = TrainConfig(epochs=args.epochs, batch=args.batch, lr=args.lr, seed=args.seed,
                      schedule=args.schedule, fresh_windows=args.fresh_windows, threads=args.threads,
                      init_from=args.init, precision=args.precision,
                      low_mass_fraction=args.low_mass_fraction, target=args.target, aux=args.aux,
                      aux_weight=args.aux_weight, device=args.device)
    if args.init and args.resume:
        raise CliError("--init starts a continued run; --resume continues one: use one of them")
    try:
        metrics = train(args.data, str(out), model_cfg, cfg, resume=args.resume, progress=not args.quiet,
                        stop_after=args.stop_after)
    except (DatasetError, TrainingError, CheckpointError) as e:
        raise CliError(str(e)) from None
    print(json.dumps({"model": str(out), **metrics}, indent=2))
    return 0
