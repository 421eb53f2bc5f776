"""An adapted leg's own levels (`oe_decision.own_levels_job`) are measured with the drift its
decision uses: a leg noisier than trained has its drift capped at the trained one, so its h comes
from the CUSUM that drift gives, or its own free descents climb over it."""
import numpy as np
import pytest

from estimator.oe_decision import H_SAFETY, calibrate, cusum_run, default_lever, lever_scale, lever_signed, own_levels_job
from test_oe_levels_by_tick import TRANSIENT  # the re-anchor's femur transient of a free descent

LEVER = default_lever()
TH = (0.0, 0.3, -0.4)  # a descent's pose: femur and tibia both lean the contact's way


def own_descents(n=6, seed=0, late=9e-3):
    """Free descents [(residual, expected) per tick] of a leg whose femur reads `late` rad above
    its model (the contact's way) 28-32 ticks into the descent, 33-60 ticks long, over half a
    reading tick of noise: noisier than the trained leg."""
    rng = np.random.default_rng(seed)
    out = []
    for _ in range(n):
        k = int(rng.integers(33, 60))
        r = rng.uniform(-1.0, 1.0, (k, 3)) * 2.5e-3
        r[28:32, 1] -= late
        out.append([(tuple(row), TH) for row in r])
    return out


def quiet_trained():
    """Trained levels from quiet free descents, one with a re-anchor transient on the femur: a
    low drift and a high h."""
    rng = np.random.default_rng(9)
    res = [rng.uniform(-1.0, 1.0, (50, 3)) * 1e-3 for _ in range(20)]
    res[0][:10, 1] -= TRANSIENT
    return calibrate(res, [LEVER.directions(np.tile(TH, (50, 1))) for _ in res])


def run(job):
    try:
        while True:
            next(job)
    except StopIteration as done:
        return done.value


def test_own_levels_bound_the_legs_own_descents_with_the_drift_the_decision_uses():
    trained = quiet_trained()
    descents = own_descents()
    drift, h, r_max, _push = run(own_levels_job(descents, trained, LEVER))
    assert drift[1] == pytest.approx(trained.drift[1])  # the leg is noisier: the trained drift caps its own
    assert h[1] < trained.cusum_h[1]  # the femur's own h is its own, below the transient's
    s = lever_scale(LEVER)
    for desc in descents:
        d = np.array([lever_signed(r, th, s, LEVER.femur, LEVER.tibia) for r, th in desc])
        cusum = cusum_run(d, np.array(drift))
        assert H_SAFETY * cusum[:, 1].max() <= h[1] + 1e-12
