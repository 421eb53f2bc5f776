"""The recommended estimator walks SCARAB 5 m over rough terrain (issue 6, "must show")."""
import pytest

from estimator.registry import ALIASES, make_estimator
from gait.robot import load_robot
from lab.lockstep_walk import WalkConfig, run_walk

RECALL = 0.99  # the bar: touchdowns detected within 3 ticks of ground contact


@pytest.mark.slow
def test_recommended_estimator_walks_5_m_of_rough_terrain_without_a_fall_and_finds_its_touchdowns():
    robot = load_robot()
    est = make_estimator("recommended", robot)
    assert est.name == ALIASES["recommended"]
    result = run_walk(WalkConfig(terrain="rough", gait="tripod", swing="triangle", distance=5.0, seed=1),
                      robot, est)
    assert not result["fell"], result["fall"]
    assert result["reached"]
    td = result["touchdowns"]
    assert td["touchdowns"] >= 200  # ~50 per metre once the tripod gait is under way
    assert td["recall"] >= RECALL, td
    assert td["premature_per_100_swings"] <= 1.0, td
    assert td["latency_ticks"]["median"] <= 2, td
