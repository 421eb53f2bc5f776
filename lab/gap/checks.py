"""Bad-input checks of the gap diagnosis: fatal problems raise GapInputError (one line naming
what and where), doubtful ones come back as warnings that go into the report and the JSON and
keep the verdict from being confident."""
from __future__ import annotations

import numpy as np

from lab.logio import JointLog

MIN_SEGMENTS = 6  # replay segments: at least 4 to fit, 2 held out
MAX_ANGLE = 100.0  # rad (16 turns): a value beyond it is no joint angle
SATURATION_SHARE = 0.02  # rows pinned at the measured extreme while the command goes past it


class GapInputError(ValueError):
    """A log the diagnosis cannot use; str() is the one-line message."""


def conform(log: JointLog, joints: tuple[str, ...], period: float, what: str) -> JointLog:
    """The log with its joint columns in the plant's order; errors for missing joints or a
    different sample period."""
    missing = [j for j in joints if j not in log.joints]
    if missing:
        raise GapInputError(f"{what}: no column(s) {', '.join('set_' + j + '/meas_' + j for j in missing)} "
                            f"(the plant's joints are {', '.join(joints)}; the log has {', '.join(log.joints)})")
    if abs(log.period - period) > 1e-9 * max(1.0, period):
        raise GapInputError(f"{what}: period={log.period:g} s, the plant runs at {period:g} s")
    idx = [log.joints.index(j) for j in joints]
    return JointLog(dict(log.meta), log.t, log.leg, tuple(joints), log.set[:, idx], log.meas[:, idx], log.contact)


def signal_warnings(log: JointLog, resolution: float, what: str) -> list[str]:
    """Time gaps, joints that never move, saturated measurements."""
    warnings = []
    runs = log.segment_bounds()
    if len(runs) > 1:
        warnings.append(f"{what}: {len(runs) - 1} gap(s) in time; replay segments never span a gap")
    quantum = max(resolution, 1e-6)
    moving = []
    for j, name in enumerate(log.joints):
        if np.ptp(log.set[:, j]) < 3 * quantum or np.ptp(log.meas[:, j]) < 3 * quantum:
            warnings.append(f"{what}: joint {name} (nearly) never moves; effects at it cannot be identified")
        else:
            moving.append(name)
        m, s = log.meas[:, j], log.set[:, j]
        hi, lo = m.max(), m.min()
        pinned = ((m >= hi) & (s > hi + 2 * quantum)) | ((m <= lo) & (s < lo - 2 * quantum))
        if pinned.mean() > SATURATION_SHARE:
            warnings.append(f"{what}: joint {name} measurement saturates ({100 * pinned.mean():.0f} % of rows pinned "
                            f"at {hi if (m >= hi).sum() >= (m <= lo).sum() else lo:.3f} rad while the command goes past)")
    if not moving:
        raise GapInputError(f"{what}: no joint moves; there is nothing to diagnose")
    return warnings


def check_values(log: JointLog, spikes: np.ndarray | None, what: str) -> None:
    """Every set-point and every reading that is not a spike is an angle: within MAX_ANGLE rad."""
    for name, arr, skip in (("set", log.set, None), ("meas", log.meas, spikes)):
        bad = np.abs(arr) > MAX_ANGLE
        if skip is not None:
            bad &= ~skip
        if bad.any():
            k, j = (int(i) for i in np.argwhere(bad)[0])
            raise GapInputError(f"{what}: {name}_{log.joints[j]} = {arr[k, j]:g} rad at t = {log.t[k]:g} s "
                                f"(row {k + 1}) is not a joint angle (beyond +-{MAX_ANGLE:g} rad)")


def check_counts(n_segments: int, what: str, length: int) -> None:
    if n_segments < MIN_SEGMENTS:
        raise GapInputError(f"{what}: too short to fit and hold out: {n_segments} replay segment(s) of "
                            f"{length} rows, need at least {MIN_SEGMENTS}")


def reference_warnings(target: JointLog, reference: JointLog) -> list[str]:
    warnings = []
    tl, rl = target.legs(), reference.legs()
    tmeta, rmeta = target.meta.get("leg"), reference.meta.get("leg")
    t_leg = tl[0] if tl else tmeta
    r_leg = rl[0] if rl else rmeta
    if t_leg and r_leg and t_leg != r_leg:
        warnings.append(f"the reference is from leg {r_leg}, the target from leg {t_leg}: the calibration may "
                        "not carry over, so differences between the legs show up as effects")
    return warnings
