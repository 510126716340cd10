"""Frozen spec dataclasses to and from JSON-able dicts: the form in data sets' and model files' metadata.

One pair of functions for every spec (E1Spec, E2Spec, E3Spec, DriverProfile, and the VehicleParams and
LoopShapingSpec inside them), so that a field added to a spec is stored and read back without anyone
remembering to list it: tuples become lists and back, nested spec dataclasses dicts and back. A key that
is no field is refused — a misspelt or foreign spec fails loudly instead of silently taking a default.
"""
from __future__ import annotations

import dataclasses
import types
import typing
from typing import Any, TypeVar

__all__ = ["spec_to_dict", "dict_to_spec"]

T = TypeVar("T")


def spec_to_dict(obj) -> dict:
    """`dataclasses.asdict` with tuples as lists (JSON has no tuples) and nested dataclasses as dicts."""
    if not dataclasses.is_dataclass(obj) or isinstance(obj, type):
        raise TypeError(f"spec_to_dict takes a dataclass instance, got {type(obj).__name__}")
    return _plain(dataclasses.asdict(obj))


def _plain(value):
    if isinstance(value, dict):
        return {k: _plain(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_plain(v) for v in value]
    return value


def dict_to_spec(cls: type[T], d: dict, where: str | None = None) -> T:
    """`cls(**d)` with lists back to tuples for tuple-typed fields and nested dataclass fields rebuilt
    (recursively); fields absent from `d` take their defaults, keys that are no field raise ValueError.

    `where` names the dict in messages (default the class; nested ones are named by their path).
    """
    where = where or cls.__name__
    if not isinstance(d, dict):
        raise ValueError(f"{where}: expected a dict, got {type(d).__name__}")
    fields = [f.name for f in dataclasses.fields(cls) if f.init]
    unknown = sorted(set(d) - set(fields))
    if unknown:
        raise ValueError(f"{where}: unknown key{'s' if len(unknown) > 1 else ''} {', '.join(unknown)} "
                         f"(known: {', '.join(fields)})")
    hints = typing.get_type_hints(cls)
    return cls(**{k: _typed(hints.get(k, Any), v, f"{where}.{k}") for k, v in d.items()})


def _typed(hint, value, where: str):
    """`value` read from JSON as the type `hint` says: a tuple, a nested dataclass, or as it is."""
    origin = typing.get_origin(hint)
    if origin in (typing.Union, types.UnionType):          # X | None: the first member the value fits
        for member in typing.get_args(hint):
            if member is type(None):
                if value is None:
                    return None
                continue
            if _fits(member, value):
                return _typed(member, value, where)
        return value
    if dataclasses.is_dataclass(hint):                     # a dict (anything else is refused there)
        return value if isinstance(value, hint) else dict_to_spec(hint, value, where)
    if (hint is tuple or origin is tuple) and isinstance(value, (list, tuple)):
        args = typing.get_args(hint)
        if len(args) == 2 and args[1] is Ellipsis:
            return tuple(_typed(args[0], v, where) for v in value)
        if args and len(args) == len(value):
            return tuple(_typed(a, v, where) for a, v in zip(args, value))
        return tuple(value)
    return value


def _fits(hint, value) -> bool:
    if dataclasses.is_dataclass(hint):
        return isinstance(value, dict)
    if hint is tuple or typing.get_origin(hint) is tuple:
        return isinstance(value, (list, tuple))
    return True
