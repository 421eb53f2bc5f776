"""Estimator faults for `inject` (scarabd --fault-injection): drills of the guarded fallback.

Each fault wraps the estimator now in the chosen slot of the target legs so that its updates
misbehave from the next call on, until `inject clear` (same targets; `all` clears both slots)
unwraps it or the estimator is replaced. A re-arm alone retries the wrapped model, which falls
back again; after `clear`, the leg stays on the threshold until re-armed, like after any
fallback:

    estimator_raise  every update raises
    estimator_nan    every update returns NaN
    estimator_slow   every update burns `value` seconds of CPU first (default 1 ms, at most 5 ms)

target: `all` or a leg (`LF`) for the active estimators, `shadow` or `shadow.LF` for the shadow.
The reply carries the loop tick the fault was applied in: the first update after it, in that
same tick when a target leg is swinging, must already be answered by the fallback.
"""
from __future__ import annotations

import time

import numpy as np

from gait.contact import Estimate
from gait.robot import LEG_NAMES
from scarabd.estimator_slots import EstimatorSlots, parse_legs
from scarabd.fault_injection import FaultContext, clears, fault

MAX_SLOW_S = 0.005
DEFAULT_SLOW_S = 0.001


class InjectedFault(RuntimeError):
    """What estimator_raise makes a model raise."""


class FaultyEstimator:
    """Wraps a ContactEstimator; `mode` says how its updates fail."""

    def __init__(self, inner, mode: str, legs, slow_s: float = 0.0):
        self.inner, self.mode, self.slow_ns = inner, mode, int(slow_s * 1e9)
        self.legs = frozenset(legs)  # the others pass through (a guard may serve several legs)
        self.name = getattr(inner, "name", type(inner).__name__)

    @property
    def fault(self) -> str:
        return f"estimator_{self.mode}"

    def injected_fault(self, leg: int) -> str | None:
        """The fault this leg's updates suffer (the outermost, when faults are stacked)."""
        if leg in self.legs:
            return self.fault
        probe = getattr(self.inner, "injected_fault", None)
        return probe(leg) if probe is not None else None

    def start_swing(self, leg, measured, goal):
        self.inner.start_swing(leg, measured, goal)

    def update(self, leg, goal, measured, checking):
        if leg not in self.legs:
            return self.inner.update(leg, goal, measured, checking)
        if self.mode == "raise":
            raise InjectedFault("injected by estimator_raise")
        if self.mode == "slow":  # CPU, not sleep: the guard measures the model's CPU time
            end = time.thread_time_ns() + self.slow_ns
            while time.thread_time_ns() < end:
                pass
            return self.inner.update(leg, goal, measured, checking)
        est = self.inner.update(leg, goal, measured, checking)
        return Estimate(np.full(3, np.nan), np.full(3, np.nan), est.contact)


def _target(text: str) -> tuple[str, tuple[int, ...]]:
    slot, _, legs = text.partition(".")
    if slot == "shadow":
        return "shadow", parse_legs(legs or "all")
    return "active", parse_legs(text)


def _wrap(ctx: FaultContext, args: dict, mode: str, slow_s: float = 0.0) -> dict:
    slots = ctx.supervisor.ctl.estimator
    if not isinstance(slots, EstimatorSlots):
        raise ValueError(f"{args['fault']}: the controller's estimator is not slot-managed")
    slot, legs = _target(args["target"])
    table = slots.active if slot == "active" else slots.shadow
    legs = [k for k in legs if table[k] is not None]
    if not legs:
        raise ValueError(f"{args['fault']}: no {slot} estimator on {args['target']}")
    guards = {id(table[k]): table[k] for k in legs}
    for g in guards.values():
        g.inner = FaultyEstimator(g.inner, mode, legs, slow_s)
    return {"slot": slot, "legs": [LEG_NAMES[k] for k in legs], "tick": ctx.loop.tick}


def _unwrap(estimator, legs: frozenset, ended: list[tuple[str, frozenset]]):
    """`estimator` without the faults on `legs` in its chain of FaultyEstimators; each fault
    removed goes into `ended` as (fault, the legs it had there)."""
    if not isinstance(estimator, FaultyEstimator):
        return estimator
    estimator.inner = _unwrap(estimator.inner, legs, ended)
    hit = estimator.legs & legs
    if not hit:
        return estimator
    ended.append((estimator.fault, hit))
    estimator.legs -= hit
    return estimator if estimator.legs else estimator.inner


def _names(legs) -> str:
    return ",".join(LEG_NAMES[k] for k in sorted(legs))


@clears("estimator faults: a leg or legs (LF, LF,RM), shadow, shadow.LF")
def _clear_estimator_faults(ctx: FaultContext, target: str) -> list[str] | None:
    every = tuple(range(len(LEG_NAMES)))
    if target == "all":
        targets = (("active", every), ("shadow", every))
    else:
        try:
            targets = (_target(target),)
        except ValueError:  # not a leg (LF.femur is a servo: another module's target)
            return None
    slots = ctx.supervisor.ctl.estimator
    if not isinstance(slots, EstimatorSlots):
        return []
    lines = []
    for slot, legs in targets:
        table = slots.active if slot == "active" else slots.shadow
        for g in {id(table[k]): table[k] for k in legs if table[k] is not None}.values():
            ended: list[tuple[str, frozenset]] = []
            g.inner = _unwrap(g.inner, frozenset(legs), ended)
            lines += [f"{name} on {_names(hit)} ({slot})" for name, hit in ended]
    report = slots.leg_report()
    down = [leg for leg, r in report.items() if r["fallback"] is not None and not r["fallback"]["rearmed"]]
    if lines and down:
        lines.append(f"{','.join(down)} stay on threshold until `scarabctl estimator rearm`")
    return lines


@fault("estimator_raise", "make the estimator of `target` (all, LF, shadow, shadow.LF) raise on every update")
def _raise(ctx: FaultContext, args: dict) -> dict:
    return _wrap(ctx, args, "raise")


@fault("estimator_nan", "make the estimator of `target` (all, LF, shadow, shadow.LF) return NaN")
def _nan(ctx: FaultContext, args: dict) -> dict:
    return _wrap(ctx, args, "nan")


@fault("estimator_slow", "make each update of the estimator of `target` burn `value` s of CPU (default 0.001, max 0.005)")
def _slow(ctx: FaultContext, args: dict) -> dict:
    seconds = float(args["value"]) or DEFAULT_SLOW_S
    if not 0.0 < seconds <= MAX_SLOW_S:
        raise ValueError(f"estimator_slow: value is seconds of CPU per update, expected (0, {MAX_SLOW_S}], got {seconds:g}")
    return _wrap(ctx, args, "slow", seconds)
