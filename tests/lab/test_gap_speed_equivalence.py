"""The gap diagnosis's fast paths compute what the plain computation does: the coupled
constraint solve equals a dense projected Gauss-Seidel on each row's own constraints; a set's
replay does not depend on the sets that share its pass, history guesses stopped early included
(the remembered replays and the lockstep fits rely on that); lockstep fits equal fits run one
after the other, and so does the ladder with its refits side by side. Why these paths exist and what they gain: docs/design/gap-speed.md."""
from __future__ import annotations

import numpy as np
import pytest

import lab.gap.leg_physics as leg_physics
from lab.gap import soft_constraints as sc
from lab.gap.bench_plant import load_bench_plant
from lab.gap.fit import least_squares_fit
from lab.gap.leg_plant import LegPlant
from lab.gap.lockstep import side_by_side
from lab.gap.plant import Segment
from tests.lab.gap_synth import lagging_leg_segments
from lab.gap.replay_memo import ReplayMemo
from pathlib import Path

PLANT_TOML = Path(__file__).parents[2] / "lab" / "gap" / "plants" / "xl330-pendulum.toml"


def _random_link_inverse(rng, rows):
    """The links' inverse mass matrix of random positive definite ones (coxa apart)."""
    mcc = rng.uniform(1e-4, 1e-3, rows)
    mff, mtt = rng.uniform(2e-4, 1e-3, rows), rng.uniform(1e-4, 5e-4, rows)
    dft = rng.uniform(-0.8, 0.8, rows) * np.sqrt(mff * mtt)
    return sc.link_inverse(mcc, mff, dft, mtt)


def _dense_forces(i, loose, fric_l, fric_m, half, im, ml, ml0, v, vm, a0l, a0m, r):
    """Row i's constraint forces from A = J M^-1 J^T over its links and motors, written out
    densely: friction on each link, then per loose joint its motor's friction and its tooth."""
    joints = sorted(loose[:, i])
    cons = [("L", j) for j in range(3)] + [("M", j) for j in joints] + [("T", j) for j in joints]

    def inverse(m):
        out = np.zeros((6, 6))
        for (a, b), e in m.items():
            out[a, b] = e[i]
        out[3:, 3:] = np.diag(im[:, i])
        return out

    s = {j: -1.0 if r[j, i] >= 0 else 1.0 for j in joints}
    jac = np.zeros((len(cons), 6))
    jac0 = np.zeros((len(cons), 6))
    for c, (kind, j) in enumerate(cons):
        if kind == "L":
            jac[c, j] = jac0[c, j] = 1.0
        elif kind == "M":
            jac[c, 3 + j] = jac0[c, 3 + j] = 1.0
        else:
            jac[c, j], jac[c, 3 + j] = s[j], -s[j]
            jac0[c, j], jac0[c, 3 + j] = 1.0, -1.0
    a = jac @ inverse(ml) @ jac.T
    a0 = np.diag(jac0 @ inverse(ml0) @ jac0.T)
    b, lo, hi, reg = [], [], [], []
    for c, (kind, j) in enumerate(cons):
        if kind == "L":
            b.append(-sc.SOFT_B * v[j, i] - a0l[j, i]), lo.append(-fric_l[j, i]), hi.append(fric_l[j, i])
            imp = sc.SOFT_IMPEDANCE
        elif kind == "M":
            b.append(-sc.SOFT_B * vm[j, i] - a0m[j, i]), lo.append(-fric_m[j, i]), hi.append(fric_m[j, i])
            imp = sc.SOFT_IMPEDANCE
        else:
            pen = abs(r[j, i]) - half[j, i]
            imp = float(sc.tooth_impedance(np.array([pen]))[0])
            b.append(-sc.TOOTH_B * s[j] * (v[j, i] - vm[j, i]) + sc.TOOTH_K * imp * pen
                     - s[j] * (a0l[j, i] - a0m[j, i]))
            lo.append(0.0), hi.append(np.inf if pen > 0 else 0.0)
        reg.append((1 - imp) / imp * a0[c])
    f = np.zeros(len(cons))
    for _ in range(sc.SOLVER_SWEEPS):
        for c in range(len(cons)):
            g = b[c] - a[c] @ f + a[c, c] * f[c]
            f[c] = min(max(g / (a[c, c] + reg[c]), lo[c]), hi[c])
    return dict(zip(cons, f))


@pytest.mark.parametrize("n_loose", [1, 2])
def test_the_coupled_solve_gives_each_row_the_dense_solve_of_its_own_constraints(n_loose):
    rng = np.random.default_rng(n_loose)
    rows = 300
    loose = np.sort(np.array([rng.choice(3, n_loose, replace=False) for _ in range(rows)]).T, axis=0)
    play = np.zeros((3, rows), bool)
    for k in range(n_loose):
        play[loose[k], np.arange(rows)] = True
    fric_l = np.where(rng.random((3, rows)) < 0.3, 0.0, rng.uniform(0.01, 0.1, (3, rows)))
    fric_m = np.where(play, rng.uniform(0.01, 0.1, (3, rows)), 0.0)
    half = np.where(play, rng.uniform(0.01, 0.1, (3, rows)), 0.0)
    r = half * rng.uniform(-1.3, 1.3, (3, rows))  # inside the play and pressing on a tooth
    v, vm = rng.normal(0, 2, (3, rows)), rng.normal(0, 2, (3, rows))
    a0l, a0m = rng.normal(0, 300, (3, rows)), rng.normal(0, 300, (3, rows))
    ml, ml0 = _random_link_inverse(rng, rows), _random_link_inverse(rng, rows)
    im = 1 / rng.uniform(0.8e-4, 1.6e-4, (3, rows))  # each row's rotors, each joint its own
    solve = sc.CoupledSolve(fric_l, fric_m, loose, half, im, ml0)
    f, _ = solve.forces(v, vm, a0l, a0m, ml, r)
    touching = 0
    for i in range(rows):
        dense = _dense_forces(i, loose, fric_l, fric_m, half, im, ml, ml0, v, vm, a0l, a0m, r)
        fast = {(kind, j if kind == "L" else int(loose[j, i])): fk[i] for (kind, j), fk in zip(solve.cons, f)}
        for c, value in dense.items():
            assert fast.get(c, 0.0) == pytest.approx(value, rel=1e-9, abs=1e-9 * (1 + abs(value))), (i, c)
        touching += any(c[0] == "T" and value > 0 for c, value in dense.items())
    assert touching > rows // 10  # the teeth push in many rows


def test_a_sets_replay_does_not_depend_on_the_sets_sharing_its_pass(monkeypatch):
    plant = LegPlant()
    segs = lagging_leg_segments(8, 25)
    by = {s.key: s for s in plant.effect_sites()}
    sets = [[], [(by["spring:femur"], [0.3, -0.5])], [(by["delay:all"], [0.03])],
            [(by["viscous_friction:tibia"], [-0.15]), (by["torque_limit:coxa"], [0.2])]]
    sets += [[(by[f"backlash:{j}"], [play])] for j in ("coxa", "femur", "tibia") for play in (0.04, 0.12, 0.2)]
    sets += [[(by["backlash:tibia"], [0.1]), (by["backlash:coxa"], [0.12])],
             [(by["backlash:femur"], [0.08]), (by["delay:all"], [0.02]), (by["coulomb_friction:femur"], [0.1])]]
    windows = []
    real = leg_physics.run

    def spy(*args, **kw):
        windows.append(args[-1] if len(args) > 8 else kw.get("ticks"))
        return real(*args, **kw)

    monkeypatch.setattr(leg_physics, "run", spy)
    together = plant.simulate_many(segs, {}, sets)
    assert any(w is not None for w in windows)  # some history guesses stopped early
    for effects, sims in zip(sets, together):
        alone = plant.simulate_many(segs, {}, [effects])[0]
        for a, b in zip(sims, alone):
            np.testing.assert_array_equal(a, b, err_msg=str([s.key for s, _ in effects]))


def _bench_segments(plant, n_seg=6, n=200):
    rng = np.random.default_rng(3)
    t = np.arange(n) * plant.period
    goals = rng.uniform(0.4, 1.2) * np.sin(2 * np.pi * rng.uniform(0.5, 2.0, n_seg)[:, None] * t)
    segs = [Segment(g[:, None], g[:, None], i * 2.0, {"kp": "400"}) for i, g in enumerate(goals)]
    site = {s.effect: s for s in plant.effect_sites()}
    cal = {"kt": 0.32, "R": 3.3, "armature": 0.002, "coulomb": 0.05, "viscous": 0.01}
    sims = plant.simulate(segs, cal, [(site["gain"], [1.6]), (site["delay"], [0.015])])
    return [Segment(s.set, m, s.t0, s.info) for s, m in zip(segs, sims)], cal, site


def test_remembered_replays_are_the_plants_and_read_only():
    plant = load_bench_plant(PLANT_TOML)
    segs, cal, site = _bench_segments(plant)
    memo = ReplayMemo(plant)
    sets = [[(site["gain"], [1.2])], [], [(site["delay"], [0.01])]]
    first = memo.simulate_many(segs, cal, sets)
    again = memo.simulate_many(segs, cal, sets[::-1])
    for a, b, c in zip(first, plant.simulate_many(segs, cal, sets), again[::-1]):
        for x, y, z in zip(a, b, c):
            np.testing.assert_array_equal(x, y)
            assert z is x and not x.flags.writeable


def test_lockstep_fits_equal_fits_one_after_the_other():
    plant = load_bench_plant(PLANT_TOML)
    segs, cal, site = _bench_segments(plant)
    fits = [lambda pl, e=e, x=x: least_squares_fit(pl, segs, cal, [], [site[e]], x, max_nfev=6)
            for e, x in (("gain", [1.0]), ("delay", [0.0]), ("offset", [0.0]))]
    alone = [f(plant) for f in fits]
    together = side_by_side(ReplayMemo(plant), fits)
    for a, b in zip(alone, together):
        assert a.effects[0][1] == b.effects[0][1] and a.fit_sse == b.fit_sse and a.evaluations == b.evaluations

    def broken(pl):
        pl.simulate(segs, cal, [(site["gain"], [1.0])])
        raise ValueError("this fit fails")

    with pytest.raises(ValueError, match="this fit fails"):
        side_by_side(ReplayMemo(plant), [fits[0], broken, fits[1]])


def test_the_ladder_with_its_refits_side_by_side_equals_it_with_them_one_after_the_other(monkeypatch):
    from lab.gap import ladder
    from lab.gap.segments import make_segments
    from tests.lab.gap_synth import bench_log, bench_plant

    plant = bench_plant()
    log = bench_log(plant, n=2400, calibration={"kt": 0.35, "R": 3.0, "armature": 0.002, "coulomb": 0.03,
                                                "viscous": 0.01, "load_mu": 0.1}, seed=5)
    rungs = ladder.rungs_for(plant)[:3]  # stribeck, load, directional: two refits each
    together = ladder.ladder_calibration(plant, make_segments(log), rungs=rungs)[2]
    monkeypatch.setattr(ladder, "side_by_side", lambda pl, fits: [f(pl) for f in fits])
    alone = ladder.ladder_calibration(plant, make_segments(log), rungs=rungs)[2]
    assert together == alone
