"""Training the free-run model: windows, a one-step start, free-run refinement, error statistics.

The loss is the simulation error over windows as long as a swing (each window started from the
measured state), the criterion the model is used under. The one-step (equation-error) least
squares only provides the starting point: on its own it is the seed's trap.
"""
from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np
from scipy.optimize import least_squares

from estimator.freerun import FEATURES, N_FEATURES, GravityShape, regressors, simulate
from lab.logio import JointLog
from hal.ax12 import RAD_PER_TICK

WINDOW = 120  # ticks: about one swing (1.2 s)
MAX_WINDOWS = 400  # enough excitation; bounds the fit's cost on long logs
QUANTISATION_SIGMA = RAD_PER_TICK / np.sqrt(12.0)


@dataclass(frozen=True)
class Windows:
    goals: np.ndarray  # (T, S, 3), goal in force during each tick
    meas: np.ndarray  # (T, S, 3), measured at the end of each tick
    th0: np.ndarray  # (S, 3)
    w0: np.ndarray  # (S, 3)

    def __len__(self) -> int:
        return self.goals.shape[1]


def make_windows(log: JointLog, length: int = WINDOW, stride: int | None = None,
                 max_windows: int = MAX_WINDOWS, rng: np.random.Generator | None = None) -> Windows:
    """Free-run windows inside contiguous segments of a one-leg log. Sample k of a window
    predicts meas[a + k + 1] from the goal set at a + k, as the log's rows are ordered."""
    stride = stride or length // 2
    starts = []
    for a, b in log.segment_bounds():
        for s in range(a + 1, b - length - 1, stride):
            starts.append(s)
    if not starts:
        raise ValueError(f"log too short for free-run windows of {length} ticks")
    starts = np.array(starts)
    if len(starts) > max_windows:
        rng = rng or np.random.default_rng(0)
        starts = np.sort(rng.choice(starts, max_windows, replace=False))
    idx = starts[None, :] + np.arange(length)[:, None]  # (T, S)
    return Windows(
        goals=log.set[idx],
        meas=log.meas[idx + 1],
        th0=log.meas[starts],
        w0=log.meas[starts] - log.meas[starts - 1],
    )


def one_step_fit(log: JointLog, grav: GravityShape) -> np.ndarray:
    """Equation-error least squares on measured states: the starting point of the free-run fit."""
    rows, targets = [], []
    for a, b in log.segment_bounds():
        if b - a < 3:
            continue
        th_prev = log.meas[a + 1 : b - 1]
        w_prev = log.meas[a + 1 : b - 1] - log.meas[a : b - 2]
        u = log.set[a + 1 : b - 1]
        rows.append(regressors(th_prev, w_prev, u, grav))
        targets.append(log.meas[a + 2 : b] - th_prev)
    phi = np.concatenate(rows)  # (N, 3, F)
    dy = np.concatenate(targets)  # (N, 3)
    params = np.zeros((3, N_FEATURES))
    for j in range(3):
        a = phi[:, j, :]
        keep = np.abs(a).sum(axis=0) > 0  # the coxa has no gravity feature
        sol, *_ = np.linalg.lstsq(a[:, keep], dy[:, j], rcond=None)
        params[j, keep] = sol
    return params


@dataclass(frozen=True)
class FitResult:
    params: np.ndarray  # (3, F)
    one_step_params: np.ndarray
    free_run_rmse: np.ndarray  # (3,) on the training windows
    one_step_start_rmse: np.ndarray  # (3,) free-run RMSE of the one-step solution
    seconds: float
    windows: int


def free_run_fit(log: JointLog, grav: GravityShape, *, length: int = WINDOW,
                 max_windows: int = MAX_WINDOWS, max_nfev: int = 60, progress=None) -> FitResult:
    """progress(fraction) is called as the optimiser evaluates the free run (an estimate: the
    optimiser may stop before max_nfev)."""
    t0 = time.perf_counter()
    win = make_windows(log, length, max_windows=max_windows)
    p0 = one_step_fit(log, grav)
    mask = np.ones_like(p0, dtype=bool)
    mask[0, FEATURES.index("gravity")] = False  # the coxa carries no gravity moment

    def unpack(x):
        p = np.zeros_like(p0)
        p[mask] = x
        return p

    calls = [0]
    budget = (1 + int(mask.sum())) * max_nfev  # each step: one evaluation + a finite-difference Jacobian

    def residuals(x):
        calls[0] += 1
        if progress is not None:
            progress(min(calls[0] / budget, 1.0))
        pred = simulate(unpack(x), win.goals, win.th0, win.w0, grav)
        return (pred - win.meas).ravel()

    def rmse(p):
        pred = simulate(p, win.goals, win.th0, win.w0, grav)
        return np.sqrt(np.mean((pred - win.meas) ** 2, axis=(0, 1)))

    start = rmse(p0)
    sol = least_squares(residuals, p0[mask], method="trf", x_scale="jac", max_nfev=max_nfev)
    params = unpack(sol.x)
    return FitResult(params, p0, rmse(params), start, time.perf_counter() - t0, len(win))


def split_log(log: JointLog, holdout: float = 0.2) -> tuple[JointLog, JointLog]:
    """Fit part and held-out tail of a log, split in time (a gap separates them)."""
    n = len(log.t)
    cut = int(n * (1.0 - holdout))
    return log.take(np.arange(cut)), log.take(np.arange(cut, n))


def train_free_run(log: JointLog, robot, *, air_swings: JointLog | None = None,
                   leg: str = "LF", max_nfev: int = 60, progress=None):
    """Fit the free-run model on free motion (random targets, plus the air swings if given) and
    calibrate its decision on the descents of the air swings (else on held-out windows).
    progress(fraction) follows the fit."""
    from lab.training.air_calibration import descent_residuals
    from estimator.oe import FreeRunModel
    from estimator.oe_decision import FootLever, calibrate

    log, _ = log.one_leg(leg, "to fit")
    if log.contact is not None and log.contact.any():
        log = log.take(np.flatnonzero(~log.contact))  # free motion only (a gap marks each cut)
    fit_log, holdout = split_log(log)
    if air_swings is not None:
        fit_log = concat_logs(fit_log, air_swings)
    grav = GravityShape.from_robot(robot)
    fit = free_run_fit(fit_log, grav, max_nfev=max_nfev, progress=progress)
    win = make_windows(holdout, stride=WINDOW // 2, max_windows=10**9)
    pred = simulate(fit.params, win.goals, win.th0, win.w0, grav)
    holdout_rmse = np.sqrt(np.mean((pred - win.meas) ** 2, axis=(0, 1)))
    model = FreeRunModel(fit.params, grav, None, psi_rms=sensitivity_rms(fit.params, fit_log, grav))
    if air_swings is not None:
        res, sig = descent_residuals(model, air_swings, robot, leg)
        source = "air-swing descents"
    else:
        res = list(np.transpose(pred - win.meas, (1, 0, 2)))
        sig = list(np.transpose(FootLever.from_robot(robot).directions(pred), (1, 0, 2)))
        source = "held-out random-target windows"
    model.calibration = calibrate(res, sig, by_tick=air_swings is not None)  # descents: levels by tick too
    model.meta = {
        "fit_seconds": round(fit.seconds, 3),
        "windows": fit.windows,
        "window_ticks": WINDOW,
        "free_run_rmse_fit": fit.free_run_rmse.tolist(),
        "free_run_rmse_holdout": holdout_rmse.tolist(),
        "holdout_windows": len(win),
        "calibration": source,
        "air_swings": len(res) if air_swings is not None else 0,
    }
    return model


def sensitivity_rms(params: np.ndarray, log: JointLog, grav: GravityShape, windows: int = 30,
                    length: int = 60) -> np.ndarray:
    """(3, F) RMS of the position sensitivities d th / d p over free-run windows of the log: the
    scale of the adaptation's prior (how much a parameter moves the prediction over a swing)."""
    from estimator.freerun import RecursivePredictionError, state_jacobians, step

    win = make_windows(log, length, stride=length, max_windows=windows)
    acc = np.zeros_like(params)
    n = 0
    for s in range(len(win)):
        rpe = RecursivePredictionError(params)
        th, w = win.th0[s].copy(), np.zeros(3)
        for k in range(length):
            u = win.goals[k, s]
            d_th, d_w = state_jacobians(th, w, u, params, grav)
            th, w, phi = step(th, w, u, params, grav)
            rpe.propagate(phi, d_th, d_w)
            acc += rpe.s_th**2
            n += 1
    return np.sqrt(acc / max(n, 1))


def concat_logs(a: JointLog, b: JointLog) -> JointLog:
    """b after a, with a time gap between them so no window spans the join."""
    gap = (a.t[-1] + 1.0) - b.t[0] if len(a.t) else 0.0
    return JointLog(dict(a.meta), np.concatenate([a.t, b.t + gap]), None, a.joints,
                    np.concatenate([a.set, b.set]), np.concatenate([a.meas, b.meas]), None)
