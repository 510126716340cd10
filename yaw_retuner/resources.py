"""Where the shipped model files are: the source checkout (editable install) or the installed share folder."""
from __future__ import annotations

import sys
from pathlib import Path

__all__ = ["shipped_model", "shipped_folder"]


def _places(folder: str) -> list[Path]:
    """Where a shipped folder may be: the checkout, the ament share folder, the venv's share folder."""
    places = [Path(__file__).resolve().parents[1] / folder]
    try:
        from ament_index_python.packages import PackageNotFoundError, get_package_share_directory
        try:
            places.append(Path(get_package_share_directory("yaw_retuner")) / folder)
        except (PackageNotFoundError, OSError):      # not in an ament index, or none set up
            pass
    except ImportError:
        pass
    places.append(Path(sys.prefix) / "share" / "yaw_retuner" / folder)
    return places


def shipped_model(name: str) -> Path:
    """Path of a shipped model (which scenario uses which: core.scenario); FileNotFoundError naming the places
    looked in."""
    places = _places("models")
    for p in places:
        if (p / name).is_file():
            return p / name
    raise FileNotFoundError(f"shipped model {name} not found in {', '.join(map(str, places))}")


def shipped_folder(folder: str) -> Path | None:
    """The first of the places that holds the shipped `folder` (e.g. "config/vehicles"), or None."""
    return next((p for p in _places(folder) if p.is_dir()), None)
