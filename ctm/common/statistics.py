"""Aggregation of run results: metrics flattened to columns, grouped over seeds, compared.

Pure functions over the dicts that `ctm.common.metrics.evaluate` returns, so that the campaign
runner, the paper's reproduction and the reports share one reading of "mean and spread".
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Iterable, Sequence

import numpy as np


def dotted(table: dict, prefix: str = "") -> dict[str, object]:
    """A nested table as {"a.b.c": leaf}: the inverse of `ctm.common.scenario.apply_override`."""
    flat: dict[str, object] = {}
    for key, value in table.items():
        path = f"{prefix}{key}"
        if isinstance(value, dict) and value:
            flat.update(dotted(value, f"{path}."))
        else:
            flat[path] = value
    return flat


def joint_column(metric: str, joint: int) -> str:
    """The column of a per-joint metric, joints counted from 1 as in the paper's tables."""
    return f"{metric}.j{joint + 1}"


def flatten(result: dict) -> dict[str, object]:
    """One column per scalar: per-joint lists become `metric.jN`, nested dicts `metric.key`."""
    flat: dict[str, object] = {}
    for key, value in result.items():
        if isinstance(value, list):
            flat.update({joint_column(key, j): v for j, v in enumerate(value)})
        elif isinstance(value, dict):
            flat.update({f"{key}.{k}": v for k, v in value.items()})
        elif value is not None:
            flat[key] = value
    return flat


def differing(tables: Sequence[dict], ignore: Iterable[str] = ()) -> list[str]:
    """Dotted paths whose values are not the same in every table, in first-seen order."""
    flats = [dotted(t) for t in tables]
    skip = set(ignore)
    paths = dict.fromkeys(p for flat in flats for p in flat if p not in skip)
    return [p for p in paths if len({repr(flat.get(p)) for flat in flats}) > 1]


@dataclass(frozen=True)
class Spread:
    """Mean, sample standard deviation and range of one figure over repetitions (seeds)."""

    mean: float
    std: float
    low: float
    high: float
    n: int

    def __str__(self) -> str:
        if self.n == 0:
            return "—"
        return f"{self.mean:.4f}" if self.n == 1 else f"{self.mean:.4f} ± {self.std:.4f}"


def spread(values: Iterable[float]) -> Spread:
    finite = np.array([v for v in values if v is not None and math.isfinite(v)], dtype=float)
    if finite.size == 0:
        return Spread(math.nan, math.nan, math.nan, math.nan, 0)
    std = float(np.std(finite, ddof=1)) if finite.size > 1 else 0.0
    return Spread(float(finite.mean()), std, float(finite.min()), float(finite.max()), int(finite.size))


def group(rows: Iterable[dict], keys: Sequence[str]) -> list[tuple[tuple, list[dict]]]:
    """(values of `keys`, rows) pairs in first-seen order. Values are compared by repr, so that a
    per-joint list (unhashable) is a grid value like any other."""
    groups: dict[tuple, tuple[tuple, list[dict]]] = {}
    for row in rows:
        cell = tuple(row.get(k) for k in keys)
        groups.setdefault(tuple(map(repr, cell)), (cell, []))[1].append(row)
    return list(groups.values())


def reduction(ours: float, other: float) -> float:
    """How much smaller `ours` is than `other`, in percent of `other`; negative when it is larger.

    The paper's reading: Table I's "38 %" is 1 − PM/OB."""
    if other == 0 or not (math.isfinite(ours) and math.isfinite(other)):
        return math.nan
    return 100.0 * (other - ours) / other
