"""The offline jobs on Dask (yaw_retuner.parallel): a cluster of 2 worker processes replays a fleet of bags,
evaluates a sim-to-real table and calibrates, each equal to the serial run; a worker killed mid-task loses
nothing; a bag that cannot be read is a row with its reason; the serial path never imports Dask."""
import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from yaw_retuner.cli import main as cli
from yaw_retuner.parallel import SchedulerError, Tasks, check_scheduler, chunks

MODELS = Path(__file__).resolve().parents[1] / "models"


@pytest.mark.parametrize("text", ["local", "local:1", "local:16", "tcp://127.0.0.1:8786", "tcp://node-3.lab:40000"])
def test_schedulers_accepted(text):
    assert check_scheduler(text) == text


@pytest.mark.parametrize("text", ["", "local:0", "local:-1", "local:two", "tcp://host", "tcp://host:0",
                                  "tcp://host:70000", "http://host:8786", "127.0.0.1:8786", "ray://x:1"])
def test_schedulers_refused_with_what_is_accepted(text):
    with pytest.raises(SchedulerError, match="expected local, local:N"):
        check_scheduler(text)


def test_chunks_cover_every_window_once_in_order():
    assert chunks(7, 3) == [slice(0, 3), slice(3, 6), slice(6, 7)]
    assert chunks(0, 3) == []
    with pytest.raises(ValueError, match="chunk size"):
        chunks(5, 0)


def test_serial_tasks_run_in_order_and_never_import_dask():
    code = ("import sys; from yaw_retuner.parallel import Tasks\n"
            "with Tasks(None) as t: r = t.map(pow, [(2, k) for k in range(5)])\n"
            "print(r, any(m.split('.')[0] in ('dask', 'distributed') for m in sys.modules))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60, check=True)
    assert out.stdout.strip() == "[1, 2, 4, 8, 16] False"


@pytest.mark.parametrize("argv", [["replay", "x", "--scheduler", "local:0"],
                                  ["calibrate", "--model", "m", "--windows", "w", "--out", "o", "--scheduler", "ray"],
                                  ["evaluate", "--scheduler", "tcp://h"]])
def test_a_wrong_scheduler_is_refused_before_any_work(argv, capsys):
    with pytest.raises(SystemExit) as e:
        cli(argv)
    assert e.value.code == 2 and "expected local, local:N" in capsys.readouterr().err


@pytest.mark.slow
def test_an_unreachable_scheduler_is_a_clear_error(tmp_path, capsys):
    bag = tmp_path / "a" / "x.mcap"
    bag.parent.mkdir()
    bag.write_bytes(b"")
    (tmp_path / "b").mkdir()
    (tmp_path / "b" / "y.mcap").write_bytes(b"")
    assert cli(["replay", str(tmp_path), "--out", str(tmp_path / "out"), "--scheduler", "tcp://127.0.0.1:9"]) == 2
    assert "cannot connect" in capsys.readouterr().err


# ---- on a cluster of 2 worker processes -----------------------------------------------------------------------

@pytest.fixture(scope="module")
def cluster():
    """A LocalCluster of 2 single-thread worker processes, reached as a remote scheduler would be (tcp://)."""
    from dask.distributed import LocalCluster
    with LocalCluster(n_workers=2, threads_per_worker=1, processes=True, host="127.0.0.1",
                      dashboard_address="127.0.0.1:0") as c:
        yield c.scheduler_address


@pytest.fixture(scope="module")
def fleet(tmp_path_factory):
    """Five demo bags (the car and the paper's twin, several seeds) and one that cannot be read."""
    root = tmp_path_factory.mktemp("fleet")
    for scenario, seed in (("car", 1), ("car", 2), ("paper", 1), ("paper", 2), ("car", 3)):
        out = root / f"{scenario}_{seed}"
        assert cli(["demo", "--scenario", scenario, "--seed", str(seed), "--duration", "20", "--out", str(out)]) == 0
    broken = root / "broken"
    broken.mkdir()
    (broken / "broken_0.mcap").write_bytes(b"\x89MCAP0\r\nnot a bag")
    return root


def _fleet_json(out: Path) -> dict:
    return json.loads((out / "fleet.json").read_text())


@pytest.mark.slow
def test_fleet_replay_on_two_workers_equals_the_serial_run(fleet, cluster, tmp_path, capsys):
    serial, dask = tmp_path / "serial", tmp_path / "dask"
    assert cli(["replay", str(fleet), "--out", str(serial)]) == 1            # one bag unreadable: exit 1
    assert cli(["replay", str(fleet / "*"), "--out", str(dask), "--scheduler", cluster]) == 1
    a, b = _fleet_json(serial), _fleet_json(dask)
    assert a == b
    rows = {Path(r["bag"]).name: r for r in a["bags"]}
    assert a["summary"]["bags"] == 6 and a["summary"]["replayed"] == 5 and a["summary"]["unreadable"] == 1
    assert rows["broken"]["status"] == "unreadable" and rows["broken"]["reason"]
    for name, r in rows.items():
        if name != "broken":
            assert r["windows"] >= 3 and r["identical_to_online"] is True and r["kp_rms_error_pct"] < 3
    for f in sorted((serial / "bags").rglob("replay.json")):
        assert f.read_text() == (dask / f.relative_to(serial)).read_text()
    assert (dask / "fleet.png").stat().st_size > 10_000
    head = (dask / "fleet.csv").read_text().splitlines()[0].split(",")
    assert head[:4] == ["name", "bag", "status", "reason"] and "kp_rms_error_pct" in head
    assert "unreadable" in capsys.readouterr().err


@pytest.mark.slow
def test_sim2real_table_on_two_workers_equals_the_serial_run(cluster):
    from yaw_retuner.sim2real import GROUPS, run_sim2real
    groups = tuple(g for g in GROUPS if g.name in ("car 20 m/s", "latency 1", "Pacejka"))
    e3 = str(MODELS / "e3_wavenet.pt")
    args = (5, 4, {"WN-E3": e3}, ("GB", "GB-ext", "BB", "VRFT"), 2, groups)
    kw = {"tuners": {"tuner-E3": (e3, False)}}
    a, b = run_sim2real(*args, **kw), run_sim2real(*args, **kw, scheduler=cluster)
    for g in a["groups"]:
        for m, fa in a["groups"][g]["methods"].items():
            fb = b["groups"][g]["methods"][m]
            for k, va in fa.items():
                if "seconds" in k:
                    continue
                if m == "BB":            # MINPACK rounds with its work arrays' addresses (yaw_retuner.parallel)
                    np.testing.assert_allclose(np.asarray(fb[k], float), np.asarray(va, float), rtol=1e-6,
                                               atol=1e-6, err_msg=f"{g} {m} {k}")
                else:
                    assert np.array_equal(np.asarray(va), np.asarray(fb[k]), equal_nan=True), (g, m, k)
        assert a["groups"][g]["methods"]["tuner-E3"]["windows"] >= 1


@pytest.mark.slow
def test_calibration_on_two_workers_equals_the_serial_run(cluster, tmp_path, capsys):
    windows = tmp_path / "cal.npz"
    assert cli(["dataset", "--experiment", "e3", "--scenarios", "90", "--seed", "31", "--out", str(windows)]) == 0
    common = ["calibrate", "--model", str(MODELS / "e3_wavenet.pt"), "--windows", str(windows)]
    assert cli([*common, "--out", str(tmp_path / "serial.json")]) == 0
    assert cli([*common, "--out", str(tmp_path / "dask.json"), "--scheduler", cluster]) == 0
    assert (tmp_path / "serial.json").read_bytes() == (tmp_path / "dask.json").read_bytes()
    assert json.loads((tmp_path / "serial.json").read_text())["windows"] >= 60


def _bag_key(bag: str) -> str:
    """A bag's name with its folder's: two demos finished within one second name their bags alike."""
    return f"{Path(bag).parent.name}_{Path(bag).name}"


def _replay_dying_once(marker_dir: str, bag: str, model, hop):
    """A replay whose worker process dies (os._exit, as a kill or the OOM killer would end it) the first time
    it is given this bag."""
    from yaw_retuner.fleet import replay_task
    marker = Path(marker_dir) / _bag_key(bag)
    if not marker.exists():
        marker.write_text(str(os.getpid()))
        os._exit(1)
    return replay_task(bag, model, hop)


@pytest.mark.slow
def test_a_worker_killed_mid_task_loses_no_bag(fleet, cluster, tmp_path):
    import cloudpickle

    from yaw_retuner.fleet import find_bags, replay_task
    cloudpickle.register_pickle_by_value(sys.modules[__name__])     # the workers cannot import this test module
    bags = [str(b) for b in find_bags([str(fleet)]) if b.name != "broken"][:3]
    markers = tmp_path / "deaths"
    markers.mkdir()
    with Tasks(cluster) as tasks:
        got = tasks.map(_replay_dying_once, [(str(markers), b, None, None) for b in bags])
    assert sorted(p.name for p in markers.iterdir()) == sorted(_bag_key(b) for b in bags)   # each died once
    assert len({p.read_text() for p in markers.iterdir()}) >= 2     # in more than one worker process
    want = [replay_task(b, None, None) for b in bags]
    assert [json.dumps(g, sort_keys=True) for g in got] == [json.dumps(w, sort_keys=True) for w in want]


@pytest.mark.slow
@pytest.mark.parametrize("experiment", ["e1", "e2"])
def test_evaluate_on_two_workers_equals_the_serial_run(experiment, cluster, tmp_path):
    common = ["evaluate", "--experiment", experiment, "--scenarios", "40", "--seed", "9"]
    if experiment == "e1":
        common += ["--wavenet", str(MODELS / "e1_wavenet.pt")]
    assert cli([*common, "--out", str(tmp_path / "serial")]) == 0
    assert cli([*common, "--out", str(tmp_path / "dask"), "--scheduler", cluster]) == 0
    a, b = (json.loads((tmp_path / d / "results.json").read_text())["methods"] for d in ("serial", "dask"))
    assert list(a) == list(b) == (["GB", "BB", "VRFT", "WN"] if experiment == "e1" else ["GB", "VRFT", "WN", "CNN"])
    for m in a:
        for k, v in a[m].items():
            if "seconds" in k:
                continue
            if m == "BB" and isinstance(v, float):       # MINPACK rounds with its work arrays' addresses
                assert b[m][k] == pytest.approx(v, rel=1e-6, abs=1e-4), (m, k)
            else:
                assert b[m][k] == v, (m, k)
    for fig in ("fig5a_errors_kp.json", "fig5b_errors_ti.json", "fig6_phase_margin.json"):
        va, vb = (json.loads((tmp_path / d / fig).read_text())["values"] for d in ("serial", "dask"))
        for m in va:
            if m == "BB":             # per-window errors 1 - k/k̂ near 0: the gains' 1e-8 is an absolute 1e-8 here
                np.testing.assert_allclose(np.array(vb[m], float), np.array(va[m], float), rtol=1e-6, atol=1e-6)
            else:
                assert va[m] == vb[m], (fig, m)


BLAS_THREADS = ("from threadpoolctl import threadpool_info; "
                "print(sorted({i['num_threads'] for i in threadpool_info() if i['user_api'] == 'blas'}))")


@pytest.mark.parametrize("start, expected", [
    ("import numpy", None),                                            # OpenBLAS's own default: the cores
    ("from yaw_retuner.cli import main; main(['rule', '--mu', '0.5', '--mass-delta', '0'])", [1]),
    ("from yaw_retuner.nodes.runner import run_node\n"                  # a node that refuses its arguments
     "assert run_node(None, ['x', '--ros-args', '-p']) == 2", [1]),
])
def test_the_command_line_and_the_nodes_run_blas_on_one_thread(start, expected, tmp_path):
    # The refinement's 4x4 matrices gain nothing from a second BLAS thread and lose much on a loaded machine
    # (yaw_retuner/core/blas.py): every process the project starts limits BLAS to one thread, torch untouched.
    env = {**os.environ, "OPENBLAS_NUM_THREADS": "", "OMP_NUM_THREADS": ""}
    env = {k: v for k, v in env.items() if v}
    code = f"{start}\n{BLAS_THREADS}"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120, env=env,
                         cwd=tmp_path)
    last = out.stdout.strip().splitlines()[-1]
    if expected is None:
        assert last == f"[{os.cpu_count()}]" or os.cpu_count() == 1, out.stdout   # the test can tell them apart
    else:
        assert last == str(expected), (out.stdout, out.stderr)
