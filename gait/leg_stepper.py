"""One leg's part of the adaptive gait: its state, its swing, the contact check and the hold.

The whole-robot controller (gait.controller) decides when a leg swings and to where; the leg's
stepper walks that swing one sample per tick, asks the estimator about contact while the foot
descends and, on contact or at the end of the path, holds the joints where they are (seed
section 3.3). As OpenSHC's LegStepper, one object per leg carries all of that leg's state.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from enum import Enum

import numpy as np

from gait.contact import ContactEstimator, Estimate
from gait.kinematics import LegKinematics
from gait.robot import leg_joints
from gait.trajectory import SwingPath


class LegState(str, Enum):
    STANCE = "stance"
    SWING_UP = "swing_up"  # lifting and moving forward: no contact check
    SWING_DOWN = "swing_down"  # descending: contact checked every tick
    HOLD = "hold"  # down (contact or final position), waiting for the other swinging legs
    MOVE = "move"  # standing up or sitting down
    OFF = "off"  # taken out of the gait (a failed servo): tucked up, see Controller.disable_leg()


@dataclass(frozen=True)
class SwingRecord:
    """One finished swing, for evaluation against ground truth and for telemetry."""

    leg: int
    start_tick: int  # first tick of the swing (the first new goal)
    descend_tick: int  # first tick with the contact check active
    touchdown_tick: int  # tick the nominal foothold was commanded
    end_tick: int  # tick the leg stopped
    reason: str  # "contact" (estimator), "final" (no contact found), "open_loop" (regular)


@dataclass
class Swing:
    """A swing in progress: its path, its first tick and the sample commanded last."""

    path: SwingPath
    start_tick: int
    index: int = -1  # -1 before the first sample
    descend_tick: int = -1


@dataclass
class LegStepper:
    """The per-leg state of the gait. `swing` stays set through the body phase that follows
    it (until the next frame begins); `held` is None while the swing still runs."""

    index: int
    kin: LegKinematics
    state: LegState = LegState.STANCE
    swing: Swing | None = None
    held: np.ndarray | None = None  # (3,) joints held since the swing ended
    held_reason: str = ""
    estimate: Estimate | None = None  # the estimator's answer at the last swing tick
    contact: bool = False
    planned: tuple | None = None  # (settings, adaptive, start, target, path) planned ahead
    joints: slice = field(init=False, repr=False)  # this leg's three joints in an 18-joint array

    def __post_init__(self):
        self.joints = leg_joints(self.index)

    def begin_swing(self, path: SwingPath, tick: int, estimator: ContactEstimator,
                    measured: np.ndarray, goals: np.ndarray) -> None:
        """Start `path` at the next tick (`tick` + 1) and reset the estimator for this leg."""
        self.swing = Swing(path, tick + 1)
        self.state = LegState.SWING_UP
        self.restart_estimator(estimator, measured, goals)

    def restart_estimator(self, estimator: ContactEstimator, measured: np.ndarray, goals: np.ndarray) -> None:
        j = self.joints
        estimator.start_swing(self.index, measured[j], goals[j])

    def end_swing(self) -> None:
        """Forget the swing (a new frame begins, or the gait stopped)."""
        self.swing, self.held, self.held_reason = None, None, ""

    def take_planned(self, settings, adaptive: bool, start: np.ndarray, target: np.ndarray) -> SwingPath | None:
        """The swing planned ahead if it is still the one wanted (same settings, start and
        target), else None; either way the plan ahead is used up."""
        ahead, self.planned = self.planned, None
        if ahead is None:
            return None
        a_settings, was_adaptive, a_start, a_target, path = ahead
        if (a_settings == settings and was_adaptive == adaptive and a_start.tolist() == start.tolist()
                and a_target.tolist() == target.tolist()):
            return path
        return None

    def step_swing(self, tick: int, estimator: ContactEstimator, measured: np.ndarray,
                   goals: np.ndarray, adaptive: bool) -> SwingRecord | None:
        """One swing tick: check contact (adaptive, descending), then hold or command the next
        sample into `goals`. Returns the swing's record on the tick the leg stops."""
        sw, j = self.swing, self.joints
        path = sw.path
        q = measured[j]
        checking = adaptive and sw.index >= 0 and path.checks[sw.index]
        est = estimator.update(self.index, goals[j].copy(), q, checking)
        self.estimate = est
        self.contact = checking and bool(est.contact)
        if self.contact:
            return self._hold(q.copy(), "contact", tick, goals)
        sw.index += 1
        i = sw.index
        checks = path.checks
        if i >= len(checks):
            return self._hold(goals[j].copy(), "final" if adaptive else "open_loop", tick, goals)
        if checks[i]:
            self.state = LegState.SWING_DOWN
            if sw.descend_tick < 0:
                sw.descend_tick = tick
        f, k = path.flat, 3 * i
        goals[j] = self.kin.nearest_angles_body(f[k], f[k + 1], f[k + 2])
        return None

    def _hold(self, q: np.ndarray, reason: str, tick: int, goals: np.ndarray) -> SwingRecord:
        sw = self.swing
        goals[self.joints] = q
        self.held, self.held_reason, self.state = q, reason, LegState.HOLD
        td = sw.start_tick + sw.path.touchdown_index
        return SwingRecord(self.index, sw.start_tick, sw.descend_tick, td, tick, reason)
