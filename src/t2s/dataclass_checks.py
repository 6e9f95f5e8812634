"""Checks shared by the typed configs: choices read off their ``Literal`` types, and the
difference between a stored config and the one in hand.

One place states each rule, so a field's allowed values are its type annotation and
nothing else, and a checkpoint is compared with a model the same way everywhere.
"""

from __future__ import annotations

import functools
import typing
from collections.abc import Mapping
from dataclasses import asdict, fields
from typing import Any

from t2s import T2SError

#: ``field(metadata=INIT_ONLY)``: the field only shapes initial values, all of which a
#: state dict holds, so a checkpoint loads into a model that differs only in such fields.
INIT_ONLY = {"init_only": True}


def absent(value: Any) -> dict[str, Any]:
    """``field(metadata=absent(v))``: configs stored before the field existed behaved as ``v``,
    so an older run or checkpoint reads as what it was, not as today's default."""
    return {"absent": value}


def fill_absent(cls: type, stored: Mapping[str, Any]) -> dict[str, Any]:
    """``stored`` with every field it lacks that says how versions before it behaved (``absent``)."""
    out = dict(stored)
    for f in fields(cls):
        if f.name not in out and "absent" in f.metadata:
            out[f.name] = f.metadata["absent"]
    return out


@functools.cache
def _choices(cls: type) -> dict[str, tuple[Any, ...]]:
    hints = typing.get_type_hints(cls)
    return {f.name: typing.get_args(hints[f.name]) for f in fields(cls)
            if typing.get_origin(hints[f.name]) is typing.Literal}


def check_choices(config: Any) -> None:
    """Every ``Literal``-typed field of the dataclass ``config`` holds one of its values."""
    cls: type = type(config)
    for name, allowed in _choices(cls).items():
        value = getattr(config, name)
        if value not in allowed:
            raise T2SError(f"{type(config).__name__}.{name} must be one of {allowed}, got {value!r}")


def stored_differences(stored: Mapping[str, Any], config: Any, mine: str) -> list[str]:
    """``name: checkpoint X, <mine> Y`` for each field of ``config`` that ``stored`` (its
    ``asdict`` as a checkpoint kept it) has otherwise, init-only fields aside."""
    values, stored = asdict(config), fill_absent(type(config), stored)
    return [f"{f.name}: checkpoint {stored.get(f.name)!r}, {mine} {values[f.name]!r}" for f in fields(config)
            if not f.metadata.get("init_only") and stored.get(f.name) != values[f.name]]
