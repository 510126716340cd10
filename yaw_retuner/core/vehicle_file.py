"""A vehicle description: one small YAML file per car, read into the `VehicleParams` the physics takes.

    name: bmw_320i                        # a word: letters, digits, _ and -
    description: BMW 320i (E36)           # optional, free text
    source: CommonRoad vehicle models ... # optional, where the figures come from
    mass_kg: 1093                         # the car as driven without extra load (the family's ΔM adds to it)
    yaw_inertia_kgm2: 1791
    lf_m: 1.156                           # centre of gravity to the front axle
    lr_m: 1.422                           # centre of gravity to the rear axle
    cornering_stiffness_front_n_per_rad: 123550   # each axle (both tyres) at mu = 1
    cornering_stiffness_rear_n_per_rad: 100440
    pacejka_shape: 1.3                    # optional: the Pacejka tyres' C_s (default 1.3)
    steering_ratio: 1.0                   # optional: measured steer per road-wheel steer (1: measured at the wheel)
    speed_range_mps: [10, 35]             # optional: the speeds the car is tuned at, within the family's 10-35

Instead of an axle's cornering stiffness the file may give its Pacejka stiffness factor B [1/rad]
(`pacejka_b_front_per_rad`, `pacejka_b_rear_per_rad`): then C0 = B · C_s · F_z at the axle's static load.

Every value is checked against a plausible range for a road car, in its unit, so that a value given in other
units (tonnes, millimetres, kN/rad) is named rather than simulated. `load_vehicle` raises `VehicleFileError`
with one line per bad field. `vehicle_of(x)` takes a path, a shipped car's name (`config/vehicles/NAME.yaml`),
a `Vehicle`, or None (the paper's car).
"""
from __future__ import annotations

import math
import re
from dataclasses import dataclass, replace
from pathlib import Path

import yaml

from .car import GRAVITY, SPEED_RANGE
from .vehicle import NOMINAL, VehicleParams

__all__ = ["Vehicle", "VehicleFileError", "load_vehicle", "parse_vehicle", "vehicle_of", "shipped_vehicles",
           "write_vehicle",
           "DEFAULT_VEHICLE", "FIELDS"]

# key in the file: (VehicleParams field or None, unit, plausible range, (the side a wrong unit falls on, why))
_TONNES = ("low", "a mass in t is 1000 times too small: give kg")
_MM = ("high", "a length in mm is 1000 times too large: give m")
_KN = ("low", "a stiffness in kN/rad is 1000 times too small: give N/rad")
FIELDS = {
    "mass_kg": ("mass_kg", "kg", (300.0, 10000.0), _TONNES),
    "yaw_inertia_kgm2": ("jz_kgm2", "kg m^2", (100.0, 50000.0), None),
    "lf_m": ("lf_m", "m", (0.3, 4.0), _MM),
    "lr_m": ("lr_m", "m", (0.3, 4.0), _MM),
    "cornering_stiffness_front_n_per_rad": ("cf_n_per_rad", "N/rad", (1.0e4, 1.0e6), _KN),
    "cornering_stiffness_rear_n_per_rad": ("cr_n_per_rad", "N/rad", (1.0e4, 1.0e6), _KN),
    "pacejka_b_front_per_rad": (None, "1/rad", (1.0, 60.0), None),
    "pacejka_b_rear_per_rad": (None, "1/rad", (1.0, 60.0), None),
    "pacejka_shape": ("pacejka_shape", "", (1.0, 1.9), None),
    "steering_ratio": ("steering_ratio", "", (1.0, 30.0), None),
}
TEXT = ("name", "description", "source")
REQUIRED = ("name", "mass_kg", "yaw_inertia_kgm2", "lf_m", "lr_m")
WHEELBASE_RANGE = (1.5, 6.0)            # m
INERTIA_INDEX_RANGE = (0.3, 3.0)        # Jz / (m lf lr): near 1 for road cars (0.69-1.0 for the shipped ones)
_NAME = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_-]{0,63}$")


class VehicleFileError(ValueError):
    """A vehicle file that cannot be used: the message names the file and every bad field."""


@dataclass(frozen=True)
class Vehicle:
    """A described car: its physics (`params`), the speeds it is tuned at, and where it came from."""

    name: str
    params: VehicleParams
    speed_range: tuple[float, float] = SPEED_RANGE
    description: str = ""
    source: str = ""
    path: str = ""

    @property
    def is_default(self) -> bool:
        """Whether this is the paper's car (the shipped models' own)."""
        return self.params == replace(NOMINAL, speed_mps=self.params.speed_mps, ts_s=self.params.ts_s)

    def summary(self) -> dict:
        p = self.params
        return {"name": self.name, "mass_kg": p.mass_kg, "yaw_inertia_kgm2": p.jz_kgm2, "lf_m": p.lf_m,
                "lr_m": p.lr_m, "cornering_stiffness_front_n_per_rad": p.cf_n_per_rad,
                "cornering_stiffness_rear_n_per_rad": p.cr_n_per_rad, "pacejka_shape": p.pacejka_shape,
                "steering_ratio": p.steering_ratio, "speed_range_mps": list(self.speed_range)}


def _number(key: str, value, problems: list[str]) -> float | None:
    unit, (lo, hi), hint = FIELDS[key][1], FIELDS[key][2], FIELDS[key][3]
    u = f" {unit}" if unit else ""
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        problems.append(f"{key}: must be a number{(' in ' + unit) if unit else ''}, got {value!r}")
        return None
    v = float(value)
    if not math.isfinite(v):
        problems.append(f"{key}: must be finite, got {value!r}")
        return None
    if v <= 0 and lo > 0:
        problems.append(f"{key}: must be > 0{u}, got {v:g}")
        return None
    if not lo <= v <= hi:
        extra = f" ({hint[1]})" if hint and (v < lo) == (hint[0] == "low") else ""
        problems.append(f"{key}: {v:g}{u} lies outside the plausible [{lo:g}, {hi:g}]{u} of a road car{extra}")
        return None
    return v


def parse_vehicle(d, where: str = "vehicle") -> Vehicle:
    """A `Vehicle` from the file's mapping; VehicleFileError naming every bad field."""
    if not isinstance(d, dict):
        raise VehicleFileError(f"{where}: a vehicle file holds a mapping of fields, got {type(d).__name__}")
    problems: list[str] = []
    known = set(FIELDS) | set(TEXT) | {"speed_range_mps"}
    for key in sorted(set(map(str, d)) - known):
        problems.append(f"{key}: not a field of a vehicle file (known: {', '.join(sorted(known))})")
    for key in REQUIRED:
        if key not in d:
            problems.append(f"{key}: missing")
    for key in TEXT:
        if key in d and not isinstance(d[key], str):
            problems.append(f"{key}: must be text, got {d[key]!r}")
    if isinstance(d.get("name"), str) and not _NAME.match(d["name"]):
        problems.append(f"name: {d['name']!r} must be a word of letters, digits, _ and - (at most 64)")
    values = {k: _number(k, d[k], problems) for k in FIELDS if k in d}
    for axle in ("front", "rear"):
        stiff, factor = f"cornering_stiffness_{axle}_n_per_rad", f"pacejka_b_{axle}_per_rad"
        if (stiff in d) == (factor in d):
            problems.append(f"{stiff}: give the {axle} axle's cornering stiffness [N/rad] or its Pacejka "
                            f"{factor} [1/rad], {'not both' if stiff in d else 'one of them'}")
    speeds = d.get("speed_range_mps", list(SPEED_RANGE))
    speed_range = None
    if not (isinstance(speeds, (list, tuple)) and len(speeds) == 2
            and all(isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v) for v in speeds)):
        problems.append(f"speed_range_mps: must be [low, high] in m/s, got {speeds!r}")
    elif not SPEED_RANGE[0] <= float(speeds[0]) < float(speeds[1]) <= SPEED_RANGE[1]:
        problems.append(f"speed_range_mps: {list(speeds)} m/s must be an interval within the family's "
                        f"[{SPEED_RANGE[0]:g}, {SPEED_RANGE[1]:g}] m/s (low < high)")
    else:
        speed_range = (float(speeds[0]), float(speeds[1]))
    lf, lr, m, jz = (values.get(k) for k in ("lf_m", "lr_m", "mass_kg", "yaw_inertia_kgm2"))
    if lf is not None and lr is not None and not WHEELBASE_RANGE[0] <= lf + lr <= WHEELBASE_RANGE[1]:
        problems.append(f"lf_m + lr_m: the wheelbase {lf + lr:g} m lies outside the plausible "
                        f"[{WHEELBASE_RANGE[0]:g}, {WHEELBASE_RANGE[1]:g}] m")
    if None not in (lf, lr, m, jz):
        index = jz / (m * lf * lr)
        if not INERTIA_INDEX_RANGE[0] <= index <= INERTIA_INDEX_RANGE[1]:
            problems.append(f"yaw_inertia_kgm2: {jz:g} kg m^2 gives a dynamic index Jz / (m lf lr) of {index:.3g}, "
                            f"outside the plausible [{INERTIA_INDEX_RANGE[0]:g}, {INERTIA_INDEX_RANGE[1]:g}] "
                            "(is it in kg m^2, and the lengths in m?)")
    if problems:
        raise VehicleFileError(f"{where}: " + "; ".join(problems))
    shape = values.get("pacejka_shape", NOMINAL.pacejka_shape)
    loads = {"front": m * GRAVITY * lr / (lf + lr), "rear": m * GRAVITY * lf / (lf + lr)}
    stiffness = {}
    for axle in ("front", "rear"):
        given = values.get(f"cornering_stiffness_{axle}_n_per_rad")
        stiffness[axle] = given if given is not None else values[f"pacejka_b_{axle}_per_rad"] * shape * loads[axle]
        lo, hi = FIELDS[f"cornering_stiffness_{axle}_n_per_rad"][2]
        if not lo <= stiffness[axle] <= hi:
            problems.append(f"pacejka_b_{axle}_per_rad: gives a cornering stiffness of {stiffness[axle]:.4g} N/rad, "
                            f"outside the plausible [{lo:g}, {hi:g}] N/rad")
    if problems:
        raise VehicleFileError(f"{where}: " + "; ".join(problems))
    params = replace(NOMINAL, mass_kg=m, jz_kgm2=jz, lf_m=lf, lr_m=lr, cf_n_per_rad=stiffness["front"],
                     cr_n_per_rad=stiffness["rear"], pacejka_shape=shape,
                     steering_ratio=values.get("steering_ratio", 1.0))
    return Vehicle(d["name"], params, speed_range, d.get("description", ""), d.get("source", ""))


def load_vehicle(path) -> Vehicle:
    """The vehicle file at `path`; VehicleFileError if it is missing, not YAML, or any field is bad."""
    p = Path(path)
    if not p.is_file():
        raise VehicleFileError(f"{p}: no such vehicle file" + ("" if not p.exists() else " (not a regular file)"))
    try:
        if p.stat().st_size > 64 * 1024:
            raise VehicleFileError(f"{p}: {p.stat().st_size} bytes is not a vehicle file (at most 64 KiB)")
        d = yaml.safe_load(p.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, yaml.YAMLError) as e:
        raise VehicleFileError(f"{p}: not a readable YAML file ({type(e).__name__}: {str(e)[:160]})") from None
    return replace(parse_vehicle(d, str(p)), path=str(p))


def write_vehicle(vehicle: Vehicle, path) -> Path:
    """`vehicle` as a vehicle file at `path` (that `load_vehicle` reads back to the same physics)."""
    d = {"name": vehicle.name, **({"description": vehicle.description} if vehicle.description else {}),
         **({"source": vehicle.source} if vehicle.source else {}), **vehicle.summary()}
    d["speed_range_mps"] = [float(v) for v in vehicle.speed_range]
    p = Path(path)
    p.write_text(yaml.safe_dump(d, sort_keys=False), encoding="utf-8")
    return p


def shipped_vehicles() -> dict[str, Path]:
    """The shipped vehicle files by name."""
    from ..resources import shipped_folder
    folder = shipped_folder("config/vehicles")
    return {f.stem: f for f in sorted(folder.glob("*.yaml"))} if folder is not None else {}


def vehicle_of(spec) -> Vehicle:
    """A `Vehicle` from a path, a shipped car's name, a Vehicle, or None/"" (the paper's car)."""
    if isinstance(spec, Vehicle):
        return spec
    if spec is None or spec == "" or spec == DEFAULT_VEHICLE.name:
        return DEFAULT_VEHICLE
    text = str(spec)
    if _NAME.match(text) and not text.endswith((".yaml", ".yml")) and not Path(text).exists():
        shipped = shipped_vehicles()
        if text not in shipped:
            raise VehicleFileError(f"{text}: neither a vehicle file nor a shipped car (shipped: "
                                   f"{', '.join(sorted(shipped)) or 'none found'})")
        return load_vehicle(shipped[text])
    return load_vehicle(text)


DEFAULT_VEHICLE = Vehicle("paper_sports_car", NOMINAL, SPEED_RANGE,
                          "the two-seat sports car of the paper (its single-track model)",
                          "the seed paper's vehicle table")
