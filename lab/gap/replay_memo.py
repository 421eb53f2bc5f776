"""A plant that remembers its replays, for the length of one diagnosis or one fit.

The search asks for the same replay more than once: a zoom's centre is the grid's point, least
squares evaluates its start again and its result once more, a Jacobian's base point is the
point just evaluated, the held-out replays at the end repeat the candidates'. A plant's replay
of a set does not depend on which other sets share its pass (the Plant contract: `simulate_many`
equals `simulate` per set), so a remembered replay is the replay. Keys are the segments (by
identity; the memo keeps them alive), the calibration and the effects with their values.
Remembered arrays are read-only.
"""
from __future__ import annotations

from typing import Mapping, Sequence

import numpy as np

from lab.gap.plant import Effects, Plant, Segment


def _key(calibration: Mapping[str, float], effects: Effects) -> tuple:
    return (tuple(sorted((k, float(v)) for k, v in calibration.items())),
            tuple((site.key, tuple(float(v) for v in values)) for site, values in effects))


class ReplayMemo:
    """`plant` with remembered replays; every other member is the plant's."""

    def __init__(self, plant: Plant):
        self.plant = plant
        self._segments: dict[tuple, tuple] = {}  # id key -> the segments (kept alive)
        self._replays: dict[tuple, list[np.ndarray]] = {}

    def __getattr__(self, name):
        return getattr(self.plant, name)

    def simulate(self, segments: Sequence[Segment], calibration: Mapping[str, float],
                 effects: Effects) -> list[np.ndarray]:
        return self.simulate_pairs(segments, [(calibration, effects)])[0]

    def simulate_many(self, segments: Sequence[Segment], calibration: Mapping[str, float],
                      effect_sets: Sequence[Effects]) -> list[list[np.ndarray]]:
        return self.simulate_pairs(segments, [(calibration, e) for e in effect_sets])

    def simulate_pairs(self, segments: Sequence[Segment],
                       pairs: Sequence[tuple[Mapping[str, float], Effects]]) -> list[list[np.ndarray]]:
        """Replays of (calibration, effects) pairs: the remembered ones, the others in one
        batched pass of the plant."""
        ids = tuple(map(id, segments))
        self._segments.setdefault(ids, tuple(segments))
        keys = [(ids, _key(c, e)) for c, e in pairs]
        todo: dict[tuple, tuple] = {}
        for k, pair in zip(keys, pairs):
            if k not in self._replays:
                todo.setdefault(k, pair)
        if todo:
            for k, sims in zip(todo, self._replay(segments, list(todo.values()))):
                for s in sims:
                    s.flags.writeable = False
                self._replays[k] = sims
        return [self._replays[k] for k in keys]

    simulate_variants = simulate_pairs

    def _replay(self, segments, pairs) -> list[list[np.ndarray]]:
        plant = self.plant
        batched = getattr(plant, "simulate_pairs", None) or getattr(plant, "simulate_variants", None)
        if batched is not None:
            return list(batched(segments, pairs))
        many = getattr(plant, "simulate_many", None)
        if many is None:
            return [plant.simulate(segments, c, e) for c, e in pairs]
        out: list = [None] * len(pairs)
        by_calibration: dict[tuple, list[int]] = {}
        for i, (c, _) in enumerate(pairs):
            by_calibration.setdefault(_key(c, ())[0], []).append(i)
        for idx in by_calibration.values():
            for i, sims in zip(idx, many(segments, pairs[idx[0]][0], [pairs[i][1] for i in idx])):
                out[i] = sims
        return out


def remembering(plant: Plant) -> ReplayMemo:
    """`plant` itself if it already remembers its replays, else a ReplayMemo of it."""
    return plant if isinstance(plant, ReplayMemo) else ReplayMemo(plant)
