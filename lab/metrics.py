"""Prediction-error metrics of the seed thesis (eqs. 11-13), one-step and free-run.

    RMSE(x, y)  = sqrt(mean((x - y)^2))            eq. 11/12, per joint (column)
    cRMSE(X, Y) = sum over joints of RMSE          eq. 13

A model here is anything with `joints` and `predict_segment(goals, meas, mode, horizon)`
returning predictions of meas (NaN where it cannot predict, e.g. the warm-up history):
the regressors (`OneStepRegressor`) and the analytic model (`DynamicModel`). Errors are pooled
over the log's contiguous segments; a model never predicts across a time gap.

  one_step   every prediction starts from the measured past (how the seed scored Table 4)
  free_run   the model runs on the goals alone after its warm-up (`horizon`: it restarts from
             the measurement every `horizon` ticks - a truncated simulation, e.g. a swing)

The gap between the two is the point of reference contact-and-gap.md section B: a one-step
regressor can score well while drifting when run free.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol

import numpy as np

from lab.logio import JointLog


class SequenceModel(Protocol):
    joints: tuple[str, ...]

    def predict_segment(self, goals: np.ndarray, meas: np.ndarray, mode: str = "one_step",
                        horizon: int | None = None) -> np.ndarray: ...


def rmse(estimated, real):
    """RMSE (eq. 11/12): (J,) per column of (N, J) signals, a float for (N,); rows with a NaN
    (where a model does not predict) are skipped."""
    x, y = np.asarray(estimated, dtype=float), np.asarray(real, dtype=float)
    if x.shape != y.shape:
        raise ValueError(f"shapes differ: {x.shape} vs {y.shape}")
    d = x - y
    if d.ndim == 1:
        d = d[:, None]
    d = d[np.isfinite(d).all(axis=1)]
    if len(d) == 0:
        raise ValueError("no finite sample pairs to compare")
    out = np.sqrt(np.mean(d * d, axis=0))
    return out if np.ndim(estimated) > 1 else float(out[0])


def crmse(estimated, real) -> float:
    """Cumulative RMSE (eq. 13): the sum of the per-column RMSEs."""
    return float(np.sum(rmse(estimated, real)))


@dataclass(frozen=True)
class PredictionScore:
    mode: str
    horizon: int | None
    joints: tuple[str, ...]
    rmse: tuple[float, ...]  # rad per joint
    crmse: float  # rad
    samples: int

    def as_dict(self) -> dict:
        return {"mode": self.mode, "horizon": self.horizon, "joints": list(self.joints),
                "rmse": list(self.rmse), "crmse": self.crmse, "samples": self.samples}


def _check(model: SequenceModel, log: JointLog) -> None:
    if tuple(model.joints) != tuple(log.joints):
        raise ValueError(f"model joints {tuple(model.joints)} differ from the log's {log.joints}")
    if len(log.legs()) > 1:
        raise ValueError("the log interleaves several legs; select one leg first")


def predictions(model: SequenceModel, log: JointLog, mode: str = "one_step",
                horizon: int | None = None) -> np.ndarray:
    """(N, J) predictions of log.meas, segment by segment (NaN where the model cannot predict)."""
    _check(model, log)
    pred = np.full(log.meas.shape, np.nan)
    for a, b in log.segment_bounds():
        pred[a:b] = model.predict_segment(log.set[a:b], log.meas[a:b], mode, horizon)
    return pred


def prediction_residuals(model: SequenceModel, log: JointLog, mode: str = "one_step",
                         horizon: int | None = None) -> np.ndarray:
    """(M, J) predicted - measured over the rows the model predicts."""
    r = predictions(model, log, mode, horizon) - log.meas
    return r[np.isfinite(r).all(axis=1)]


def prediction_score(model: SequenceModel, log: JointLog, mode: str = "one_step",
                     horizon: int | None = None) -> PredictionScore:
    r = prediction_residuals(model, log, mode, horizon)
    per = rmse(r, np.zeros_like(r))
    return PredictionScore(mode, horizon, tuple(log.joints), tuple(float(v) for v in per),
                           float(per.sum()), int(len(r)))


def one_step_vs_free_run(model: SequenceModel, log: JointLog, horizon: int | None = None) -> dict[str, PredictionScore]:
    """Both scores side by side, so a near-identity one-step model stays visible."""
    return {"one_step": prediction_score(model, log, "one_step"),
            "free_run": prediction_score(model, log, "free_run", horizon)}
