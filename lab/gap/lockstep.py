"""Independent fits side by side, their replays merged into one pass of the plant.

A replay of a few parameter sets costs about as much as one of many (numpy's per-step overhead
dominates), so fits that do not depend on each other (the candidates least squares refines, the
rivals of a combination) run in threads whose replay requests wait for each other and go to the
plant as one batch. Each fit gets exactly the replays it would get alone (a set's replay does
not depend on its batch: the Plant contract), and only one thread replays at a time, so the
results do not depend on the threads' timing.
"""
from __future__ import annotations

import threading
from typing import Callable, Sequence, TypeVar

from lab.gap.plant import Plant

T = TypeVar("T")


class _Rounds:
    """Collects one replay request per running fit, then serves them all in one pass."""

    def __init__(self, plant: Plant, fits: int):
        self.plant, self.running = plant, fits
        self.cond = threading.Condition()
        self.pending: dict[int, tuple] = {}
        self.served: dict[int, object] = {}

    def request(self, fit: int, segments, pairs):
        with self.cond:
            self.pending[fit] = (segments, list(pairs))
            self._serve_if_all_wait()
            self.cond.wait_for(lambda: fit in self.served)
            got = self.served.pop(fit)
        if isinstance(got, BaseException):
            raise got
        return got

    def finished(self) -> None:
        with self.cond:
            self.running -= 1
            self._serve_if_all_wait()

    def _serve_if_all_wait(self) -> None:
        if not self.pending or len(self.pending) < self.running:
            return
        batch, self.pending = sorted(self.pending.items()), {}
        by_segments: dict[tuple, list[int]] = {}
        for fit, (segments, _) in batch:
            by_segments.setdefault(tuple(map(id, segments)), []).append(fit)
        requests = dict(batch)
        for fits in by_segments.values():
            segments = requests[fits[0]][0]
            try:
                sims = self.plant.simulate_pairs(segments, [p for f in fits for p in requests[f][1]])
            except Exception:  # some fit asked for a set the plant cannot replay: find which
                for f in fits:
                    try:
                        self.served[f] = list(self.plant.simulate_pairs(segments, requests[f][1]))
                    except Exception as exc:  # raised in that fit's thread
                        self.served[f] = exc
                continue
            i = 0
            for f in fits:
                n = len(requests[f][1])
                self.served[f] = list(sims[i:i + n])
                i += n
        self.cond.notify_all()


class _FitPlant:
    """What one fit sees: the plant, with its replays going through the shared rounds."""

    def __init__(self, rounds: _Rounds, fit: int):
        self._rounds, self._fit = rounds, fit

    def __getattr__(self, name):
        return getattr(self._rounds.plant, name)

    def simulate_pairs(self, segments, pairs):
        return self._rounds.request(self._fit, segments, pairs)

    simulate_variants = simulate_pairs

    def simulate_many(self, segments, calibration, effect_sets):
        return self.simulate_pairs(segments, [(calibration, e) for e in effect_sets])

    def simulate(self, segments, calibration, effects):
        return self.simulate_pairs(segments, [(calibration, effects)])[0]


def side_by_side(plant: Plant, fits: Sequence[Callable[[Plant], T]]) -> list[T]:
    """fit(plant) for each fit, run side by side with their replays merged; results in order.
    The plant needs `simulate_pairs` (lab.gap.replay_memo.ReplayMemo has it). An exception in
    a fit is raised here, after every fit has ended."""
    if len(fits) <= 1:
        return [f(plant) for f in fits]
    rounds = _Rounds(plant, len(fits))
    results: list = [None] * len(fits)
    errors: list = [None] * len(fits)

    def work(i: int) -> None:
        try:
            results[i] = fits[i](_FitPlant(rounds, i))
        except BaseException as exc:  # re-raised in the caller's thread
            errors[i] = exc
        finally:
            rounds.finished()

    threads = [threading.Thread(target=work, args=(i,), name=f"gap-fit-{i}", daemon=True) for i in range(len(fits))]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    for e in errors:
        if e is not None:
            raise e
    return results
