"""Which estimator each leg uses: the active ones (they decide) and an optional shadow.

`EstimatorSlots` is the ContactEstimator the daemon's controller calls. Per leg it holds a
guarded active estimator (`estimator.guarded`) and optionally a guarded shadow that gets the
same calls on the same inputs; the shadow's estimates go to telemetry only and never decide.
Commands (load, promote, rearm) change the slots between ticks with a few list assignments:
the models are built and validated off the control thread beforehand. A shadow failure drops
the whole shadow; an active failure falls that leg back to the threshold estimator, and the
slots remember when (their clock, monotonic ns) and why, so that `name`, the telemetry and
`leg_report` say what actually decides each leg. Pure except `file_spec`, which reads a model
file's metadata and is called off the loop.

Each command's effect: docs/design/estimator-guard.md ("The slots").
"""
from __future__ import annotations

import time
from pathlib import Path
from typing import Callable, Sequence

import numpy as np

from estimator.guarded import GuardedEstimator, GuardPolicy
from gait.contact import ContactEstimator, Estimate
from gait.robot import LEG_NAMES

SLOTS = ("active", "shadow")

# Why a guard fell back, as one word: its reason text is for people, these are for programs.
# Matched against estimator.guarded's reason texts (tests/scarabd/test_status_estimators.py
# drives the real guard, so a reworded reason fails there, not silently here).
CAUSES = ("budget", "hard_limit", "raised", "non_finite", "malformed", "other")


def fallback_cause(reason: str) -> str:
    """The guard's reason for a fallback -> one of CAUSES."""
    if "exceeded the" in reason and "budget" in reason:
        return "budget"
    if "hard limit" in reason:
        return "hard_limit"
    if reason.startswith(("raised", "start_swing raised")):
        return "raised"
    if "non-finite" in reason:
        return "non_finite"
    if "malformed" in reason:
        return "malformed"
    return "other"


def parse_legs(text: str) -> tuple[int, ...]:
    """'all' or comma-separated leg names ('LF,RM') -> leg indices; ValueError names the bad one."""
    if text.strip().lower() == "all":
        return tuple(range(len(LEG_NAMES)))
    legs = []
    for part in text.split(","):
        name = part.strip().upper()
        if name not in LEG_NAMES:
            raise ValueError(f"unknown leg {part.strip()!r}; legs are {', '.join(LEG_NAMES)} or all")
        if LEG_NAMES.index(name) not in legs:
            legs.append(LEG_NAMES.index(name))
    return tuple(sorted(legs))


def file_spec(file: str, kind: str) -> str:
    """The estimator spec of a model file: KIND:FILE, the kind read from the file when 'auto'.
    Reads the file (off the control thread only); errors name the file."""
    from estimator import model_store
    from estimator.registry import EstimatorSpecError

    path = Path(file)
    if not path.is_absolute():
        raise EstimatorSpecError(f"{file}: give the model file as an absolute path (the daemon's working directory is not yours)")
    if kind == "auto":
        if not path.is_file():
            raise EstimatorSpecError(f"{file}: model file not found")
        try:
            kind = model_store.load_model(path).kind
        except model_store.ModelFormatError as exc:
            raise EstimatorSpecError(str(exc)) from None
    return f"{kind}:{path}"


def compact_name(names: Sequence[str | None]) -> str | None:
    """One name when every leg agrees, else 'LF,LM=a; RF=b' by groups (None legs left out)."""
    present = [(LEG_NAMES[k], n) for k, n in enumerate(names) if n is not None]
    if not present:
        return None
    distinct = list(dict.fromkeys(n for _, n in present))
    if len(distinct) == 1 and len(present) == len(names):
        return distinct[0]
    return "; ".join(",".join(leg for leg, n in present if n == d) + "=" + d for d in distinct)


class EstimatorSlots:
    """Active and shadow estimators per leg (module doc); itself a ContactEstimator."""

    def __init__(self, initial: ContactEstimator, policy: GuardPolicy = GuardPolicy(),
                 emit: Callable[..., None] | None = None, clock: Callable[[], int] = time.monotonic_ns):
        self.emit = emit or (lambda name, **fields: None)
        self._clock = clock  # when a leg fell back (read only then, never per tick)
        n = len(LEG_NAMES)
        guard = self._guard(initial, policy)
        self.active: list[GuardedEstimator] = [guard] * n
        self.shadow: list[GuardedEstimator | None] = [None] * n
        self.shadow_estimates: list[tuple | None] = [None] * n  # (expected, error, contact) as lists
        # legs whose estimator was installed mid-swing and has not seen a swing start yet
        self._fresh = [False] * n
        self._shadow_fresh = [False] * n
        self._since: list[int | None] = [None] * n  # clock() when each active leg fell back
        self._rearmed = [False] * n  # re-armed, back on its model at its next swing start
        self._static: dict | None = None  # telemetry parts that change only with the slots

    # --- the ContactEstimator protocol --------------------------------------------------------
    @property
    def name(self) -> str:
        """What decides contact now, per leg: the model, or `threshold` on a leg in fallback."""
        return self._static_parts()["name"]

    def start_swing(self, leg: int, measured: np.ndarray, goal: np.ndarray) -> None:
        self._fresh[leg] = False
        active = self.active[leg]
        was_down = active.reasons[leg] is not None
        active.start_swing(leg, measured, goal)
        if was_down and active.reasons[leg] is None:  # a re-arm took effect
            self._since[leg] = None
            self._rearmed[leg] = False
            self._changed()
        self.shadow_estimates[leg] = None
        shadow = self.shadow[leg]
        if shadow is not None:
            self._shadow_fresh[leg] = False
            shadow.start_swing(leg, measured, goal)

    def update(self, leg: int, goal: np.ndarray, measured: np.ndarray, checking: bool) -> Estimate:
        active = self.active[leg]
        if self._fresh[leg]:
            self._fresh[leg] = False
            active.start_swing(leg, measured, goal)
        est = active.update(leg, goal, measured, checking)
        shadow = self.shadow[leg]
        if shadow is not None:
            if self._shadow_fresh[leg]:
                self._shadow_fresh[leg] = False
                shadow.start_swing(leg, measured, goal)
            s = shadow.update(leg, goal, measured, checking)
            if self.shadow[leg] is shadow:  # not dropped by a failure during that call
                self.shadow_estimates[leg] = ([float(v) for v in s.expected], [float(v) for v in s.error], bool(checking and s.contact))
        return est

    # --- commands (between ticks) -------------------------------------------------------------------
    def install(self, estimator: ContactEstimator, legs: Sequence[int], slot: str = "active",
                policy: GuardPolicy = GuardPolicy()) -> dict:
        """Put a built estimator into `slot` for `legs`; legs mid-swing start it at their next update."""
        if slot not in SLOTS:
            raise ValueError(f"unknown slot {slot!r}; slots are {', '.join(SLOTS)}")
        if not legs:
            raise ValueError("no legs given")
        guard = self._guard(estimator, policy)
        target, fresh = (self.active, self._fresh) if slot == "active" else (self.shadow, self._shadow_fresh)
        for leg in legs:
            target[leg] = guard
            fresh[leg] = True
            if slot == "shadow":
                self.shadow_estimates[leg] = None
            else:
                self._since[leg], self._rearmed[leg] = None, False
        self._changed()
        names = [LEG_NAMES[k] for k in legs]
        self.emit("estimator_loaded", slot=slot, estimator=guard.name, legs=names)
        return {"slot": slot, "estimator": guard.name, "legs": names, "active": self.name,
                "shadow": self.shadow_name}

    def promote(self) -> dict:
        legs = [k for k, s in enumerate(self.shadow) if s is not None]
        if not legs:
            raise ValueError("there is no shadow estimator to promote; load one with --shadow first")
        name = self.shadow_name
        for leg in legs:
            self.active[leg] = self.shadow[leg]
            self._fresh[leg] = self._shadow_fresh[leg]
            self._since[leg], self._rearmed[leg] = None, False
        self._clear_shadow()
        names = [LEG_NAMES[k] for k in legs]
        self.emit("estimator_promoted", estimator=name, legs=names, active=self.name)
        return {"promoted": name, "legs": names, "active": self.name}

    def drop_shadow(self, reason: str = "command") -> dict:
        name = self.shadow_name
        if name is None:
            return {"dropped": None, "active": self.name}
        self._clear_shadow()
        self.emit("estimator_shadow_dropped", estimator=name, reason=reason)
        return {"dropped": name, "active": self.name}

    def rearm(self, legs: Sequence[int]) -> dict:
        """Legs in fallback retry their model from their next swing start. "injected" names
        the re-armed legs whose model still carries an injected fault: they will fall back
        again (`inject clear` ends the fault; scarabd.faults_estimator)."""
        armed = [k for k in legs if self.active[k].rearm(k)]
        for k in armed:
            self._rearmed[k] = True
        names = [LEG_NAMES[k] for k in armed]
        if names:
            self.emit("estimator_rearmed", legs=names)
        injected = {LEG_NAMES[k]: f for k in armed if (f := self._injected(self.active[k], k)) is not None}
        return {"rearmed": names, "active": self.name, "injected": injected}

    # --- introspection -------------------------------------------------------------------------------
    @property
    def shadow_name(self) -> str | None:
        return compact_name([None if s is None else s.name for s in self.shadow])

    def fallback_reasons(self) -> list[str | None]:
        return [g.reasons[k] for k, g in enumerate(self.active)]

    def leg_report(self) -> dict[str, dict]:
        """Per leg, what decides its contact and why: {"estimator": the one deciding now,
        "model": the active slot's (what a re-arm retries), "budget_us", "hard_limit_us": its
        guard's, "fallback": None or {"cause" (CAUSES), "reason", "since_ns" (this object's
        clock; None if it fell back before it came here), "rearmed" (back on the model at its
        next swing)}, "injected": the fault injected into its model, or None, "levels": where
        its model's decision levels came from (model_store.PROVENANCE_SOURCES: `simulated-air-
        swings` is our world's, not the robot's), or None (no model file, or it does not say)}.
        Read off the control thread: each field is one read, a report taken during a tick may
        mix two."""
        out = {}
        for k, g in enumerate(self.active):
            reason = g.reasons[k]
            fallback = None if reason is None else {
                "cause": fallback_cause(reason), "reason": reason, "since_ns": self._since[k],
                "rearmed": self._rearmed[k]}
            out[LEG_NAMES[k]] = {
                "estimator": g.fallback.name if reason is not None else g.name, "model": g.name,
                "budget_us": g.policy.budget_ns / 1e3, "hard_limit_us": g.policy.hard_ns / 1e3,
                "fallback": fallback, "injected": self._injected(g, k), "levels": self._levels_source(g, k)}
        return out

    def update_cost(self) -> dict:
        """Per leg, the CPU its active estimator's updates took ({count, p50_us, p99_us,
        max_us}, or None before its first update); read off the control thread."""
        return {LEG_NAMES[k]: g.cost.summary(k) for k, g in enumerate(self.active)}

    def telemetry(self) -> dict:
        """Plain data for the tick message: {"name", "active", "model", "fallback", "shadow"}:
        per leg the estimator deciding now ("active": `threshold` on a leg in fallback), the
        active slot's model, and why the leg fell back (None: it did not). The parts that only
        commands and fallbacks change are built once per change, not per tick."""
        static = self._static_parts()
        shadow = None
        if static["shadow_name"] is not None:
            legs = {}
            for k, s in enumerate(self.shadow):
                e = self.shadow_estimates[k]
                legs[LEG_NAMES[k]] = None if s is None else {
                    "name": s.name, "expected": None if e is None else e[0],
                    "error": None if e is None else e[1], "contact": None if e is None else e[2]}
            shadow = {"name": static["shadow_name"], "legs": legs}
        return {"name": static["name"], "active": static["active"], "model": static["model"],
                "fallback": static["fallback"], "shadow": shadow}

    # --- internals -----------------------------------------------------------------------------------
    def _static_parts(self) -> dict:
        static = self._static
        if static is None:
            reasons = self.fallback_reasons()
            deciding = [g.name if r is None else g.fallback.name for g, r in zip(self.active, reasons)]
            static = self._static = {
                "name": compact_name(deciding),
                "active": dict(zip(LEG_NAMES, deciding)),
                "model": {LEG_NAMES[k]: g.name for k, g in enumerate(self.active)},
                "fallback": dict(zip(LEG_NAMES, reasons)),
                "shadow_name": self.shadow_name,
            }
        return static

    @staticmethod
    def _injected(guard: GuardedEstimator, leg: int) -> str | None:
        """The fault injected into the guard's model on `leg` (an estimator that carries one
        answers `injected_fault(leg)`: scarabd.faults_estimator), else None."""
        probe = getattr(guard.inner, "injected_fault", None)
        return probe(leg) if probe is not None else None

    @staticmethod
    def _levels_source(guard: GuardedEstimator, leg: int) -> str | None:
        """Where the decision levels of the guard's model on `leg` came from: the model's
        `levels_source` (FreeRunModel), through a per-leg router; None if it has none."""
        inner = guard.inner
        legs = getattr(inner, "estimators", None)  # estimator.registry.PerLegEstimator
        if legs is not None:
            inner = legs[leg]
        source = getattr(getattr(inner, "model", None), "levels_source", None)
        return source if isinstance(source, str) else None

    def _guard(self, estimator: ContactEstimator, policy: GuardPolicy) -> GuardedEstimator:
        if isinstance(estimator, GuardedEstimator):
            estimator.on_fallback = self._failed
            return estimator
        return GuardedEstimator(estimator, policy, on_fallback=self._failed)

    def _failed(self, guard: GuardedEstimator, leg: int, reason: str) -> None:
        if self.shadow[leg] is guard:
            self.drop_shadow(reason=f"{LEG_NAMES[leg]}: {reason}")
            return
        if self.active[leg] is guard:
            self._since[leg], self._rearmed[leg] = self._clock(), False
        self._changed()
        self.emit("estimator_fallback", leg=LEG_NAMES[leg], estimator=guard.name, reason=reason,
                  cause=fallback_cause(reason), to=guard.fallback.name)

    def _clear_shadow(self) -> None:
        n = len(LEG_NAMES)
        self.shadow = [None] * n
        self.shadow_estimates = [None] * n
        self._shadow_fresh = [False] * n
        self._changed()

    def _changed(self) -> None:
        self._static = None
