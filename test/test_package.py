"""The ament_python package: package.xml, `colcon build`, and resolution the way `ros2 run` does it."""
import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
VENV_BIN = Path(sys.executable).parent


def test_package_xml_is_format_3_ament_python():
    from catkin_pkg.package import parse_package
    pkg = parse_package(str(ROOT / "package.xml"))
    assert pkg.package_format == 3 and pkg.name == "yaw_retuner"
    assert pkg.get_build_type() == "ament_python"
    assert "rclpy" in {d.name for d in pkg.exec_depends}
    pkg.validate()                     # rejects odd maintainer e-mails, which makes colcon fall back silently


@pytest.fixture(scope="module")
def colcon_install(tmp_path_factory):
    colcon = shutil.which("colcon", path=str(VENV_BIN)) or shutil.which("colcon")
    if colcon is None:
        pytest.fail("colcon is not installed: run scripts/setup-venv.sh")
    ws = tmp_path_factory.mktemp("ws")
    listed = subprocess.run([colcon, "list", "--base-paths", str(ROOT)], capture_output=True, text=True,
                            check=True, timeout=120).stdout
    assert "yaw_retuner" in listed and "(ros.ament_python)" in listed, listed
    proc = subprocess.run([colcon, "--log-base", str(ws / "log"), "build", "--base-paths", str(ROOT),
                           "--build-base", str(ws / "build"), "--install-base", str(ws / "install")],
                          capture_output=True, text=True, timeout=600, cwd=ws)
    assert proc.returncode == 0, proc.stdout + proc.stderr
    return ws / "install"


def _sourced(install: Path, command: str) -> subprocess.CompletedProcess:
    # What a user does: source the install space, then run. The venv stays first on PATH.
    script = f'source "{install}/setup.bash" && {command}'
    env = dict(os.environ, PATH=f"{VENV_BIN}:{os.environ['PATH']}")
    return subprocess.run(["bash", "-c", script], capture_output=True, text=True, timeout=120, cwd="/", env=env)


def test_colcon_build_is_found_through_the_ament_index(colcon_install):
    proc = _sourced(colcon_install, "python -c 'from ament_index_python.packages import get_package_prefix as g; "
                                    "import yaw_retuner; print(g(\"yaw_retuner\")); print(yaw_retuner.__file__)'")
    assert proc.returncode == 0, proc.stderr
    prefix, module = proc.stdout.split()
    assert Path(prefix) == colcon_install / "yaw_retuner"
    assert module.startswith(str(colcon_install))          # the installed copy, not the source tree


def test_installed_executable_resolves_and_runs_like_ros2_run(colcon_install):
    # `ros2 run yaw_retuner <exe>` = get_package_prefix('yaw_retuner') / 'lib' / 'yaw_retuner' / <exe>
    proc = _sourced(colcon_install, "python -c 'from ament_index_python.packages import get_package_prefix as g; "
                                    "print(g(\"yaw_retuner\"))'")
    exe = Path(proc.stdout.strip()) / "lib" / "yaw_retuner" / "yaw-retuner"
    assert exe.is_file() and os.access(exe, os.X_OK)
    run = _sourced(colcon_install, f'"{exe}" rule --mu 0.7 --mass-delta 150 --compact')
    assert run.returncode == 0, run.stderr
    assert '"feasible": true' in run.stdout


def test_venv_entry_point():
    exe = VENV_BIN / "yaw-retuner"
    if not exe.exists():
        pytest.skip("not running from the project's .venv")
    out = subprocess.run([str(exe), "--version"], capture_output=True, text=True, timeout=60)
    assert out.returncode == 0 and out.stdout.startswith("yaw-retuner ")
