"""``name=value`` settings on the command line: ``--set section.field=value``, ``--algo-option
name=value`` and ``--grid name=v1,v2``.

Both take a JSON value where one parses (numbers, booleans, null, lists) and the plain
string otherwise, so ``--set policy.head=mse`` needs no quotes.
"""

from __future__ import annotations

import json
from typing import Any

from t2s import T2SError

SECTIONS = ("policy", "train", "eval")


def parse_value(raw: str) -> Any:
    """JSON where it parses (numbers, booleans, null, lists), else the plain string."""
    try:
        return json.loads(raw)
    except json.JSONDecodeError:
        return raw


def split_assignment(item: str, flag: str, example: str) -> tuple[str, str]:
    """``name=raw`` as (name, raw); ``flag`` and ``example`` go into the error."""
    name, sep, raw = item.partition("=")
    if not sep or not name:
        raise T2SError(f"{flag} {item!r}: write {example}")
    return name, raw


def parse_assignments(items: list[str] | None, flag: str, example: str) -> list[tuple[str, Any]]:
    """``name=value`` strings as (name, value) pairs."""
    return [(name, parse_value(raw)) for name, raw in (split_assignment(i, flag, example) for i in items or [])]


def parse_grid(items: list[str] | None) -> dict[str, list[Any]]:
    """``--grid name=v1,v2`` strings as {name: [v1, v2]} (e.g. ``mu=0.5,0.9``)."""
    grid = {}
    for item in items or []:
        name, raw = split_assignment(item, "--grid", "name=value1,value2 (e.g. --grid mu=0.5,0.9)")
        values = [parse_value(v.strip()) for v in raw.split(",") if v.strip()]
        if not values:
            raise T2SError(f"--grid {item!r}: give at least one value")
        grid[name] = values
    return grid


def parse_overrides(items: list[str] | None) -> dict[str, dict[str, Any]]:
    """``--set section.field=value`` strings (e.g. ``train.epochs=5``) as ``with_overrides`` arguments."""
    example = "section.field=value with section policy, train or eval (e.g. --set train.epochs=5)"
    sections: dict[str, dict[str, Any]] = {}
    for key, value in parse_assignments(items, "--set", example):
        section, dot, name = key.partition(".")
        if not dot or section not in SECTIONS or not name:
            raise T2SError(f"--set {key}=…: write {example}")
        sections.setdefault(section, {})[name] = value
    return sections


def parse_algo_options(items: list[str] | None) -> dict[str, Any]:
    """``--algo-option name=value`` strings (e.g. ``lam=1e4``, ``mu=0.9``) as algorithm options."""
    return dict(parse_assignments(items, "--algo-option", "name=value (e.g. --algo-option mu=0.9)"))


def run_config(profile: str, seed: int, overrides: list[str] | None):
    """The named profile with the run seed and the ``--set`` overrides applied."""
    from t2s.lifelong.config import profile as named_profile

    return named_profile(profile, seed).with_overrides(**parse_overrides(overrides))
