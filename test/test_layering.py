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
        if rel.parts[0] in ("learning", "nodes") or rel.name == "evaluation.py":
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


def test_the_run_time_path_never_imports_dask():
    # Dask serves the offline jobs (--scheduler); the nodes and the demo run without it, installed or not.
    for f in [*sorted((PKG / "nodes").rglob("*.py")), PKG / "commands" / "demo.py", PKG / "retuner" / "tuner.py"]:
        assert not _imports(f) & {"dask", "distributed"}, f"{f.relative_to(PKG)} imports Dask"
    top = ast.parse((PKG / "parallel.py").read_text())
    at_top = {(n.module or "") if isinstance(n, ast.ImportFrom) else a.name for n in top.body
              if isinstance(n, (ast.Import, ast.ImportFrom)) for a in n.names}
    assert not {m.split(".")[0] for m in at_top} & {"dask", "distributed"}     # only inside Tasks, when asked for
    code = ("import sys, yaw_retuner.nodes.tuner, yaw_retuner.nodes.plant, yaw_retuner.nodes.graph, "
            "yaw_retuner.commands.demo, yaw_retuner.commands.replay, yaw_retuner.sim2real, yaw_retuner.fleet; "
            "print(','.join(m for m in ('dask', 'distributed') if m in sys.modules))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True, timeout=120)
    assert out.stdout.strip() == ""


# The floors of the package, lowest first: a module imports only from its own floor's subpackage or from a
# lower floor (docs/design.md §11). The top-level modules (replay, the CLI, commands/, …) sit above them all.
FLOORS = {"files": 0, "resources": 0, "parallel": 0, "core": 1, "bags": 1, "identification": 2, "learning": 2,
          "retuner": 3, "nodes": 4}
TOP = 5


def _package_imports(path: Path) -> list[tuple[str, ...]]:
    """The in-package modules a source file imports (relative imports resolved), as path parts."""
    rel = path.relative_to(PKG).with_suffix("").parts
    out = []
    for node in ast.walk(ast.parse(path.read_text(), filename=str(path))):
        if isinstance(node, ast.ImportFrom) and node.level > 0:
            base = list(rel[:-1])[:len(rel) - node.level]
            out.append(tuple(base + (node.module.split(".") if node.module else [])))
        elif isinstance(node, ast.ImportFrom) and node.module and node.module.startswith("yaw_retuner."):
            out.append(tuple(node.module.split(".")[1:]))
    return [t for t in out if t]


def test_imports_inside_the_package_only_go_down_a_floor_or_stay_in_their_subpackage():
    bad = []
    for f in sorted(PKG.rglob("*.py")):
        rel = f.relative_to(PKG).with_suffix("").parts
        mine = FLOORS.get(rel[0], TOP)
        for target in _package_imports(f):
            theirs = FLOORS.get(target[0], TOP)
            if target[0] != rel[0] and theirs >= mine and not (mine == TOP and theirs == TOP):
                bad.append(f"{'/'.join(rel)} imports {'.'.join(target)}")
    assert bad == []


def test_no_module_imports_a_private_name_of_another():
    bad = []
    for f in sorted(PKG.rglob("*.py")):
        for node in ast.walk(ast.parse(f.read_text(), filename=str(f))):
            if isinstance(node, ast.ImportFrom) and (node.level > 0 or (node.module or "").startswith("yaw_retuner")):
                bad += [f"{f.relative_to(PKG)}: {a.name}" for a in node.names
                        if a.name.startswith("_") and not a.name.startswith("__")]
    assert bad == []


def test_the_floor_check_catches_an_upward_import(tmp_path, monkeypatch):
    fake = tmp_path / "yaw_retuner"
    (fake / "core").mkdir(parents=True)
    (fake / "core" / "x.py").write_text("from ..nodes import tuner\nfrom ..retuner.settings import _private\n")
    monkeypatch.setattr(sys.modules[__name__], "PKG", fake)
    assert _package_imports(fake / "core" / "x.py") == [("nodes",), ("retuner", "settings")]
    import pytest
    with pytest.raises(AssertionError):
        test_imports_inside_the_package_only_go_down_a_floor_or_stay_in_their_subpackage()
    with pytest.raises(AssertionError):
        test_no_module_imports_a_private_name_of_another()
