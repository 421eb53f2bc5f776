"""Our contact estimator (kind `oe`): a free-run model of each leg, a one-sided CUSUM decision
on its own free-motion error statistics (`estimator.oe_decision`), and online adaptation of
each leg's model from the free part of its finished swings (`estimator.freerun_adapt`).

Per swing: the state is reset from the measurement at swing start and re-anchored on it (the
position, never the velocity) after LIFT_OFF_TICKS, when the foot has unloaded, and at the first
tick of the descent, the last instant known to be free: the decision then sees only what the
descent itself does. A swing runs on one model and one set of levels from start to end; an
adapted leg switches at the next swing start. Off the gait (`scarab detect` on any motion), the
continuous mode (`update_continuous`) needs no swing boundary and holds a contact only until the
leg is free again. Decisions, alternatives and measurements:
docs/design/oe-estimator.md, docs/design/online-adaptation.md.
"""
from __future__ import annotations

import itertools
import math
import pickle
from array import array
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from estimator import model_store
from estimator.adaptation_worker import AdaptationSetup, AdaptationWorker, LegAdaptationState
from estimator.freerun import E_FULL, N_FEATURES, GravityShape, LegModel
from estimator.freerun_adapt import MARGIN, MAX_SAMPLES, FreeSegment, SwingReplayAdaptation
from estimator.oe_decision import (  # noqa: F401 (Calibration, FootLever: part of this module's API)
    DRIFT_QUANTILE, H_SAFETY, R_MAX_SAFETY, Calibration, FootLever, calibrate, confirm_step, default_lever,
    catchup_rate, lever_scale, lever_signed, lever_signed_reach, misfit_step, own_levels_job, spike_joint, upward_push,
    upward_push_reach, widening,
)
from gait.contact import Estimate
from gait.robot import JOINT_NAMES
from hal.ax12 import RAD_PER_TICK

KIND = "oe"
_ESTIMATOR_IDS = itertools.count()  # keys of a worker's legs: ids of live objects get reused
LIFT_OFF_TICKS = 25  # swing ticks before the first re-anchor: the foot is still unloading
# Descent ticks on which a joint reads beyond its free levels the way no contact turns it while
# the push reads up (in all, so not a one-tick spike) before the push test is off for
# the rest of the swing. A bump's edge turns the tibia so too, but its push shows within 3 ticks
# of that (tests/estimator/test_oe_own_levels.py, a push twice as much inward as up); a leg whose
# model no longer fits shows it for tens of ticks (rubber(t) after a change, contact benchmark:
# a median of 8 ticks before the push test's false alarm).
PUSH_MISMATCH_TICKS = 4
CHANNELS = 6  # decision channels per leg: coxa, femur, tibia, upward push; femur, tibia the other way
BACK = 3  # channel of joint j counted the other way: BACK + j (continuous mode, femur and tibia)
# Continuous mode: ticks in a row a held contact's one-step residual must stay within the free
# drift before the flag releases (docs/design/oe-estimator.md, "Continuous mode").
RELEASE_TICKS = 2
# The misfit baseline's rate (`oe_decision.misfit_step`): how far a tick, as a share of the drift,
# a channel's baseline may come back towards 0. A misfit that follows the pose moves slowly (a band
# on the femur: ~0.5 mrad a tick against a drift of ~5), a touchdown at the joint's speed along
# its lever (5-20 mrad a tick); at 0.25 free descents of a synthetic band raised alarms, at 0.5
# none (docs/design/oe-estimator.md, "A femur band after a sudden change"). None: no baseline.
MISFIT_RATE = 0.5
# ... and at most half a reading tick a tick: how fast a misfit moves is the leg's, not the
# sensor's; a noisy reading widens the drift (worn-sensor#0: femur 8.0 mrad against 4.8 in our
# world) but not the band's return, and the baseline's median of three already passes over
# one-tick noise. Uncapped, the baseline ate 4 of a touchdown's 7 mrad a tick there
# (docs/design/oe-estimator.md, "The worn sensor's bands").
MISFIT_RATE_MAX = 0.5 * RAD_PER_TICK


class _LegState:
    """One swinging leg, in plain floats: the free run's state and the decision's CUSUM. The
    swing's record for adaptation is kept in flat float arrays (three values per tick), so a
    tick adds no object for the garbage collector to trace."""

    __slots__ = ("th", "w", "last_measured", "r1", "r2", "r3", "cusum", "cusum0", "over1", "over2",
                 "x1", "x2", "x3", "s1", "s2", "s3", "pend", "ref", "reach1", "free", "free_cusum", "off_ticks", "base", "levels",
                 "widening", "push_off", "contact", "ticks", "dticks", "checking", "goals", "meas",
                 "anchor", "descent", "descent_th", "detected", "handed_over", "held", "calm", "catchup", "episodes",
                 "mb", "mx1", "mx2", "u_prev")

    def __init__(self, measured: list[float]):
        self.th = list(measured)
        self.w = [0.0, 0.0, 0.0]
        self.last_measured = list(measured)
        self.r1 = self.r2 = self.r3 = None  # the last three residuals: the anchors' spike test
        # the decision, per channel (coxa, femur, tibia, upward push; the continuous mode's femur
        # and tibia counted the other way): `oe_decision.confirm_step`
        self.cusum = [0.0] * CHANNELS
        self.cusum0 = [0.0] * CHANNELS
        self.over1 = [False] * CHANNELS
        self.over2 = [False] * CHANNELS
        self.x1 = [0.0] * CHANNELS
        self.x2 = [0.0] * CHANNELS
        self.x3 = [0.0] * CHANNELS
        self.pend = [0] * CHANNELS  # the last sample jumped out of reach: 1, and showed a contact: 2
        self.ref = [0.0] * CHANNELS  # the sample before it
        self.reach1 = [0.0] * CHANNELS  # the reach it jumped out of
        self.s1 = [0.0] * CHANNELS
        self.s2 = [0.0] * CHANNELS
        self.s3 = [0.0] * CHANNELS
        self.free = [0.0] * CHANNELS  # largest contact-way sample of the free descent
        self.free_cusum = [0.0] * CHANNELS  # and its largest CUSUM
        self.held = False  # continuous mode: a contact is flagged until the leg is free again
        self.calm = 0  # continuous mode, held: ticks in a row the leg moved as its model does
        self.catchup = False  # continuous mode, released: the leg still catching up with its goal
        self.episodes = 0  # continuous mode: contacts detected (each released before the next)
        self.off_ticks = 0  # descent ticks a joint read off its model while the push read up (see update)
        self.base = None  # (drift, h, r_max, push) the swing's levels, as the model has them
        self.levels = None  # the same, widened (`oe_decision.widening`): what the descent decides on
        self.widening = 1.0
        self.push_off = False  # the push test off: the descent showed the model does not fit
        self.contact = False
        self.ticks = 0
        self.dticks = 0  # descent ticks decided so far: the row of the levels by descent tick
        self.checking = False
        # the swing's record for adaptation (from the lift-off re-anchor on)
        self.goals: array | None = None
        self.meas: array | None = None
        self.anchor: tuple | None = None
        self.descent: int | None = None
        self.descent_th: tuple | None = None  # the position the descent was re-anchored on
        self.detected: int | None = None
        self.handed_over = False  # its free segment went to the adaptation worker
        self.u_prev = None  # the last tick's goal: the misfit baseline's catch-up (`oe_decision.catchup_rate`)
        self.mb = [0.0] * CHANNELS  # the misfit baseline per channel (`oe_decision.misfit_step`)
        self.mx1 = [0.0] * CHANNELS  # and the last two samples before it
        self.mx2 = [0.0] * CHANNELS

    @property
    def recorded(self) -> int:
        """Ticks in the record."""
        return len(self.goals) // 3

    def free_end(self) -> int | None:
        """How many of the recorded ticks are known to be free of contact (`freerun_adapt`), or
        None when none is."""
        if self.goals is None:
            return None
        if self.detected is not None:
            end = self.detected - MARGIN
        elif self.descent is not None:
            end = self.descent  # nothing detected: a missed contact could be anywhere after
        else:
            return None  # never checked (an open-loop swing): where it touched down is unknown
        end = min(end, MAX_SAMPLES)
        return end if end > 0 else None

    def free_segment(self) -> FreeSegment | None:
        """The part of this swing known to be free of contact, or None."""
        end = self.free_end()
        if end is None:
            return None
        return _segment(self.goals[: 3 * end].tobytes(), self.meas[: 3 * end].tobytes(), *self._rest(end))

    def free_payload(self) -> "_SegmentPayload | None":
        """`free_segment` for the adaptation worker: it pickles as two float buffers."""
        end = self.free_end()
        if end is None:
            return None
        return _SegmentPayload(self.goals[: 3 * end].tobytes(), self.meas[: 3 * end].tobytes(), *self._rest(end))

    def whole_segment(self) -> FreeSegment | None:
        """The whole record as a free segment, for a swing known to be free from start to end (a
        swing in the air: `calibrate_on_swings`), or None if it never reached the lift-off
        re-anchor."""
        if self.goals is None:
            return None
        end = min(self.recorded, MAX_SAMPLES)
        return _segment(self.goals[: 3 * end].tobytes(), self.meas[: 3 * end].tobytes(), *self._rest(end))

    def _rest(self, end: int) -> tuple:
        d = self.descent if self.descent is not None and 0 < self.descent < end else None
        return self.anchor[0], self.anchor[1], d, None if d is None else self.descent_th

    def mismatch(self) -> float | None:
        """This swing's free descent for `oe_decision.widening` at the leg's next swing: how far
        beyond what its levels (as the model has them, unwidened) were set on it went, its largest
        contact-way sample over r_max / R_MAX_SAFETY and its largest CUSUM over h / H_SAFETY,
        worst channel; None if it never descended or detected nothing (a missed contact could be
        anywhere in it)."""
        if self.base is None or not self.contact:
            return None
        drift, h, r_max, push = self.base
        free = 0.0
        for c in range(3):
            free = max(free, R_MAX_SAFETY * self.free[c] / r_max[c], H_SAFETY * self.free_cusum[c] / h[c])
        if push is not None:
            free = max(free, R_MAX_SAFETY * self.free[3] / push[2], H_SAFETY * self.free_cusum[3] / push[1])
        return free


def _med3(a: float, b: float, c: float) -> float:
    return max(min(a, b), min(max(a, b), c))


def robust_anchor(th: list, r1: list | None, r2: list | None, r3: list | None, measured: list) -> list:
    """The position to re-anchor the free run on: the last measurement, unless it is a one-tick
    spike. Each of the last three measurements, carried forward by the model's own motion since
    (th - r: the model's position less its residual then), estimates where the joint is; their
    median is the last measurement within the 1-tick resolution on free motion, and ignores any
    one of them. Why: a spike in the anchor sample shifts the whole descent's residual, a step
    that no persistence test can tell from a contact. None of the residuals yet: `measured`."""
    if r3 is None:
        return list(measured)
    return [th[j] - _med3(r1[j], r2[j], r3[j]) for j in range(3)]


def _rows(buffer: bytes) -> tuple:
    """Flat float bytes -> a tuple of (x, y, z) per tick."""
    a = array("d")
    a.frombytes(buffer)
    return tuple(zip(a[0::3], a[1::3], a[2::3]))


def _segment(goals: bytes, meas: bytes, anchor_th: tuple, anchor_w: tuple, descent: int | None,
             descent_th: tuple | None = None) -> FreeSegment:
    return FreeSegment(_rows(goals), _rows(meas), anchor_th, anchor_w, descent, descent_th)


class _SegmentPayload:
    """A FreeSegment handed to the adaptation worker, unpickled there as one (`_segment`). The
    hand-over pickles on the control thread: two float buffers cost a tenth of the segment's
    few hundred small tuples."""

    __slots__ = ("args",)

    def __init__(self, *args):
        self.args = args

    def __reduce__(self):
        return _segment, self.args


class _Prepickled:
    """An object pickled once, when made: the worker's setup of a leg is the same at every swing,
    so each hand-over copies its bytes instead of pickling its arrays again."""

    __slots__ = ("blob",)

    def __init__(self, obj):
        self.blob = pickle.dumps(obj)

    def __reduce__(self):
        return pickle.loads, (self.blob,)


# The training record's "calibration" of a model file without provenance -> its levels' source.
_LEGACY_LEVELS_SOURCE = {"air-swing descents": "simulated-air-swings",
                         "held-out random-target windows": "log-holdout"}


class FreeRunModel:
    """Parameters, gravity shape, calibration and provenance: what a model file holds."""

    def __init__(self, params: np.ndarray, grav: GravityShape, calibration: Calibration | None,
                 meta: dict | None = None, psi_rms: np.ndarray | None = None, leg: str | None = None,
                 provenance: dict | None = None):
        if params.shape != (3, N_FEATURES) or not np.isfinite(params).all():
            raise ValueError(f"free-run parameters must be finite (3, {N_FEATURES})")
        self.params = params
        self.leg = leg  # the leg it was trained on (None: any)
        # RMS of the position sensitivities on training motion: the adaptation's prior scale
        self.psi_rms = np.ones_like(params) if psi_rms is None else psi_rms
        self.grav = grav
        self.calibration = calibration
        self.meta = dict(meta or {})
        # where its parts came from: {"levels_source": one of model_store.PROVENANCE_SOURCES, ...}
        self.provenance = dict(provenance or {})

    @property
    def levels_source(self) -> str | None:
        """Where the decision levels came from (model_store.PROVENANCE_SOURCES). A file written
        before provenance existed says it in its training record only: "air-swing descents"
        there were simulated on our world's block, "held-out random-target windows" the log's."""
        source = self.provenance.get("levels_source")
        if source is None:
            source = _LEGACY_LEVELS_SOURCE.get(self.meta.get("calibration"))
        return source

    def save(self, path: str | Path, *, data_sha256: str | None = None) -> None:
        model_store.save_model(
            path, kind=KIND, history=1, joints=JOINT_NAMES, leg=self.leg, data_sha256=data_sha256,
            arrays={"params": self.params, "psi_rms": self.psi_rms, **self.calibration.as_arrays(),
                    "gravity": np.array([self.grav.femur_near, self.grav.tibia_far])},
            training=self.meta,
            params={"drift_quantile": DRIFT_QUANTILE, "h_safety": H_SAFETY,
                    "r_max_safety": R_MAX_SAFETY, "lift_off_ticks": LIFT_OFF_TICKS},
            provenance=self.provenance or None,
        )

    @classmethod
    def from_stored(cls, s: model_store.StoredModel, where: str = "model") -> "FreeRunModel":
        model_store.require_kind(s, KIND, where)
        if tuple(s.joints) != JOINT_NAMES:
            raise model_store.ModelFormatError(f"{where}: joints {s.joints}, expected {JOINT_NAMES}")
        g = s.array("gravity", (2,), where)
        by_tick = [None, None]
        if "cusum_h_by_tick" in s.arrays or "r_max_by_tick" in s.arrays:  # files from before have neither
            by_tick = [s.array(name, (None, 3), where) for name in ("cusum_h_by_tick", "r_max_by_tick")]
            if by_tick[0].shape != by_tick[1].shape or not len(by_tick[0]):
                raise model_store.ModelFormatError(f"{where}: the levels by descent tick must have one row "
                                                   "or more, as many for h as for r_max")
            if not all(np.isfinite(a).all() and (a > 0).all() for a in by_tick):
                raise model_store.ModelFormatError(f"{where}: the levels by descent tick must be finite and positive")
        cal = Calibration(
            s.array("drift", (3,), where), s.array("cusum_h", (3,), where),
            s.array("r_max", (3,), where), s.array("checked", (3,), where).astype(bool), *by_tick,
        )
        if (cal.drift < 0).any() or (cal.cusum_h <= 0).any() or (cal.r_max <= 0).any():
            raise model_store.ModelFormatError(f"{where}: decision statistics must be positive")
        psi_rms = s.array("psi_rms", (3, N_FEATURES), where)
        if (psi_rms < 0).any():
            raise model_store.ModelFormatError(f"{where}: psi_rms must be >= 0")
        return cls(s.array("params", (3, N_FEATURES), where), GravityShape(float(g[0]), float(g[1])),
                   cal, s.training, psi_rms, s.leg, s.provenance)

    @classmethod
    def load(cls, path: str | Path) -> "FreeRunModel":
        return cls.from_stored(model_store.load_model(path, KIND), str(path))


class FreeRunEstimator:
    """ContactEstimator over a FreeRunModel, with per-leg online adaptation.

    The per-tick path runs on plain floats (`LegModel`); adaptation records the swing and
    either spends a bounded amount of work per call on finished swings (`SwingReplayAdaptation`;
    `time_update` measures it) or, given a worker, hands them to its process at swing start
    (`estimator.adaptation_worker`) and does none in `update`."""

    def __init__(self, model: FreeRunModel, *, adapt: bool = True, name: str = KIND,
                 lever: FootLever | None = None, worker: AdaptationWorker | None = None,
                 continuous: bool = False):
        """worker: run the adaptation in that worker's child process (the daemon), not in
        slices inside `update` (the lab's lockstep runs, deterministic tick by tick).
        continuous: decide on any motion, without swing boundaries (`update_continuous`); the
        gait's swings keep the default."""
        self.model = model
        self.continuous = continuous
        lever = lever or default_lever()
        self._a_f, self._a_t = lever.femur, lever.tibia
        self._lf = lever_scale(lever)
        self.name = name
        self.adapt = adapt
        self._legs: dict[int, _LegState] = {}
        self._models: dict[int, LegModel] = {}
        self._adapt: dict[int, SwingReplayAdaptation] = {}
        self._lever = lever
        cal = model.calibration
        self._trained_levels = (cal.drift.tolist(), cal.cusum_h.tolist(), cal.r_max.tolist())
        # the trained h and r_max by descent tick, per joint (None: the same on every tick)
        self._h_by_tick = self._r_max_by_tick = None
        self._last_row = 0  # the row that holds from there on
        if cal.h_by_tick is not None:
            self._h_by_tick = cal.h_by_tick.T.tolist()
            self._r_max_by_tick = cal.r_max_by_tick.T.tolist()
            self._last_row = len(cal.h_by_tick) - 1
        # continuous mode: femur and tibia also tested the other way (False: the gait's rule alone)
        self.both_ways = True
        self._last: dict[int, float] = {}  # per leg: its last detected swing's free-descent mismatch
        self._spiky: set[int] = set()  # legs whose readings spiked beyond their free range: they decide on two samples
        self._levels: dict[int, tuple] = {}  # per leg, once its adaptation has own levels
        self._push: dict[int, tuple] = {}  # per leg, with them: (drift, h, r_max) of the push test
        self._checked = [j for j in range(3) if cal.checked[j]]
        self._unchecked = [j for j in range(3) if not cal.checked[j]]
        self._push_checked = bool(cal.checked[1] and cal.checked[2])  # the push reads both
        self._worker = worker
        self._key = next(_ESTIMATOR_IDS)
        self._installed: dict[int, LegAdaptationState] = {}  # the worker's state each leg runs on
        self._setup = None if worker is None else _Prepickled(AdaptationSetup(
            model.params, (model.grav.femur_near, model.grav.tibia_far), model.psi_rms, cal.drift,
            cal.cusum_h, cal.r_max, cal.checked, (lever.femur, lever.tibia)))

    def _model(self, leg: int) -> LegModel:
        m = self._models.get(leg)
        if m is None:
            m = self._models[leg] = LegModel(self.model.params, self.model.grav)
        return m

    def params(self, leg: int) -> np.ndarray:
        m = self._models.get(leg)
        return self.model.params if m is None else np.array(m.rows)

    def reset_adaptation(self) -> None:
        self._key = next(_ESTIMATOR_IDS)  # a worker starts the legs afresh under a new key
        self._installed.clear()
        self._models.clear()
        self._adapt.clear()
        self._levels.clear()
        self._push.clear()
        self._last.clear()
        self._spiky.clear()

    def levels(self, leg: int) -> tuple:
        """(drift, h, r_max) per joint the decision of `leg` uses now, as its model has them (its
        descent widens them by `widening(leg)`)."""
        return self._levels.get(leg, self._trained_levels)

    def widening(self, leg: int) -> float:
        """The factor on the levels of `leg`'s current descent (`oe_decision.widening`); 1.0
        before its descent began."""
        st = self._legs.get(leg)
        return 1.0 if st is None else st.widening

    def push_suspended(self, leg: int) -> bool:
        """Whether the push test of `leg`'s current descent is off: the descent showed a residual
        the way no contact turns a joint, beyond its free levels, while the push read up (the
        model does not fit; see `update`)."""
        st = self._legs.get(leg)
        return st is not None and st.push_off

    def decision_levels(self, leg: int) -> tuple | None:
        """(drift, h, r_max, push levels or None) the current descent of `leg` decides on, widened;
        None before its descent began."""
        st = self._legs.get(leg)
        return None if st is None else st.levels

    def _descent_levels(self, leg: int, st: _LegState) -> tuple:
        """At a descent's first tick: the swing's levels, widened by how far the leg is off its
        model (`oe_decision.widening`)."""
        drift, h, r_max = self._levels.get(leg, self._trained_levels)
        push = self._push.get(leg)
        st.base = (drift, h, r_max, push)
        w = st.widening = widening(self._last.get(leg))
        if w == 1.0:
            return st.base
        return ([w * v for v in drift], [w * v for v in h], [w * v for v in r_max],
                None if push is None else (w * push[0], w * push[1], w * push[2]))

    def push_levels(self, leg: int) -> tuple | None:
        """(drift, h, r_max) of the `upward_push` test of `leg`, or None: not tested (a leg on
        the trained levels, or femur and tibia not both checked)."""
        return self._push.get(leg)

    def adaptation(self, leg: int) -> SwingReplayAdaptation:
        ad = self._adapt.get(leg)
        if ad is None:
            trained, lever = self.model.calibration, self._lever
            ad = self._adapt[leg] = SwingReplayAdaptation(
                LegModel(self.model.params, self.model.grav), self.model.psi_rms,
                levels_job=lambda descents: own_levels_job(descents, trained, lever))
        return ad

    def adaptation_updates(self, leg: int) -> int:
        """Replayed samples in the accepted updates of `leg` so far (with a worker: as far as
        its answers have come in)."""
        if self._worker is not None:
            state = self._worker.latest((self._key, leg))
            return 0 if state is None else state.stats["steps"]
        ad = self._adapt.get(leg)
        return 0 if ad is None else ad.stats["steps"]

    def _install(self, leg: int, own_levels) -> None:
        if own_levels is not None:  # a swing runs on one set of decision levels
            drift, h, r_max, push = own_levels
            self._levels[leg] = (drift, h, r_max)
            if self._push_checked:
                self._push[leg] = push
        else:  # none yet, or dropped: the leg changed (`freerun_adapt`), the trained levels again
            self._levels.pop(leg, None)
            self._push.pop(leg, None)

    def _hand_over(self, leg: int, st: _LegState) -> None:
        """The swing's free segment to the adaptation worker, once: at the detection (then it is
        complete; the legs of a frame land at different ticks, so their hand-overs spread over
        them) or, if nothing was detected, at the next swing start."""
        if not st.handed_over:
            st.handed_over = True
            seg = st.free_payload()
            if seg is not None:
                self._worker.submit((self._key, leg), self._setup, seg)

    def _start_swing_offloaded(self, leg: int, prev: _LegState | None) -> None:
        key = (self._key, leg)
        if prev is not None:
            self._hand_over(leg, prev)
        state = self._worker.latest(key)
        if state is not None and state is not self._installed.get(leg):
            model = LegModel(self.model.params, self.model.grav)
            model.rows = [list(r) for r in state.rows]
            self._models[leg] = model
            self._installed[leg] = state
            self._install(leg, state.own_levels)

    def start_swing(self, leg: int, measured: np.ndarray, goal: np.ndarray) -> None:
        prev = self._legs.get(leg)
        if prev is not None:
            self._last[leg] = prev.mismatch()
        if self.adapt:
            if self._worker is not None:
                self._start_swing_offloaded(leg, prev)
            else:
                ad = self.adaptation(leg)
                seg = prev.free_segment() if prev is not None else None
                if seg is not None:
                    ad.submit(seg)
                self._models[leg] = ad.accepted  # a swing runs on one model from start to end
                self._install(leg, ad.own_levels)
        # A swing starts from rest: the state is the measurement with zero velocity.
        self._legs[leg] = _LegState([float(v) for v in measured])

    def update(self, leg: int, goal: np.ndarray, measured: np.ndarray, checking: bool) -> Estimate:
        if self.continuous:
            return self.update_continuous(leg, goal, measured, checking)
        st = self._legs.get(leg)
        if st is None:
            self.start_swing(leg, measured, goal)
            st = self._legs[leg]
        model = self._model(leg)
        y = measured.tolist() if isinstance(measured, np.ndarray) else [float(v) for v in measured]
        u = goal.tolist() if isinstance(goal, np.ndarray) else [float(v) for v in goal]
        if st.ticks == LIFT_OFF_TICKS or (checking and not st.checking):
            # Re-anchor the position on the last measurement known to be free of contact: once
            # the foot has unloaded (the lift-off transient of a loaded leg is not in the model)
            # and when the descent begins; not on a one-tick spike (`robust_anchor`). The
            # velocity stays the model's own: no measured derivative (10-bit, noisy) enters the
            # free run.
            st.th = robust_anchor(st.th, st.r1, st.r2, st.r3, st.last_measured)
            for c in range(CHANNELS):  # the misfit baseline measures from the anchor on
                st.mb[c] = st.mx1[c] = st.mx2[c] = 0.0
            if self.adapt and st.ticks == LIFT_OFF_TICKS:
                st.goals, st.meas, st.anchor = array("d"), array("d"), (tuple(st.th), tuple(st.w))
            if checking and not st.checking and st.goals is not None:
                st.descent = st.recorded
                st.descent_th = tuple(st.th)
        st.checking = checking
        u_prev = st.u_prev if st.u_prev is not None else u
        st.u_prev = u
        rec = st.goals is not None and st.detected is None and len(st.goals) <= 3 * (MAX_SAMPLES + MARGIN)
        if rec:
            st.goals.extend(u)
            st.meas.extend(y)
        th = st.th
        v = st.w = model.free_velocities(th, st.w, u)
        th = st.th = [th[0] + v[0], th[1] + v[1], th[2] + v[2]]
        r = [th[0] - y[0], th[1] - y[1], th[2] - y[2]]
        st.ticks += 1
        st.last_measured = y
        # the lift-off transient (before the re-anchor) is no spike; once the leg is known to
        # spike, the test only serves the record, while there is one
        if st.ticks > LIFT_OFF_TICKS + 2 and (rec or leg not in self._spiky):
            j = spike_joint(st.r1, st.r2, r, v)
            if j >= 0:
                # The leg decides on two samples from now on if the spike left the range its
                # free descents' residual keeps (the levels' r_max over its margin): a worn
                # potentiometer's 2-tick flicker stays inside it, and the levels, set on that
                # noise, already pass over it (docs/design/oe-estimator.md, "A worn sensor's
                # flicker is no spike").
                if abs(st.r1[j]) * R_MAX_SAFETY > self.levels(leg)[2][j]:
                    self._spiky.add(leg)
                n = len(st.meas) if rec else 0
                if n >= 6:
                    # The last tick's reading was a spike, not what the leg did: the record the
                    # adaptation learns from (and sets own levels on) takes it halfway between
                    # its neighbours' residuals, so no spike is fitted or widens a level.
                    st.meas[n - 6 + j] += st.r1[j] - 0.5 * (st.r2[j] + r[j])
        st.r3, st.r2, st.r1 = st.r2, st.r1, r
        contact = False
        if checking:
            lv = st.levels
            if lv is None:  # the descent's first tick
                lv = st.levels = self._descent_levels(leg, st)
            drift, h, r_max, push = lv
            persist = leg in self._spiky
            d = lever_signed_reach(r, v, th, self._lf, self._a_f, self._a_t)
            # Along the descent h and r_max are at most the trained ones of this descent tick,
            # widened as the swing's are: what free descents did from this tick on
            # (`oe_decision.level_profiles`). The swing's own levels stay an upper bound.
            h_by_tick = self._h_by_tick
            if h_by_tick is not None:
                row = st.dticks
                if row > self._last_row:
                    row = self._last_row
                wide = st.widening
            st.dticks += 1
            for j in self._checked:
                if MISFIT_RATE is None:
                    x = d[j]
                else:
                    rate = MISFIT_RATE * drift[j]
                    rate = catchup_rate(rate if rate < MISFIT_RATE_MAX else MISFIT_RATE_MAX, v[j], u[j] - u_prev[j])
                    x = misfit_step(st, j, d[j], rate)
                hj, rj = h[j], r_max[j]
                if h_by_tick is not None:
                    a = wide * h_by_tick[j][row]
                    if a < hj:
                        hj = a
                    a = wide * self._r_max_by_tick[j][row]
                    if a < rj:
                        rj = a
                if confirm_step(st, j, x, d[j + 3], drift[j], hj, rj, persist):
                    contact = True
            if push is not None and not st.push_off:
                p, reach = upward_push_reach(r, v, th, self._a_f, self._a_t)
                if confirm_step(st, 3, p, reach, push[0], push[1], push[2], persist):
                    contact = True
                # The push reads both joints as one force, which only holds where the model fits
                # the leg: once this descent has shown, on PUSH_MISMATCH_TICKS ticks, a joint's
                # residual the way no contact turns it, beyond the largest free one its levels were
                # set on, while the push read up, the push test is off for the rest of the swing. A
                # bump's edge turns the tibia so too, but its push shows sooner; a misfit that the
                # other joint's cancels in the push (a band on each: the femur's lead reads down)
                # leaves the test on (docs/design/oe-estimator.md, "A leg suddenly off its model").
                base_r_max = st.base[2]
                if p > 0.0 and (R_MAX_SAFETY * d[1] < -base_r_max[1] or R_MAX_SAFETY * d[2] < -base_r_max[2]):
                    st.off_ticks += 1
                    if st.off_ticks >= PUSH_MISMATCH_TICKS:
                        st.push_off = True
            if contact:
                st.contact = True
            if contact and st.goals is not None and st.detected is None:
                st.detected = st.recorded - 1
                if self._worker is not None and self.adapt:
                    self._hand_over(leg, st)
        if self.adapt:
            ad = self._adapt.get(leg)
            if ad is not None and ad.busy:
                ad.work()
        return Estimate(tuple(th), tuple(r), contact)

    def update_continuous(self, leg: int, goal: np.ndarray, measured: np.ndarray, checking: bool) -> Estimate:
        """One tick of any motion of `leg`, with no swing boundary needed (`scarab detect`): the
        free run from the last `start_swing` on, the decision on every checked tick, a contact
        held until the leg is free again. O(1), in floats.

        * Both ways: an obstacle can push a link from any side (a bar above the femur, met as it
          rises, turns the femur against its foot lever), so femur and tibia are also tested
          counted the other way (channels BACK + j): a sample beyond r_max, the largest free
          residual, is a contact; no CUSUM there, where a model that misfits one way would
          accumulate its misfit into false alarms.
        * Held: from a detection on, the flag stays and the model tracks the leg: each tick it
          starts from the last measurement (position; the velocity stays the model's own), so
          the residual is what one tick of free motion from where the leg is would give. A
          blocked leg keeps it large (the goal pulls, the leg stays); once it is within the free
          drift on every checked joint for RELEASE_TICKS ticks in a row, the leg moves as a free
          one does: the flag releases and the decision restarts from zero, so the next contact
          is found as the first was.
        * Catching up: after a release, while a joint is more than E_FULL from its goal (the
          drive saturated: the leg fell behind while held, the regime the free run fits worst),
          the model keeps starting from each measurement and the decision runs on that one-tick
          residual; then the free run goes on from there, re-anchored on the leg.
        * No lift-off or descent re-anchor: no swing, so no known free instant but the start.
        * The levels are the trained ones (no widening, no own levels); no adaptation record.
        Why held rather than sticky: in the gait a detection ends the swing, so the flag never
        needs to come back; on a continuous trajectory the free run alone would stay off the
        leg long after lift-off (the leg lags its goal while it catches up)
        (docs/design/oe-estimator.md, "Continuous mode")."""
        st = self._legs.get(leg)
        if st is None:
            self.start_swing(leg, measured, goal)
            st = self._legs[leg]
        model = self._model(leg)
        y = measured.tolist() if isinstance(measured, np.ndarray) else [float(v) for v in measured]
        u = goal.tolist() if isinstance(goal, np.ndarray) else [float(v) for v in goal]
        th = st.last_measured if st.held or st.catchup else st.th
        for j in self._unchecked:
            # A joint outside the decision runs one tick from its last reading, from rest: a
            # model's free run of a joint it does not check may be unstable (a velocity gain
            # above 1: harmless over a swing, a runaway to inf over a long log). No other joint
            # reads its state (`free_velocities`), so the decision does not change.
            th[j] = st.last_measured[j]
            st.w[j] = 0.0
        v = st.w = model.free_velocities(th, st.w, u)
        th = st.th = [th[0] + v[0], th[1] + v[1], th[2] + v[2]]
        r = [th[0] - y[0], th[1] - y[1], th[2] - y[2]]
        st.ticks += 1
        st.last_measured = y
        if not checking:
            return Estimate(tuple(th), tuple(r), st.held)
        drift, h, r_max = self._trained_levels
        if st.held:
            calm = True
            for j in self._checked:
                if r[j] > drift[j] or -r[j] > drift[j]:
                    calm = False
            st.calm = st.calm + 1 if calm else 0
            if st.calm >= RELEASE_TICKS:
                st.held = False
                st.calm = 0
                _clear_decision(st)
                st.catchup = True
            return Estimate(tuple(th), tuple(r), st.held)
        if st.catchup:
            caught = True
            for j in range(3):
                e = u[j] - y[j]
                if e > E_FULL or -e > E_FULL:
                    caught = False
            if caught:
                st.catchup = False
        persist = leg in self._spiky
        d = lever_signed_reach(r, v, th, self._lf, self._a_f, self._a_t)
        contact = False
        for j in self._checked:
            if confirm_step(st, j, d[j], d[j + 3], drift[j], h[j], r_max[j], persist):
                contact = True
            # the other way: a blow beyond the largest free residual only (no accumulation)
            if j and self.both_ways and confirm_step(st, BACK + j, -d[j], d[j + 3], drift[j], math.inf, r_max[j],
                                                     persist):
                contact = True
        if contact:
            st.held = True
            st.calm = 0
            st.episodes += 1
        return Estimate(tuple(th), tuple(r), contact)

    def episodes(self, leg: int) -> int:
        """Continuous mode: contacts of `leg` detected since its last `start_swing`."""
        st = self._legs.get(leg)
        return 0 if st is None else st.episodes


def _clear_decision(st: _LegState) -> None:
    """Every channel's decision state back to that of a fresh start, in place (no allocation)."""
    for c in range(CHANNELS):
        st.cusum[c] = st.cusum0[c] = 0.0
        st.x1[c] = st.x2[c] = st.x3[c] = 0.0
        st.s1[c] = st.s2[c] = st.s3[c] = 0.0
        st.over1[c] = st.over2[c] = False
        st.pend[c] = 0
        st.ref[c] = st.reach1[c] = 0.0


# --- swings recorded in the air: calibrating a model on the robot's own free motion -------------

NEVER = Calibration(np.zeros(3), np.full(3, np.inf), np.full(3, np.inf), np.zeros(3, dtype=bool))
HOLDOUT_EVERY = 3  # every third swing is held out of the fit: the decision levels are set on those
ADAPT_PASSES = 2  # times the fit swings are replayed through the adaptation


@dataclass(frozen=True)
class RecordedSwing:
    """One swing in the air as a scarab-log v1 segment holds it: row k is the goal sent in tick k
    and the position read in tick k, before that goal acted; from row `descent` on the goals
    descend and the gait checks for contact (`gait.air_swings.AirSwing.descending`)."""

    goals: np.ndarray  # (T, 3) rad
    meas: np.ndarray  # (T, 3) rad
    descent: int


def replace_calibration(model: FreeRunModel, calibration: Calibration) -> FreeRunModel:
    return FreeRunModel(model.params, model.grav, calibration, model.meta, model.psi_rms, model.leg, model.provenance)


def replay_swing(model: FreeRunModel, swing: RecordedSwing, lever: FootLever | None = None):
    """Run a recorded swing through the estimator exactly as the gait feeds it (row k's goal is
    in force until row k + 1's measurement; no decision, no adaptation) -> (residuals expected -
    measured over the descent (D, 3), their touchdown directions `FootLever.directions` (D, 3),
    the swing's free segment from the lift-off re-anchor for the adaptation, or None)."""
    lever = lever or default_lever()
    probe = FreeRunEstimator(replace_calibration(model, NEVER), adapt=True, lever=lever)
    probe.start_swing(0, swing.meas[0], swing.goals[0])
    res, dirs = [], []
    for k in range(len(swing.goals) - 1):
        checking = k >= swing.descent
        est = probe.update(0, swing.goals[k], swing.meas[k + 1], checking)
        if checking:
            res.append(est.error)
            dirs.append(lever.directions(est.expected))
    empty = np.zeros((0, 3))
    return (np.array(res) if res else empty, np.array(dirs) if dirs else empty,
            probe._legs[0].whole_segment())


def descent_residuals(model: FreeRunModel, swings, lever: FootLever | None = None):
    """Residuals and touchdown directions over the descent of each swing: what
    `oe_decision.calibrate` takes."""
    res, dirs = [], []
    for swing in swings:
        r, d, _ = replay_swing(model, swing, lever)
        if len(r):
            res.append(r)
            dirs.append(d)
    if not res:
        raise ValueError("no swing descents: not swings in the air")
    return res, dirs


def split_swings(n: int, holdout_every: int = HOLDOUT_EVERY) -> tuple[list[int], list[int]]:
    """(fit, held out) swing indices: every `holdout_every`-th swing held out, spread over the
    whole recording (a servo that warms up or a leg that settles shows in both parts)."""
    held = [i for i in range(n) if i % holdout_every == holdout_every - 1]
    return [i for i in range(n) if i % holdout_every != holdout_every - 1], held


@dataclass(frozen=True)
class SwingCalibration:
    model: FreeRunModel  # the adapted parameters and the levels set on the held-out swings
    fit: list  # indices of the swings the parameters were adapted on
    held_out: list  # indices of the swings the levels were set on
    stats: dict  # adaptation counts, held-out descent RMS of the base and the adapted model


def calibrate_on_swings(base: FreeRunModel, swings, lever: FootLever | None = None, *,
                        holdout_every: int = HOLDOUT_EVERY, passes: int = ADAPT_PASSES) -> SwingCalibration:
    """Calibrate `base` on one leg's swings in the air, with the robot half's own numpy fitting:
    the online adaptation (`SwingReplayAdaptation`, the same bounds and acceptance rule) replays
    the fit swings `passes` times from the base parameters; the decision levels are then
    `calibrate`d on the held-out swings' descents, run by the adapted model that never saw them
    (out of sample, as the trained levels are). The base's psi_rms and checked joints are kept."""
    lever = lever or default_lever()
    fit, held = split_swings(len(swings), holdout_every)
    if not fit or not held:
        raise ValueError(f"need at least {holdout_every} swings to fit on some and set the levels on others, got {len(swings)}")
    segments = [seg for i in fit if (seg := replay_swing(base, swings[i], lever)[2]) is not None]
    ad = SwingReplayAdaptation(LegModel(base.params, base.grav), base.psi_rms)
    for _ in range(passes):
        for seg in segments:
            ad.submit(seg)
            ad.finish()
    adapted = FreeRunModel(np.array(ad.accepted.rows), base.grav, None, psi_rms=base.psi_rms, leg=base.leg)
    res, dirs = descent_residuals(adapted, [swings[i] for i in held], lever)
    checked = base.calibration.checked if base.calibration is not None else (False, True, True)
    adapted.calibration = calibrate(res, dirs, checked, by_tick=True)
    base_res, _ = descent_residuals(base, [swings[i] for i in held], lever)
    rms = lambda rs: np.sqrt(np.mean(np.concatenate(rs) ** 2, axis=0)).tolist()  # noqa: E731
    stats = {**ad.stats, "segments": len(segments), "passes": passes,
             "held_out_descent_samples": int(sum(len(r) for r in res)),
             "held_out_rms_base": rms(base_res), "held_out_rms": rms(res)}
    return SwingCalibration(adapted, fit, held, stats)


def time_update(model: FreeRunModel, n: int = 2000, *, adapting: bool = True, repeats: int = 5,
                clock: str = "wall") -> float:
    """Median microseconds per `FreeRunEstimator.update` of one leg, over `repeats` runs of n
    calls: swings of 100 ticks on a moving goal (80 ascending, 20 checked), the leg 3 mrad off
    the model (a changed leg). adapting=True: adaptation on, so most calls also replay a finished
    swing (the first swing's calls have none; steady state ~3/4 of the calls do work).
    clock="cpu": process CPU time instead of wall time (for a loaded machine)."""
    from estimator.freerun import time_update as _time

    est = FreeRunEstimator(model, adapt=adapting)
    q = np.array([0.0, 0.3, -0.3])
    goals = [q + np.array([0.1 * np.sin(0.05 * i), 0.2 * np.sin(0.03 * i), 0.2 * np.sin(0.04 * i)])
             for i in range(100)]
    state = {"k": 0, "meas": q}

    def call():
        k = state["k"] % 100
        state["k"] += 1
        if k == 0:
            est.start_swing(0, state["meas"], goals[0])
        e = est.update(0, goals[k], state["meas"], k >= 80)
        state["meas"] = np.add(e.expected, 0.003)

    for _ in range(200):  # two swings: the adaptation's queue is in its steady state
        call()
    return 1e6 * _time(call, n, repeats, clock)
