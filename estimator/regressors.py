"""The seed thesis's one-step regressors (eq. 14) and their contact estimator.

    q(t+1) = f(u(t-n+1), ..., u(t), q(t-n+1), ..., q(t))

per leg, with u the goals and q the measured positions of its joints and n the history size
(the seed settled on n = 5). Kinds: linear, poly (degree-2 products), relu (sklearn MLP).
sklearn only trains; prediction runs in plain numpy from the exported weights, so a saved
model is a handful of arrays (model_store) and one leg-prediction takes microseconds.

Kinds, features, windows and decision margins: docs/design/regressors.md.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from estimator import model_store
from gait.contact import Estimate
from gait.robot import JOINT_NAMES
from hal.ax12 import RAD_PER_TICK

KINDS = ("linear", "poly", "relu")
DEFAULT_HISTORY = 5
DEFAULT_HIDDEN = 100
MARGIN_QUANTILE = 0.999
MARGIN_FACTOR = 1.5
MIN_MARGIN = 2 * RAD_PER_TICK
JOINT_RANGE = 2.62  # rad, +-150 deg: free-run feedback is clipped here so divergence stays finite
MIN_SAMPLES = 20


# --- features --------------------------------------------------------------------------------


def window_features(goals: np.ndarray, meas: np.ndarray, history: int) -> np.ndarray:
    """(L, J) goals and measurements of one contiguous segment -> (L-n+1, 2nJ) windows, the
    row i being the window that ends at sample i+n-1."""
    goals, meas = np.asarray(goals, dtype=float), np.asarray(meas, dtype=float)
    length, j = goals.shape
    if length < history:
        return np.empty((0, 2 * history * j))
    # sliding_window_view puts the window axis last: (L-n+1, J, n) -> time-major (L-n+1, n*J)
    u = np.lib.stride_tricks.sliding_window_view(goals, history, axis=0).transpose(0, 2, 1)
    q = np.lib.stride_tricks.sliding_window_view(meas, history, axis=0).transpose(0, 2, 1)
    return np.concatenate([u.reshape(len(u), -1), q.reshape(len(q), -1)], axis=1)




def _poly2(x: np.ndarray, iu: np.ndarray, ju: np.ndarray) -> np.ndarray:
    """[x, x_i * x_j for i <= j] along the last axis (degree-2 features without the bias)."""
    return np.concatenate([x, x[..., iu] * x[..., ju]], axis=-1)


# --- numpy predictors -------------------------------------------------------------------------


class _Linear:
    def __init__(self, w: np.ndarray, b: np.ndarray):
        self.w, self.b = w, b  # (J, F), (J,)
        self._wt = np.ascontiguousarray(w.T)

    def __call__(self, x: np.ndarray) -> np.ndarray:
        return x @ self._wt + self.b

    def arrays(self) -> dict[str, np.ndarray]:
        return {"w": self.w, "b": self.b}


class _Poly2(_Linear):
    """OLS on [x, x_i x_j (i <= j)], evaluated as x W_lin + x^T Q_o x: the same numbers as the
    feature expansion without building its F(F+1)/2 columns (10x faster in batch)."""

    def __init__(self, w: np.ndarray, b: np.ndarray, n_inputs: int):
        self.w, self.b = w, b  # exported in the feature layout of `_poly2`
        f, j = n_inputs, len(b)
        iu, ju = np.triu_indices(f)
        quad = np.zeros((j, f, f))
        quad[:, iu, ju] = w[:, f:]
        self._wt = np.ascontiguousarray(w[:, :f].T)
        self._q = np.ascontiguousarray(quad.transpose(1, 0, 2).reshape(f, j * f))  # [i, o*F + k]
        self._shape = (j, f)

    def __call__(self, x: np.ndarray) -> np.ndarray:
        t = (x @ self._q).reshape(x.shape[:-1] + self._shape)
        return x @ self._wt + self.b + (t * x[..., None, :]).sum(axis=-1)


class _Relu:
    def __init__(self, x_mean, x_scale, w1, b1, w2, b2, y_mean, y_scale):
        self.x_mean, self.x_scale = x_mean, x_scale
        self.w1, self.b1, self.w2, self.b2 = w1, b1, w2, b2  # (F, H), (H,), (H, J), (J,)
        self.y_mean, self.y_scale = y_mean, y_scale

    def __call__(self, x: np.ndarray) -> np.ndarray:
        h = np.maximum((x - self.x_mean) / self.x_scale @ self.w1 + self.b1, 0.0)
        return (h @ self.w2 + self.b2) * self.y_scale + self.y_mean

    def arrays(self) -> dict[str, np.ndarray]:
        names = ("x_mean", "x_scale", "w1", "b1", "w2", "b2", "y_mean", "y_scale")
        return {n: getattr(self, n) for n in names}


def _predictor_from_arrays(kind: str, s: model_store.StoredModel, n_in: int, j: int, where: str):
    if kind == "linear":
        return _Linear(s.array("w", (j, n_in), where), s.array("b", (j,), where))
    if kind == "poly":
        n_feat = n_in + n_in * (n_in + 1) // 2
        return _Poly2(s.array("w", (j, n_feat), where), s.array("b", (j,), where), n_in)
    hidden = s.array("w1", (n_in, None), where).shape[1]
    return _Relu(
        s.array("x_mean", (n_in,), where), s.array("x_scale", (n_in,), where),
        s.array("w1", (n_in, hidden), where), s.array("b1", (hidden,), where),
        s.array("w2", (hidden, j), where), s.array("b2", (j,), where),
        s.array("y_mean", (j,), where), s.array("y_scale", (j,), where),
    )


# --- the model ---------------------------------------------------------------------------------


@dataclass(eq=False)
class OneStepRegressor:
    """A trained f of eq. 14 for one plant (a leg, or a bench), predicting in numpy."""

    kind: str
    history: int
    joints: tuple[str, ...]
    predictor: Any = field(repr=False)
    margins: np.ndarray  # (J,) default decision margins, rad
    leg: str | None = None
    data_sha256: str | None = None
    training: dict = field(default_factory=dict)

    @property
    def n_inputs(self) -> int:
        return 2 * self.history * len(self.joints)

    def predict(self, x: np.ndarray) -> np.ndarray:
        """Batch: (M, 2nJ) feature rows -> (M, J) next positions."""
        return self.predictor(np.asarray(x, dtype=float))

    def predict_next(self, goals: np.ndarray, meas: np.ndarray) -> np.ndarray:
        """One step: the last n goals and measurements, (n, J) oldest first -> q(t+1), (J,)."""
        return self.predictor(np.concatenate((np.ravel(goals), np.ravel(meas))))

    def predict_segment(self, goals: np.ndarray, meas: np.ndarray, mode: str = "one_step",
                        horizon: int | None = None) -> np.ndarray:
        """Predictions of meas[k] for one contiguous segment, NaN for the n warm-up rows.

        one_step: from the measured history (the seed's evaluation and deployment).
        free_run: the model's own predictions replace the measurements after the warm-up;
        with `horizon`, the history is reset from the measurements every `horizon` steps.
        """
        goals, meas = np.asarray(goals, dtype=float), np.asarray(meas, dtype=float)
        n, (length, j) = self.history, meas.shape
        pred = np.full((length, j), np.nan)
        if length <= n:
            return pred
        if mode == "one_step":
            pred[n:] = self.predict(window_features(goals, meas, n)[:-1])
            return pred
        if mode != "free_run":
            raise ValueError(f"mode must be 'one_step' or 'free_run', got {mode!r}")
        fed = meas.copy()
        for k in range(n, length):
            if horizon and (k - n) % horizon == 0:
                fed[k - n : k] = meas[k - n : k]
            y = np.clip(self.predict_next(goals[k - n : k], fed[k - n : k]), -JOINT_RANGE, JOINT_RANGE)
            pred[k] = fed[k] = y
        return pred

    # --- persistence ---
    def save(self, path: str | Path) -> None:
        model_store.save_model(
            path, kind=self.kind, arrays={**self.predictor.arrays(), "margins": self.margins},
            joints=self.joints, history=self.history, leg=self.leg,
            data_sha256=self.data_sha256, training=self.training,
        )

    @classmethod
    def load(cls, path: str | Path, kind: str | None = None) -> "OneStepRegressor":
        return cls.from_stored(model_store.load_model(path, kind), str(path))

    @classmethod
    def from_stored(cls, s: model_store.StoredModel, where: str = "model") -> "OneStepRegressor":
        model_store.require_kind(s, KINDS, where, family="regressor")
        if s.history < 1:
            raise model_store.ModelFormatError(f"{where}: history {s.history} must be >= 1")
        j = len(s.joints)
        predictor = _predictor_from_arrays(s.kind, s, 2 * s.history * j, j, where)
        margins = s.array("margins", (j,), where)
        if (margins <= 0).any():
            raise model_store.ModelFormatError(f"{where}: margins must be positive")
        return cls(s.kind, s.history, s.joints, predictor, margins, s.leg, s.data_sha256, s.training)








# --- the contact estimator ---------------------------------------------------------------------


class RegressorEstimator:
    """A one-step regressor as a `ContactEstimator` (the seed's deployment).

    Per leg it keeps the last n (goal, measured) pairs. At tick k it receives the goal in
    force during the last tick, u(k-1), and the new measurement q(k): the pair (u(k-1), q(k-1))
    enters the history and the regressor's q(k) is the expected position. Contact when
    |expected - measured| of a checked joint exceeds its margin. A swing start fills the
    history with the current (goal, measured) pair - the leg has been standing there.
    """

    def __init__(self, model: OneStepRegressor, margins=None, checked=None, name: str | None = None):
        if tuple(model.joints) != JOINT_NAMES:
            raise ValueError(f"a leg estimator needs joints {JOINT_NAMES}, the model has {model.joints}")
        self.model = model
        self.margins = np.array(model.margins if margins is None else margins, dtype=float)
        self.checked = np.ones(3, dtype=bool) if checked is None else np.array(checked, dtype=bool)
        if self.margins.shape != (3,) or not (self.margins > 0).all() or self.checked.shape != (3,):
            raise ValueError("margins must be 3 positive numbers and checked 3 booleans")
        self.name = name or model.kind
        self._x: dict[int, np.ndarray] = {}  # per leg: the feature row [u window, q window]
        self._last: dict[int, np.ndarray] = {}

    def start_swing(self, leg: int, measured: np.ndarray, goal: np.ndarray) -> None:
        n = self.model.history
        self._x[leg] = np.concatenate([np.tile(np.asarray(goal, dtype=float), n),
                                       np.tile(np.asarray(measured, dtype=float), n)])
        self._last[leg] = np.array(measured, dtype=float)

    def update(self, leg: int, goal: np.ndarray, measured: np.ndarray, checking: bool) -> Estimate:
        if leg not in self._last:
            self.start_swing(leg, measured, goal)
        x, nj = self._x[leg], 3 * self.model.history
        # shift both windows by one pair and append (u(k-1), q(k-1)); numpy copies overlaps safely
        x[: nj - 3], x[nj : 2 * nj - 3] = x[3:nj], x[nj + 3 :]
        x[nj - 3 : nj], x[2 * nj - 3 :] = goal, self._last[leg]
        expected = self.model.predictor(x)
        measured = np.array(measured, dtype=float)
        self._last[leg] = measured
        error = expected - measured
        contact = bool(checking and (self.checked & (np.abs(error) > self.margins)).any())
        return Estimate(expected, error, contact)
