"""The one atomic write and the one output-directory check (yaw_retuner.files) and the writers that use them."""
import json
import os
import stat

import numpy as np
import pytest

from yaw_retuner.files import atomic_file, atomic_write_text, current_umask, prepare_output_dir


def _mode(path):
    return stat.S_IMODE(os.stat(path).st_mode)


def test_atomic_file_replaces_the_target_whole_with_the_permissions_less_the_umask(tmp_path):
    target = tmp_path / "a.txt"
    target.write_text("old")
    old = os.umask(0o027)
    try:
        assert current_umask() == 0o027
        with atomic_file(target) as f:
            f.write("new ")
            assert target.read_text() == "old"                  # nothing seen before the rename
            f.write("text")
        assert target.read_text() == "new text"
        assert _mode(target) == 0o640
        atomic_write_text(tmp_path / "b.bin", "x", perm=0o666)
        assert _mode(tmp_path / "b.bin") == 0o640
    finally:
        os.umask(old)
    with atomic_file(tmp_path / "c.bin", "wb", fsync=True) as f:
        f.write(b"\0\1")
    assert (tmp_path / "c.bin").read_bytes() == b"\0\1"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["a.txt", "b.bin", "c.bin"]


@pytest.mark.parametrize("error", [RuntimeError, KeyboardInterrupt])
def test_atomic_file_leaves_the_old_file_and_no_temporary_on_any_exception(tmp_path, error):
    target = tmp_path / "a.json"
    target.write_text("{}")
    with pytest.raises(error):
        with atomic_file(target) as f:
            f.write('{"half": ')
            raise error()
    assert target.read_text() == "{}"
    assert [p.name for p in tmp_path.iterdir()] == ["a.json"]
    with pytest.raises(ValueError, match="mode"):
        with atomic_file(target, "a"):
            pass


def test_the_datasets_writer_still_refuses_what_is_no_regular_file(tmp_path):
    from yaw_retuner.core.datasets import DatasetError, atomic_write_text as checked_write, load_npz, save_npz
    (tmp_path / "d").mkdir()
    with pytest.raises(DatasetError, match="is a directory"):
        checked_write(tmp_path / "d", "x")
    os.mkfifo(tmp_path / "fifo")
    with pytest.raises(DatasetError, match="FIFO"):
        save_npz(tmp_path / "fifo", {"a": np.zeros(3)}, {})
    path = save_npz(tmp_path / "x.npz", {"a": np.arange(3.0)}, {"k": 1})
    arrays, meta = load_npz(path)
    assert meta == {"k": 1} and np.array_equal(arrays["a"], np.arange(3.0))
    assert _mode(path) == 0o666 & ~current_umask()


def test_prepare_output_dir_creates_and_refuses_with_a_clear_message(tmp_path):
    out = prepare_output_dir(tmp_path / "a" / "b")
    assert out.is_dir() and not list(out.iterdir())              # the probe is gone
    assert prepare_output_dir(out) == out
    (tmp_path / "f").write_text("x")
    with pytest.raises(NotADirectoryError, match="exists and is not a directory"):
        prepare_output_dir(tmp_path / "f")
    with pytest.raises(OSError, match="is not writable"):
        prepare_output_dir(tmp_path / "f" / "below")
    if os.geteuid() != 0:                                        # root writes anywhere
        ro = tmp_path / "ro"
        ro.mkdir(mode=0o500)
        with pytest.raises(PermissionError, match=f"output directory {ro} is not writable"):
            prepare_output_dir(ro)


def test_evaluation_results_are_written_atomically_into_a_checked_directory(tmp_path, monkeypatch):
    from yaw_retuner import evaluation
    monkeypatch.setattr(evaluation, "_plots", lambda res, out: [])
    res = {"windows": 2, "spec": {}, "seed": 0, "methods": {"GB": {
        "kp_rms_pct": 1.0, "ti_rms_pct": 2.0, "paper_kp_rms_pct": None, "paper_ti_rms_pct": None,
        "seconds_median": 1e-3, "failed": 0, "phase_margin_deg_median": 80.0,
        "phase_margin_deg_min": 79.0, "phase_margin_deg_max": 81.0, "_errors_kp": np.array([0.01, np.nan]),
        "_errors_ti": np.array([0.02, 0.0]), "_pm": np.array([80.0, 79.0]), "_seconds": np.array([1e-3, 1e-3])}}}
    out = tmp_path / "e1"
    files = evaluation.write_results(res, out)
    assert sorted(files) == sorted(p.name for p in out.iterdir())     # no temporary or probe left
    assert json.loads((out / "fig5a_errors_kp.json").read_text())["values"]["GB"] == [0.01, None]
    assert json.loads((out / "results.json").read_text())["methods"]["GB"]["kp_rms_pct"] == 1.0
    (tmp_path / "file").write_text("x")
    with pytest.raises(NotADirectoryError):
        evaluation.write_results(res, tmp_path / "file")
