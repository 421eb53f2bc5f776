"""Estimators by name (DESIGN section 5.2): `KIND` or `KIND:MODEL_FILE[,MODEL_FILE...]`.

Kinds: threshold (no model file), dynamic (optional calibrated file from `fit_dynamic`),
linear (alias ols), poly, relu (the seed's regressors; a model file is required), oe (our
free-run estimator, `estimator.oe`; without a file, the model shipped in the package, trained
on the vanilla dataset: `DEFAULT_OE_MODEL`). A model file belongs to one leg;
give one file to use it for all six legs (the seed trained on one leg and found the legs alike),
or six files, one per leg, each naming its leg in its metadata.
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from estimator import model_store
from estimator.adaptation_worker import shared_worker
from estimator.dynamic import DynamicEstimator, DynamicModel
from estimator.oe import FreeRunEstimator, FreeRunModel
from estimator.regressors import OneStepRegressor, RegressorEstimator
from estimator.threshold import ThresholdEstimator
from gait.contact import ContactEstimator, Estimate
from gait.robot import LEG_NAMES, Robot

KINDS = ("threshold", "dynamic", "linear", "poly", "relu", "oe")
ALIASES = {
    "ols": "linear",
    # The estimator the project recommends: our output-error estimator with online adaptation,
    # the one that meets the contact benchmark's criteria on every leg modification
    # (docs/design/contact-benchmark.md). `dynamic` stays better on the block trials T1-T6.
    "recommended": "oe",
}
NEEDS_MODEL = ("linear", "poly", "relu")
# Trained by `scarab train vanilla.csv --kind oe --air-swings 60 --seed 0` on the seed's vanilla
# dataset (LF, on the block); see estimator/models/README.md.
DEFAULT_OE_MODEL = Path(__file__).with_name("models") / "oe-vanilla.model"
# Online adaptation of oe (estimator.freerun_adapt) is on: unadapted, the rubber-band legs'
# touchdowns come late (docs/design/contact-benchmark.md). FreeRunEstimator(model, adapt=False)
# is the unadapted model.
OE_ADAPT = True
NO_MODEL = ("threshold",)


class EstimatorSpecError(ValueError):
    """An estimator name or model file that cannot be used; one clear line."""


@dataclass(frozen=True)
class EstimatorSpec:
    kind: str  # canonical kind (aliases resolved)
    files: tuple[Path, ...]
    text: str  # as given


def resolve_kind(name: str) -> str:
    kind = ALIASES.get(name, name)
    if kind not in KINDS:
        known = ", ".join(KINDS + tuple(ALIASES))
        raise EstimatorSpecError(f"unknown estimator kind {name!r}; kinds are {known}")
    return kind


def parse_spec(spec: str) -> EstimatorSpec:
    text = spec.strip()
    name, sep, rest = text.partition(":")
    kind = resolve_kind(name.strip())
    files = tuple(Path(p.strip()) for p in rest.split(",")) if sep else ()
    if sep and (not files or any(not str(p) or str(p) == "." for p in files)):
        raise EstimatorSpecError(f"estimator {text!r}: empty model file name after ':'")
    if kind in NO_MODEL and files:
        raise EstimatorSpecError(f"estimator {text!r}: {kind} takes no model file")
    if kind in NEEDS_MODEL and not files:
        raise EstimatorSpecError(f"estimator {text!r}: {kind} needs a model file ({name}:MODEL_FILE, from 'scarab train')")
    if len(files) not in (0, 1, len(LEG_NAMES)):
        raise EstimatorSpecError(f"estimator {text!r}: give one model file for all legs or {len(LEG_NAMES)}, one per leg; got {len(files)}")
    return EstimatorSpec(kind, files, text)


class PerLegEstimator:
    """Routes each leg's calls to that leg's estimator (a ContactEstimator itself)."""

    def __init__(self, estimators: list[ContactEstimator] | tuple[ContactEstimator, ...], name: str):
        if len(estimators) != len(LEG_NAMES):
            raise ValueError(f"need {len(LEG_NAMES)} estimators, got {len(estimators)}")
        self.estimators = tuple(estimators)
        self.name = name

    def start_swing(self, leg: int, measured: np.ndarray, goal: np.ndarray) -> None:
        self.estimators[leg].start_swing(leg, measured, goal)

    def update(self, leg: int, goal: np.ndarray, measured: np.ndarray, checking: bool) -> Estimate:
        return self.estimators[leg].update(leg, goal, measured, checking)


def _load(kind: str, path: Path):
    if not path.is_file():
        raise EstimatorSpecError(f"{path}: model file not found")
    try:
        stored = model_store.load_model(path, kind)
        if kind == "dynamic":
            return DynamicModel.from_stored(stored, str(path))
        if kind == "oe":
            return FreeRunModel.from_stored(stored, str(path))
        return OneStepRegressor.from_stored(stored, str(path))
    except model_store.ModelFormatError as exc:
        raise EstimatorSpecError(str(exc)) from None


def _leg_estimator(kind: str, model, offload: bool = False) -> ContactEstimator:
    try:
        if kind == "dynamic":
            return DynamicEstimator(model)
        if kind == "oe":
            return FreeRunEstimator(model, adapt=OE_ADAPT, worker=shared_worker() if offload else None)
        return RegressorEstimator(model)
    except ValueError as exc:
        raise EstimatorSpecError(f"{kind} model: {exc}") from None


def make_estimator(spec: str, robot: Robot, *, offload_adaptation: bool = False) -> ContactEstimator:
    """The ContactEstimator named by `spec` for `robot`; raises EstimatorSpecError.
    offload_adaptation: online adaptation runs in a child process (the daemon: nothing but the
    decision on the control thread), not inside each update (lockstep runs)."""
    s = parse_spec(spec)
    if s.kind == "threshold":
        return ThresholdEstimator()
    if s.kind == "dynamic" and not s.files:
        model = DynamicModel.from_robot(robot)
        return PerLegEstimator([DynamicEstimator(model) for _ in LEG_NAMES], "dynamic")
    if s.kind == "oe" and not s.files:
        model = _load("oe", DEFAULT_OE_MODEL)
        return PerLegEstimator([_leg_estimator("oe", model, offload_adaptation) for _ in LEG_NAMES], "oe")
    models = [_load(s.kind, p) for p in s.files]
    name = f"{s.kind}:{','.join(str(p) for p in s.files)}"
    if len(models) == 1:
        return PerLegEstimator([_leg_estimator(s.kind, models[0], offload_adaptation) for _ in LEG_NAMES], name)
    by_leg: dict[str, ContactEstimator] = {}
    for path, model in zip(s.files, models):
        if model.leg not in LEG_NAMES:
            raise EstimatorSpecError(f"{path}: the model names no leg; with several files each must belong to one leg")
        if model.leg in by_leg:
            raise EstimatorSpecError(f"{path}: a second model for leg {model.leg}")
        by_leg[model.leg] = _leg_estimator(s.kind, model, offload_adaptation)
    return PerLegEstimator([by_leg[leg] for leg in LEG_NAMES], name)
