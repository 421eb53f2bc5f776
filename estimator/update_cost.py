"""What each leg's estimator updates cost: a fixed histogram per leg, O(1) and allocation-free
to record (the guard records every timed update on the control thread), read as median, p99
and max from any thread (a reading taken while the loop records may be one update stale)."""
from __future__ import annotations

MAX_US = 2000  # 1-us bins up to the guard's hard limit; one more bin holds everything above


class UpdateCost:
    def __init__(self, legs: int = 6):
        self._bins = [[0] * (MAX_US + 2) for _ in range(legs)]
        self._count = [0] * legs
        self._max_ns = [0] * legs

    def record(self, leg: int, elapsed_ns: int) -> None:
        us = elapsed_ns // 1000
        self._bins[leg][us if us <= MAX_US else MAX_US + 1] += 1
        self._count[leg] += 1
        if elapsed_ns > self._max_ns[leg]:
            self._max_ns[leg] = elapsed_ns

    def summary(self, leg: int) -> dict | None:
        """{"count", "p50_us", "p99_us", "max_us"} (quantiles to the 1-us bin; a quantile
        above MAX_US reads as MAX_US + 1), or None before the leg's first update."""
        n = self._count[leg]
        if n == 0:
            return None
        return {"count": n, "p50_us": self._quantile(leg, 0.5), "p99_us": self._quantile(leg, 0.99),
                "max_us": round(self._max_ns[leg] / 1e3, 1)}

    def _quantile(self, leg: int, q: float) -> int:
        rank, seen = q * self._count[leg], 0
        for us, c in enumerate(self._bins[leg]):
            seen += c
            if seen >= rank:
                return us
        return MAX_US + 1
