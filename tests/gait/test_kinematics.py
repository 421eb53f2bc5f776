"""FK/IK in the DESIGN section 4 convention."""
import math

import numpy as np
import pytest

from gait.kinematics import UnreachableError, ik_nearest_all, robot_kinematics
from gait.robot import load_robot

KIN = robot_kinematics(load_robot())


def test_fk_matches_the_design_formula_at_known_angles():
    k = KIN[0]
    # All joints at zero: femur horizontal, tibia straight down.
    assert np.allclose(k.fk([0, 0, 0]), [0.052 + 0.066, 0, -0.132])
    # Femur up 90 deg, tibia perpendicular: tibia points outward horizontally.
    assert np.allclose(k.fk([0, math.pi / 2, 0]), [0.052 + 0.132, 0, 0.066])
    # Coxa +90 deg (counter-clockwise seen from above) turns the foot to leg-frame +y.
    assert np.allclose(k.fk([math.pi / 2, 0, 0]), [0, 0.118, -0.132])


@pytest.mark.parametrize("leg", range(6))
def test_ik_fk_round_trip_over_the_workspace(leg):
    k = KIN[leg]
    rng = np.random.default_rng(leg)
    checked = 0
    for _ in range(3000):
        q = rng.uniform(k.lower, k.upper)
        q[2] = rng.uniform(max(k.lower[2], -1.5), min(k.upper[2], 1.5))  # knee-up branch
        p = k.fk(q)
        if p[0] * math.cos(q[0]) + p[1] * math.sin(q[0]) < 0.07:
            continue  # foot folded back over the coxa: not part of the leg's workspace
        try:
            q2 = k.ik(p)
        except UnreachableError:
            continue  # the solution of a pose near a limit may wrap outside; checked below
        checked += 1
        assert np.allclose(q2, q, atol=1e-9)
        assert np.allclose(k.fk(q2), p, atol=1e-12)
    assert checked > 1500


def test_body_frame_round_trip():
    for k in KIN:
        p = np.array([0.2, -0.05, -0.1])
        assert np.allclose(k.leg_to_body(k.body_to_leg(p)), p)
        q = k.ik_body(k.leg_to_body([0.15, 0.0, -0.09]))
        assert np.allclose(k.fk_body(q), k.leg_to_body([0.15, 0.0, -0.09]))


@pytest.mark.parametrize(
    "target, why",
    [
        ((0.5, 0.0, -0.1), "too far"),
        ((0.06, 0.0, 0.0), "too close"),
        ((0.0, 0.0, -0.1), "coxa axis"),
        ((float("nan"), 0.0, -0.1), "not finite"),
        ((-0.15, 0.01, -0.09), "coxa"),  # behind the mount: coxa limit
    ],
)
def test_unreachable_targets_raise_a_clear_error(target, why):
    with pytest.raises(UnreachableError, match=why):
        KIN[0].ik(target)


def test_ik_nearest_never_returns_nan():
    k = KIN[0]
    for target in [(0.5, 0, -0.1), (0.06, 0, 0), (0.0, 0.0, -0.1), (-0.2, 0.0, -0.1)]:
        q = k.ik_nearest(target)
        assert np.isfinite(q).all()
        assert (q >= k.lower).all() and (q <= k.upper).all()


def test_ik_nearest_never_raises_for_a_finite_target_near_the_coxa_axis():
    # a target pulled within 1 mm of the coxa axis leaves the reachable annulus again; the
    # planner's IK must still answer (it used to raise "too close to reach" there)
    rng = np.random.default_rng(7)
    for k in KIN:
        for _ in range(500):
            q = k.ik_nearest(rng.normal(size=3) * 0.03)
            assert np.isfinite(q).all() and (q >= k.lower).all() and (q <= k.upper).all()


def test_all_legs_at_once_is_each_leg_on_its_own():
    rng = np.random.default_rng(3)
    stand = np.array([k.leg_to_body((0.12, 0.0, -0.08)) for k in KIN])
    for scale in (0.01, 0.05, 0.2):
        for _ in range(200):
            feet = stand + rng.normal(size=(6, 3)) * scale
            each = np.concatenate([k.ik_nearest_body(p) for k, p in zip(KIN, feet)])
            assert np.array_equal(ik_nearest_all(KIN, feet), each)
            # and each leg's body-frame IK is its leg-frame IK after the mount transform
            assert np.allclose(each[:3], KIN[0].ik_nearest(KIN[0].body_to_leg(feet[0])), atol=1e-12)
    with pytest.raises(UnreachableError, match="not finite"):
        ik_nearest_all(KIN, np.full((6, 3), np.nan))


def test_the_tick_s_float_forward_kinematics_is_fk_body_to_the_bit():
    rng = np.random.default_rng(4)
    for k in KIN:
        for _ in range(500):
            q = rng.uniform(k.lower, k.upper)
            assert k.foot_body(*q.tolist()) == tuple(k.leg_to_body(k.fk(q)).tolist())
            assert k.fk_body(q).tolist() == k.leg_to_body(k.fk(q)).tolist()


def test_ik_of_all_legs_takes_an_array_or_rows_of_floats():
    feet = np.array([k.leg_to_body((0.12, 0.0, -0.09)) for k in KIN])
    assert ik_nearest_all(KIN, feet).tolist() == ik_nearest_all(KIN, feet.tolist()).tolist()


def _reference_nearest_angles(k, x, y, z):
    """The nearest-point IK as first written (min/max clamps), for the bit-for-bit check."""
    a_c, a_f, a_t = k.a_c, k.a_f, k.a_t
    rho = math.hypot(x, y)
    tc = math.atan2(y, x) if rho > 1e-6 else 0.0
    r = rho - a_c
    d = math.hypot(r, z)
    d_min, d_max = abs(a_t - a_f) * 1.0001, (a_f + a_t) * 0.9999
    if d < 1e-9:
        r, z, d = d_min, 0.0, d_min
    kk = min(max(d, d_min), d_max) / d
    r = max(a_c + r * kk, 1e-3) - a_c
    z *= kk
    s = min(max((r * r + z * z - a_f * a_f - a_t * a_t) / (2.0 * a_f * a_t), -1.0), 1.0)
    tt = math.asin(s)
    tf = math.atan2(z, r) - math.atan2(-a_t * math.cos(tt), a_f + a_t * s)
    tf = (tf + math.pi) % (2 * math.pi) - math.pi
    lo, hi = k.lower.tolist(), k.upper.tolist()
    return tuple(min(max(v, a), b) for v, a, b in zip((tc, tf, tt), lo, hi))


def test_the_nearest_point_ik_is_its_reference_to_the_bit_inside_and_outside_the_workspace():
    rng = np.random.default_rng(9)
    for k in KIN:
        for _ in range(3000):
            p = rng.normal(0.0, 0.15, 3)
            assert k.nearest_angles(*p.tolist()) == _reference_nearest_angles(k, *p.tolist())
        assert k.nearest_angles(0.0, 0.0, 0.0) == _reference_nearest_angles(k, 0.0, 0.0, 0.0)
