"""Where the shipped model files are: the source checkout (editable install) or the installed share folder."""
from __future__ import annotations

import sys
from pathlib import Path

__all__ = ["DEFAULT_TUNER_MODEL", "DEFAULT_TUNER_EXPERIMENT", "TWIN_TUNER_MODEL", "shipped_model"]

# The tuner node's default: the speed-aware WaveNet of the real-car family (docs/learning.md, "The real car").
DEFAULT_TUNER_MODEL = "e3_wavenet.pt"
DEFAULT_TUNER_EXPERIMENT = "e3"
# The closed-loop WaveNet of the paper's twin (docs/design.md §6): the demo's `--scenario paper`.
TWIN_TUNER_MODEL = "e2_wavenet.pt"


def shipped_model(name: str = DEFAULT_TUNER_MODEL) -> Path:
    """Path of a shipped model; FileNotFoundError naming the places looked in."""
    places = [Path(__file__).resolve().parents[1] / "models"]
    try:
        from ament_index_python.packages import PackageNotFoundError, get_package_share_directory
        try:
            places.append(Path(get_package_share_directory("yaw_retuner")) / "models")
        except (PackageNotFoundError, OSError):      # not in an ament index, or none set up
            pass
    except ImportError:
        pass
    places.append(Path(sys.prefix) / "share" / "yaw_retuner" / "models")
    for p in places:
        if (p / name).is_file():
            return p / name
    raise FileNotFoundError(f"shipped model {name} not found in {', '.join(map(str, places))}")
