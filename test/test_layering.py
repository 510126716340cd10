"""The numerical core stays free of rclpy and torch (docs/design.md §11): nodes and learning build on it."""
import ast
import subprocess
import sys
from pathlib import Path

PKG = Path(__file__).resolve().parents[1] / "yaw_retuner"
FORBIDDEN_IN_CORE = {"rclpy", "torch", "mcap", "rosbags", "matplotlib", "std_msgs", "rosgraph_msgs"}


def _imports(path: Path) -> set[str]:
    tree = ast.parse(path.read_text(), filename=str(path))
    names = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            names.update(a.name.split(".")[0] for a in node.names)
        elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
            names.add(node.module.split(".")[0])
    return names


def test_core_sources_import_neither_rclpy_nor_torch():
    files = sorted((PKG / "core").rglob("*.py"))
    assert len(files) >= 6
    for f in files:
        bad = _imports(f) & FORBIDDEN_IN_CORE
        assert not bad, f"{f.relative_to(PKG)} imports {bad}"


def test_identification_is_torch_and_ros_free_and_torch_stays_in_learning():
    for f in sorted((PKG / "identification").rglob("*.py")):
        assert not _imports(f) & FORBIDDEN_IN_CORE, f
    for f in sorted(PKG.rglob("*.py")):
        rel = f.relative_to(PKG)
        if rel.parts[0] in ("learning", "nodes") or rel.name in ("evaluation.py", "cli_learning.py", "cli_runtime.py"):
            continue
        assert "torch" not in _imports(f), f"{rel} imports torch"


def test_bags_stand_alone_without_rclpy_or_torch():
    # The bag layer uses the bag libraries (mcap, mcap_ros2, rosbags' parser), never rclpy or torch.
    for f in sorted((PKG / "bags").rglob("*.py")):
        assert not _imports(f) & {"rclpy", "torch"}, f"{f.relative_to(PKG)}"


def test_every_subpackage_is_a_regular_package():
    # find_packages() in setup.py skips folders without __init__.py: colcon would install without them.
    for d in (p for p in PKG.rglob("*") if p.is_dir() and p.name != "__pycache__"):
        assert (d / "__init__.py").is_file(), d


def test_importing_core_and_cli_loads_neither_rclpy_nor_torch():
    code = ("import sys, yaw_retuner.core, yaw_retuner.cli; "
            "print(','.join(m for m in ('rclpy', 'torch') if m in sys.modules))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True, timeout=60)
    assert out.stdout.strip() == ""
