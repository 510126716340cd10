import numpy as np
import pytest
from numpy.testing import assert_allclose

from yaw_retuner.core.signals import PRBS_PERIOD, add_snr_noise, noise_std_for_snr, prbs_sequence, prbs_windows

from reference import lfsr9


def test_prbs_is_the_9_bit_maximum_length_sequence():
    s = prbs_sequence().astype(int)
    assert s.shape == (511,) and PRBS_PERIOD == 511
    assert s.sum() == 256                                        # 2^(n-1) ones, 2^(n-1) - 1 zeros
    ext = np.concatenate([s, s])
    assert np.all(ext[9:511 + 9] == ext[4:511 + 4] ^ ext[0:511])  # a_k = a_{k-5} xor a_{k-9}
    assert_allclose(s, lfsr9(511))                               # the textbook shift-register code
    lv = 2 * s - 1                                               # two-valued periodic autocorrelation
    acf = np.array([np.dot(lv, np.roll(lv, k)) for k in range(511)])
    assert acf[0] == 511 and np.all(acf[1:] == -1)


def test_prbs_sequence_is_read_only():
    with pytest.raises(ValueError):
        prbs_sequence()[0] = 0


def test_windows_start_at_their_offset_and_wrap():
    s = prbs_sequence()
    w = prbs_windows([0, 300, 510], 250, 0.5)
    assert w.shape == (3, 250) and set(np.unique(w)) == {-0.5, 0.5}
    for row, off in zip(w, [0, 300, 510]):
        bits = s[(off + np.arange(250)) % 511]
        assert_allclose(row, np.where(bits == 1, 0.5, -0.5))


def test_snr_noise_level():
    rng = np.random.default_rng(0)
    y = np.sin(np.linspace(0, 20, 250))[None].repeat(2000, 0) * rng.uniform(0.01, 0.1, (2000, 1))
    sigma = noise_std_for_snr(y, 30.0)
    assert_allclose(sigma, np.sqrt(np.mean(y ** 2, axis=1)) / 10 ** 1.5)
    noisy = add_snr_noise(y, 30.0, rng.standard_normal(y.shape))
    ratio = np.sqrt(np.mean((noisy - y) ** 2, axis=1)) / sigma
    assert np.mean(ratio) == pytest.approx(1.0, abs=0.01)
    with pytest.raises(ValueError):
        add_snr_noise(y, 30.0, np.zeros((3, 3)))
