"""Contact benchmark: the estimators under test, each learned one trained on vanilla data only.

"Vanilla" is the unmodified leg. The seed's regressors (linear, poly, relu) are trained as in
`scarab experiment` (history 5, the training half of the Table 3 vanilla dataset, LF). Our `oe`
is trained by its own trainer (`train_free_run`) on the same vanilla half plus swings in the air
of the unmodified LF leg on the block, on whose descents it calibrates its decision. The analytic
`dynamic` model and `threshold` are not trained. One LF model serves all six legs (the seed
found the legs alike).

Trained models are kept in a model directory under the names of what they were trained from (the
data's hash, the trainer's settings and the source of the training code), so a re-run reuses
them and a change of the data or of the training code retrains. Model files are read through
`estimator.model_store` (never unpickled).
"""
from __future__ import annotations

import hashlib
import inspect
import json
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable


from estimator.dynamic import DynamicEstimator, DynamicModel
from lab.logio import JointLog
from lab.metrics import crmse, prediction_score
from estimator.registry import PerLegEstimator
from estimator.regressors import DEFAULT_HIDDEN, DEFAULT_HISTORY, OneStepRegressor, RegressorEstimator
from estimator.threshold import ThresholdEstimator
from gait.contact import ContactEstimator
from gait.robot import LEG_NAMES, Robot

KINDS = ("threshold", "dynamic", "linear", "poly", "relu", "oe")
LABELS = {"threshold": "threshold", "dynamic": "analytic (seed baseline)", "linear": "linear (seed)",
          "poly": "polynomial (seed)", "relu": "ReLU (seed)", "oe": "oe (ours)"}
ADAPTS = ("oe",)  # estimators with online adaptation
TRAIN_LEG = "LF"
AIR_SWING_SEED = 3


@dataclass
class Candidate:
    """One estimator kind under test: how to make a fresh six-leg estimator and score its model."""

    kind: str
    model: object | None
    info: dict = field(default_factory=dict)

    @property
    def label(self) -> str:
        return LABELS[self.kind]

    @property
    def adapts(self) -> bool:
        return self.kind in ADAPTS

    def make(self, adapt: bool = False) -> ContactEstimator:
        """A fresh estimator for all six legs; `adapt` only for estimators that adapt."""
        if self.kind == "threshold":
            return ThresholdEstimator()
        if self.kind == "dynamic":
            per_leg = [DynamicEstimator(self.model) for _ in LEG_NAMES]
        elif self.kind == "oe":
            from estimator.oe import FreeRunEstimator

            per_leg = [FreeRunEstimator(self.model, adapt=adapt) for _ in LEG_NAMES]
        else:
            per_leg = [RegressorEstimator(self.model) for _ in LEG_NAMES]
        return PerLegEstimator(per_leg, self.kind)

    def free_run_crmse(self, log: JointLog, horizon: int, estimator: ContactEstimator | None = None) -> float:
        """cRMSE (rad) of the model run free on the goals of free motion, restarted from the
        measurement every `horizon` ticks (a swing). The threshold estimator's prediction is the
        goal itself. oe is run through its estimator with the check on (nothing measured enters
        its free run); `estimator`: an adapted one instead of a fresh one."""
        if self.kind == "threshold":
            return crmse(log.set, log.meas)
        if self.kind == "oe":
            from lab.experiments.replay import replay, swing_starts

            r = replay(estimator or self.make(), log, TRAIN_LEG, restart_every=horizon)
            keep = ~swing_starts(log, horizon)
            return crmse(r.expected[keep], log.meas[keep])
        return prediction_score(self.model, log, "free_run", horizon).crmse


def adaptation_updates(estimator: ContactEstimator) -> int | None:
    """Adaptation steps taken so far, summed over the legs (None if it does not adapt)."""
    per_leg = getattr(estimator, "estimators", None) or ()
    counts = [e.adaptation_updates(i) for i, e in enumerate(per_leg) if hasattr(e, "adaptation_updates")]
    return int(sum(counts)) if counts else None


def _source_hash(*modules) -> str:
    h = hashlib.sha256()
    for m in modules:
        h.update(inspect.getsource(m).encode())
    return h.hexdigest()


def _model_path(model_dir: Path, kind: str, data_sha: str, settings: dict, code: str) -> Path:
    blob = json.dumps({"kind": kind, "data": data_sha, "settings": settings, "code": code}, sort_keys=True)
    return model_dir / f"{kind}-{hashlib.sha256(blob.encode()).hexdigest()[:16]}.model"


def prepare_candidates(kinds: list[str], robot: Robot, vanilla_train: JointLog, model_dir: Path, *,
                       relu_max_iter: int, air_swings: int, oe_max_nfev: int,
                       say: Callable[[str], None], world=None) -> dict[str, Candidate]:
    """Train (or load from `model_dir`) every learned estimator of `kinds` on vanilla data.
    `world`: the test reality the data came from; the oe's air swings are swung there too (the
    robot's own motion on its block), never in our world."""
    from estimator import regressors
    from lab.training import regressor_fit

    model_dir.mkdir(parents=True, exist_ok=True)
    data_sha = vanilla_train.sha256()
    out: dict[str, Candidate] = {}
    for kind in kinds:
        if kind == "threshold":
            out[kind] = Candidate(kind, None, {"trained_on": None})
            continue
        if kind == "dynamic":
            out[kind] = Candidate(kind, DynamicModel.from_robot(robot),
                                  {"trained_on": None, "note": "seed Table 1/2 parameters, not fitted"})
            continue
        t0 = time.perf_counter()
        if kind == "oe":
            from estimator import freerun, oe
            from lab.training import air_calibration, freerun_fit

            settings = {"air_swings": air_swings, "air_seed": AIR_SWING_SEED, "max_nfev": oe_max_nfev, "leg": TRAIN_LEG}
            code = _source_hash(oe, freerun, freerun_fit, air_calibration)
            path = _model_path(model_dir, kind, data_sha, settings, code)
            cached = path.is_file()
            if cached:
                model = oe.FreeRunModel.load(path)
            else:
                say(f"training oe on vanilla ({len(vanilla_train)} rows + {air_swings} air swings) ...")
                block = None
                if world is not None:
                    from hal.emulator.world import World

                    block = World(world.robot, block=True, variant=world.variant)
                air = air_calibration.collect_air_swings(robot, TRAIN_LEG, air_swings, seed=AIR_SWING_SEED, world=block)
                model = freerun_fit.train_free_run(vanilla_train, robot, air_swings=air, leg=TRAIN_LEG,
                                                   max_nfev=oe_max_nfev)
                model.save(path, data_sha256=data_sha)
        else:
            settings = {"history": DEFAULT_HISTORY, "hidden": DEFAULT_HIDDEN, "max_iter": relu_max_iter,
                        "random_state": 0, "leg": TRAIN_LEG}
            code = _source_hash(regressors, regressor_fit)
            path = _model_path(model_dir, kind, data_sha, settings, code)
            cached = path.is_file()
            if cached:
                model = OneStepRegressor.load(path, kind)
            else:
                say(f"training {kind} on vanilla ({len(vanilla_train)} rows) ...")
                model = regressor_fit.train_regressor(vanilla_train, kind, DEFAULT_HISTORY, leg=TRAIN_LEG,
                                                     hidden=DEFAULT_HIDDEN, random_state=0, max_iter=relu_max_iter)
                model.save(path)
        out[kind] = Candidate(kind, model, {
            "trained_on": f"vanilla training half ({len(vanilla_train)} rows of {TRAIN_LEG})"
                          + (f" + {air_swings} air swings of the unmodified {TRAIN_LEG}" if kind == "oe" else ""),
            "settings": settings, "training_code_sha256": code[:16], "model_file": str(path), "from_cache": cached,
            "train_seconds": None if cached else round(time.perf_counter() - t0, 2)})
    return out
