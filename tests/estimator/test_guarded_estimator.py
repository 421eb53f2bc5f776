"""The guard around an estimator: a model that raises, returns garbage or keeps overrunning its
CPU budget is answered by the threshold estimator in the same call, for that leg only."""
from __future__ import annotations

import numpy as np
import pytest

from estimator.guarded import GuardedEstimator, GuardPolicy
from estimator.threshold import ThresholdEstimator
from gait.contact import Estimate

GOAL = np.array([0.0, -0.30, 0.40])
FREE = GOAL - np.array([0.0, 0.01, 0.01])  # lagging a little: no threshold contact
BLOCKED = GOAL - np.array([0.0, 0.20, 0.0])  # far behind: the threshold sees contact


class Model:
    """Says 'expected = goal + 1 rad' (recognisable) and can be told to misbehave per leg."""

    name = "model"

    def __init__(self):
        self.bad: dict[int, str] = {}
        self.starts: list[int] = []

    def start_swing(self, leg, measured, goal):
        if self.bad.get(leg) == "start":
            raise RuntimeError("cannot start")
        self.starts.append(leg)

    def update(self, leg, goal, measured, checking):
        mode = self.bad.get(leg)
        if mode == "raise":
            raise ZeroDivisionError("model bug")
        if mode == "nan":
            return Estimate(np.full(3, np.nan), np.zeros(3), False)
        if mode == "shape":
            return Estimate(np.zeros(2), np.zeros(2), False)
        if mode == "none":
            return None
        return Estimate(goal + 1.0, goal + 1.0 - measured, False)


class FakeClock:
    """Each update reads the clock twice; `costs` says how long each update took (ns)."""

    def __init__(self):
        self.t, self.costs, self._start = 0, [], True

    def __call__(self):
        if not self._start:
            self.t += self.costs.pop(0) if self.costs else 1_000
        self._start = not self._start
        return self.t


def guarded(policy=GuardPolicy(), clock=None):
    model, calls = Model(), []
    g = GuardedEstimator(model, policy, on_fallback=lambda guard, leg, why: calls.append((leg, why)),
                         clock=clock or FakeClock())
    return g, model, calls


def is_model(est) -> bool:
    return np.allclose(est.expected, GOAL + 1.0)


@pytest.mark.parametrize("mode, why", [("raise", "raised ZeroDivisionError: model bug"),
                                       ("nan", "non-finite"), ("shape", "malformed"), ("none", "raised AttributeError")])
def test_a_failing_leg_is_answered_by_the_threshold_in_the_same_call(mode, why):
    g, model, calls = guarded()
    assert is_model(g.update(1, GOAL, FREE, True))
    model.bad[1] = mode
    est = g.update(1, GOAL, BLOCKED, True)
    assert not is_model(est) and est.contact  # the threshold's answer, and it sees the contact
    assert np.allclose(est.expected, GOAL) and np.isfinite(est.error).all()
    assert len(calls) == 1 and calls[0][0] == 1 and why in calls[0][1] and g.reasons[1] == calls[0][1]
    assert is_model(g.update(0, GOAL, FREE, True))  # the other legs keep the model
    model.bad.clear()  # the leg stays on the fallback (announced once) until re-armed
    assert not is_model(g.update(1, GOAL, FREE, True)) and len(calls) == 1


def test_start_swing_that_raises_falls_back_that_leg():
    g, model, calls = guarded()
    model.bad[2] = "start"
    g.start_swing(2, FREE, GOAL)
    assert calls and "start_swing raised RuntimeError" in g.reasons[2]
    assert not is_model(g.update(2, GOAL, FREE, False))


def test_one_slow_call_is_tolerated_k_of_n_fall_back():
    clock = FakeClock()
    g, model, calls = guarded(GuardPolicy(budget_ns=300_000, k=3, n=10), clock)
    over, ok = 400_000, 50_000
    clock.costs = [over, ok, ok, over] + [ok] * 20
    for _ in range(24):  # two over-budget calls in any 10: still the model
        assert is_model(g.update(0, GOAL, FREE, False))
    clock.costs = [over, ok, over, ok, ok, over]
    results = [g.update(0, GOAL, FREE, False) for _ in range(6)]
    assert all(is_model(r) for r in results[:5]) and not is_model(results[5])  # the 3rd in 10 falls back
    assert "3 of its last 10 updates exceeded the 300 us budget" in g.reasons[0]
    assert [leg for leg, _ in calls] == [0]


def test_calls_beyond_the_hard_limit_fall_back_when_they_recur_not_when_the_host_stole_one():
    """A vCPU the host took away for a few ms charges that time to the thread that was running:
    a lone update over the hard limit, even one every 200 calls, keeps the model; a model that
    goes over it 3 times within 200 calls falls back at the third."""
    clock = FakeClock()
    g, _, calls = guarded(GuardPolicy(budget_ns=300_000, hard_ns=2_000_000), clock)
    ok, hard = 1_000, 2_500_000
    for _ in range(5):  # isolated: 199 ordinary calls between each two
        clock.costs = [hard] + [ok] * 199
        assert all(is_model(g.update(4, GOAL, FREE, True)) for _ in range(200))
    clock.costs = [hard] + [ok] * 150 + [hard] + [ok] * 30 + [hard]
    results = [g.update(4, GOAL, FREE, True) for _ in range(183)]
    assert all(is_model(r) for r in results[:-1]) and not is_model(results[-1])
    assert "3 of its last 200 updates took over the 2000 us hard limit of CPU (last 2500 us)" == g.reasons[4]
    assert [leg for leg, _ in calls] == [4]


def test_with_a_hard_limit_of_one_call_the_first_call_over_it_falls_back():
    clock = FakeClock()
    g, _, calls = guarded(GuardPolicy(hard_k=1), clock)
    clock.costs = [2_500_000]
    assert not is_model(g.update(4, GOAL, FREE, True))
    assert "hard limit" in g.reasons[4] and len(calls) == 1
    with pytest.raises(ValueError, match="hard_k <= hard_n"):
        GuardPolicy(hard_k=5, hard_n=4)


def test_rearm_takes_effect_at_the_next_swing_start():
    g, model, calls = guarded()
    assert g.rearm(3) is False  # not in fallback: nothing to re-arm
    model.bad[3] = "raise"
    g.update(3, GOAL, FREE, True)
    model.bad.clear()
    assert g.rearm(3) is True
    assert not is_model(g.update(3, GOAL, FREE, True))  # mid-swing: still the fallback
    g.start_swing(3, FREE, GOAL)
    assert g.reasons[3] is None and model.starts[-1] == 3
    assert is_model(g.update(3, GOAL, FREE, True))


def test_the_real_thread_clock_passes_a_fast_model():
    g = GuardedEstimator(ThresholdEstimator())  # default policy, thread CPU clock
    for _ in range(50):
        g.update(0, GOAL, FREE, True)
    assert g.reasons == [None] * 6


@pytest.mark.parametrize("kwargs, match", [({"budget_ns": 0}, "positive"), ({"budget_ns": 3_000_000}, "hard limit"),
                                           ({"k": 0}, "k <= n"), ({"k": 5, "n": 4}, "k <= n")])
def test_bad_policies_are_refused(kwargs, match):
    with pytest.raises(ValueError, match=match):
        GuardPolicy(**kwargs)
    with pytest.raises(ValueError, match="budget_us"):
        GuardPolicy.from_budget_us(float("nan"))
