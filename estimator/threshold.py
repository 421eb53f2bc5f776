"""The fixed-threshold contact estimator of Mrva & Faigl (seed eqs. 3-4).

err(k) = theta_des - theta_real; a foot-strike is declared when the error of a checked joint
exceeds a fixed threshold. The expected position of a free leg is simply the goal in force.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from gait.contact import Estimate

# rad per joint (coxa, femur, tibia), hand-tuned as Mrva & Faigl's was: just above the largest
# free-swing error seen in simulated tripod walks on flat and rough ground at the factory
# compliance (femur 0.086, tibia 0.055 rad max; 0.069 / 0.053 at p95). Most of that error is the
# servo's lag behind a moving goal, which a model-based estimator predicts and this one cannot. The coxa moves sideways and meets the ground last, so it is not checked by default.
DEFAULT_THRESHOLDS = (np.inf, 0.080, 0.060)


@dataclass
class ThresholdEstimator:
    thresholds: tuple[float, float, float] = DEFAULT_THRESHOLDS
    name: str = "threshold"

    def __post_init__(self):
        t = np.asarray(self.thresholds, dtype=float)
        if t.shape != (3,) or np.isnan(t).any() or (t <= 0).any():
            raise ValueError(f"thresholds must be 3 positive numbers, got {self.thresholds!r}")
        self._t = t

    def start_swing(self, leg: int, measured: np.ndarray, goal: np.ndarray) -> None:
        pass  # stateless

    def update(self, leg: int, goal: np.ndarray, measured: np.ndarray, checking: bool) -> Estimate:
        error = goal - measured
        contact = bool(checking and (np.abs(error) > self._t).any())
        return Estimate(goal, error, contact)
