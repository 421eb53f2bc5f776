"""A contact estimator run under a guard, with a per-leg fallback to the threshold estimator.

A model that raises, returns anything but finite (3,) arrays, or keeps overrunning its time
budget must never stop the robot or cost a deadline: that leg's call is answered by the
threshold estimator in the same tick, and the leg stays on it until re-armed. The reason is
kept per leg for telemetry and reported once through `on_fallback`. Per leg, because the
estimators keep their state per leg. Budget: CPU time per `update`, `k` over `budget_ns`
among the leg's last `n` calls, or `hard_k` over `hard_ns` among its last `hard_n`, falls back;
`start_swing` is guarded for exceptions only. One call over the hard limit is not enough: on a
shared or virtual host, time stolen from the vCPU is charged to the thread that was running.

Why per leg, and the budget's numbers: docs/design/estimator-guard.md.
"""
from __future__ import annotations

import math
import time
from dataclasses import dataclass
from typing import Callable

import numpy as np

from estimator.threshold import ThresholdEstimator
from estimator.update_cost import UpdateCost
from gait.contact import ContactEstimator, Estimate

N_LEGS = 6
MAX_REASON = 160  # characters of an exception message kept for telemetry


@dataclass(frozen=True)
class GuardPolicy:
    budget_ns: int = 300_000
    k: int = 3
    n: int = 20
    hard_ns: int = 2_000_000
    hard_k: int = 3
    hard_n: int = 200

    def __post_init__(self):
        if not 0 < self.budget_ns <= self.hard_ns:
            raise ValueError(f"time budget must be positive and at most the hard limit ({self.hard_ns / 1e3:g} us), "
                             f"got {self.budget_ns / 1e3:g} us")
        if not 1 <= self.k <= self.n:
            raise ValueError(f"need 1 <= k <= n for the over-budget rule, got k={self.k}, n={self.n}")
        if not 1 <= self.hard_k <= self.hard_n:
            raise ValueError(f"need 1 <= hard_k <= hard_n for the hard-limit rule, got hard_k={self.hard_k}, "
                             f"hard_n={self.hard_n}")

    @classmethod
    def from_budget_us(cls, budget_us: float) -> "GuardPolicy":
        if not math.isfinite(budget_us) or not 10.0 <= budget_us <= 2000.0:
            raise ValueError(f"budget_us: expected 10-2000 us per leg update, got {budget_us:g}")
        return cls(budget_ns=int(budget_us * 1000))


def _describe(exc: BaseException) -> str:
    text = f"{type(exc).__name__}: {exc}"
    return text if len(text) <= MAX_REASON else text[: MAX_REASON - 3] + "..."


class GuardedEstimator:
    """A ContactEstimator that runs `inner` under the guard (module doc); O(1) per call."""

    def __init__(self, inner: ContactEstimator, policy: GuardPolicy = GuardPolicy(), *,
                 on_fallback: Callable[["GuardedEstimator", int, str], None] | None = None,
                 clock: Callable[[], int] = time.thread_time_ns):
        self.inner = inner
        self.name = getattr(inner, "name", type(inner).__name__)
        self.policy = policy
        self.fallback = ThresholdEstimator()
        self.on_fallback = on_fallback
        self._clock = clock
        self.reasons: list[str | None] = [None] * N_LEGS  # why each leg fell back (None: guarded model in use)
        self._rearm = [False] * N_LEGS
        # per leg: ring of the last n over-budget flags and their sum
        self._ring = [[False] * policy.n for _ in range(N_LEGS)]
        self._pos = [0] * N_LEGS
        self._over = [0] * N_LEGS
        # per leg: its update count, and the counts of its last hard_k updates over the hard limit
        self._calls = [0] * N_LEGS
        self._hard = [[-policy.hard_n] * policy.hard_k for _ in range(N_LEGS)]
        self._hard_pos = [0] * N_LEGS
        self.cost = UpdateCost(N_LEGS)  # CPU per update, per leg (telemetry, benchmarks)

    # --- the ContactEstimator protocol -------------------------------------------------------
    def start_swing(self, leg: int, measured: np.ndarray, goal: np.ndarray) -> None:
        if self._rearm[leg]:  # a re-arm takes effect at a swing start: the model starts clean
            self._rearm[leg] = False
            self._clear(leg)
        if self.reasons[leg] is None:
            try:
                self.inner.start_swing(leg, measured, goal)
            except Exception as exc:
                self._fail(leg, f"start_swing raised {_describe(exc)}")
        self.fallback.start_swing(leg, measured, goal)

    def update(self, leg: int, goal: np.ndarray, measured: np.ndarray, checking: bool) -> Estimate:
        if self.reasons[leg] is None:
            t0 = self._clock()
            try:
                est = self.inner.update(leg, goal, measured, checking)
                reason = self._invalid(est)
            except Exception as exc:
                reason = f"raised {_describe(exc)}"
            if reason is None:
                elapsed = self._clock() - t0
                self.cost.record(leg, elapsed)
                reason = self._timed(leg, elapsed)
                if reason is None:
                    return est
            self._fail(leg, reason)
        return self.fallback.update(leg, goal, measured, checking)

    # --- control ------------------------------------------------------------------------------
    def rearm(self, leg: int) -> bool:
        """Try the model again from the leg's next swing start; False if it had not fallen back."""
        if self.reasons[leg] is None:
            return False
        self._rearm[leg] = True
        return True

    def in_fallback(self, leg: int) -> bool:
        return self.reasons[leg] is not None

    # --- checks ---------------------------------------------------------------------------------
    @staticmethod
    def _invalid(est) -> str | None:
        expected, error = est.expected, est.error
        try:
            if len(expected) != 3 or len(error) != 3 or getattr(expected, "ndim", 1) != 1 or getattr(error, "ndim", 1) != 1:
                return "returned a malformed estimate (expected and error must be 3 numbers)"
            # A NaN or inf anywhere makes the sum non-finite; far cheaper than np.isfinite on (3,)
            total = math.fsum(expected) + math.fsum(error)
        except (TypeError, ValueError):
            return "returned a malformed estimate (expected and error must be 3 numbers)"
        if not math.isfinite(total):
            return "returned non-finite values"
        return None

    def _timed(self, leg: int, elapsed_ns: int) -> str | None:
        p = self.policy
        self._calls[leg] = call = self._calls[leg] + 1
        if elapsed_ns > p.hard_ns:
            hard, j = self._hard[leg], self._hard_pos[leg]
            hard[j] = call
            self._hard_pos[leg] = j = (j + 1) % p.hard_k
            if call - hard[j] < p.hard_n:  # hard[j]: the oldest of the last hard_k, this one included
                return (f"{p.hard_k} of its last {p.hard_n} updates took over the {p.hard_ns / 1e3:.0f} us hard limit "
                        f"of CPU (last {elapsed_ns / 1e3:.0f} us)")
        over = elapsed_ns > p.budget_ns
        ring, i = self._ring[leg], self._pos[leg]
        self._over[leg] += int(over) - int(ring[i])
        ring[i] = over
        self._pos[leg] = (i + 1) % p.n
        if self._over[leg] >= p.k:
            return (f"{self._over[leg]} of its last {p.n} updates exceeded the {p.budget_ns / 1e3:.0f} us budget "
                    f"(last {elapsed_ns / 1e3:.0f} us)")
        return None

    def _fail(self, leg: int, reason: str) -> None:
        self.reasons[leg] = reason
        self._rearm[leg] = False
        if self.on_fallback is not None:
            self.on_fallback(self, leg, reason)

    def _clear(self, leg: int) -> None:
        self.reasons[leg] = None
        self._ring[leg] = [False] * self.policy.n
        self._pos[leg] = self._over[leg] = 0
        self._hard[leg] = [-self.policy.hard_n] * self.policy.hard_k
        self._hard_pos[leg] = 0
