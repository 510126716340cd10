"""The numerical core stays free of rclpy and torch (DESIGN.md §11): nodes and learning build on it."""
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


def test_importing_core_and_cli_loads_neither_rclpy_nor_torch():
    code = ("import sys, yaw_retuner.core, yaw_retuner.cli; "
            "print(','.join(m for m in ('rclpy', 'torch') if m in sys.modules))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True, timeout=60)
    assert out.stdout.strip() == ""
