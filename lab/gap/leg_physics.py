"""The leg plant's physics step: servo, links and motors of R rows of one leg at once.

What the world does (hal/emulator/world.py), written for one leg in numpy: Coulomb friction and
the backlash teeth are MuJoCo's soft constraints, not a hard stick-slip or a rigid stop, and with
a backlash, friction and tooth forces are solved together through the links' mass matrix, damping
implicit (`LegSteps.coupled_step`), at the world's 1 kHz. `run` replays goal ticks from a start
state; `lab.gap.leg_plant.LegPlant` folds calibration and effects into the per-row parameters it
runs on. Why each of these, with the measurements: docs/design/gap-leg-plant.md.
"""
from __future__ import annotations

import numpy as np

from estimator.dynamic import _ARRAY
from hal.ax12 import CENTER_TICK, MAX_TICK, RAD_PER_TICK


# MuJoCo's frictionloss is a soft constraint (default solref 0.02 1, solimp 0.9 0.95): below
# the friction limit it does not stop the joint, it pulls the velocity towards a slow creep,
# a = (1 - d) a0 - d b v with d = 0.9, b = 2 / (0.95 * 0.02 s). A gravity-loaded joint in the
# servo's dead band therefore creeps to where the drive holds it, instead of sticking anywhere
# the friction could hold.
SOFT_IMPEDANCE = 0.9
SOFT_B = 2.0 / (0.95 * 0.02)
# The world's backlash tooth is a MuJoCo joint limit, solref "0.004 1" (world.PLAY_SOLREF),
# default solimp (0.9 0.95 0.001 0.5 2): a critically damped contact of 4 ms that the link
# penetrates, not a rigid inelastic stop. Over a limit cycle of the loose joint the difference
# decides whether the cycle lasts.
TOOTH_TC = 0.004
TOOTH_IMP = (0.9, 0.95, 0.001)  # impedance at zero / full penetration, width (rad)
TOOTH_B = 2.0 / (TOOTH_IMP[1] * TOOTH_TC)
TOOTH_K = 1.0 / (TOOTH_IMP[1] ** 2 * TOOTH_TC ** 2)
PLAY_DAMPING = 1e-4  # N*m*s/rad between motor and link inside the play (the world's, world.PLAY_DAMPING)
SOLVER_SWEEPS = 3  # Gauss-Seidel sweeps of the coupled constraint solve (weak couplings: converged)
PLAY_SUBSTEPS = 10  # steps per tick with play: the world's 1 kHz (a loose joint's limit cycle is
# chaotic; at 2 ms a replay loses it)


def _stick(v, d):
    """Coulomb friction over one step: velocity change d (>= 0) removed, never reversing."""
    return np.where(np.abs(v) <= d, 0.0, v - np.copysign(d, v))


def _soft_friction(v0, v_free, d, dt):
    """Friction over one step as MuJoCo's soft frictionloss: v0 the velocity before the step,
    v_free after it without friction, d (>= 0) the most friction can remove (F dt / m)."""
    need = SOFT_IMPEDANCE * (SOFT_B * dt * v0 + (v_free - v0))
    return v_free - np.clip(need, -d, d)


def friction_law(soft: bool, dt: float):
    """(v0, v_free, d) -> velocity after a step with friction: MuJoCo's soft frictionloss (as
    the world), or with soft False a hard stick-slip."""
    if soft:
        return lambda v0, v_free, d: _soft_friction(v0, v_free, d, dt)
    return lambda v0, v_free, d: _stick(v_free, d)


def _soft_tooth(r, v, vm, vn, vmn, half, has_play, jr, ilink, dt):
    """Link and motor velocities after a step with the tooth contact at |r| = half (r = link -
    motor angle): the relative acceleration is pulled towards the limit's reference, as
    MuJoCo's soft constraint does (a = (1 - d) a0 + d a_ref, pushing only). The impulse is
    shared by the link (its diagonal inertia `ilink`) and the rotor. Only for `coupled = False`
    (the plant before the coupled solve, kept for comparison in docs/gap.md)."""
    pen = np.abs(r) - half
    touch = has_play & (pen > 0)
    if not touch.any():
        return vn, vmn
    s = np.sign(r)
    a0 = s * ((vn - v) - (vmn - vm)) / dt  # outward relative acceleration without the tooth
    x = np.clip(pen / TOOTH_IMP[2], 0.0, 1.0)
    imp = TOOTH_IMP[0] + (TOOTH_IMP[1] - TOOTH_IMP[0]) * np.where(x < 0.5, 2 * x * x, 1 - 2 * (1 - x) ** 2)
    aref = -TOOTH_B * s * (v - vm) - TOOTH_K * imp * pen
    dvr = np.where(touch, dt * np.minimum(imp * (aref - a0), 0.0), 0.0)  # outward change, <= 0
    return vn + s * dvr * jr / (jr + ilink), vmn - s * dvr * ilink / (jr + ilink)


def mass_terms(p, q, v):
    """LegDynamics.terms at link angles q, speeds v, with the thin-rod inertia of each link
    about its centre (the rods form, with the folded inertias)."""
    c, f, t = q
    vc, vf, vt = v
    i_c, i_f, i_t = p.inertia
    dcc, dff, dft, dtt, hc, hf, ht, gf, gt = p.leg.terms(q, v, _ARRAY)
    sf, cf = np.sin(f), np.cos(f)
    ss, cs = np.sin(f + t), np.cos(f + t)
    vc2 = vc * vc
    return (dcc + i_c + i_f * cf * cf + i_t * ss * ss, dff + i_f + i_t, dft + i_t, dtt + i_t,
            hc - 2 * i_f * sf * cf * vf * vc + 2 * i_t * cs * ss * (vf + vt) * vc,
            hf + i_f * vc2 * sf * cf - i_t * vc2 * cs * ss,
            ht - i_t * vc2 * cs * ss, gf, gt)


def _link_inverse(mcc, mff, dft, mtt) -> dict:
    """Inverse of the links' mass matrix (the coxa is decoupled from femur and tibia on the
    block), as {(i, k): entry} for the non-zero entries."""
    det = mff * mtt - dft * dft
    return {(0, 0): 1.0 / mcc, (1, 1): mtt / det, (2, 2): mff / det, (1, 2): -dft / det, (2, 1): -dft / det}


def _cons_dofs(c, s):
    """A constraint's Jacobian as (dof kind, joint, coefficient): link friction on the link,
    motor friction on the motor, the tooth on s * (link - motor)."""
    kind, j = c
    if kind == "L":
        return (("l", j, 1.0),)
    if kind == "M":
        return (("m", j, 1.0),)
    return (("l", j, s), ("m", j, -s))


def _inverse_entry(a, b, ml, im):
    """Entry of the inverse mass matrix of links and motors between dofs a and b, or None."""
    if a[0] == b[0] == "l":
        return ml.get((a[1], b[1]))
    if a[0] == b[0] == "m" and a[1] == b[1]:
        return im
    return None


def _cons_inverse_inertia(ci, ck, ml, im, si, sk):
    """J_i M^-1 J_k^T between two constraints (MuJoCo's A)."""
    total = 0.0
    for a in _cons_dofs(ci, si):
        for b in _cons_dofs(ck, sk):
            e = _inverse_entry(a, b, ml, im)
            if e is not None:
                total = total + a[2] * b[2] * e
    return total


def _coupled(ci, ck) -> bool:
    """Whether two constraints share inertia (a non-zero A entry)."""
    ml = _link_inverse(1.0, 1.0, 0.0, 1.0)
    return any(_inverse_entry(a, b, ml, 1.0) is not None for a in _cons_dofs(ci, 1.0) for b in _cons_dofs(ck, 1.0))


class LegSteps:
    """The physics steps of one replay: R rows of the leg (sets x segments, or guesses), each
    with its folded parameters `p` (per-row arrays), on the plant's servo and step settings."""

    def __init__(self, plant, p, rows: int):
        self.plant, self.p = plant, p
        has_play = p.play > 0
        self.has_play, self.any_play = has_play, bool(has_play.any())
        substeps = plant.substeps
        if self.any_play and plant.coupled:
            substeps = max(substeps, PLAY_SUBSTEPS)
        self.substeps = substeps
        self.dt = dt = plant.period / substeps
        self.fr = friction_law(plant.soft_friction, dt)
        self.jr = plant._armature
        sign = self.sign = plant._sign
        self.bias = CENTER_TICK + 0.5 + sign * (plant._map_offset + p.offset) / RAD_PER_TICK
        self.gain_tick = sign / RAD_PER_TICK
        self.half = p.play / 2
        # joint coupled to its motor: friction and damping of gear and effect act together;
        # with play the link side keeps only the positive extras (negative ones act on the
        # motor, as in the world)
        self.fric_rigid = np.maximum(p.friction + p.extra_friction, 0.0)
        self.damp_rigid = p.damping + p.extra_damping
        self.fric_link = np.maximum(p.extra_friction, 0.0)
        self.damp_link = np.maximum(p.extra_damping, 0.0)
        self.fric_motor = np.maximum(p.friction + np.minimum(p.extra_friction, 0.0), 0.0)
        self.damp_motor = p.damping + np.minimum(p.extra_damping, 0.0)
        self.capped = bool(np.isfinite(p.cap).any())
        self.delay = np.rint(p.delay_steps * (substeps / plant.substeps)).astype(np.int64)  # (R,) physics steps
        self.same_delay = bool((self.delay == self.delay[0]).all())
        self.rows = np.arange(rows)
        self.rigid0 = ~has_play
        self._constraints(rows)

    def _constraints(self, S: int) -> None:
        """With play, friction and teeth are solved together (`coupled_step`). Constraints: per
        joint j, friction on the link ("L", j), on the motor ("M", j), the tooth ("T", j) on
        the distance half - |link - motor|. Only those some row can use are kept."""
        p, has_play, rigid0, jr = self.p, self.has_play, self.rigid0, self.jr
        fric_l = self.fric_l = np.where(rigid0, self.fric_rigid, self.fric_link)
        fric_m = self.fric_m = np.where(has_play, self.fric_motor, 0.0)
        self.damp_l = np.where(rigid0, self.damp_rigid, self.damp_link)
        cons = [("L", j) for j in range(3) if (fric_l[:, j] > 0).any()] \
            + [("M", j) for j in range(3) if (fric_m[:, j] > 0).any()] + [("T", j) for j in range(3) if has_play[:, j].any()]
        self.cons = cons
        arm = self.arm = np.where(rigid0, jr, 0.0)
        im = self.im = 1.0 / jr
        if self.any_play:
            # MuJoCo regularises each constraint with its inverse inertia at qpos0 (all joints 0)
            z = np.zeros(S)
            dcc0, dff0, dft0, dtt0, *_ = mass_terms(p, (z, z, z), (z, z, z))
            ml0 = _link_inverse(dcc0 + arm[:, 0], dff0 + arm[:, 1], dft0, dtt0 + arm[:, 2])
            self.a0diag = {c: _cons_inverse_inertia(c, c, ml0, im, 1.0, 1.0) for c in cons}
            self.couplings = [[k for k, ck in enumerate(cons) if k != i and _coupled(ci, ck)] for i, ci in enumerate(cons)]

    # --- one step ---------------------------------------------------------------------------
    def goal(self, goal_ticks, step: int):
        """The goal ticks the servos see at physics step `step`, each row after its delay."""
        substeps, delay = self.substeps, self.delay
        if self.same_delay:
            return goal_ticks[max(step - int(delay[0]), 0) // substeps]
        return goal_ticks[np.maximum(step - delay, 0) // substeps, self.rows]

    def servo_torque(self, goal, q, v, vm):
        """The servo: potentiometer on the output (link) shaft, integer error, compliance curve,
        back-EMF on the motor's speed, the torque cap."""
        p = self.p
        pos = np.clip(np.floor(q * self.gain_tick + self.bias), 0, MAX_TICK)
        err = (goal - pos).astype(np.int64) + MAX_TICK
        tau = self.sign * p.drive * self.plant._lut[err] - p.brake * (np.where(self.has_play, vm, v) if self.any_play else v)
        if self.capped:
            tau = np.clip(tau, -p.cap, p.cap)
        return tau

    def step(self, tau, dm, q, v, qm, vm) -> None:
        """Advance links (q, v) and motors (qm, vm) in place by one physics step."""
        if not self.any_play:
            v[:] = self.velocity_step(self.rigid0, tau, v, dm, q)
            q += self.dt * v
        elif self.plant.coupled:
            self.coupled_step(tau, dm, q, v, qm, vm)
        else:
            self.uncoupled_play_step(tau, dm, q, v, qm, vm)

    def velocity_step(self, rigid, tau, v0, dm, q):
        """Link velocities after dt; `rigid` joints carry their rotor (no play open)."""
        p, dt, fr = self.p, self.dt, self.fr
        dcc, dff, dft, dtt, hc, hf, ht, gf, gt = dm
        arm = np.where(rigid, self.jr, 0.0)
        fric = np.where(rigid, self.fric_rigid, self.fric_link)
        damp = np.where(rigid, self.damp_rigid, self.damp_link)
        link_tau = np.where(rigid, tau, 0.0) - damp * v0 - (p.spring_k * q - p.spring_moment)
        rc = link_tau[:, 0] - hc
        rf = link_tau[:, 1] - hf - gf
        rt = link_tau[:, 2] - ht - gt
        mcc, mff, mtt = dcc + arm[:, 0], dff + arm[:, 1], dtt + arm[:, 2]
        det = mff * mtt - dft * dft
        vn = np.empty_like(v0)
        vn[:, 0] = fr(v0[:, 0], v0[:, 0] + dt * rc / mcc, fric[:, 0] * dt / mcc)
        vn[:, 1] = fr(v0[:, 1], v0[:, 1] + dt * (mtt * rf - dft * rt) / det, fric[:, 1] * dt / mff)
        vn[:, 2] = fr(v0[:, 2], v0[:, 2] + dt * (mff * rt - dft * rf) / det, fric[:, 2] * dt / mtt)
        return vn

    def uncoupled_play_step(self, tau, dm, q, v, qm, vm) -> None:
        """Play, solved one by one (`coupled = False`): motor and link move apart until a tooth
        closes the play; the soft tooth pushes them back as the world's joint limit does; the
        rigid one (soft_tooth False) makes the pair one body for the step, momentum kept."""
        dt, jr, half, has_play = self.dt, self.jr, self.half, self.has_play
        vn = self.velocity_step(self.rigid0, tau, v, dm, q)
        vmn = self.fr(vm, vm + dt * (tau - self.damp_motor * vm) / jr, self.fric_motor * dt / jr)
        if self.plant.soft_tooth:
            vn, vmn = _soft_tooth(q - qm, v, vm, vn, vmn, half, has_play, jr,
                                 np.column_stack([dm[0], dm[1], dm[3]]), dt)
            q += dt * vn
            qm += dt * vmn
            vm[:] = vmn
            v[:] = vn
            return
        d = (q + dt * vn) - (qm + dt * vmn)
        over = has_play & (np.abs(d) > half)
        if over.any():
            ilink = np.column_stack([dm[0], dm[1], dm[3]])
            v0 = np.where(over, (jr * vm + ilink * v) / (jr + ilink), v)
            vn = self.velocity_step(~has_play | over, tau, v0, dm, q)
            q += dt * vn
            qm[:] = np.where(over, q - np.clip(d, -half, half), qm + dt * vmn)
            vm[:] = np.where(over, vn, vmn)
        else:
            q += dt * vn
            qm += dt * vmn
            vm[:] = vmn
        v[:] = vn

    # --- the coupled solve --------------------------------------------------------------------
    def coupled_step(self, tau, dm, q, v, qm, vm) -> None:
        """One step of links and motors with friction and teeth solved together, as the
        world's solver does: a friction or tooth force on one joint also moves the others
        through the links' mass matrix (a free tibia link hanging on a femur that its gear
        friction brakes is pushed by that friction); damping implicit (MuJoCo's Euler)."""
        p, dt, jr, has_play, arm = self.p, self.dt, self.jr, self.has_play, self.arm
        damp_l, damp_motor = self.damp_l, self.damp_motor
        dcc, dff, dft, dtt, hc, hf, ht, gf, gt = dm
        r = q - qm
        slip = np.where(has_play, PLAY_DAMPING * (v - vm), 0.0)  # the world's damping in the play
        link_tau = np.where(self.rigid0, tau, 0.0) - damp_l * v - slip - (p.spring_k * q - p.spring_moment)
        force_l = [link_tau[:, 0] - hc, link_tau[:, 1] - hf - gf, link_tau[:, 2] - ht - gt]
        force_m = tau - damp_motor * vm + slip
        mcc, mff, mtt = dcc + arm[:, 0], dff + arm[:, 1], dtt + arm[:, 2]
        ml = _link_inverse(mcc, mff, dft, mtt)
        a0l = [ml[0, 0] * force_l[0], ml[1, 1] * force_l[1] + ml[1, 2] * force_l[2],
               ml[1, 2] * force_l[1] + ml[2, 2] * force_l[2]]
        a0m = force_m * self.im
        sv = -np.where(r >= 0, 1.0, -1.0)  # tooth direction: the distance grows with sv (link - motor)
        f = self._solve(*self._constraint_rows(r, v, vm, a0l, a0m, ml, sv), ml, sv)
        gl, gm = list(force_l), force_m.copy()  # smooth + constraint forces
        for (kind, j), fk in zip(self.cons, f):
            if kind == "L":
                gl[j] = gl[j] + fk
            elif kind == "M":
                gm[:, j] += fk
            else:
                gl[j] = gl[j] + sv[:, j] * fk
                gm[:, j] -= sv[:, j] * fk
        # implicit damping: (M + dt D) a = forces
        v[:, 0] += dt * gl[0] / (mcc + dt * damp_l[:, 0])
        mi = _link_inverse(mcc, mff + dt * damp_l[:, 1], dft, mtt + dt * damp_l[:, 2])
        v[:, 1] += dt * (mi[1, 1] * gl[1] + mi[1, 2] * gl[2])
        v[:, 2] += dt * (mi[1, 2] * gl[1] + mi[2, 2] * gl[2])
        vm[:] = np.where(has_play, vm + dt * gm / (jr + dt * damp_motor), v)
        q[:] += dt * v
        qm[:] = np.where(has_play, qm + dt * vm, q)

    def _constraint_rows(self, r, v, vm, a0l, a0m, ml, sv):
        """Per constraint: reference minus unconstrained acceleration b, force bounds lo and hi,
        and the diagonal of A + R (MuJoCo's soft-constraint regularisation)."""
        pen = np.abs(r) - self.half
        touch = self.has_play & (pen > 0)
        x = np.clip(pen / TOOTH_IMP[2], 0.0, 1.0)
        imp_t = TOOTH_IMP[0] + (TOOTH_IMP[1] - TOOTH_IMP[0]) * np.where(x < 0.5, 2 * x * x, 1 - 2 * (1 - x) ** 2)
        fric_l, fric_m, im = self.fric_l, self.fric_m, self.im
        b, lo, hi, diag = [], [], [], []
        for kind, j in self.cons:
            if kind == "L":
                b.append(-SOFT_B * v[:, j] - a0l[j])
                lo.append(-fric_l[:, j]), hi.append(fric_l[:, j])
                imp = SOFT_IMPEDANCE
            elif kind == "M":
                b.append(-SOFT_B * vm[:, j] - a0m[:, j])
                lo.append(-fric_m[:, j]), hi.append(fric_m[:, j])
                imp = SOFT_IMPEDANCE
            else:
                jv, ja = sv[:, j] * (v[:, j] - vm[:, j]), sv[:, j] * (a0l[j] - a0m[:, j])
                b.append(-TOOTH_B * jv + TOOTH_K * imp_t[:, j] * pen[:, j] - ja)
                lo.append(0.0), hi.append(np.where(touch[:, j], np.inf, 0.0))
                imp = imp_t[:, j]
            diag.append(_cons_inverse_inertia((kind, j), (kind, j), ml, im, sv[:, j], sv[:, j])
                        + (1.0 - imp) / imp * self.a0diag[(kind, j)])
        return b, lo, hi, diag

    def _solve(self, b, lo, hi, diag, ml, sv):
        """The constraint forces: projected Gauss-Seidel over the coupled constraints."""
        cons, im = self.cons, self.im
        pairs = [[(k, _cons_inverse_inertia(cons[i], cons[k], ml, im, sv[:, cons[i][1]], sv[:, cons[k][1]]))
                  for k in ks] for i, ks in enumerate(self.couplings)]
        f = [np.zeros(len(self.rows)) for _ in cons]
        for sweep in range(SOLVER_SWEEPS if len(cons) > 1 else 1):
            for i in range(len(cons)):
                g = b[i]
                for k, a_ik in pairs[i]:
                    g = g - a_ik * f[k]
                f[i] = np.minimum(np.maximum(g / diag[i], lo[i]), hi[i])
        return f


def run(plant, p, goal_ticks, q, v, qm, vm, out) -> None:
    """Replay rows of the leg over goal_ticks (n, R, 3) from the state (q, v) of the links and
    (qm, vm) of the motors, advanced in place; out[k] (k >= 1) receives the measured angles."""
    steps = LegSteps(plant, p, goal_ticks.shape[1])
    substeps = steps.substeps
    for k in range(1, goal_ticks.shape[0]):
        for sub in range(substeps):
            tau = steps.servo_torque(steps.goal(goal_ticks, (k - 1) * substeps + sub), q, v, vm)
            dm = mass_terms(p, (q[:, 0], q[:, 1], q[:, 2]), (v[:, 0], v[:, 1], v[:, 2]))
            steps.step(tau, dm, q, v, qm, vm)
        out[k] = q + p.offset
