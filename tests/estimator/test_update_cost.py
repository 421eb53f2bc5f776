"""The guard's record of what each leg's estimator updates cost."""
from __future__ import annotations

import numpy as np

from estimator.guarded import GuardedEstimator
from estimator.threshold import ThresholdEstimator
from estimator.update_cost import MAX_US, UpdateCost


def test_median_p99_and_max_per_leg():
    c = UpdateCost(legs=2)
    assert c.summary(0) is None
    for us in range(1, 101):  # 1..100 us
        c.record(0, us * 1000 + 400)
    c.record(1, 7_500_000)  # one 7.5 ms update: beyond the bins, still its max
    s = c.summary(0)
    assert s["count"] == 100 and s["p50_us"] == 50 and s["p99_us"] == 99 and s["max_us"] == 100.4
    assert c.summary(1) == {"count": 1, "p50_us": MAX_US + 1, "p99_us": MAX_US + 1, "max_us": 7500.0}


def test_the_guard_records_every_timed_update_of_each_leg():
    ticks = iter(range(0, 10**9, 20_000))  # every clock read 20 us later: each update costs 20 us
    g = GuardedEstimator(ThresholdEstimator(), clock=lambda: next(ticks))
    q = np.zeros(3)
    g.start_swing(2, q, q)
    for _ in range(5):
        g.update(2, q, q, True)
    assert g.cost.summary(2) == {"count": 5, "p50_us": 20, "p99_us": 20, "max_us": 20.0}
    assert g.cost.summary(0) is None
