"""Online adaptation of one leg's free-run model from the free part of its finished swings.

A finished swing's samples from the lift-off re-anchor up to MARGIN ticks before its detection
(the ascent alone if nothing was detected) are free: a `FreeSegment`. It is replayed, as the live
estimator ran it, through a recursive prediction-error update of a candidate copy of the accepted
parameters (descent samples weighing DESCENT_WEIGHT), spread over later `update` calls. The
candidate stays within BOUND_RAD of the trained model and is accepted only if it is no worse than
the trained model on its segment and on the last accepted one, nor far worse than the accepted
model there (HELD_OUT_SLACK); both held-out tests are waived after MAX_GUARDED refusals in a row
(the leg changed: the old segment no longer describes it). The accepted
models' held-out descents give the leg its own decision levels. Why: docs/design/online-adaptation.md.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from estimator.freerun import ADAPTED_INDEX, FastRecursivePredictionError, LegModel

MARGIN = 2  # ticks before a detection that may already hold the contact (the benchmark's median latency)
MIN_SAMPLES = 20  # shorter free segments carry too little to learn from
MAX_SAMPLES = 400  # a segment longer than this (a stuck swing) is cut to its first MAX_SAMPLES
BOUND_RAD = 0.05  # projection region: no parameter moves the free run by more than ~this (10 ticks)
COV_FLOOR = 0.02  # trace(P) >= COV_FLOOR x prior trace: adaptation keeps tracking
FORGETTING = 0.998
DESCENT_WEIGHT = 60.0  # a free descent sample counts as this many ascent samples (the decision's part)
TIE = 1e-12  # rad^2 per sample: squared errors this close are equal (float rounding, far below
# the 1-tick resolution, 2.6e-5 rad^2); a noise-free segment of the trained model ties with it
HELD_OUT_SLACK = 1.5  # a candidate may lose to the accepted model on the held-out segment up to this
MAX_GUARDED = 3  # consecutive guarded refusals before the next candidate is let in
PRIOR_SAMPLES = 300.0  # the trained parameters count as this many samples (a few swings)
MAX_ERROR = 0.01  # rad: per-sample error clip of the update (one wild sample cannot throw the candidate far)
# Work units per `update` call: one replayed RPEM step costs 1 (~40 us), one evaluation tick of a
# free run 0.1 (~4 us), so a call spends at most ~40-50 us on adaptation.
WORK_PER_CALL = 1.0
FIT_COST = 1.0
EVAL_COST = 0.1
LEVEL_SAMPLES = 200  # held-out descent samples behind a leg's own levels (~5 swings: in place early)


@dataclass(frozen=True)
class FreeSegment:
    """Free samples of one swing: goal and measurement of each tick from the lift-off re-anchor
    on, the state the live run had there, and where the descent's re-anchor happened."""

    goals: tuple  # T x 3 floats
    meas: tuple  # T x 3 floats
    anchor_th: tuple  # 3 floats: the position the run was re-anchored on before tick 0
    anchor_w: tuple  # 3 floats: the model velocity it kept
    descent: int | None  # index of the first descent tick (re-anchored there, on descent_th)
    # the position the live run was re-anchored on at the descent (None: meas[descent - 1]); the
    # live estimator's anchor is spike-robust (`oe.robust_anchor`), so the replay takes it as run
    descent_th: tuple | None = None

    def __len__(self) -> int:
        return len(self.goals)

    def descent_anchor(self) -> list:
        return list(self.descent_th) if self.descent_th is not None else list(self.meas[self.descent - 1])


def free_run_sse(model: LegModel, seg: FreeSegment, descent_out: list | None = None,
                 descent_weight: float = 1.0):
    """Generator: the squared free-run error of `model` on `seg`, summed over ticks and joints,
    a descent tick counting descent_weight times, run as the live estimator runs it. Yields once
    per tick; the total is its return value.
    descent_out: if given, receives (residual expected - measured, expected) of each descent tick."""
    th, w = list(seg.anchor_th), list(seg.anchor_w)
    sse = 0.0
    weight = 1.0
    for k in range(len(seg)):
        if k == seg.descent:
            th = seg.descent_anchor()
            weight = descent_weight
        v = model.velocities(model.regressors(th, w, seg.goals[k]))
        y = seg.meas[k]
        for j in range(3):
            w[j] = v[j]
            th[j] += v[j]
            sse += weight * (th[j] - y[j]) ** 2
        if descent_out is not None and seg.descent is not None and k >= seg.descent:
            descent_out.append(((th[0] - y[0], th[1] - y[1], th[2] - y[2]), tuple(th)))
        yield
    return sse


def _judge(model: LegModel, seg: FreeSegment, stats: dict, key: str, descent_out: list | None = None):
    """Generator (work units): stats[key] = the error acceptance judges `model` on, over `seg`:
    the free-run error the fit minimises, a descent sample weighing DESCENT_WEIGHT (the decision
    runs on the descent)."""
    gen = free_run_sse(model, seg, descent_out, DESCENT_WEIGHT)
    while True:
        try:
            next(gen)
        except StopIteration as done:
            stats[key] = done.value
            return
        yield EVAL_COST


class SwingReplayAdaptation:
    """One leg's adaptation: accepted parameters, the covariance, the queue of free segments."""

    def __init__(self, trained: LegModel, psi_rms: np.ndarray, levels_job=None):
        """levels_job(descents) -> generator yielding work units and returning the decision
        levels for a list of descents [(residual, expected) per tick]; None: no own levels."""
        self.trained = trained
        self.accepted = trained.copy()
        rms = np.asarray(psi_rms, dtype=float)
        base = np.array(trained.rows)
        with np.errstate(divide="ignore"):
            bound = np.where(rms > 1e-12, BOUND_RAD / rms, 0.0)
        self.lower = (base - bound).tolist()
        self.upper = (base + bound).tolist()
        probe = FastRecursivePredictionError(trained, psi_rms, forgetting=FORGETTING, prior_samples=PRIOR_SAMPLES,
                                             max_error=MAX_ERROR)
        self.p = probe.p.copy()
        self.p_prior_trace = probe.p.trace(axis1=1, axis2=2).copy()
        self.p_prior = probe.p.copy()
        self.held_out: FreeSegment | None = None
        self.held_out_sse: float | None = None  # the accepted model's error on it (its fit's)
        self._guarded = 0  # consecutive refusals by the held-out guard
        self.pending: FreeSegment | None = None
        self._job = None
        self._credit = 0.0
        self.stats = {"accepted": 0, "refused": 0, "guarded": 0, "stale": 0, "changes": 0, "dropped": 0, "steps": 0}
        self.last_decision: dict | None = None
        self.levels_job = levels_job
        self.descents: list = []  # held-out free descents of accepted models, newest last
        self.own_levels = None  # what levels_job returned on them, once LEVEL_SAMPLES are in

    # --- segments in -------------------------------------------------------------------------

    def submit(self, seg: FreeSegment) -> None:
        """A finished swing's free segment. While one is being worked on, the newest waits and
        an older waiting one is dropped (the leg's latest motion matters most)."""
        if len(seg) < MIN_SAMPLES:
            return
        if self.pending is not None:
            self.stats["dropped"] += 1
        self.pending = seg

    @property
    def busy(self) -> bool:
        return self._job is not None or self.pending is not None

    def work(self, budget: float = WORK_PER_CALL) -> None:
        """Spend up to `budget` work units on the queued segments (called once per tick)."""
        self._credit = min(self._credit + budget, budget)
        while self._credit > 0.0:
            if self._job is None:
                if self.pending is None:
                    self._credit = 0.0
                    return
                self._job = self._process(self.pending)
                self.pending = None
            try:
                self._credit -= next(self._job)
            except StopIteration:
                self._job = None

    def finish(self) -> None:
        """Do all queued work now (tests, offline use)."""
        while self.busy:
            self.work(1e9)

    # --- the job -----------------------------------------------------------------------------

    def _project(self, rows) -> None:
        lo, hi = self.lower, self.upper
        for j in range(3):
            row, a, b = rows[j], lo[j], hi[j]
            for f in ADAPTED_INDEX:
                v = row[f]
                row[f] = a[f] if v < a[f] else (b[f] if v > b[f] else v)

    def _bound_covariance(self, p: np.ndarray) -> None:
        tr = p.trace(axis1=1, axis2=2)
        for j in range(3):
            top = self.p_prior_trace[j]
            if tr[j] > top:
                p[j] *= top / tr[j]
            elif tr[j] < COV_FLOOR * top:
                p[j] += self.p_prior[j] * ((COV_FLOOR * top - tr[j]) / top)

    def _process(self, seg: FreeSegment):
        cand = self.accepted.copy()
        rpe = FastRecursivePredictionError(cand, None, forgetting=FORGETTING, max_error=MAX_ERROR)
        rpe.p = self.p.copy()
        th, w = list(seg.anchor_th), list(seg.anchor_w)
        for k in range(len(seg)):
            if k == seg.descent:
                th = seg.descent_anchor()
                rpe.reset_position_sensitivity()
            u, y = seg.goals[k], seg.meas[k]
            phis = cand.regressors(th, w, u)
            d_th, d_w = cand.jacobians(th, w, u, phis)
            v = cand.velocities(phis)
            for j in range(3):
                w[j] = v[j]
                th[j] += v[j]
            rpe.propagate(phis, d_th, d_w)
            rpe.update([y[0] - th[0], y[1] - th[1], y[2] - th[2]],
                       DESCENT_WEIGHT if seg.descent is not None and k >= seg.descent else 1.0)
            self._project(cand.rows)
            yield FIT_COST
        # once per segment: within a segment forgetting can inflate P by 1/0.998^T (~1.2x)
        self._bound_covariance(rpe.p)
        sse: dict = {}
        tie = TIE * DESCENT_WEIGHT  # per sample, on the weighed error
        yield from _judge(cand, seg, sse, "candidate")
        yield from _judge(self.trained, seg, sse, "trained")
        ok = sse["candidate"] <= sse["trained"] + tie * len(seg)
        held_out_descent: list = []
        if ok and self.held_out is not None:
            yield from _judge(cand, self.held_out, sse, "candidate_held_out", held_out_descent)
            yield from _judge(self.trained, self.held_out, sse, "trained_held_out")
            beats_trained = sse["candidate_held_out"] <= sse["trained_held_out"] + tie * len(self.held_out)
            # Worse than the trained model on the older segment, where the trained model itself
            # does far better than on the newest one (by more than HELD_OUT_SLACK per sample): a leg
            # that changed since, or a contact the newest segment holds. Far worse there than the
            # accepted model: the same. Either is held back; after MAX_GUARDED in a row the next
            # one is let in (a leg that changed makes every candidate lose on the old segment). A
            # candidate that only fitted noise, on a leg the trained model still describes, is
            # refused with nothing counted.
            stale = (not beats_trained and sse["trained"] * len(self.held_out)
                     > HELD_OUT_SLACK * sse["trained_held_out"] * len(seg))
            if stale or (beats_trained and sse["candidate_held_out"] > HELD_OUT_SLACK * self.held_out_sse):
                self._guarded += 1
                self.stats["stale" if stale else "guarded"] += 1
                ok = self._guarded > MAX_GUARDED
            else:
                ok = beats_trained
        self.last_decision = {"accepted": ok, **sse}
        if ok:
            changed = self._guarded > MAX_GUARDED
            self._guarded = 0
            self.accepted = cand
            self.p = rpe.p
            self.held_out = seg
            self.held_out_sse = sse["candidate"]
            self.stats["accepted"] += 1
            self.stats["steps"] += len(seg)
            if changed:
                # The leg changed: the covariance restarts from the prior, so the adaptation
                # follows as fast as on a fresh leg, and the own levels, set on the leg as it was,
                # are dropped (the trained ones again until new descents hold LEVEL_SAMPLES).
                self.stats["changes"] += 1
                self.p = self.p_prior.copy()
                self.descents = []
                self.own_levels = None
            elif self.levels_job is not None and held_out_descent:
                yield from self._update_levels(held_out_descent)
        else:
            self.stats["refused"] += 1

    def _update_levels(self, descent: list):
        # Out of sample: the accepted model on the segment it was not fitted on. Only accepted
        # segments enter (a refused one may hold a contact).
        # The newest descents that hold LEVEL_SAMPLES: the fewest swings, so the levels follow
        # the model in use (a fixed window of swings kept stale, unadapted residuals).
        self.descents.append(descent)
        while len(self.descents) > 1 and sum(len(d) for d in self.descents[1:]) >= LEVEL_SAMPLES:
            self.descents.pop(0)
        if sum(len(d) for d in self.descents) < LEVEL_SAMPLES:
            return
        self.own_levels = yield from self.levels_job(self.descents)  # it yields its own work units

