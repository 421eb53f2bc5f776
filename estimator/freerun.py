"""A free-run (output-error) model of one leg's collision-free motion, driven by the goals only.

Why: the seed's one-step regressors are fed the last measured position and learn "next = last",
so once a foot is blocked the residual vanishes after a sample or two. This model's state
(position, per-tick velocity) is reset from the measurement at swing start and then runs free
on the commanded goals, so a blocked joint keeps a residual that grows for as long as the goal
keeps moving. Per joint a grey-box velocity update on learned weights (servo P loop, friction,
gravity load, spring); trained on the free-run error (multiple shooting), adapted online by
recursive least squares on the model's own state, so adaptation never learns "next = last".

Structure and training: docs/design/oe-estimator.md ("The free-run model").
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from gait.robot import Robot

FEATURES = ("velocity", "error_small", "error", "gravity", "friction", "position", "bias")
N_FEATURES = len(FEATURES)
E_SMALL = 0.02  # rad: the AX-12 dead band and punch ramp live inside this
E_FULL = 0.16  # rad: margin + slope (1 + 32 ticks): beyond it the drive is saturated
W_FRIC = 0.002  # rad per tick: the velocity scale of the Coulomb term's smooth sign
G = 9.81


@dataclass(frozen=True)
class GravityShape:
    """Gravity moment shapes on femur and tibia for a level body (leg frame z up)."""

    femur_near: float  # m_f a_cf + m_t a_f  (kg m), multiplies cos(femur)
    tibia_far: float  # m_t a_ct (kg m), multiplies sin(femur + tibia)

    @classmethod
    def from_robot(cls, robot: Robot) -> "GravityShape":
        f, t = robot.femur, robot.tibia
        return cls(f.mass * f.com + t.mass * f.length, t.mass * t.com)

    def features(self, th: np.ndarray) -> np.ndarray:
        """(..., 3) joint angles -> (..., 3) moment shapes in N m (coxa 0)."""
        out = np.zeros_like(th)
        s = np.sin(th[..., 1] + th[..., 2])
        out[..., 1] = -G * (self.femur_near * np.cos(th[..., 1]) + self.tibia_far * s)
        out[..., 2] = -G * self.tibia_far * s
        return out


def regressors(th: np.ndarray, w: np.ndarray, u: np.ndarray, grav: GravityShape) -> np.ndarray:
    """(..., 3) state and goal -> (..., 3, N_FEATURES) regressor rows."""
    e = u - th
    return np.stack(
        [w, np.clip(e, -E_SMALL, E_SMALL), np.clip(e, -E_FULL, E_FULL), grav.features(th),
         np.tanh(w / W_FRIC), th, np.ones_like(th)],
        axis=-1,
    )


def step(th, w, u, params, grav: GravityShape):
    """One tick of the free-run model. params (3, N_FEATURES). Returns (th, w, regressors)."""
    phi = regressors(th, w, u, grav)
    w_new = np.einsum("...jf,jf->...j", phi, params)
    return th + w_new, w_new, phi


def state_jacobians(th, w, u, params, grav: GravityShape) -> tuple[np.ndarray, np.ndarray]:
    """d w(k) / d th(k-1) and d w(k) / d w(k-1) per joint (own joint only: the gravity coupling
    between femur and tibia is left out of the sensitivity, a small term)."""
    e = u - th
    d_err = -(params[:, 1] * (np.abs(e) < E_SMALL) + params[:, 2] * (np.abs(e) < E_FULL))
    s = th[1] + th[2]
    dg = np.array([0.0, -G * (-grav.femur_near * np.sin(th[1]) + grav.tibia_far * np.cos(s)),
                   -G * grav.tibia_far * np.cos(s)])
    d_th = d_err + params[:, 3] * dg + params[:, 5]
    d_w = params[:, 0] + params[:, 4] * (1.0 - np.tanh(w / W_FRIC) ** 2) / W_FRIC
    return d_th, d_w


def simulate(params, goals, th0, w0, grav: GravityShape) -> np.ndarray:
    """Free run over windows. goals (T, S, 3) = goal in force during each tick; th0, w0 (S, 3)
    the measured state before the first tick. Returns (T, S, 3) predicted positions."""
    th, w = np.asarray(th0, dtype=float), np.asarray(w0, dtype=float)
    out = np.empty_like(goals, dtype=float)
    for k in range(len(goals)):
        th, w, _ = step(th, w, goals[k], params, grav)
        # a diverging candidate must give a large but finite error to the optimiser
        np.clip(th, -math.pi, math.pi, out=th)
        np.clip(w, -0.5, 0.5, out=w)
        out[k] = th
    return out


ADAPTED = np.array([True, False, False, True, True, True, True])  # velocity, gravity, friction,
# position, bias: what a changed leg alters (inertia and damping, load, friction, a spring and its
# rest angle). The servo-loop gains on the error stay as trained: the servo did not change.


class RecursivePredictionError:
    """Online adaptation of an output-error model: recursive prediction-error method (RPEM).

    The error is in position, the parameters act on the per-tick velocity, so the regressor of
    the update is the sensitivity of the predicted position to the parameters, propagated through
    the model's own dynamics (psi), not the instantaneous regressor (that would read a lasting
    position offset as a velocity bias). Exponential forgetting; the prior covariance is that of
    `prior_samples` samples with the training data's sensitivity scale, so the trained parameters
    count as that much data: a few seconds of motion move them, a handful of ticks cannot."""

    def __init__(self, params: np.ndarray, psi_rms: np.ndarray | None = None, *,
                 forgetting: float = 0.998, prior_samples: float = 300.0, max_error: float = 0.01):
        self.params = np.array(params, dtype=float)
        self.forgetting = forgetting
        rms = np.ones_like(self.params) if psi_rms is None else np.asarray(psi_rms, dtype=float)
        scale = np.where((rms > 1e-12) & ADAPTED[None, :], 1.0 / np.maximum(rms, 1e-12) ** 2, 0.0)
        self.p = np.stack([np.diag(row / prior_samples) for row in scale])
        self.max_error = max_error
        self.updates = 0
        self.reset_sensitivity()

    def reset_sensitivity(self) -> None:
        """The state was re-anchored on a measurement: it no longer depends on the parameters."""
        self.s_th = np.zeros_like(self.params)
        self.s_w = np.zeros_like(self.params)

    def propagate(self, phi: np.ndarray, d_th: np.ndarray, d_w: np.ndarray) -> None:
        """After a model step with regressor phi (3, F) and state Jacobians (3,) each."""
        self.s_w = phi + d_th[:, None] * self.s_th + d_w[:, None] * self.s_w
        self.s_th = self.s_th + self.s_w

    def update(self, error: np.ndarray) -> None:
        """error (3,): measured - predicted position at this tick."""
        lam = self.forgetting
        for j in range(self.params.shape[0]):
            x = self.s_th[j]
            px = self.p[j] @ x
            denom = lam + x @ px
            if not np.any(px) or denom <= 0:
                continue
            gain = px / denom
            # a single bad sample (a scuff of the ground) must not throw the model away
            self.params[j] += gain * float(np.clip(error[j], -self.max_error, self.max_error))
            self.p[j] = (self.p[j] - np.outer(gain, px)) / lam
            tr = np.trace(self.p[j])
            if tr > 1e6:  # keep P bounded when the excitation is poor (forgetting inflates it)
                self.p[j] *= 1e6 / tr
        self.updates += 1


# --- the per-tick path: one leg in plain floats and small batched arrays -------------------------
# One leg is 3 joints x 7 features: numpy's per-call overhead (about a microsecond per ufunc)
# dominates arrays this small, so the model's step runs on Python floats and only the
# adaptation's algebra, batched over the three joints and the adapted features, on numpy.

ADAPTED_INDEX = tuple(int(i) for i in np.flatnonzero(ADAPTED))


class LegModel:
    """`step` and `state_jacobians` for one leg in plain floats (agree with them to rounding)."""

    __slots__ = ("rows", "fn", "tf")

    def __init__(self, params: np.ndarray, grav: GravityShape):
        self.rows = [[float(v) for v in row] for row in params]
        self.fn = G * grav.femur_near
        self.tf = G * grav.tibia_far

    def copy(self) -> "LegModel":
        out = LegModel.__new__(LegModel)
        out.rows = [list(row) for row in self.rows]
        out.fn, out.tf = self.fn, self.tf
        return out

    def regressors(self, th, w, u) -> list[tuple]:
        s = math.sin(th[1] + th[2])
        grav = (0.0, -(self.fn * math.cos(th[1]) + self.tf * s), -self.tf * s)
        out = []
        for j in range(3):
            e = u[j] - th[j]
            es = E_SMALL if e > E_SMALL else (-E_SMALL if e < -E_SMALL else e)
            ef = E_FULL if e > E_FULL else (-E_FULL if e < -E_FULL else e)
            out.append((w[j], es, ef, grav[j], math.tanh(w[j] / W_FRIC), th[j], 1.0))
        return out

    def free_velocities(self, th, w, u) -> list[float]:
        """`velocities(regressors(th, w, u))`, to the bit, without building the regressor rows:
        the estimator's per-tick step."""
        s = math.sin(th[1] + th[2])
        grav = (0.0, -(self.fn * math.cos(th[1]) + self.tf * s), -self.tf * s)
        out = []
        for j in range(3):
            p, wj, tj = self.rows[j], w[j], th[j]
            e = u[j] - tj
            es = E_SMALL if e > E_SMALL else (-E_SMALL if e < -E_SMALL else e)
            ef = E_FULL if e > E_FULL else (-E_FULL if e < -E_FULL else e)
            out.append(p[0] * wj + p[1] * es + p[2] * ef + p[3] * grav[j] + p[4] * math.tanh(wj / W_FRIC)
                       + p[5] * tj + p[6])
        return out

    def velocities(self, phis) -> list[float]:
        out = []
        for p, f in zip(self.rows, phis):
            out.append(p[0] * f[0] + p[1] * f[1] + p[2] * f[2] + p[3] * f[3] + p[4] * f[4]
                       + p[5] * f[5] + p[6])
        return out

    def jacobians(self, th, w, u, phis) -> tuple[list[float], list[float]]:
        """d w(k) / d th(k-1) and d w(k) / d w(k-1), own joint only (as `state_jacobians`)."""
        c = math.cos(th[1] + th[2])
        dg = (0.0, self.fn * math.sin(th[1]) - self.tf * c, -self.tf * c)
        d_th, d_w = [], []
        for j in range(3):
            p = self.rows[j]
            e = u[j] - th[j]
            d_th.append(-(p[1] * (abs(e) < E_SMALL) + p[2] * (abs(e) < E_FULL)) + p[3] * dg[j] + p[5])
            t = phis[j][4]
            d_w.append(p[0] + p[4] * (1.0 - t * t) / W_FRIC)
        return d_th, d_w


class FastRecursivePredictionError:
    """`RecursivePredictionError` on the adapted features only (the others have zero prior
    covariance, so they never move), batched over the joints: same update, a fraction of the
    cost. Adapts the `LegModel` rows in place."""

    def __init__(self, leg: LegModel, psi_rms: np.ndarray | None = None, *,
                 forgetting: float = 0.998, prior_samples: float = 300.0, max_error: float = 0.01):
        base = np.array(leg.rows)
        rms = (np.ones_like(base) if psi_rms is None else np.asarray(psi_rms, dtype=float))[:, ADAPTED_INDEX]
        scale = np.where(rms > 1e-12, 1.0 / np.maximum(rms, 1e-12) ** 2, 0.0) / prior_samples
        self.leg = leg
        self.p = np.stack([np.diag(row) for row in scale])  # (3, m, m)
        self.forgetting = forgetting
        self.max_error = max_error
        self.updates = 0
        self.reset_sensitivity()

    def reset_sensitivity(self) -> None:
        m = len(ADAPTED_INDEX)
        self.s_th = np.zeros((3, m))
        self.s_w = np.zeros((3, m))

    def reset_position_sensitivity(self) -> None:
        """The position was re-anchored on a measurement but the velocity kept (the descent's
        anchor): the velocity still depends on the parameters."""
        self.s_th = np.zeros_like(self.s_th)

    def propagate(self, phis, d_th, d_w) -> None:
        psi = np.array([[f[i] for i in ADAPTED_INDEX] for f in phis])
        jac = np.array([d_th, d_w])
        self.s_w = psi + jac[0][:, None] * self.s_th + jac[1][:, None] * self.s_w
        self.s_th += self.s_w

    def update(self, error, weight: float = 1.0) -> None:
        """error (3,): measured - predicted position at this tick; `weight`: how many ordinary
        samples this one counts as (weighted least squares)."""
        lam = self.forgetting
        x = self.s_th if weight == 1.0 else self.s_th * math.sqrt(weight)
        px = (self.p @ x[:, :, None])[:, :, 0]
        denom = lam + (x * px).sum(axis=1)  # >= lam: P stays positive semi-definite
        gain = px / denom[:, None]
        m = self.max_error
        err = [m if e > m else (-m if e < -m else e) for e in error]
        if weight != 1.0:
            err = [e * math.sqrt(weight) for e in err]
        delta = (gain * np.array(err)[:, None]).tolist()
        for j in range(3):
            row = self.leg.rows[j]
            for i, f in enumerate(ADAPTED_INDEX):
                row[f] += delta[j][i]
        p = self.p
        p -= gain[:, :, None] * px[:, None, :]
        p /= lam
        tr = p.trace(axis1=1, axis2=2).tolist()
        for j in range(3):  # keep P bounded when the excitation is poor (forgetting inflates it)
            if tr[j] > 1e6:
                p[j] *= 1e6 / tr[j]
        self.updates += 1


def time_update(update, n: int = 2000, repeats: int = 5, clock: str = "wall") -> float:
    """Median over `repeats` of the mean seconds per call of `update()` over n calls. clock
    "cpu" counts this process's CPU time only (a fairer number on a shared, loaded machine)."""
    import time

    now = time.process_time if clock == "cpu" else time.perf_counter
    runs = []
    for _ in range(repeats):
        t0 = now()
        for _ in range(n):
            update()
        runs.append((now() - t0) / n)
    return float(np.median(runs))

