"""Trains the seed's one-step regressors (estimator.regressors) on a contact-free log.

sklearn fits; the trained weights are exported to the numpy predictors the robot runs, so a
robot install needs no sklearn. Decision margins: eps_j = max(MARGIN_FACTOR *
quantile_{MARGIN_QUANTILE}(|r_j|), MIN_MARGIN) over the one-step training residuals r of joint j.
"""
from __future__ import annotations

import time
import warnings
from typing import Any

import numpy as np

from estimator.regressors import (
    DEFAULT_HIDDEN, DEFAULT_HISTORY, KINDS, MARGIN_FACTOR, MARGIN_QUANTILE, MIN_MARGIN, MIN_SAMPLES,
    OneStepRegressor, _Linear, _Poly2, _poly2, _Relu, window_features,
)
from lab.logio import JointLog


def training_pairs(log: JointLog, history: int) -> tuple[np.ndarray, np.ndarray]:
    """(X, Y): every window that has a successor inside its segment, and that successor."""
    xs, ys = [], []
    for a, b in log.segment_bounds():
        if b - a <= history:
            continue
        x = window_features(log.set[a:b], log.meas[a:b], history)
        xs.append(x[:-1])  # the last window has no q(t+1) in this segment
        ys.append(log.meas[a + history : b])
    j = len(log.joints)
    if not xs:
        return np.empty((0, 2 * history * j)), np.empty((0, j))
    return np.concatenate(xs), np.concatenate(ys)


def residual_margins(residuals: np.ndarray, quantile: float = MARGIN_QUANTILE,
                     factor: float = MARGIN_FACTOR, floor: float = MIN_MARGIN) -> np.ndarray:
    """Per-joint decision margins from contact-free residuals (see the module docstring)."""
    r = np.abs(np.asarray(residuals, dtype=float))
    r = r[np.isfinite(r).all(axis=1)]
    if len(r) == 0:
        raise ValueError("no residuals to derive margins from")
    return np.maximum(factor * np.quantile(r, quantile, axis=0), floor)


def train_regressor(
    log: JointLog,
    kind: str,
    history: int = DEFAULT_HISTORY,
    *,
    leg: str | None = None,
    hidden: int = DEFAULT_HIDDEN,
    random_state: int = 0,
    max_iter: int = 500,
    tol: float = 1e-7,
) -> OneStepRegressor:
    """Fit a regressor on the (contact-free) motion of one leg of `log`."""
    if kind not in KINDS:
        raise ValueError(f"unknown regressor kind {kind!r}; kinds are {', '.join(KINDS)}")
    if history < 1:
        raise ValueError(f"history must be >= 1, got {history}")
    log, leg = log.one_leg(leg, "to train on")
    x, y = training_pairs(log, history)
    if len(x) < MIN_SAMPLES:
        raise ValueError(
            f"only {len(x)} training windows of history {history} in the log; need >= {MIN_SAMPLES}"
        )
    n_in, j = x.shape[1], y.shape[1]
    settings: dict[str, Any] = {"samples": int(len(x))}
    t0 = time.perf_counter()
    if kind in ("linear", "poly"):
        from sklearn.linear_model import LinearRegression

        feats = x if kind == "linear" else _poly2(x, *np.triu_indices(n_in))
        ols = LinearRegression().fit(feats, y)
        w, b = np.asarray(ols.coef_, dtype=float).reshape(j, -1), np.asarray(ols.intercept_, dtype=float).reshape(j)
        predictor = _Linear(w, b) if kind == "linear" else _Poly2(w, b, n_in)
    else:
        from sklearn.exceptions import ConvergenceWarning
        from sklearn.neural_network import MLPRegressor

        x_mean, x_scale = x.mean(axis=0), _scale(x)
        y_mean, y_scale = y.mean(axis=0), _scale(y)
        net = MLPRegressor(
            hidden_layer_sizes=(hidden,), activation="relu", solver="adam", max_iter=max_iter,
            early_stopping=True, validation_fraction=0.1, random_state=random_state, tol=tol,
        )
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always", ConvergenceWarning)
            net.fit((x - x_mean) / x_scale, (y - y_mean) / y_scale)
        (w1, w2), (b1, b2) = net.coefs_, net.intercepts_
        predictor = _Relu(x_mean, x_scale, w1, b1, w2, b2, y_mean, y_scale)
        settings.update(hidden=hidden, random_state=random_state, max_iter=max_iter, tol=tol,
                        iterations=int(net.n_iter_), solver="adam", early_stopping=True,
                        converged=not any(issubclass(w.category, ConvergenceWarning) for w in caught),
                        validation_fraction=0.1)
    settings["fit_seconds"] = round(time.perf_counter() - t0, 4)
    residuals = predictor(x) - y
    settings.update(margin_quantile=MARGIN_QUANTILE, margin_factor=MARGIN_FACTOR, margin_floor=MIN_MARGIN,
                    train_rmse=np.sqrt(np.mean(residuals**2, axis=0)).tolist())
    return OneStepRegressor(kind, history, log.joints, predictor, residual_margins(residuals), leg,
                            log.sha256(), settings)


def _scale(a: np.ndarray) -> np.ndarray:
    s = a.std(axis=0)
    return np.where(s > 1e-12, s, 1.0)  # a constant input (a joint never moved) stays unscaled

