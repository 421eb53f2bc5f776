"""Calibrates the analytic leg model (estimator.dynamic) on a contact-free log."""
from __future__ import annotations

import math

import numpy as np

from estimator.dynamic import DynamicModel, replace_servo
from gait.robot import JOINT_NAMES, Robot
from lab.logio import JointLog
from lab.metrics import prediction_residuals
from lab.training.regressor_fit import residual_margins
from estimator.regressors import MIN_MARGIN


def fit_dynamic(log: JointLog, robot: Robot | None = None, *, leg: str | None = None,
                horizon: int = 50, fit_gain: bool = True, kp_range: tuple[float, float] = (0.1, 10.0),
                margin_quantile: float = 0.999, margin_factor: float = 1.5, rods: bool = False) -> DynamicModel:
    """Calibrate the model on contact-free motion: optionally the controller gain k_p (golden
    section on log k_p, minimising the `horizon`-tick free-run cRMSE - a swing's length), then
    the margins from the free-run residuals as for the regressors (quantile x factor, floor)."""
    log, leg = log.one_leg(leg, "to fit")
    if tuple(log.joints) != JOINT_NAMES:
        raise ValueError(f"the dynamic model needs joints {JOINT_NAMES}, the log has {log.joints}")
    model = DynamicModel.from_robot(robot, rods=rods)
    model.dt = log.period
    kp0 = model.servo.kp

    def cost(log_kp: float) -> float:
        trial = replace_servo(model, kp=math.exp(log_kp))
        r = prediction_residuals(trial, log, "free_run", horizon)
        return float(np.sum(np.sqrt(np.mean(r * r, axis=0))))

    if fit_gain:
        lo, hi = math.log(kp0 * kp_range[0]), math.log(kp0 * kp_range[1])
        model = replace_servo(model, kp=math.exp(_golden_section(cost, lo, hi)))
    r = prediction_residuals(model, log, "free_run", horizon)
    model.margins = residual_margins(r, margin_quantile, margin_factor, MIN_MARGIN)
    model.leg, model.data_sha256 = leg, log.sha256()
    model.training = {"horizon": horizon, "fit_gain": fit_gain, "kp_initial": kp0, "kp": model.servo.kp,
                      "samples": int(len(r)), "margin_quantile": margin_quantile, "margin_factor": margin_factor,
                      "free_run_rmse": np.sqrt(np.mean(r * r, axis=0)).tolist()}
    return model


def _golden_section(f, lo: float, hi: float, tol: float = 1e-3) -> float:
    r = (math.sqrt(5) - 1) / 2
    a, b = lo, hi
    c, d = b - r * (b - a), a + r * (b - a)
    fc, fd = f(c), f(d)
    while b - a > tol:
        if fc < fd:
            b, d, fd = d, c, fc
            c = b - r * (b - a)
            fc = f(c)
        else:
            a, c, fc = c, d, fd
            d = a + r * (b - a)
            fd = f(d)
    return (a + b) / 2

