"""Recursive mapping of the primitive set (SPEC section 4, paper section 5.2): genealogy (12)-(16), frames (10)-(11).

Work in progress: the parameters are fixed here so the scene schema can build them.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Literal

COUNT_RULES = ("primitives", "literal")


@dataclass(frozen=True)
class MappingParams:
    """Every constant of equations (10)-(16) and the selection windows.

    Lists indexed by level (``selection_ratio``, ``window_steps``) give level 1 first; when a list is shorter than
    ``max_level`` its last value holds for the remaining levels.
    """

    max_level: int = 4
    """Scene limit of Lmax: the deepest recursion level (the paper uses 4 or 5)."""
    selection_ratio: tuple[float, ...] = (0.3,)
    """M[L] in [0, 1] for L = 1, 2, ... (eq. 13)."""
    first_window_steps: int = 100
    """te[1] - ts[1], in steps: how long level-1 sources are selected after the first condensation."""
    level_delay_steps: int = 50
    """chi: ts[L] = ts[L-1] + chi dt for L >= 2."""
    window_steps: tuple[int, ...] = (60,)
    """te[L] - ts[L] in steps for L = 2, 3, ... (the paper's "te = ts + 60 dt"; figure 8 uses 40..60)."""
    size_scale: float = 1.5
    """R0 of eq. (16): a copy above a cell of density f is scaled by R = R0 f."""
    speed_scale: float = 2.0
    """A0 of eq. (16): a copy above a cell of density f plays the primitive A = 1 + A0 f times as fast."""
    count_rule: Literal["primitives", "literal"] = "primitives"
    """How eq. (13) counts level-(L-1) cloud particles for L >= 2: "literal" uses Nc[L-1](t) as printed, which
    multiplies counts by thousands per level; "primitives" (default) counts them in whole primitives,
    Nc[L-1](t) / Nf(last frame), which reproduces the paper's Table 1 (docs/reproduction.md)."""
    seed: int = 0
    """Seed of the random source selection (eq. 15)."""

    def __post_init__(self) -> None:
        _check(isinstance(self.max_level, int) and 1 <= self.max_level <= 16, "max_level", self.max_level,
               "an integer in [1, 16]")
        _check(len(self.selection_ratio) >= 1 and all(0.0 <= m <= 1.0 for m in self.selection_ratio),
               "selection_ratio", self.selection_ratio, "one or more ratios in [0, 1]")
        _check(len(self.window_steps) >= 1 and all(isinstance(w, int) and w >= 0 for w in self.window_steps),
               "window_steps", self.window_steps, "one or more whole numbers of steps >= 0")
        for name in ("first_window_steps", "level_delay_steps"):
            value = getattr(self, name)
            _check(isinstance(value, int) and value >= 0, name, value, "a whole number of steps >= 0")
        for name in ("size_scale", "speed_scale"):
            value = getattr(self, name)
            _check(math.isfinite(value) and value >= 0, name, value, "a finite number >= 0")
        _check(self.count_rule in COUNT_RULES, "count_rule", self.count_rule, f"one of {COUNT_RULES}")
        _check(isinstance(self.seed, int) and self.seed >= 0, "seed", self.seed, "an integer >= 0")

    def ratio(self, level: int) -> float:
        """M[level]."""
        return self.selection_ratio[min(level, len(self.selection_ratio)) - 1]

    def window(self, level: int) -> int:
        """te[level] - ts[level], in steps."""
        if level == 1:
            return self.first_window_steps
        return self.window_steps[min(level - 1, len(self.window_steps)) - 1]


def _check(ok: bool, name: str, value: object, expected: str) -> None:
    if not ok:
        raise ValueError(f"mapping parameter {name} = {value!r} is invalid: expected {expected}")
