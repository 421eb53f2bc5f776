"""The reference's ladder of plant structures (lab/gap/ladder.py): fitted on the reference's fit
segments, chosen on its held-out ones with a BIC penalty, folded into the nominal plant the
diagnosis runs on; the floor next to the quantisation floor, and `provisional` when the plant
cannot fit its reference. Synthetic bench logs (tests/lab/gap_synth.py), a few seconds each."""
from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest

from lab.gap import ladder as L
from lab.gap.bench_plant import STRUCTURE_DEFAULTS, load_bench_plant
from lab.gap.diagnose import calibrate_on, diagnose
from lab.gap.plant import Segment
from lab.gap.segments import make_segments, split
from tests.lab.gap_synth import bench_log, bench_plant, site_of

PLANTS = Path(__file__).parents[2] / "lab" / "gap" / "plants"
TRUTH = {"kt": 0.35, "R": 3.0, "armature": 0.002, "coulomb": 0.03, "viscous": 0.01}


@pytest.fixture(scope="module")
def plant():
    return bench_plant()


def _ladder(plant, log, **kw):
    params, held, record = L.ladder_calibration(plant, make_segments(log), **kw)
    json.dumps(record, allow_nan=False)  # every number finite
    return params, held, record


def test_rungs_of_the_bench_plant_follow_the_issue_order(plant):
    names = [r.name for r in L.rungs_for(plant)]
    assert names == ["stribeck", "load", "directional", "backlash", "firmware_gain", "torque_limit", "delay", "offset"]
    ax12 = load_bench_plant(PLANTS / "ax12a-horn.toml")
    assert "compliance" in [r.name for r in L.rungs_for(ax12)] and "firmware_gain" not in [r.name for r in L.rungs_for(ax12)]
    for rung in L.rungs_for(plant) + L.rungs_for(ax12):  # every key is one the plant reads
        assert set(rung.keys) <= set(STRUCTURE_DEFAULTS)


def test_the_criterion_asks_a_parameter_to_pay_for_itself():
    """BIC on held-out MSE with n = held-out segments: one more parameter must lower the MSE
    by the factor n^(-1/n) (20 segments: 14 %, i.e. ~7 % of RMSE)."""
    sc = L._Scorer.__new__(L._Scorer)
    sc.n_eff = 20
    need = 20 ** (-1 / 20)
    assert sc.criterion(need * 0.999, 6) < sc.criterion(1.0, 5) < sc.criterion(need * 1.001, 6)


def test_a_plain_coulomb_viscous_reference_keeps_m1_and_fits_to_its_quantisation_floor(plant):
    log = bench_log(plant, n=4800, calibration=TRUTH, seed=3)
    params, held, rec = _ladder(plant, log)
    assert rec["winner"]["structure"] == "M1", [(r["rung"], r["accepted"]) for r in rec["structures"]]
    assert set(params) == set(TRUTH)
    assert rec["quantisation_floor_rad"] == pytest.approx(plant.resolution / math.sqrt(12))
    assert rec["floor_ratio"] < L.PROVISIONAL_RATIO and not rec["provisional"]  # ~4x: the start speed (bench_plant._start_speed)
    assert len(rec["structures"]) == 1 + len(L.rungs_for(plant))
    assert rec["encoder"]["on_grid_share"] == 1.0
    assert rec["encoder"]["observed_step_rad"] == pytest.approx(plant.resolution, rel=1e-3)


def test_load_dependent_friction_in_the_reference_wins_and_is_recovered(plant):
    truth = dict(TRUTH, load_mu=0.25)
    log = bench_log(plant, n=4800, calibration=truth, seed=4)
    params, held, rec = _ladder(plant, log)
    rows = {r["rung"]: r for r in rec["structures"]}
    assert rows["load"]["accepted"]
    assert "load" in rec["winner"]["rungs"] and rec["winner"]["k"] <= 7
    assert params["load_mu"] == pytest.approx(0.25, abs=0.05)
    assert rec["floor_rad"] < 0.5 * rows["M1"]["held_rmse_rad"]
    assert not rec["provisional"]


def test_a_delay_in_the_reference_is_found_by_its_rung(plant):
    truth = dict(TRUTH, delay=0.02)
    log = bench_log(plant, n=4800, calibration=truth, seed=5)
    params, held, rec = _ladder(plant, log)
    assert "delay" in rec["winner"]["rungs"], [(r["rung"], r["accepted"], r.get("held_rmse_rad")) for r in rec["structures"]]
    assert params["delay"] == pytest.approx(0.02, abs=0.004)


@pytest.mark.slow  # a whole diagnosis on top of the ladder
def test_a_reference_the_plant_cannot_fit_makes_every_verdict_provisional(plant):
    """A reading distorted outside every rung (a lagging, wobbling sensor): the floor is many
    quantisation floors; the ladder says so in one line, the diagnosis warns and marks its verdict."""
    def sensor(y):
        return y + 0.02 * np.sin(np.arange(len(y)) * 0.37)
    ref = bench_log(plant, n=3600, calibration=TRUTH, seed=6, sensor=sensor)
    target = bench_log(plant, n=3600, calibration=TRUTH, seed=7, sensor=sensor,
                       effects=[(site_of(plant, "payload:arm"), [0.2, 0.1])])
    cal = calibrate_on(plant, ref)
    rec = cal["ladder"]
    assert rec["provisional"] and rec["floor_ratio"] > L.PROVISIONAL_RATIO
    assert "cannot fit its reference" in rec["line"] and "provisional" in rec["line"] and "\n" not in rec["line"]
    diag = diagnose(plant, target, ref, calibration=cal)
    r = diag.result
    assert r["verdict"]["provisional"] is True and r["verdict"]["provisional_reason"] == rec["line"]
    assert any("cannot fit its reference" in w for w in r["warnings"])
    json.dumps(r, allow_nan=False)


@pytest.mark.slow  # a whole diagnosis on top of the ladder
def test_the_winner_is_the_nominal_plant_of_the_diagnosis(plant):
    """Reference with load friction, target with a payload on top: the diagnosis runs on the
    learned structure (its parameters in calibration.params) and names the payload alone."""
    truth = dict(TRUTH, load_mu=0.25)
    ref = bench_log(plant, n=4800, calibration=truth, seed=8)
    target = bench_log(plant, n=3600, calibration=truth, seed=9, effects=[(site_of(plant, "payload:arm"), [0.15, 0.1])])
    r = diagnose(plant, target, ref).result
    cal = r["calibration"]
    assert "ladder" in cal and cal["params"] == cal["ladder"]["params"] and "load_mu" in cal["params"]
    assert r["verdict"]["provisional"] is False
    assert [e["effect"] for e in r["verdict"]["effects"]] == ["payload"], r["verdict"]
    assert r["verdict"]["shrink"] > 0.7
    json.dumps(r, allow_nan=False)


def test_effects_act_on_top_of_the_learned_structure(plant):
    """A nominal duty gain and an effect's gain multiply; load friction, delay, offset and play add."""
    n = 400
    goal = np.sin(np.arange(n) * 0.02)[:, None]
    seg = [Segment(goal, np.zeros((n, 1)), 0.0, {"kp": "400"})]
    s = lambda cal, eff: plant.simulate(seg, dict(TRUTH, **cal), eff)[0]
    site = lambda key: site_of(plant, key)
    assert np.allclose(s({"duty_gain": 0.8}, [(site("gain:arm"), [0.5])]), s({"duty_gain": 0.4}, []))
    assert np.allclose(s({"load_mu": 0.1}, [(site("load_friction:arm"), [0.15])]), s({"load_mu": 0.25}, []))
    assert np.allclose(s({"delay": 0.01}, [(site("delay:all"), [0.01])]), s({"delay": 0.02}, []))
    assert np.allclose(s({"offset": 0.02}, [(site("offset:arm"), [0.03])]), s({"offset": 0.05}, []))
    assert np.allclose(s({"backlash": 0.02}, [(site("backlash:arm"), [0.01])]), s({"backlash": 0.03}, []))
    # the directional term: equal coefficients are the plain load term
    assert np.allclose(s({"load_mu": 0.2, "load_mu_ext": 0.2}, []), s({"load_mu": 0.2}, []))
    assert not np.allclose(s({"load_mu": 0.2, "load_mu_ext": 0.05}, []), s({"load_mu": 0.2}, []))
    # a Stribeck effect is a second term beside a nominal one
    base = s({"stribeck": 0.05, "stribeck_v": 0.1}, [])
    assert not np.allclose(s({"stribeck": 0.05, "stribeck_v": 0.1}, [(site("stribeck_friction:arm"), [0.05, 0.5])]), base)
    with pytest.raises(ValueError, match="unknown calibration"):
        s({"no_such_structure": 1.0}, [])


def test_an_ax12_plant_fits_its_compliance_registers():
    """The AX-12 curve as fitted, not as the datasheet: a horn whose firmware runs margin 3,
    slope 64, punch 8 is found by the compliance rung's grid (registers are integers)."""
    ax12 = load_bench_plant(PLANTS / "ax12a-horn.toml")
    start = {p.name: p.start for p in ax12.calibration_params()}
    truth = dict(start, compliance_margin=3, compliance_slope=64, punch=8)
    rng = np.random.default_rng(11)
    n = 1500
    levels = np.repeat(rng.uniform(-1.2, 1.2, n // 50), 50)  # steps, held 0.5 s
    goal = np.convolve(levels, np.ones(5) / 5, mode="same")[:, None]
    seg = Segment(goal, np.full((n, 1), goal[0, 0]), 0.0, {})
    y = ax12.simulate([seg], truth, [])[0]
    meas = np.round(y / ax12.resolution) * ax12.resolution
    from lab.logio import JointLog
    log = JointLog({"period": "0.01", "source": "synthetic"}, np.arange(n) * 0.01, None, ("arm",), goal, meas)
    rungs = [r for r in L.rungs_for(ax12) if r.name == "compliance"]
    params, held, rec = _ladder(ax12, log, rungs=rungs)
    assert rec["winner"]["rungs"] == ["M1", "compliance"]
    assert (params["compliance_margin"], params["compliance_slope"]) == (3, 64)
    # the punch trades off against Coulomb friction on holds (8 vs the fitted value): the
    # replay is as good as the truth's, not the register
    sc = L._Scorer(ax12, *split(make_segments(log)))
    true_held = sc.score(L._Model(("truth",), [], truth)).held_rmse
    assert rec["floor_rad"] < 1.5 * true_held  # measured 1.44x: the punch-friction trade-off
    assert rec["structures"][0]["held_rmse_rad"] > 5 * rec["floor_rad"]  # the factory curve does not fit
