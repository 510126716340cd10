"""The learning layer: shapes, causality, normalisation, checkpoints, a training run that learns, resume."""
import math

import numpy as np
import pytest
import torch

from yaw_retuner.core import generate_e1
from yaw_retuner.core.datasets import save_npz
from yaw_retuner.core.experiments import E1Spec
from yaw_retuner.learning.checkpoint import CheckpointError, load_checkpoint, resume_path, save_checkpoint
from yaw_retuner.learning.models import CNN, CNNConfig, WaveNet, WaveNetConfig, build_model, config_from_dict
from yaw_retuner.learning.normalise import NormalisationError, Normaliser
from yaw_retuner.learning.predictor import NUMPY_CHUNK, Predictor
from yaw_retuner.learning.train import TrainConfig, TrainingError, relative_rms_pct, train

torch.set_num_threads(1)


def test_paper_wavenet_size_and_receptive_field():
    m = WaveNet(WaveNetConfig())
    n_params = sum(p.numel() for p in m.parameters())
    assert 2000 < n_params < 2200                           # "4 channels, ~2.1k parameters"
    assert m.receptive_field == 1 + 4 * 1024 >= 2 * 250     # sees the whole interleaved window
    x = torch.randn(3, 2, 250)
    assert m(x).shape == (3, 2) and m.sequence(x).shape == (3, 2, 500)


@pytest.mark.parametrize("cfg", [WaveNetConfig(), WaveNetConfig(interleave=False, channels=6, readout="mean")])
def test_wavenet_is_causal(cfg):
    torch.manual_seed(0)
    m = WaveNet(cfg).eval()
    x = torch.randn(1, 2, 250)
    x2 = x.clone()
    x2[0, :, 200:] += 1.0                                    # change the future from sample 200 on
    t_cut = 400 if cfg.interleave else 200
    with torch.no_grad():
        a, b = m.sequence(x), m.sequence(x2)
    assert torch.equal(a[..., :t_cut], b[..., :t_cut])
    assert not torch.allclose(a[..., t_cut:], b[..., t_cut:])


def test_wavenet_interleaves_u_and_y():
    # With interleave, the first sequence entry sees u1 only, the second u1 and y1.
    m = WaveNet(WaveNetConfig()).eval()
    x = torch.zeros(1, 2, 250)
    x2 = x.clone()
    x2[0, 1, 0] = 1.0                                        # y1
    with torch.no_grad():
        a, b = m.sequence(x), m.sequence(x2)
    assert torch.equal(a[..., 0], b[..., 0]) and not torch.equal(a[..., 1], b[..., 1])


def test_parallel_wavenets_are_two_single_output_nets():
    m = build_model(WaveNetConfig(separate=True))
    assert len(m.nets) == 2 and all(n.cfg.outputs == 1 for n in m.nets)
    assert m(torch.randn(2, 2, 250)).shape == (2, 2)
    assert sum(p.numel() for p in m.parameters()) == 2 * sum(p.numel() for p in WaveNet(
        WaveNetConfig(outputs=1)).parameters())


def test_cnn_layers_as_in_the_paper():
    m = CNN(CNNConfig())
    convs = [layer for layer in m.features if isinstance(layer, torch.nn.Conv2d)]
    assert [c.out_channels for c in convs] == [96, 48, 96]
    assert [tuple(c.kernel_size) for c in convs] == [(2, 2), (120, 1), (20, 1)]
    assert sum(isinstance(layer, torch.nn.BatchNorm2d) for layer in m.features) == 3
    assert m.fc.in_features == 96 * (250 - 1 - 119 - 19)
    assert m(torch.randn(4, 2, 250)).shape == (4, 2)


@pytest.mark.parametrize("train_mode", [False, True])
@pytest.mark.parametrize("readout", ["flatten", "mean"])
def test_cnn_one_dimensional_forward_is_the_paper_image_network(train_mode, readout):
    """forward() runs the 2-D convolutions as 1-D ones: the same numbers as the Conv2d stack on the image."""
    torch.manual_seed(3)
    m = CNN(CNNConfig(filters=(6, 5, 4), kernels=(2, 30, 7), dropout=0.0, readout=readout))
    for bn in (layer for layer in m.features if isinstance(layer, torch.nn.BatchNorm2d)):   # non-trivial running stats
        bn.running_mean.uniform_(-0.5, 0.5)
        bn.running_var.uniform_(0.5, 2.0)
    m.train(train_mode)
    x = torch.randn(5, 2, 250)
    image = m.features(x.transpose(1, 2).unsqueeze(1))              # (B, f3, L, 1): time x signal image
    reference = m.fc(image.flatten(1) if readout == "flatten" else image.mean(dim=(2, 3)))
    assert m.fc.in_features == (4 * (250 - 1 - 29 - 6) if readout == "flatten" else 4)
    torch.testing.assert_close(m(x), reference, rtol=1e-5, atol=1e-6)
    swapped = x.flip(1)                                             # the signals are not interchangeable
    assert not torch.allclose(m(swapped), reference, rtol=1e-4, atol=1e-5)


def test_config_round_trip_and_rejection():
    with pytest.raises(ValueError, match="CNN readout"):
        CNN(CNNConfig(readout="last"))
    assert config_from_dict({"arch": "cnn"}).readout == "flatten"      # model files from before the option
    for cfg in (WaveNetConfig(channels=7), CNNConfig(dropout=0.3), CNNConfig(readout="mean")):
        from yaw_retuner.learning.models import config_to_dict
        assert config_from_dict(config_to_dict(cfg)) == cfg
    with pytest.raises(ValueError, match="unknown architecture"):
        config_from_dict({"arch": "lstm"})
    with pytest.raises(ValueError, match="unknown wavenet config"):
        config_from_dict({"arch": "wavenet", "depth": 3})


def test_normaliser_is_amplitude_invariant_and_round_trips():
    d = generate_e1(50, seed=3)
    norm = Normaliser.fit(d["kp"], d["ti"])
    x1 = norm.inputs(d["u"], d["y"], 250)
    x2 = norm.inputs(3.7 * d["u"], 3.7 * d["y"], 250)      # a linear plant: same gains at any amplitude
    np.testing.assert_allclose(x1, x2, rtol=1e-6)
    assert abs(float(np.median(np.sqrt(np.mean(x1[:, 1] ** 2, axis=1)))) - 1.0) < 0.1
    kp, ti = norm.gains(norm.targets(d["kp"], d["ti"]))
    np.testing.assert_allclose(kp, d["kp"], rtol=1e-6)
    np.testing.assert_allclose(ti, d["ti"], rtol=1e-6)
    t = norm.targets(d["kp"], d["ti"])
    assert abs(t.mean()) < 1e-5 and abs(t.std() - 1) < 1e-4


@pytest.mark.parametrize("u,y,match", [
    (np.zeros((2, 249)), np.zeros((2, 249)), "250 samples"),
    (np.zeros((2, 250)), np.zeros((3, 250)), "must both be"),
    (np.full((1, 250), np.nan), np.zeros((1, 250)), "NaN"),
    (np.ones((1, 250)), np.full((1, 250), np.inf), "NaN or inf"),
    (np.zeros((1, 250)), np.zeros((1, 250)), "no excitation"),
])
def test_normaliser_rejects_bad_windows(u, y, match):
    with pytest.raises(NormalisationError, match=match):
        Normaliser(0, 1, 0, 1).inputs(u, y, 250)


@pytest.mark.slow
def test_overfits_one_batch():
    torch.manual_seed(0)
    d = generate_e1(64, seed=4)
    norm = Normaliser.fit(d["kp"], d["ti"])
    x = torch.from_numpy(norm.inputs(d["u"], d["y"], 250))
    t = torch.from_numpy(norm.targets(d["kp"], d["ti"]))
    for cfg, lr in ((WaveNetConfig(interleave=False, readout="mean", channels=8), 3e-3), (WaveNetConfig(), 1e-2)):
        torch.manual_seed(0)
        m = build_model(cfg)
        opt = torch.optim.Adam(m.parameters(), lr=lr)
        first = None
        for _ in range(150):
            loss = torch.nn.functional.mse_loss(m(x), t)
            first = first if first is not None else loss.item()
            opt.zero_grad()
            loss.backward()
            opt.step()
        assert loss.item() < 0.05 * first, (cfg, first, loss.item())


def test_relative_rms_is_the_papers_metric():
    assert relative_rms_pct(np.array([1.0, 1.0]), np.array([1.0, 0.5])) == pytest.approx(100 / math.sqrt(2))


@pytest.fixture(scope="module")
def tiny_data(tmp_path_factory):
    p = tmp_path_factory.mktemp("d") / "tiny.npz"
    d = generate_e1(300, seed=5)
    d.pop("y_clean")
    save_npz(p, d, {"spec": E1Spec().to_dict(), "seed": 5})
    return p


SMALL = WaveNetConfig(interleave=False, readout="mean", channels=4, layers=6)


def test_train_writes_a_loadable_model_and_resumes_identically(tiny_data, tmp_path):
    cfg = TrainConfig(epochs=2, batch=64, threads=1, fresh_windows=True)
    full = tmp_path / "full.pt"
    train(str(tiny_data), str(full), SMALL, cfg, progress=False, log=lambda s: None)
    part = tmp_path / "part.pt"
    train(str(tiny_data), str(part), SMALL, cfg, progress=False, log=lambda s: None, stop_after=1)  # "interrupted"
    assert len(torch.load(resume_path(part), weights_only=True)["log"]) == 1
    assert resume_path(part).exists()
    train(str(tiny_data), str(part), SMALL, cfg, resume=True, progress=False, log=lambda s: None)
    a = torch.load(resume_path(full), weights_only=True)
    b = torch.load(resume_path(part), weights_only=True)
    assert len(b["log"]) == 2 and b["epoch"] == 2
    for k in a["last_model"]:
        assert torch.equal(a["last_model"][k], b["last_model"][k]), k    # resumed == uninterrupted
    ck = load_checkpoint(full)
    assert set(ck) >= {"model", "config", "normalisation", "experiment", "log", "metrics", "label_bounds", "train"}
    assert ck["experiment"]["experiment"] == "e1" and ck["metrics"]["epochs"] == 2
    assert "optimizer" not in ck                                            # the shipped file stays small
    p = Predictor(full, experiment="e1", ts_s=0.02, window=250)
    d = generate_e1(20, seed=6)
    kp, ti = p.predict(d["u"], d["y"])
    assert kp.shape == (20,) and np.all(kp > 0) and np.all(ti > 0)


def test_a_continued_run_starts_from_the_weights_and_numbers_its_epochs_after_them(tiny_data, tmp_path):
    base = tmp_path / "base.pt"
    train(str(tiny_data), str(base), SMALL, TrainConfig(epochs=1, batch=64, threads=1, fresh_windows=True),
          progress=False, log=lambda s: None)
    more = tmp_path / "more.pt"
    cfg = TrainConfig(epochs=1, batch=64, threads=1, fresh_windows=True, lr=0.0, init_from=str(base))
    train(str(tiny_data), str(more), WaveNetConfig(channels=7), cfg, progress=False, log=lambda s: None)
    a, b = load_checkpoint(base), load_checkpoint(more)
    assert b["config"] == a["config"]                          # the architecture comes from the init model
    assert b["normalisation"] == a["normalisation"]
    for k in a["model"]:                                       # lr 0: the weights are the init model's
        assert torch.equal(a["model"][k], b["model"][k]), k
    assert b["metrics"]["epochs"] == 2 and b["log"][0]["epoch"] == 2 and len(b["previous_log"]) == 1
    assert b["metrics"]["train_seconds"] > a["metrics"]["train_seconds"]
    with pytest.raises(TrainingError, match="--init"):
        train(str(tiny_data), str(tmp_path / "x.pt"), SMALL,
              TrainConfig(epochs=1, init_from=str(tmp_path / "missing.pt")), progress=False, log=lambda s: None)


@pytest.mark.skipif(not torch.ops.mkldnn._is_mkldnn_bf16_supported(), reason="CPU without bfloat16 support")
def test_bf16_training_learns_is_recorded_and_kept_on_resume(tiny_data, tmp_path):
    small_cnn = CNNConfig(filters=(8, 6, 8), kernels=(2, 30, 7))
    m = tmp_path / "cnn.pt"
    cfg = TrainConfig(epochs=3, batch=32, lr=3e-3, threads=1, precision="bf16")
    train(str(tiny_data), str(m), small_cnn, cfg, progress=False, log=lambda s: None, stop_after=2)
    train(str(tiny_data), str(m), small_cnn, TrainConfig(epochs=3, threads=1), resume=True, progress=False,
          log=lambda s: None)
    ck = load_checkpoint(m)
    assert ck["train"]["precision"] == "bf16"                  # resumed without --precision: the run's own
    assert all(v.dtype == torch.float32 for v in ck["model"].values() if v.is_floating_point())
    losses = [h["train_loss"] for h in ck["log"]]
    assert losses[-1] < losses[0], losses
    plain = tmp_path / "plain.pt"
    train(str(tiny_data), str(plain), SMALL, TrainConfig(epochs=1, threads=1), progress=False, log=lambda s: None)
    assert load_checkpoint(plain)["train"]["precision"] == "fp32"


def test_unknown_precision_and_bad_low_mass_fraction_are_refused(tiny_data, tmp_path):
    with pytest.raises(TrainingError, match="precision must be one of"):
        train(str(tiny_data), str(tmp_path / "m.pt"), SMALL, TrainConfig(epochs=1, precision="fp16"),
              progress=False, log=lambda s: None)
    with pytest.raises(TrainingError, match="needs --fresh-windows"):
        train(str(tiny_data), str(tmp_path / "m.pt"), SMALL, TrainConfig(epochs=1, low_mass_fraction=0.2),
              progress=False, log=lambda s: None)
    with pytest.raises(TrainingError, match=r"in \[0, 1\]"):
        train(str(tiny_data), str(tmp_path / "m.pt"), SMALL,
              TrainConfig(epochs=1, low_mass_fraction=-0.1, fresh_windows=True), progress=False, log=lambda s: None)
    with pytest.raises(TrainingError, match="E2 option"):            # tiny_data is an E1 set
        train(str(tiny_data), str(tmp_path / "m.pt"), SMALL,
              TrainConfig(epochs=1, low_mass_fraction=0.2, fresh_windows=True), progress=False, log=lambda s: None)


def test_resume_without_checkpoint_and_mismatched_window(tiny_data, tmp_path):
    with pytest.raises(TrainingError, match="no checkpoint"):
        train(str(tiny_data), str(tmp_path / "m.pt"), SMALL, TrainConfig(epochs=1), resume=True)
    with pytest.raises(TrainingError, match="window"):
        train(str(tiny_data), str(tmp_path / "m.pt"), WaveNetConfig(window=100), TrainConfig(epochs=1))


def test_checkpoint_errors(tmp_path):
    with pytest.raises(CheckpointError, match="no such"):
        load_checkpoint(tmp_path / "missing.pt")
    bad = tmp_path / "corrupt.pt"
    bad.write_bytes(b"\x00garbage" * 10)
    with pytest.raises(CheckpointError, match="not a readable"):
        load_checkpoint(bad)
    other = tmp_path / "other.pt"
    torch.save({"weights": torch.zeros(2)}, other)
    with pytest.raises(CheckpointError, match="not a yaw_retuner model"):
        load_checkpoint(other)
    partial = tmp_path / "partial.pt"
    save_checkpoint(partial, {"model": {}})
    with pytest.raises(CheckpointError, match="lacks"):
        load_checkpoint(partial)


def test_predictor_refuses_a_mismatched_model(tiny_data, tmp_path):
    m = tmp_path / "m.pt"
    train(str(tiny_data), str(m), SMALL, TrainConfig(epochs=1, threads=1), progress=False, log=lambda s: None)
    with pytest.raises(CheckpointError, match="experiment"):
        Predictor(m, experiment="e2")
    with pytest.raises(CheckpointError, match="Ts"):
        Predictor(m, ts_s=0.01)
    with pytest.raises(CheckpointError, match="samples"):
        Predictor(m, window=500)


@pytest.mark.parametrize("cfg", [WaveNetConfig(), WaveNetConfig(interleave=False, readout="mean", channels=6),
                                 WaveNetConfig(separate=True, layers=9), CNNConfig(filters=(8, 4, 8))])
def test_optimised_predictor_equals_the_eager_model(tiny_data, tmp_path, cfg):
    m = tmp_path / "m.pt"
    train(str(tiny_data), str(m), cfg, TrainConfig(epochs=1, threads=1), progress=False, log=lambda s: None)
    fast, eager = Predictor(m), Predictor(m, optimise=False)
    if cfg.arch == "wavenet":
        assert fast._numpy is not None                          # the NumPy forward pass is in use
    else:
        assert fast._forward is not fast.model                  # the traced path is in use
    d = generate_e1(70, seed=8)
    for n in (1, 3, 2, NUMPY_CHUNK + 1, 70, 1):                 # new chunk sizes, several chunks, a cached plan
        a, b = fast.predict(d["u"][:n], d["y"][:n]), eager.predict(d["u"][:n], d["y"][:n])
        np.testing.assert_allclose(a[0], b[0], rtol=1e-5)
        np.testing.assert_allclose(a[1], b[1], rtol=1e-5)
