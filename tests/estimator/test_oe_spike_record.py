"""A one-tick reading spike is not what the leg did, so it is not what the adaptation learns: the
swing's record handed to the adaptation (`_LegState.free_segment`) carries the spiked tick back
between its neighbours, and a leg whose readings spike adapts and sets its own levels as the same
leg read cleanly does.

Same synthetic plant as test_oe_adaptation (a free-run model with known parameters, readings with
a little noise); a spike is one reading off by whole AX-12 ticks for one tick only."""
import numpy as np
import pytest
from test_oe_adaptation import ASCENT, MODEL, TRAINED, swing
from test_oe_own_levels import PLANT, TOUCHDOWN, descent_detection
from test_oe_robust_decision import spiked

from estimator.oe import LIFT_OFF_TICKS, FreeRunEstimator
from hal.ax12 import RAD_PER_TICK


def run(est, q0, goals, meas, block_at=TOUCHDOWN):
    """One swing of leg 0, the foot held from descent tick `block_at` on; the swing's state."""
    meas = meas.copy()
    k0 = ASCENT + block_at
    meas[k0:, 1:] = meas[k0, 1:]
    descent_detection(est, q0, goals, meas)
    return est._legs[0]


@pytest.mark.parametrize("tick", [LIFT_OFF_TICKS + 10, ASCENT - 20, ASCENT + 7, ASCENT + 20])
@pytest.mark.parametrize("joint, ticks", [(0, 40), (1, -15), (2, 8), (1, 8)])
def test_the_record_the_adaptation_learns_from_leaves_the_spike_out(tick, joint, ticks):
    """Any spike beyond what the joint moves in a tick plus two ticks of reading (`spike_joint`),
    in the ascent or the free descent of a leg as trained."""
    sw = swing(TRAINED, 3)
    clean = run(FreeRunEstimator(MODEL, adapt=True), *sw).free_segment()
    got = run(FreeRunEstimator(MODEL, adapt=True), *spiked(sw, tick, joint, ticks)).free_segment()
    n = len(clean)  # the spiky leg decides on two samples: its record may run a tick longer
    assert n <= len(got) <= n + 1
    k = tick - LIFT_OFF_TICKS  # the record starts at the lift-off re-anchor
    diff = np.abs(np.array(got.meas[:n]) - np.array(clean.meas))
    assert diff[k, joint] < RAD_PER_TICK  # back within a tick of what the leg read
    diff[k, joint] = 0.0
    assert diff.max() == 0.0  # and nothing else touched


def test_a_leg_whose_readings_spike_adapts_as_the_same_leg_read_cleanly():
    """40 swings of the changed leg, one 40-tick spike in each (a random joint and tick of the
    free part): the accepted model is that of the clean readings within a small share of the
    trained-to-adapted change, and the leg's own levels are those of the clean readings."""
    rng = np.random.default_rng(5)
    clean, spiky = FreeRunEstimator(MODEL, adapt=True), FreeRunEstimator(MODEL, adapt=True)
    for s in range(40):
        sw = swing(PLANT, s)
        run(clean, *sw)
        tick = int(rng.integers(LIFT_OFF_TICKS + 5, ASCENT + TOUCHDOWN - 5))
        run(spiky, *spiked(sw, tick, int(rng.integers(3)), 40 * int(rng.choice([-1, 1]))))
    for est in (clean, spiky):
        while est.adaptation(0).busy:
            est.adaptation(0).work()
    assert 0 in spiky._spiky and 0 not in clean._spiky
    moved = np.abs(clean.params(0) - MODEL.params).max()
    assert moved > 0.0  # the clean leg did adapt
    # the spiky leg decides on two samples, so its records end a tick later now and then: 12 % of
    # the change measured (spikes fitted as readings: 70 %, and the push's h and r_max 20x wider)
    assert np.abs(spiky.params(0) - clean.params(0)).max() < 0.2 * moved
    for a, b in zip(spiky.levels(0), clean.levels(0)):
        np.testing.assert_allclose(a, b, rtol=0.05)
    np.testing.assert_allclose(spiky.push_levels(0), clean.push_levels(0), rtol=0.05)
