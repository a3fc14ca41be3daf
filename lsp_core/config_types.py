"""Typed values for config dataclasses given as JSON (``--set KEY=VALUE``, JSON or JSON5 config files).

JSON has one number type and Python's ``bool`` is an ``int``, so ``batch_trajectories=true`` or ``hidden=64.5``
would pass a dataclass's range checks and fail (or silently mean something else) deep inside a run.
:func:`check_field_types` compares each value with its field's annotation first and raises one ValueError naming
the key, the field's type and what was given: ints are ints (not bools, not 64.0), floats are finite numbers,
bools are bools, strings strings, ``X | None`` takes None, tuples and lists take JSON arrays.
"""
from __future__ import annotations

import dataclasses
import json
import math
import types
import typing
from typing import Any


def _matches(value: Any, hint: Any) -> bool:
    origin = typing.get_origin(hint)
    if origin in (typing.Union, types.UnionType):
        return any(_matches(value, arg) for arg in typing.get_args(hint))
    if origin is typing.Literal:
        return value in typing.get_args(hint)
    if hint is type(None):
        return value is None
    if hint is bool:
        return isinstance(value, bool)
    if hint is int:
        return isinstance(value, int) and not isinstance(value, bool)
    if hint is float:
        return isinstance(value, (int, float)) and not isinstance(value, bool) and math.isfinite(value)
    if hint is str:
        return isinstance(value, str)
    if origin in (tuple, list) or hint in (tuple, list):
        args = [a for a in typing.get_args(hint) if a is not Ellipsis]
        return isinstance(value, (list, tuple)) and (len(args) != 1 or all(_matches(v, args[0]) for v in value))
    if origin is dict or hint is dict:
        return isinstance(value, dict)
    return True                                 # other annotations: the dataclass's own checks decide


def _describe(hint: Any) -> str:
    names = {bool: "true or false", int: "an integer", float: "a finite number", str: "a string",
             type(None): "null"}
    if typing.get_origin(hint) in (typing.Union, types.UnionType):
        return " or ".join(_describe(arg) for arg in typing.get_args(hint))
    if typing.get_origin(hint) in (tuple, list):
        return "a list"
    return names.get(hint, str(hint))


def check_field_types(cls: type, values: dict, where: str = "") -> None:
    """ValueError naming the first value of ``values`` whose type does not fit the field of dataclass ``cls``
    (``where``, e.g. ``"--set "``, starts the message). Unknown keys are left to the caller."""
    hints = typing.get_type_hints(cls)
    names = {f.name for f in dataclasses.fields(cls)}
    for key, value in values.items():
        if key in names and not _matches(value, hints[key]):
            given = json.dumps(value, default=str)
            raise ValueError(f"{where}{key}={given}: {cls.__name__}.{key} takes {_describe(hints[key])}, "
                             f"got {type(value).__name__}")
