"""Data-parallel training through torchrun: two gloo processes follow the one-process run's trajectory."""
import pytest
import os
import subprocess
import sys

import numpy as np

from yaw_retuner.core.datasets import save_npz
from yaw_retuner.core.experiments import E1Spec, generate_e1
from yaw_retuner.learning.checkpoint import load_checkpoint

pytestmark = pytest.mark.slow       # multi-process, command-line or long-graph: scripts/test.sh --fast leaves it out

# Same weights after every step up to the order of floating-point sums (each process sums half a batch):
# measured here, the largest relative gap over 3 epochs is 4e-8; this bound leaves room for other CPUs.
RTOL = 1e-4


def _train(data, out, nproc):
    args = ["train", "--arch", "wavenet", "--data", str(data), "--out", str(out), "--epochs", "3", "--batch", "64",
            "--channels", "4", "--threads", "1", "--quiet", "--force", "--seed", "3"]
    if nproc == 1:
        cmd = [sys.executable, "-m", "yaw_retuner.cli", *args]
    else:
        cmd = [sys.executable, "-m", "torch.distributed.run", "--standalone", f"--nproc_per_node={nproc}",
               "-m", "yaw_retuner.cli", *args]
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=600, env=env)
    assert proc.returncode == 0, proc.stderr[-3000:]
    return load_checkpoint(out)["log"]


def test_two_gloo_processes_match_the_single_process_loss_trajectory(tmp_path):
    data = tmp_path / "e1.npz"
    save_npz(data, generate_e1(640, 4), {"spec": E1Spec().to_dict(), "seed": 4})
    one = _train(data, tmp_path / "one.pt", 1)
    two = _train(data, tmp_path / "two.pt", 2)
    assert len(one) == len(two) == 3
    for key in ("train_loss", "val_kp_pct", "val_ti_pct"):
        np.testing.assert_allclose([h[key] for h in two], [h[key] for h in one], rtol=RTOL, err_msg=key)
    assert one[-1]["train_loss"] < one[0]["train_loss"]                  # it learned something
