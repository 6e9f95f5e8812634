"""``name=value`` settings on the command line: ``--set section.field=value`` and ``--algo-option name=value``.

Both take a JSON value where one parses (numbers, booleans, null, lists) and the plain
string otherwise, so ``--set policy.head=mse`` needs no quotes.
"""

from __future__ import annotations

import json
from typing import Any

from t2s import T2SError

SECTIONS = ("policy", "train", "eval")


def parse_assignments(items: list[str] | None, flag: str, example: str) -> list[tuple[str, Any]]:
    """``name=value`` strings as (name, value) pairs; ``flag`` and ``example`` go into the error."""
    pairs = []
    for item in items or []:
        name, sep, raw = item.partition("=")
        if not sep or not name:
            raise T2SError(f"{flag} {item!r}: write {example}")
        try:
            value = json.loads(raw)
        except json.JSONDecodeError:
            value = raw
        pairs.append((name, value))
    return pairs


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
