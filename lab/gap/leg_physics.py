"""The leg plant's physics step: servo, links and motors of R rows of one leg at once.

What the world does (hal/emulator/world.py), written for one leg in numpy: Coulomb friction and
the backlash teeth are MuJoCo's soft constraints, not a hard stick-slip or a rigid stop, and with
a backlash, friction and tooth forces are solved together through the links' mass matrix, damping
implicit (`LegSteps.coupled_step`, `lab.gap.soft_constraints`), at the world's 1 kHz. `run`
replays goal ticks from a start state; `lab.gap.leg_plant.LegPlant` folds calibration and effects
into the per-row parameters it runs on. The state is held joint-major, (3, R): every per-joint
operation runs on a contiguous row, and whatever is constant over a replay is computed once.
The gear's learned structure (the reference's ladder, lab/gap/ladder.py `leg_rungs`) acts where
its Coulomb friction does: Stribeck friction as the world's Stribeck law has it (the friction
limit at the breakaway level, the loss along the motion given back as a push), load-dependent
friction raising the limit by |load_mu tau_m + load_mu_ext tau_load| (motor torque and the
links' load on the joint), and compliance curves per row; with every structure at its neutral
value a replay takes exactly the code path it took before the ladder.
Why each modelling choice, with the measurements: docs/design/gap-leg-plant.md.
"""
from __future__ import annotations

from dataclasses import fields, replace

import numpy as np

from estimator.dynamic import _ARRAY, LegDynamics
from hal.ax12 import CENTER_TICK, MAX_TICK, RAD_PER_TICK
from lab.gap.soft_constraints import (TOOTH_B, TOOTH_K, CoupledSolve, femur_tibia_inverse, friction_law, link_inverse,
                                      tooth_impedance)

PLAY_DAMPING = 1e-4  # N*m*s/rad between motor and link inside the play (the world's, world.PLAY_DAMPING)
PLAY_SUBSTEPS = 10  # steps per tick with play: the world's 1 kHz (a loose joint's limit cycle is
# chaotic; at 2 ms a replay loses it)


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
    imp = tooth_impedance(pen)
    aref = -TOOTH_B * s * (v - vm) - TOOTH_K * imp * pen
    dvr = np.where(touch, dt * np.minimum(imp * (aref - a0), 0.0), 0.0)  # outward change, <= 0
    return vn + s * dvr * jr / (jr + ilink), vmn - s * dvr * ilink / (jr + ilink)


def _rows(x, rows: int) -> np.ndarray:
    """A per-row parameter, (R, 3) or (R, 1), as a contiguous joint-major (3, R) array."""
    return np.ascontiguousarray(np.broadcast_to(x, (rows, 3)).T)


class LegSteps:
    """The physics steps of one replay: R rows of the leg (sets x segments, or guesses), each
    with its folded parameters `p` (per-row arrays), on the plant's servo and step settings.
    Arrays are joint-major, (3, R). Every row has play at the same number of joints (which
    ones may differ), so the coupled solve has the same constraints in every row."""

    def __init__(self, plant, p, rows: int):
        self.plant, self.p = plant, p
        has_play = self.has_play = _rows(p.play > 0, rows)
        count = has_play.sum(axis=0)
        if (count != count[0]).any():
            raise ValueError("a replay batch mixes rows with play at different numbers of joints; "
                             "LegPlant.simulate_pairs runs them apart")
        self.loose = np.argsort(~has_play, axis=0, kind="stable")[:count[0]]  # (n, R) joints with play
        self.any_play = bool(count[0])
        substeps = plant.substeps
        if self.any_play and plant.coupled:
            substeps = max(substeps, PLAY_SUBSTEPS)
        self.substeps = substeps
        self.dt = dt = plant.period / substeps
        self.fr = friction_law(plant.soft_friction, dt)
        self.jr = jr = _rows(p.armature, rows)  # (3, R) reflected rotor inertia
        sign = plant._sign
        self.lut = plant._lut
        lut_id = np.asarray(p.lut_id)
        self.lut_base = None
        if lut_id.any():  # fitted compliance registers: each row indexes its own curve
            self.lut = plant.compliance_flat()
            self.lut_base = np.ascontiguousarray(np.broadcast_to(lut_id * len(plant._lut), (3, rows)))
        self.stribeck_on = bool(np.any(np.asarray(p.stribeck) > 0))
        self.load_on = bool(np.any(np.asarray(p.load_mu) != 0) or np.any(np.asarray(p.load_mu_ext) != 0))
        self.structured = self.stribeck_on or self.load_on
        if self.stribeck_on:
            self.strib = _rows(p.stribeck, rows)
            self.inv_vs = _rows(1.0 / np.asarray(p.stribeck_v, dtype=float), rows)
        if self.load_on:
            self.load_mu, self.load_mu_ext = _rows(p.load_mu, rows), _rows(p.load_mu_ext, rows)
        self.drive = _rows(sign * p.drive, rows)  # torque per compliance-curve volt, signed
        self.brake = _rows(p.brake, rows)
        self.bias = _rows(CENTER_TICK + 0.5 + sign * (plant._map_offset + p.offset) / RAD_PER_TICK, rows)
        self.gain_tick = (sign / RAD_PER_TICK)[:, None]
        self.offset = _rows(p.offset, rows)
        self.half = _rows(p.play / 2, rows)
        self.capped = bool(np.isfinite(p.cap).any())
        if self.capped:
            self.cap = _rows(p.cap, rows)
            self.neg_cap = -self.cap
        self.sprung = bool(np.any(p.spring_k) or np.any(p.spring_moment))
        if self.sprung:
            self.spring_k, self.spring_moment = _rows(p.spring_k, rows), _rows(p.spring_moment, rows)
        # joint coupled to its motor: friction and damping of gear and effect act together;
        # with play the link side keeps only the positive extras (negative ones act on the
        # motor, as in the world); a negative extra takes away at most what the gear has
        self.fric_rigid = _rows(np.maximum(p.friction + p.extra_friction, 0.0), rows)  # (3, R)
        self.damp_rigid = _rows(np.maximum(p.damping + p.extra_damping, 0.0), rows)
        self.fric_link = _rows(np.maximum(p.extra_friction, 0.0), rows)
        self.damp_link = _rows(np.maximum(p.extra_damping, 0.0), rows)
        self.fric_motor = _rows(np.maximum(p.friction + np.minimum(p.extra_friction, 0.0), 0.0), rows)
        self.damp_motor = _rows(np.maximum(p.damping + np.minimum(p.extra_damping, 0.0), 0.0), rows)
        self.rigid_dt_fric = self.fric_rigid * dt
        self.delay = np.rint(p.delay_steps * (substeps / plant.substeps)).astype(np.int64)  # (R,) physics steps
        self.same_delay = bool((self.delay == self.delay[0]).all())
        self.rows = rows
        self.leg_constants = p.leg.constants(p.inertia)
        self.rigid0 = ~has_play
        self.im = 1.0 / jr
        if self.any_play:
            self._constraints(rows)

    def _constraints(self, rows: int) -> None:
        """With play, friction and teeth are solved together (`coupled_step`)."""
        has_play, rigid0, jr = self.has_play, self.rigid0, self.jr
        fric_l = np.where(rigid0, self.fric_rigid, self.fric_link)
        fric_m = np.where(has_play, self.fric_motor, 0.0)
        if self.structured:  # the gear's limits change per step (`_set_limits`): every gear constraint exists
            self.base_l, self.base_m = fric_l, fric_m
            fric_l, fric_m = fric_l + rigid0, fric_m + has_play
        self.damp_l = np.where(rigid0, self.damp_rigid, self.damp_link)
        self.dt_damp_l = self.dt * self.damp_l
        self.arm = np.where(rigid0, jr, 0.0)  # a rigid joint's link carries its rotor
        # MuJoCo regularises each constraint with its inverse inertia at qpos0 (all joints 0)
        z = np.zeros(rows)
        ml0 = link_inverse(*self._link_inertia(self.terms((z, z, z), (z, z, z))))
        self.solve = solve = CoupledSolve(fric_l, fric_m, self.loose, self.half, self.im, ml0)
        if self.structured:
            self.base_mk = [solve.gather(self.base_m, k) for k in range(len(self.loose))]
        self.motor_inertia_dt = [solve.gather(jr + self.dt * self.damp_motor, k) for k in range(len(self.loose))]

    def _link_inertia(self, dm):
        """(mcc, mff, dft, mtt): the links' mass matrix with the rotors the links carry."""
        arm = self.arm
        return dm[0] + arm[0], dm[1] + arm[1], dm[2], dm[3] + arm[2]

    # --- one step ---------------------------------------------------------------------------
    def goal_table(self, goal_ticks) -> np.ndarray:
        """Goal ticks (n, R, 3) as the (n, 3, R) table `goal` reads, plus MAX_TICK (the index
        of a zero error in the compliance curve)."""
        table = np.ascontiguousarray(goal_ticks.transpose(0, 2, 1)) + MAX_TICK
        if not self.same_delay:
            self._flat = table.reshape(-1)
            self._base = np.arange(3 * self.rows).reshape(3, self.rows)
        return table

    def goal(self, table, step: int):
        """The goal ticks (plus MAX_TICK) the servos see at physics step `step`, each row after
        its delay."""
        substeps, delay = self.substeps, self.delay
        if self.same_delay:
            return table[max(step - int(delay[0]), 0) // substeps]
        tick = np.maximum(step - delay, 0) // substeps
        return self._flat.take(tick * (3 * self.rows) + self._base)

    def servo_torque(self, goal, q, v, vm):
        """The servo: potentiometer on the output (link) shaft, integer error, compliance curve,
        back-EMF on the motor's speed, the torque cap."""
        pos = q * self.gain_tick
        pos += self.bias
        np.floor(pos, out=pos)
        np.maximum(pos, 0, out=pos)
        np.minimum(pos, MAX_TICK, out=pos)
        np.subtract(goal, pos, out=pos)  # the error, plus MAX_TICK: the curve's index
        index = pos.astype(np.intp)
        if self.lut_base is not None:
            index += self.lut_base
        tau = self.drive * self.lut.take(index)
        tau -= self.brake * (np.where(self.has_play, vm, v) if self.any_play else v)
        if self.capped:
            np.maximum(tau, self.neg_cap, out=tau)
            np.minimum(tau, self.cap, out=tau)
        return tau

    def terms(self, q, v):
        """The links' mass matrix, velocity and gravity torques (LegDynamics.terms, with each
        link's rod inertia about its centre)."""
        return self.p.leg.terms((q[0], q[1], q[2]), (v[0], v[1], v[2]), _ARRAY, constants=self.leg_constants)

    def gear_structure(self, tau, dm, speed):
        """The learned gear structure this step: (the friction limit's rise, the Stribeck push
        along the motion), (3, R) each; `speed` the gear's (the motor's where there is play)."""
        extra = np.zeros_like(tau)
        push = None
        if self.stribeck_on:  # the limit at breakaway, the loss along the motion given back
            extra += self.strib
            push = self.strib * (1.0 - np.exp(-np.square(speed * self.inv_vs))) * np.sign(speed)
        if self.load_on:
            hc, hf, ht, gf, gt = dm[4:]
            load = np.stack([-hc, -(hf + gf), -(ht + gt)])  # the links' load on each joint
            extra += np.abs(self.load_mu * tau + self.load_mu_ext * load)
        return extra, push

    def step(self, tau, dm, q, v, qm, vm) -> None:
        """Advance links (q, v) and motors (qm, vm) in place by one physics step."""
        if not self.any_play:
            if self.structured:
                extra, push = self.gear_structure(tau, dm, v)
                v[:] = self._link_velocity(tau if push is None else tau + push, v, dm, q, self.jr,
                                           (self.fric_rigid + extra) * self.dt, self.damp_rigid)
            else:
                v[:] = self._link_velocity(tau, v, dm, q, self.jr, self.rigid_dt_fric, self.damp_rigid)
            q += self.dt * v
        elif self.plant.coupled:
            self.coupled_step(tau, dm, q, v, qm, vm)
        else:
            self.uncoupled_play_step(tau, dm, q, v, qm, vm)

    def _link_velocity(self, link_tau, v0, dm, q, arm, dt_fric, damp):
        """Link velocities after dt under the drive torques `link_tau` on the links; `arm` the
        rotor inertia each link carries, `dt_fric` its friction limit times dt."""
        dt, fr = self.dt, self.fr
        dcc, dff, dft, dtt, hc, hf, ht, gf, gt = dm
        link_tau = link_tau - damp * v0
        if self.sprung:
            link_tau -= self.spring_k * q - self.spring_moment
        rc = link_tau[0] - hc
        rf = link_tau[1] - hf - gf
        rt = link_tau[2] - ht - gt
        m = np.empty_like(v0)  # each link's inertia with the rotor it carries
        np.add(dcc, arm[0], out=m[0])
        np.add(dff, arm[1], out=m[1])
        np.add(dtt, arm[2], out=m[2])
        mcc, mff, mtt = m
        det = mff * mtt - dft * dft
        free = np.empty_like(v0)  # the velocities without friction
        np.add(v0[0], dt * rc / mcc, out=free[0])
        np.add(v0[1], dt * (mtt * rf - dft * rt) / det, out=free[1])
        np.add(v0[2], dt * (mff * rt - dft * rf) / det, out=free[2])
        return fr(v0, free, dt_fric / m)

    def velocity_step(self, rigid, tau, v0, dm, q):
        """Link velocities after dt; `rigid` joints carry their rotor (no play open)."""
        fric = np.where(rigid, self.fric_rigid, self.fric_link)
        damp = np.where(rigid, self.damp_rigid, self.damp_link)
        return self._link_velocity(np.where(rigid, tau, 0.0), v0, dm, q, np.where(rigid, self.jr, 0.0),
                                   fric * self.dt, damp)

    def _set_limits(self, extra) -> None:
        """The coupled solve's gear friction limits this step: a rigid joint's on its link, a
        loose joint's on its motor, each its base limit plus the structure's rise `extra`."""
        solve = self.solve
        for c, (kind, j) in enumerate(solve.cons):
            if kind == "L":
                lim = self.base_l[j] + np.where(self.rigid0[j], extra[j], 0.0)
            elif kind == "M":
                lim = self.base_mk[j] + solve.gather(extra, j)
            else:
                continue
            solve.lo[c], solve.hi[c] = -lim, lim

    def uncoupled_play_step(self, tau, dm, q, v, qm, vm) -> None:
        """Play, solved one by one (`coupled = False`): motor and link move apart until a tooth
        closes the play; the soft tooth pushes them back as the world's joint limit does; the
        rigid one (soft_tooth False) makes the pair one body for the step, momentum kept."""
        dt, jr, half, has_play = self.dt, self.jr, self.half, self.has_play
        vn = self.velocity_step(self.rigid0, tau, v, dm, q)
        vmn = self.fr(vm, vm + dt * (tau - self.damp_motor * vm) / jr, self.fric_motor * dt / jr)
        ilink = np.stack([dm[0], dm[1], dm[3]])
        if self.plant.soft_tooth:
            vn, vmn = _soft_tooth(q - qm, v, vm, vn, vmn, half, has_play, jr, ilink, dt)
            q += dt * vn
            qm += dt * vmn
            vm[:] = vmn
            v[:] = vn
            return
        d = (q + dt * vn) - (qm + dt * vmn)
        over = has_play & (np.abs(d) > half)
        if over.any():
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

    def coupled_step(self, tau, dm, q, v, qm, vm) -> None:
        """One step of links and motors with friction and teeth solved together, as the
        world's solver does (`lab.gap.soft_constraints.CoupledSolve`); damping implicit
        (MuJoCo's Euler). A rigid joint's motor moves with its link; a loose one's link is
        driven through the play (its tooth), not by the servo directly."""
        dt, has_play, solve = self.dt, self.has_play, self.solve
        hc, hf, ht, gf, gt = dm[4:]
        if self.structured:
            extra, push = self.gear_structure(tau, dm, np.where(has_play, vm, v))
            self._set_limits(extra)
            if push is not None:
                tau = tau + push
        slip = np.where(has_play, PLAY_DAMPING * (v - vm), 0.0)  # the world's damping in the play
        link_tau = np.where(self.rigid0, tau, 0.0) - self.damp_l * v - slip
        if self.sprung:
            link_tau -= self.spring_k * q - self.spring_moment
        gl = np.empty_like(v)  # forces on the links: smooth, then + constraint forces
        np.subtract(link_tau[0], hc, out=gl[0])
        np.subtract(link_tau[1] - hf, gf, out=gl[1])
        np.subtract(link_tau[2] - ht, gt, out=gl[2])
        force_m = tau - self.damp_motor * vm + slip
        mcc, mff, dft, mtt = self._link_inertia(dm)
        ml = link_inverse(mcc, mff, dft, mtt)
        a0l = np.empty_like(v)
        np.multiply(ml[0, 0], gl[0], out=a0l[0])
        np.add(ml[1, 1] * gl[1], ml[1, 2] * gl[2], out=a0l[1])
        np.add(ml[1, 2] * gl[1], ml[2, 2] * gl[2], out=a0l[2])
        f, sv = solve.forces(v, vm, a0l, force_m * self.im, ml, q - qm)
        slots = range(len(solve.slots))
        gm = {k: solve.gather(force_m, k) for k in slots}  # a loose joint's motor: smooth + constraint forces
        for (kind, j), fk in zip(solve.cons, f):
            if kind == "L":
                gl[j] += fk
            elif kind == "M":
                gm[j] = gm[j] + fk
        for (kind, k), fk in zip(solve.cons, f):
            if kind == "T":
                push = sv[k] * fk
                solve.add(gl, k, push)
                gm[k] = gm[k] - push
        # implicit damping: (M + dt D) a = forces
        v[0] += dt * gl[0] / (mcc + self.dt_damp_l[0])
        m11, m12, m22 = femur_tibia_inverse(mff + self.dt_damp_l[1], dft, mtt + self.dt_damp_l[2])
        v[1] += dt * (m11 * gl[1] + m12 * gl[2])
        v[2] += dt * (m12 * gl[1] + m22 * gl[2])
        motor_v = {k: solve.gather(vm, k) + dt * gm[k] / self.motor_inertia_dt[k] for k in slots}
        motor_q = {k: solve.gather(qm, k) + dt * motor_v[k] for k in slots}
        q += dt * v
        vm[:] = v
        qm[:] = q
        for k in slots:
            solve.scatter(vm, k, motor_v[k])
            solve.scatter(qm, k, motor_q[k])


def run(plant, p, goal_ticks, q, v, qm, vm, out, ticks: tuple[int, int] | None = None) -> None:
    """Replay rows of the leg over goal_ticks (n, R, 3) from the state (q, v) of the links and
    (qm, vm) of the motors (R, 3), advanced in place; out[k] (k >= 1) receives the measured
    angles. `ticks` (first, last): replay only from tick `first` (the state then) to `last`."""
    steps = LegSteps(plant, p, goal_ticks.shape[1])
    substeps = steps.substeps
    table = steps.goal_table(goal_ticks)
    first, last = ticks or (0, goal_ticks.shape[0] - 1)
    qt, vt, qmt, vmt = (np.ascontiguousarray(x.T) for x in (q, v, qm, vm))
    for k in range(first + 1, last + 1):
        for sub in range(substeps):
            tau = steps.servo_torque(steps.goal(table, (k - 1) * substeps + sub), qt, vt, vmt)
            steps.step(tau, steps.terms(qt, vt), qt, vt, qmt, vmt)
        out[k] = (qt + steps.offset).T
    q[:], v[:], qm[:], vm[:] = qt.T, vt.T, qmt.T, vmt.T


def select_rows(p, rows):
    """The folded per-row parameters `p` of the given rows only."""
    def pick(x):
        if isinstance(x, LegDynamics):
            return replace(x, com=tuple(c[rows] for c in x.com), mass=tuple(m[rows] for m in x.mass))
        if isinstance(x, tuple):
            return tuple(pick(e) for e in x)
        return x[rows] if isinstance(x, np.ndarray) else x

    return replace(p, **{f.name: pick(getattr(p, f.name)) for f in fields(p)})


GUESS_LEAD_TICKS = 5  # ticks every guess runs before each group's lead is picked
GUESS_WINDOW = 5  # ticks between checks for guesses that can no longer be the best
GUESS_MIN_ROWS = 1500  # below this many rows one plain replay costs less than the stages


def run_guesses(plant, p, goal_ticks, q, v, qm, vm, out, target, groups: int, tie: tuple[float, float]) -> None:
    """`run` for rows that are guesses of G = `groups` groups (guess-major: row g * G + i),
    where what matters is which guesses of each group come closest to `target` (n, R, 3) in
    summed squared error (within the tolerance `tie` = (relative, absolute) of the best).

    Each group's lead (the guess closest after GUESS_LEAD_TICKS) is replayed to the end first;
    the other guesses then stop as soon as their error so far exceeds the lead's whole error
    beyond the tolerance (the error only grows), and their rows of `out` from there on are
    +inf. Rows that do not stop are replayed exactly as `run` replays them."""
    n, rows = goal_ticks.shape[0], goal_ticks.shape[1]
    last = n - 1
    if rows < GUESS_MIN_ROWS or last <= GUESS_LEAD_TICKS + GUESS_WINDOW:
        run(plant, p, goal_ticks, q, v, qm, vm, out)
        return

    def replay(sel, first, end):
        state = [x[sel] for x in (q, v, qm, vm)]
        part = out[:, sel]
        run(plant, select_rows(p, sel), goal_ticks[:, sel], *state, part, (first, end))
        for x, y in zip((q, v, qm, vm), state):
            x[sel] = y
        out[first + 1:end + 1, sel] = part[first + 1:end + 1]
        return ((part[first + 1:end + 1] - target[first + 1:end + 1, sel]) ** 2).sum(axis=(0, 2))

    everyone = np.arange(rows)
    error = ((out[0] - target[0]) ** 2).sum(axis=1) + replay(everyone, 0, GUESS_LEAD_TICKS)
    lead = error.reshape(-1, groups).argmin(axis=0) * groups + np.arange(groups)
    error[lead] += replay(lead, GUESS_LEAD_TICKS, last)
    # a guess whose error so far exceeds this cannot be within the tolerance of the best
    # (margin 1e-9 for the different order of summation)
    bound = (error[lead] * (1 + tie[0]) + tie[1]) * (1 + 1e-9)
    active = np.setdiff1d(everyone, lead)
    t = GUESS_LEAD_TICKS
    while active.size:
        off = error[active] > bound[active % groups]
        out[t + 1:, active[off]] = np.inf
        active = active[~off]
        if t == last or not active.size:
            break
        end = min(t + GUESS_WINDOW, last)
        error[active] += replay(active, t, end)
        t = end
