"""The backlash candidate's search (docs/gap.md, "Backlash"): a play is searched only on the
segments where its joint's load reverses (elsewhere the link rests on one tooth and the play
does not show), by a per-segment log cost, on a grid over its whole range, then around the two
best grid minima with the cost averaged over neighbouring plays. Fast: no world logs."""
from __future__ import annotations

import numpy as np
import pytest

from lab.gap import diagnose as D
from lab.gap.fit import log_segment_cost, play_search, segment_cost
from lab.gap.leg_plant import LegPlant
from lab.gap.plant import EffectSite, ParamSpec, Segment

TRUE_PLAY = 0.117


@pytest.fixture(scope="module")
def plant():
    return LegPlant()


def _held(q: np.ndarray, history: int = 30) -> Segment:
    """A segment whose measurement is the motion q (n, 3), its history the first row held."""
    before = np.tile(q[0], (history, 1))
    return Segment(q, q, 0.0, {}, before, before)


def test_the_tibias_load_reverses_only_where_it_passes_its_zero_gravity_pose(plant):
    """The tibia's gravity torque goes with sin(femur + tibia): held at 0.5 rad it never
    reverses (the link stays on one tooth), swept across 0 it does; a coxa at rest carries no
    load either way, and one swung back and forth reverses with its inertia."""
    n = 100
    t = np.arange(n) / n
    still = np.tile([0.0, 0.3, 0.2], (n, 1))
    across = still.copy()
    across[:, 2] = -0.5 + 0.4 * t  # femur + tibia from -0.2 to +0.2
    swing = still.copy()
    swing[:, 0] = 0.2 * np.sin(2 * np.pi * 2 * t)
    segs = [_held(still), _held(across), _held(swing)]
    tibia = plant.load_reversal(segs, "tibia")
    assert tibia[0] < 0 < tibia[1], tibia
    coxa = plant.load_reversal(segs, "coxa")
    assert coxa[0] <= 0 < coxa[2], coxa


def test_only_a_backlash_candidate_of_a_plant_that_can_tell_gets_its_own_segments(plant):
    n = 100
    still = np.tile([0.0, 0.3, 0.2], (n, 1))
    across = still.copy()
    across[:, 2] = np.linspace(-0.5, -0.1, n)
    segs = [_held(still), _held(across), _held(still)]
    sites = {s.key: s for s in plant.effect_sites()}
    assert D._play_segments(plant, segs, sites["backlash:tibia"]) == [segs[1]]
    assert D._play_segments(plant, segs, sites["gain:tibia"]) == []
    assert D._play_segments(plant, [segs[0], segs[2]], sites["backlash:tibia"]) == []  # never reverses

    class NoLoads:
        pass
    assert D._play_segments(NoLoads(), segs, sites["backlash:tibia"]) == []


class _CyclePlant:
    """A toy with one play parameter whose per-segment error is what the leg plant's is on a
    loose tibia (docs/gap.md, "Backlash"): segments that keep the cycle's phase have an error
    smooth in the play with its minimum at the true play; "lost" segments score a constant
    below the play that starts the cycle and, above it, a cycle out of phase: larger, and at
    random from one play to the next."""

    joints = ("a", "b", "c")
    period = 0.01
    resolution = 0.005

    def __init__(self, keep: int, lost: int):
        self.keep, self.lost = keep, lost
        self.site = EffectSite("backlash", "c", (ParamSpec("play", 0.002, 0.5, 0.05, "rad"),))

    def effect_sites(self):
        return (self.site,)

    def calibration_params(self):
        return ()

    def error(self, i: int, play: float) -> float:
        if i < self.keep:
            return min(0.05, 0.0015 + 2.0 * abs(play - TRUE_PLAY) * (1 + 0.3 * i))
        if play < TRUE_PLAY - 0.004:
            return 0.02
        return np.random.default_rng([i, int(round(play * 1e6))]).uniform(0.04, 0.09)

    def simulate(self, segments, calibration, effects):
        play = sum(v[0] for s, v in effects if s.effect == "backlash")
        out = []
        for i, s in enumerate(segments):
            e = self.error(int(s.info["i"]), play)
            sign = np.where(np.arange(len(s)) % 2, 1.0, -1.0)[:, None]
            out.append(s.meas + e * sign * np.ones((1, 3)))
        return out


def _toy_segments(count: int) -> list[Segment]:
    z = np.zeros((100, 3))
    return [Segment(z, z, 0.0, {"i": str(i)}) for i in range(count)]


def test_the_log_cost_finds_the_play_where_the_sum_of_errors_picks_one_too_small():
    """Three segments keep the cycle, two lose it: the sum of segment errors (what the grids
    pick by) is least below the play that starts the cycles; the log cost is least at it."""
    plant = _CyclePlant(keep=3, lost=2)
    segs = _toy_segments(5)
    plays = np.arange(0.08, 0.16, 0.001)

    def residual(p):
        sim = plant.simulate(segs, {}, [(plant.site, [p])])
        return np.concatenate([a[1:] - s.meas[1:] for a, s in zip(sim, segs)])

    l1 = [segment_cost(residual(p), segs) for p in plays]
    lg = [log_segment_cost(residual(p), segs, plant.resolution ** 2 / 12) for p in plays]
    assert plays[int(np.argmin(l1))] < TRUE_PLAY - 0.004
    assert abs(plays[int(np.argmin(lg))] - TRUE_PLAY) <= 0.002


def test_play_search_reaches_the_play_from_anywhere_in_its_range():
    """The grid spans 0.002-0.5 rad; the zoom around its best minima at ~0.001 rad, averaged
    over neighbours, lands within a few mrad of the truth although lost segments score at
    random above it."""
    plant = _CyclePlant(keep=3, lost=2)
    play, replays = play_search(plant, _toy_segments(5), {}, [], plant.site, plant.resolution ** 2 / 12)
    assert abs(play - TRUE_PLAY) <= 0.003, play
    assert replays <= 25 + 2 * 41


def test_log_segment_cost_counts_each_segment_in_relative_terms():
    segs = _toy_segments(2)
    r = np.concatenate([np.full((99, 3), 0.002), np.full((99, 3), 0.02)])
    assert log_segment_cost(r, segs, 0.0) == pytest.approx(99 * (np.log(0.002) + np.log(0.02)))
    halved = np.concatenate([np.full((99, 3), 0.002), np.full((99, 3), 0.01)])
    tenth = np.concatenate([np.full((99, 3), 0.0002), np.full((99, 3), 0.02)])
    # halving the error of either segment lowers the cost by the same amount...
    assert log_segment_cost(r, segs, 0.0) - log_segment_cost(halved, segs, 0.0) == pytest.approx(99 * np.log(2))
    # ... and a segment already at the sensor's noise gains little from going below it
    floor = 0.002 ** 2
    assert log_segment_cost(r, segs, floor) - log_segment_cost(tenth, segs, floor) < 99 * 0.5 * np.log(2) + 1e-9
