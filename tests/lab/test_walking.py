"""The simulated robot walks: every gait on flat ground, the adaptive gait over rough terrain.

These are whole-robot runs of the controller against the MuJoCo world in lockstep (no timing
asserts: the real-time factor is the benchmark's business).
"""
import pytest

from estimator.registry import make_estimator
from gait.robot import load_robot
from lab.lockstep_walk import WalkConfig, run_walk

ROBOT = load_robot()


@pytest.fixture(scope="module")
def flat_walk():
    """flat_walk(gait) -> one metre on flat ground with the recommended estimator, walked once
    per gait for the module (the walk is deterministic: the tests below read the same run)."""
    runs = {}

    def walk(gait: str) -> dict:
        if gait not in runs:
            runs[gait] = run_walk(WalkConfig(terrain="flat", gait=gait, distance=1.0),
                                  estimator=make_estimator("recommended", ROBOT))
        return runs[gait]

    return walk


@pytest.mark.slow
@pytest.mark.parametrize("gait", ["tripod", "wave", "pentapod"])
def test_each_gait_walks_one_metre_on_flat_ground(flat_walk, gait):
    r = flat_walk(gait)
    assert not r["fell"], r["fall"]
    assert r["reached"], f"walked only {r['distance_m']:.2f} m"
    assert r["touchdowns"]["premature"] == 0


SEEDS = (1, 2, 3)


@pytest.fixture(scope="module")
def rough_runs():
    """Adaptive and regular tripod gaits over the same three rough terrains (heightfield +-3 cm)."""
    return {
        (mode, seed): run_walk(
            WalkConfig(terrain="rough", mode=mode, distance=1.0, seed=seed),
            estimator=make_estimator("recommended", ROBOT),
        )
        for mode in ("adaptive", "regular")
        for seed in SEEDS
    }


@pytest.mark.slow
@pytest.mark.parametrize("seed", SEEDS)
def test_adaptive_tripod_detects_touchdowns_on_rough_terrain(rough_runs, seed):
    r = rough_runs[("adaptive", seed)]
    assert r["reached"] and not r["fell"]
    td = r["touchdowns"]
    assert td["touchdowns"] >= 60
    assert td["recall"] >= 0.95, td


@pytest.mark.slow
def test_no_premature_stop_on_flat_ground(flat_walk):
    r = flat_walk("tripod")  # the default gait's metre, also walked by the test above
    assert r["touchdowns"]["premature"] == 0, r["touchdowns"]
    assert r["touchdowns"]["recall"] >= 0.95


@pytest.mark.slow
def test_adaptation_keeps_the_trunk_more_level_than_the_regular_gait(rough_runs):
    ratios = []
    for seed in SEEDS:
        adaptive = rough_runs[("adaptive", seed)]["tilt_rad"]
        regular = rough_runs[("regular", seed)]["tilt_rad"]
        assert not rough_runs[("regular", seed)]["fell"]
        # on every terrain the open-loop gait tilts more, on average and at its worst
        assert regular["mean"] > adaptive["mean"] and regular["p95"] > adaptive["p95"], (seed, adaptive, regular)
        ratios.append(regular["mean"] / adaptive["mean"])
    assert sum(ratios) / len(ratios) > 1.15, ratios
