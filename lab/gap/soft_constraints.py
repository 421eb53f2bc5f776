"""MuJoCo's soft constraints as the leg plant has them: Coulomb friction and backlash teeth.

Friction (`soft_friction`, MuJoCo's frictionloss, default solref 0.02 1, solimp 0.9 0.95) does
not stop a joint below the friction limit, it pulls the velocity towards a slow creep,
a = (1 - d) a0 - d b v, d = 0.9, b = 2 / (0.95 * 0.02 s): a gravity-loaded joint in the servo's
dead band creeps to where the drive holds it instead of sticking anywhere the friction could
hold. The world's backlash tooth is a joint limit, solref "0.004 1", default solimp (0.9 0.95
0.001 0.5 2): a critically damped contact of 4 ms that the link penetrates (`tooth_impedance`).

With a backlash, each joint j has up to three constraints: friction on its link ("L", j), on
its motor ("M", j) and the tooth ("T", j) on the distance half - |link - motor|. A force on one
also moves the others through the links' mass matrix (a free tibia link hanging on a femur
that its gear friction brakes is pushed by that friction), so `CoupledSolve` solves them
together: projected Gauss-Seidel on A f = b, A = J M^-1 J^T, each constraint regularised by
its inverse inertia at qpos0 (MuJoCo's `dof_invweight0`). Every entry of A is one entry of
the links' inverse mass matrix or the rotor's inverse inertia times the teeth's directions
(+-1), so it lists once per batch which, and a step only multiplies arrays.
Why each of these, with the measurements: docs/design/gap-leg-plant.md.
"""
from __future__ import annotations

import numpy as np

SOFT_IMPEDANCE = 0.9
SOFT_B = 2.0 / (0.95 * 0.02)
TOOTH_TC = 0.004
TOOTH_IMP = (0.9, 0.95, 0.001)  # impedance at zero / full penetration, width (rad)
TOOTH_B = 2.0 / (TOOTH_IMP[1] * TOOTH_TC)
TOOTH_K = 1.0 / (TOOTH_IMP[1] ** 2 * TOOTH_TC ** 2)
SOLVER_SWEEPS = 3  # Gauss-Seidel sweeps of the coupled solve (weak couplings: converged)
_LINK_PAIRS = {(0, 0), (1, 1), (2, 2), (1, 2), (2, 1)}  # non-zero entries of the links' M^-1
_SOFT_REG = (1.0 - SOFT_IMPEDANCE) / SOFT_IMPEDANCE


def _stick(v, d):
    """Coulomb friction over one step: velocity change d (>= 0) removed, never reversing."""
    return np.where(np.abs(v) <= d, 0.0, v - np.copysign(d, v))


def _soft_friction(v0, v_free, d, dt):
    """Friction over one step as MuJoCo's soft frictionloss: v0 the velocity before the step,
    v_free after it without friction, d (>= 0) the most friction can remove (F dt / m)."""
    need = SOFT_IMPEDANCE * (SOFT_B * dt * v0 + (v_free - v0))
    return v_free - np.minimum(np.maximum(need, -d), d)  # np.clip's result, without its overhead


def friction_law(soft: bool, dt: float):
    """(v0, v_free, d) -> velocity after a step with friction: MuJoCo's soft frictionloss (as
    the world), or with soft False a hard stick-slip."""
    if soft:
        return lambda v0, v_free, d: _soft_friction(v0, v_free, d, dt)
    return lambda v0, v_free, d: _stick(v_free, d)


def femur_tibia_inverse(mff, dft, mtt):
    """(m11, m12, m22): the inverse of the femur-tibia block of the links' mass matrix."""
    det = mff * mtt - dft * dft
    return mtt / det, -dft / det, mff / det


def link_inverse(mcc, mff, dft, mtt) -> dict:
    """Inverse of the links' mass matrix (the coxa is decoupled from femur and tibia on the
    block), as {(i, k): entry} for the non-zero entries."""
    m11, m12, m22 = femur_tibia_inverse(mff, dft, mtt)
    return {(0, 0): 1.0 / mcc, (1, 1): m11, (2, 2): m22, (1, 2): m12, (2, 1): m12}


def tooth_impedance(pen):
    """MuJoCo's solimp (0.9 0.95 0.001 0.5 2) at penetration `pen` (rad)."""
    x = np.minimum(np.maximum(pen / TOOTH_IMP[2], 0.0), 1.0)
    return TOOTH_IMP[0] + (TOOTH_IMP[1] - TOOTH_IMP[0]) * np.where(x < 0.5, 2 * x * x, 1 - 2 * (1 - x) ** 2)


def _link_entry(a, b, rows: int):
    """Where row by row the links' inverse mass matrix couples joints a and b ((R,) arrays):
    the entry (i, k) if it is the same non-zero one in every row, None if it is zero in every
    row, else the flat index of each row's entry in the (9, R) stack of all nine."""
    live = np.isin(3 * a + b, [3 * i + k for i, k in _LINK_PAIRS])
    if not live.any():
        return None
    if live.all() and (a == a[0]).all() and (b == b[0]).all():
        return int(a[0]), int(b[0])
    return (3 * a + b) * rows + np.arange(rows)


class CoupledSolve:
    """The coupled solve of one batch of R rows, each with play at n joints (which ones may
    differ from row to row).

    Constraints, in the order the solve visits them: the friction of each link ("L", j), then
    for the k-th loose joint of each row (in joint order) the friction of its motor ("M", k)
    and its tooth ("T", k) on the distance half - |link - motor|. A constraint no row uses is
    left out, and an entry of A that is zero in a row (joints the mass matrix does not couple)
    adds nothing there: each row gets the forces a solve of its own constraints gives.

    `fric_l`, `fric_m` (3, R): friction limits on links and motors; `loose` (n, R): the joint
    index of each row's k-th loose joint; `half` (3, R): half the play; `im` (3, R): the rotors'
    inverse inertia; `ml0` the links' inverse mass matrix at qpos0 (for the regularisation)."""

    def __init__(self, fric_l, fric_m, loose, half, im: np.ndarray, ml0: dict):
        n, rows = loose.shape
        self.rows = rows
        # where each row's k-th loose joint is in a (3, R) array: one joint for every row, or
        # the flat index of each row's entry
        self.slots = [int(loose[k, 0]) if (loose[k] == loose[k, 0]).all() else loose[k] * rows + np.arange(rows)
                      for k in range(n)]
        fric_m = [self.gather(fric_m, k) for k in range(n)]
        self.im = im = [self.gather(im, k) for k in range(n)]  # each row's loose joint's rotor
        cons = [("L", j) for j in range(3) if (fric_l[j] > 0).any()] \
            + [("M", k) for k in range(n) if (fric_m[k] > 0).any()] + [("T", k) for k in range(n)]
        self.cons = cons
        self.half = [self.gather(half, k) for k in range(n)]
        joint = {("L", j): np.full(rows, j) for j in range(3)}  # each constraint's joint, row by row
        joint |= {(kind, k): loose[k] for k in range(n) for kind in "MT"}
        self.tooth_diag = {k: _link_entry(loose[k], loose[k], rows) for k in range(n)}
        self.pairs, self.entries = [[] for _ in cons], {}
        for i, ci in enumerate(cons):
            for k, ck in enumerate(cons):
                kinds = {ci[0], ck[0]}
                if k == i or (kinds == {"M", "T"} and ci[1] != ck[1]) or ("M" in kinds and kinds != {"M", "T"}):
                    continue
                key = (min(i, k), max(i, k))
                if kinds == {"M", "T"}:
                    entry = ("im", ci[1])
                else:
                    where = _link_entry(joint[ci], joint[ck], rows)
                    if where is None:
                        continue
                    entry = ("ml", where, tuple(c[1] for c in (cons[key[0]], cons[key[1]]) if c[0] == "T"))
                self.entries[key] = entry
                self.pairs[i].append((k, key))
        self.sweeps = SOLVER_SWEEPS if len(cons) > 1 else 1
        wheres = [e[1] for e in self.entries.values() if e[0] == "ml"] + list(self.tooth_diag.values())
        self.stacked = any(not isinstance(w, tuple) for w in wheres)  # some entry differs from row to row
        # per constraint: force bounds and the regularisation R = (1 - d) / d * A0 (d: impedance)
        self.lo, self.hi, self.a0 = [], [], []
        ml0_diag = np.stack([ml0[j, j] for j in range(3)])
        for kind, j in cons:
            if kind == "L":
                self.lo.append(-fric_l[j]), self.hi.append(fric_l[j])
                self.a0.append(_SOFT_REG * ml0[j, j])
            elif kind == "M":
                self.lo.append(-fric_m[j]), self.hi.append(fric_m[j])
                self.a0.append(im[j] + _SOFT_REG * im[j])  # the whole diagonal: A = 1/J_r, constant
            else:
                self.lo.append(0.0), self.hi.append(None)
                self.a0.append(self.gather(ml0_diag, j) + im[j])  # A0 of the tooth; R = (1 - d) / d * A0

    def gather(self, x, k: int):
        """Each row's entry of a (3, R) array at its k-th loose joint (read only)."""
        slot = self.slots[k]
        return x[slot] if isinstance(slot, int) else x.reshape(-1).take(slot)

    def scatter(self, x, k: int, values) -> None:
        """Each row's entry of the (3, R) array x at its k-th loose joint = values."""
        slot = self.slots[k]
        if isinstance(slot, int):
            x[slot] = values
        else:
            x.reshape(-1)[slot] = values

    def add(self, x, k: int, values) -> None:
        """Each row's entry of the (3, R) array x at its k-th loose joint += values."""
        slot = self.slots[k]
        if isinstance(slot, int):
            x[slot] += values
        else:
            x.reshape(-1)[slot] += values

    def forces(self, v, vm, a0l, a0m, ml: dict, r) -> tuple[list, dict]:
        """Constraint forces (one array per constraint) and the teeth's directions {slot: sv}
        (the distance half - |r| grows with sv * (link - motor)), from link and motor speeds
        v, vm (3, R), their unconstrained accelerations a0l and a0m (3, R), and r = link -
        motor (3, R)."""
        im, slots = self.im, range(len(self.slots))
        ml9 = None
        if self.stacked:
            zero = np.zeros(self.rows)
            ml9 = np.stack([ml.get((i, k), zero) for i in range(3) for k in range(3)]).reshape(-1)
        entry = lambda where: ml[where] if isinstance(where, tuple) else ml9.take(where)  # noqa: E731
        sv, pen, imp, vk, vmk, a0lk, a0mk = {}, {}, {}, {}, {}, {}, {}
        for k in slots:
            rk = self.gather(r, k)
            sv[k] = np.where(rk >= 0, -1.0, 1.0)
            pen[k] = np.abs(rk) - self.half[k]
            imp[k] = tooth_impedance(pen[k])
            vk[k], vmk[k], a0lk[k], a0mk[k] = (self.gather(x, k) for x in (v, vm, a0l, a0m))
        b, diag, hi = [], [], []
        for c, (kind, j) in enumerate(self.cons):
            if kind == "L":
                b.append(-SOFT_B * v[j] - a0l[j])
                diag.append(ml[j, j] + self.a0[c])
                hi.append(self.hi[c])
            elif kind == "M":
                b.append(-SOFT_B * vmk[j] - a0mk[j])
                diag.append(self.a0[c])
                hi.append(self.hi[c])
            else:
                jv, ja = sv[j] * (vk[j] - vmk[j]), sv[j] * (a0lk[j] - a0mk[j])
                b.append(-TOOTH_B * jv + TOOTH_K * imp[j] * pen[j] - ja)
                diag.append((entry(self.tooth_diag[j]) + im[j]) + (1.0 - imp[j]) / imp[j] * self.a0[c])
                hi.append(np.where(pen[j] > 0, np.inf, 0.0))
        a = {}
        for key, e in self.entries.items():
            if e[0] == "im":
                a[key] = -sv[e[1]] * im[e[1]]
                continue
            _, where, teeth = e
            s = sv[teeth[0]] * sv[teeth[1]] if len(teeth) == 2 else sv[teeth[0]] if teeth else None
            a[key] = entry(where) if s is None else s * entry(where)
        f: list = [None] * len(self.cons)
        for _ in range(self.sweeps):
            for i, pairs in enumerate(self.pairs):
                g = b[i]
                for k, key in pairs:
                    if f[k] is not None:  # a force still zero adds nothing
                        g = g - a[key] * f[k]
                f[i] = np.minimum(np.maximum(g / diag[i], self.lo[i]), hi[i])
        return f, sv
