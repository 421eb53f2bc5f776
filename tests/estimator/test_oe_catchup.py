"""The misfit baseline's catch-up (`oe_decision.catchup_rate`): a model outrunning its goal the
same way is catching up with a path it was put off, and the residual comes back at that speed,
so the baseline may come back as fast; a model that tracks its goal, or lags it, adds nothing,
and neither does a joint moving against its goal."""
import pytest

from estimator.oe_decision import catchup_rate

RATE = 2.56e-3  # rad a tick: half a reading tick, the baseline's rate cap


@pytest.mark.parametrize("w, du, extra", [
    (-26e-3, -20e-3, 6e-3),  # the femur band's catch-up: the model 6 mrad a tick faster down than its goal
    (26e-3, 20e-3, 6e-3),  # the same upwards
    (-20e-3, -20e-3, 0.0),  # tracking its goal: a touchdown's case, nothing added
    (-15e-3, -20e-3, 0.0),  # lagging its goal
    (5e-3, -20e-3, 0.0),  # against its goal
    (-5e-3, 0.0, 0.0),  # the goal held: no path to catch up with
])
def test_the_baseline_comes_back_as_fast_as_the_model_outruns_its_goal(w, du, extra):
    assert catchup_rate(RATE, w, du) == pytest.approx(RATE + extra)
