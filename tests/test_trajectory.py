"""Cartesian interpolation and swing shapes."""
import math

import numpy as np
import pytest

from gait.trajectory import (
    SwingShape, interpolate_by_density, interpolate_by_duration, interpolate_by_step, plan_swing,
    polyline_length,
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


@pytest.mark.parametrize("shape", list(SwingShape))
def test_swings_are_continuous_and_end_below_the_foothold(shape):
    start, end = np.array([0.2, -0.03, -0.09]), np.array([0.2, 0.03, -0.09])
    path = plan_swing(shape, start, end, step=0.0015, height=0.04, depth=0.04, circumradius=0.05)
    pts = np.vstack([start, path.points])
    steps = np.linalg.norm(np.diff(pts, axis=0), axis=1)
    assert steps.max() <= 0.0015 + 1e-9  # continuous: no jump larger than one step
    assert np.allclose(path.points[path.touchdown_index], end, atol=1e-9)
    assert np.allclose(path.points[-1], end - [0, 0, 0.04])
    # the contact check is on only while the foot descends, through to the final position
    desc = np.flatnonzero(path.descending)
    assert desc[-1] == len(path) - 1 and np.all(np.diff(desc) == 1)
    assert np.all(np.diff(path.points[desc[0]:, 2]) <= 1e-12)
    assert path.points[:, 2].max() > -0.09 + 0.035


def test_triangle_is_the_seed_equilateral_when_the_stride_matches():
    r = 0.05
    side = r * math.sqrt(3)
    start, end = np.array([0.0, 0, 0]), np.array([side, 0, 0])
    path = plan_swing(SwingShape.TRIANGLE, start, end, step=0.0004, height=0.0, depth=0.0, circumradius=r)
    apex = path.points[np.argmax(path.points[:, 2])]
    assert np.linalg.norm(apex - start) == pytest.approx(side, rel=1e-3)
    assert np.linalg.norm(apex - end) == pytest.approx(side, rel=1e-3)
    assert polyline_length(np.vstack([start, path.points])) == pytest.approx(2 * side, rel=1e-3)
