"""Cartesian interpolation and swing shapes."""
import math

import numpy as np
import pytest

from gait.trajectory import (
    SwingPath, SwingShape, interpolate_by_density, interpolate_by_duration, interpolate_by_step, plan_swing,
    plan_swing_steps, polyline_length, sample_with_corner_ramps, swing_waypoints,
)

SQUARE = np.array([[0, 0, 0], [0.1, 0, 0], [0.1, 0.1, 0]], dtype=float)


def test_fixed_step_interpolation_keeps_the_step_and_the_ends():
    pts = interpolate_by_step(SQUARE, 0.0004)  # the seed's 0.4 mm
    steps = np.linalg.norm(np.diff(pts, axis=0), axis=1)
    assert steps.max() <= 0.0004 + 1e-12
    assert np.allclose(pts[0], SQUARE[0]) and np.allclose(pts[-1], SQUARE[-1])
    assert len(pts) == 501
    with pytest.raises(ValueError):
        interpolate_by_step(SQUARE, 0.0)


def test_duration_and_density_interpolation():
    pts = interpolate_by_duration(SQUARE, 2.0, 0.01)
    assert len(pts) == 201 and np.allclose(pts[-1], SQUARE[-1])
    dens = interpolate_by_density(SQUARE, 3.0)  # 3 points per cm, 10 cm segments
    assert len(dens) == 61


@pytest.mark.parametrize("ramp", [0.0, 0.02])
@pytest.mark.parametrize("shape", list(SwingShape))
def test_swings_are_continuous_and_end_below_the_foothold(shape, ramp):
    start, end = np.array([0.2, -0.03, -0.09]), np.array([0.2, 0.03, -0.09])
    path = plan_swing(shape, start, end, step=0.0015, height=0.04, depth=0.04, circumradius=0.05, ramp=ramp)
    pts = np.vstack([start, path.points])
    steps = np.linalg.norm(np.diff(pts, axis=0), axis=1)
    assert steps.max() <= 0.0015 + 1e-9  # continuous: no jump larger than one step
    assert np.allclose(path.points[path.touchdown_index], end, atol=0.0016)
    assert path.points[-1][2] == pytest.approx(end[2] - 0.04)  # final position below the ground
    # the search below the foothold continues the descent without a corner
    d1 = path.points[path.touchdown_index] - path.points[path.touchdown_index - 3]
    d2 = path.points[-1] - path.points[-4]
    assert d1 @ d2 / np.linalg.norm(d1) / np.linalg.norm(d2) > 0.95
    # the contact check is on only while the foot descends, through to the final position
    desc = np.flatnonzero(path.descending)
    assert desc[-1] == len(path) - 1 and np.all(np.diff(desc) == 1)
    assert np.all(np.diff(path.points[desc[0]:, 2]) <= 1e-12)
    assert path.points[:, 2].max() > -0.09 + 0.035


def test_corner_ramps_slow_the_apex_and_keep_the_descent_steady():
    start, end = np.array([0.2, -0.03, -0.09]), np.array([0.2, 0.03, -0.09])
    path = plan_swing(SwingShape.TRIANGLE, start, end, step=0.0015, height=0.04, depth=0.04,
                      circumradius=0.05, ramp=0.02)
    steps = np.linalg.norm(np.diff(np.vstack([start, path.points]), axis=0), axis=1)
    apex = int(np.argmax(path.points[:, 2]))
    assert steps[apex] < 0.5 * 0.0015 and steps[0] < 0.5 * 0.0015
    # from 2 cm past the apex to the end, the foot moves at the cruise step
    assert np.allclose(steps[path.touchdown_index - 5 : -1], 0.0015)


def _ramped_samples_by_quadrature(points, step, ramp, min_fraction=0.25, corner_angle=math.radians(20.0)):
    """The speed law of `sample_with_corner_ramps` integrated numerically on a very fine grid."""
    seg = np.linalg.norm(np.diff(points, axis=0), axis=1)
    cum = np.concatenate([[0.0], np.cumsum(seg)])
    u = np.diff(points, axis=0) / seg[:, None]
    turns = np.arccos(np.clip((u[:-1] * u[1:]).sum(axis=1), -1, 1))
    corners = np.concatenate([[0.0], cum[1:-1][turns > corner_angle]])
    v0 = step * min_fraction
    accel = (step**2 - v0**2) / (2 * ramp)
    grid = np.linspace(0.0, cum[-1], 200_001)
    dist = np.min(np.abs(grid[:, None] - corners[None, :]), axis=1)
    v = np.minimum(step, np.sqrt(v0**2 + 2 * accel * dist))
    ticks = np.concatenate([[0.0], np.cumsum(np.diff(grid) * 0.5 * (1 / v[1:] + 1 / v[:-1]))])
    n = math.ceil(ticks[-1] - 1e-9)
    s = np.interp(np.arange(1, n + 1, dtype=float), ticks, grid)
    s[-1] = cum[-1]
    return np.stack([np.interp(s, cum, points[:, k]) for k in range(3)], axis=1)


@pytest.mark.parametrize("shape", list(SwingShape))
def test_ramped_sampling_follows_its_speed_law_exactly(shape):
    # the closed-form time law against quadrature: one sample per tick, at the same places
    rng = np.random.default_rng(11)
    for _ in range(5):
        start = rng.normal(size=3) * 0.05
        end = start + np.array([0.06, 0.0, 0.0]) + rng.normal(size=3) * 0.01
        waypoints, _ = swing_waypoints(shape, start, end, height=0.04, depth=0.03, circumradius=0.05)
        step = float(rng.uniform(0.001, 0.003))
        fast = sample_with_corner_ramps(waypoints, step, 0.02)
        slow = _ramped_samples_by_quadrature(waypoints, step, 0.02)
        assert fast.shape == slow.shape
        assert np.abs(fast - slow).max() < 1e-6  # m


def test_triangle_is_the_seed_equilateral_when_the_stride_matches():
    r = 0.05
    side = r * math.sqrt(3)
    start, end = np.array([0.0, 0, 0]), np.array([side, 0, 0])
    path = plan_swing(SwingShape.TRIANGLE, start, end, step=0.0004, height=0.0, depth=0.0, circumradius=r)
    apex = path.points[np.argmax(path.points[:, 2])]
    # the sampled apex lies within one 0.4 mm step of the true one
    assert np.linalg.norm(apex - start) == pytest.approx(side, abs=4e-4)
    assert np.linalg.norm(apex - end) == pytest.approx(side, abs=4e-4)
    assert polyline_length(np.vstack([start, path.points])) == pytest.approx(2 * side, abs=4e-4)


# --- the numpy sampler the control tick's float one replaces, to the bit ---------------------------
def _np_corner_ramped(points, step, ramp, min_fraction=0.25, corner_angle=math.radians(20.0)):
    seg = np.sqrt(np.square(np.diff(points, axis=0)).sum(axis=1))
    cum = np.concatenate([[0.0], np.cumsum(seg)])
    total = float(cum[-1])
    if total <= 0.0:
        return points[-1:].copy()
    if ramp > 0:
        corners, prev = [0.0], None
        for i in range(len(points) - 1):
            d = points[i + 1] - points[i]
            n = math.sqrt(float(d @ d))
            if n <= 1e-12:
                continue
            u = d / n
            if prev is not None and math.acos(max(-1.0, min(1.0, float(sum(prev * u))))) > corner_angle:
                corners.append(float(cum[i]))
            prev = u
        v0 = step * min_fraction
        accel = (step * step - v0 * v0) / (2.0 * ramp)

        def ramp_time(d):
            dr = min(d, ramp)
            return (math.sqrt(v0 * v0 + 2.0 * accel * dr) - v0) / accel + max(d - ramp, 0.0) / step

        start, base, sign, tau0, rate, t = [], [], [], [], [], 0.0
        for j, c in enumerate(corners):
            before = c - (0.0 if j == 0 else (corners[j - 1] + c) / 2.0)
            after = (total if j + 1 == len(corners) else (c + corners[j + 1]) / 2.0) - c
            t_in = ramp_time(before)
            start += [t, t + t_in]
            base += [c, c]
            sign += [-1.0, 1.0]
            tau0 += [t_in + t, -(t + t_in)]
            rate += [-1.0, 1.0]
            t += t_in + ramp_time(after)
        n = max(1, math.ceil(t - 1e-9))
        ticks = np.arange(1, n + 1, dtype=float)
        piece = np.searchsorted(np.array(start), ticks, side="right") - 1
        tau = np.maximum(np.array(tau0)[piece] + np.array(rate)[piece] * ticks, 0.0)
        tau_r = (step - v0) / accel
        tr = np.minimum(tau, tau_r)
        dist = tr * (v0 + 0.5 * accel * tr) + np.maximum(tau - tau_r, 0.0) * step
        s = np.array(base)[piece] + np.array(sign)[piece] * dist
    else:
        n = max(1, math.ceil(total / step - 1e-9))
        s = np.arange(1, n + 1, dtype=float) * step
    s = np.minimum(s, total)
    s[-1] = total
    return np.stack([np.interp(s, cum, points[:, k]) for k in range(3)], axis=1)


def _np_plan(shape, start, end, **kw):
    ramp = kw.pop("ramp")
    step = kw.pop("step")
    waypoints, td = swing_waypoints(shape, start, end, **kw)
    points = _np_corner_ramped(waypoints, step, ramp)
    td_s = float(np.linalg.norm(np.diff(waypoints, axis=0), axis=1)[:td].sum())
    walked = np.cumsum(np.linalg.norm(np.diff(np.vstack([waypoints[:1], points]), axis=0), axis=1))
    touchdown = int(min(np.searchsorted(walked, td_s - 1e-9), len(points) - 1))
    z = points[:, 2]
    apex = int(np.flatnonzero(z >= z.max() - 1e-9)[-1])
    return points, apex, touchdown


@pytest.mark.parametrize("shape", list(SwingShape))
def test_the_float_planner_is_the_numpy_sampler_to_the_bit(shape):
    rng = np.random.default_rng(5)
    for _ in range(60):
        start = np.array([0.2, 0.0, -0.09]) + rng.normal(0, 0.02, 3)
        end = np.array([0.2, 0.0, -0.09]) + rng.normal(0, 0.02, 3)
        for ramp in (0.0, 0.02):
            kw = dict(step=0.0015, height=0.04, depth=float(rng.uniform(0.0, 0.05)), circumradius=0.05, ramp=ramp)
            path = plan_swing(shape, start, end, **kw)
            points, apex, touchdown = _np_plan(shape, start, end, **kw)
            assert path.points.tolist() == points.tolist()
            assert path.touchdown_index == touchdown
            assert path.descending.tolist() == [i > apex for i in range(len(points))]
            waypoints, _ = swing_waypoints(shape, start, end, height=0.04, depth=kw["depth"], circumradius=0.05)
            assert sample_with_corner_ramps(waypoints, 0.0015, ramp).tolist() == _np_corner_ramped(
                waypoints, 0.0015, ramp).tolist()


def test_a_plan_in_pieces_is_the_plan_and_each_piece_is_bounded():
    start, end = np.array([0.2, -0.03, -0.09]), np.array([0.2, 0.03, -0.09])
    kw = dict(step=0.0015, height=0.04, depth=0.04, circumradius=0.05, ramp=0.02)
    pieces = plan_swing_steps(SwingShape.TRIANGLE, start, end, pieces=10, **kw)
    n = 0
    while True:
        try:
            next(pieces)
            n += 1
        except StopIteration as done:
            path = done.value
            break
    whole = plan_swing(SwingShape.TRIANGLE, start, end, **kw)
    assert path.points.tolist() == whole.points.tolist() and path.touchdown_index == whole.touchdown_index
    assert n == 9  # ten pieces: nine yields between them


def test_the_tick_s_view_of_a_path_is_its_points_and_mask():
    start, end = np.array([0.2, -0.03, -0.09]), np.array([0.2, 0.03, -0.09])
    path = plan_swing(SwingShape.RECTANGLE, start, end, step=0.0015, height=0.04, depth=0.04, circumradius=0.05)
    assert list(path.flat) == path.points.ravel().tolist()
    assert list(path.checks) == path.descending.tolist()
    made = SwingPath(path.points, path.descending, path.touchdown_index)  # derived when not given
    assert list(made.flat) == list(path.flat) and made.checks == path.checks
