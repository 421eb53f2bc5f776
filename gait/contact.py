"""The estimator interface the gait engine calls during a swing (DESIGN section 2).

Defined here, where it is used, so `gait` never imports an estimator implementation. Timing of
one call at tick k: `goal` is the goal that was in force during the last tick (sent at k-1),
`measured` the position just read at k. The estimator returns where a collision-free leg would
be now (`expected`) and its decision. It owns its decision rule: a fixed threshold, a model's
error statistics, a CUSUM, ...
"""
from __future__ import annotations

from typing import NamedTuple, Protocol, Sequence

import numpy as np


class Estimate(NamedTuple):
    """One leg's answer at one tick (immutable; a named tuple: each swinging leg makes one per
    tick, and a frozen dataclass costs three times as much to build). `expected` and `error` are
    3 floats each, as any sequence: a tuple of floats (the per-tick estimators: building two
    (3,) arrays costs more than their whole decision, most of all on a cold cache) or a (3,)
    array (the numpy estimators)."""

    expected: Sequence[float]  # 3 expected joint positions of a free leg, rad
    error: Sequence[float]  # 3: expected - measured, rad
    contact: bool


class ContactEstimator(Protocol):
    name: str

    def start_swing(self, leg: int, measured: np.ndarray, goal: np.ndarray) -> None:
        """A swing of `leg` begins: reset per-leg state from the measurement."""

    def update(
        self, leg: int, goal: np.ndarray, measured: np.ndarray, checking: bool
    ) -> Estimate:
        """One tick of a swing. `checking` is True while the foot descends."""
