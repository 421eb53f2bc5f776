"""The combination search per joint (issue 15 item 2): with the first effect in, a second
effect on another joint is tried, and kept, even when the first leaves that joint's gap
untouched and the joint's candidates rank far below the first joint's variants in total (a
small offset falls between the coarse grid's points, so only a fit started from the
candidate's own values finds it). Exercised on a toy plant (tests/lab/gap_synth.py)."""
from __future__ import annotations

import numpy as np
import pytest

from gap_synth import ToyPlant, site_of, toy_log
from lab.gap import diagnose as D
from lab.logio import JointLog


@pytest.fixture(scope="module")
def plant():
    return ToyPlant()


def _keys(effects):
    return [f"{e['effect']}:{e['site']}" for e in effects]


def test_a_second_effect_on_another_joint_is_tried_and_kept(plant):
    """Joint a: the rate halved (a 0.1 rad gap); joint b: a 4 mrad offset the first effect
    does not touch; joint c: a little reading noise no effect explains."""
    truth = [(site_of(plant, "gain:a"), [0.5]), (site_of(plant, "offset:b"), [0.004])]
    r = D.diagnose(plant, toy_log(truth, noise=(0, 0, 0.003))).result
    ranks = _keys(r["candidates"])
    assert ranks[0] == "gain:a" and ranks.index("offset:b") >= 4  # far down the single ranking
    steps = r["combination_steps"]
    assert [_keys(s["effects"]) for s in steps][:2] == [["gain:a"], ["gain:a", "offset:b"]]
    assert [f"{t['effect']}:{t['site']}" for t in r["combination_tried"] if t["kept"]][:1] == ["offset:b"]
    assert r["verdict"]["status"] == "named" and _keys(r["verdict"]["effects"]) == ["gain:a", "offset:b"]
    fitted = r["verdict"]["effects"][1]["params"]["offset"]
    assert fitted == pytest.approx(0.004, abs=5e-4)
    assert r["verdict"]["gap_after"]["per_joint"]["b"] < 0.3 * r["gap_before"]["per_joint"]["b"]


def test_an_addition_for_another_joint_is_tried_even_where_the_rest_of_the_gap_keeps_it_out(plant):
    """With more noise at c the offset still fixes b (tried, fitted, held out: in
    `combination_tried`), but shrinks the remaining gap by less than 30 %, so it is not kept:
    the rule for keeping an addition is the same as for any other."""
    truth = [(site_of(plant, "gain:a"), [0.5]), (site_of(plant, "offset:b"), [0.004])]
    r = D.diagnose(plant, toy_log(truth, noise=(0, 0, 0.01))).result
    tried = {f"{t['effect']}:{t['site']}": t for t in r["combination_tried"]}
    assert "offset:b" in tried and tried["offset:b"]["added_to"] == ["gain:a"]
    t = tried["offset:b"]
    assert t["params"]["offset"] == pytest.approx(0.004, abs=5e-4)
    assert t["gap_after"]["per_joint"]["b"] < 0.3 * r["gap_before"]["per_joint"]["b"]
    assert not t["passes"] and not t["kept"] and t["shrink_of_remaining"] < D.MIN_SHRINK
    assert _keys(r["verdict"]["effects"]) == ["gain:a"]


def test_one_effect_alone_gets_no_partner(plant):
    r = D.diagnose(plant, toy_log([(site_of(plant, "gain:a"), [0.5])], noise=(0, 0, 0.003))).result
    assert _keys(r["verdict"]["effects"]) == ["gain:a"]


def _distorted(log, amplitude=0.006):
    """The log read through a sensor whose error on joint c goes with its angle: a structure
    the toy plant lacks, in the reference and the field log alike (the plant's floor)."""
    meas = log.meas.copy()
    meas[:, 2] += amplitude * np.sin(60.0 * meas[:, 2])
    q = ToyPlant.resolution
    return JointLog(log.meta, log.t, log.leg, log.joints, log.set, np.round(meas / q) * q)


def test_an_addition_is_kept_by_what_it_explains_above_the_references_floor(plant):
    """A floor the plant leaves on its reference (joint c's sensor) is in the field log too and
    no effect can take it: the offset at b shrinks the rest of the gap above that floor by far
    more than 30 %, so it stays, though the rest of the plain gap shrinks by less."""
    truth = [(site_of(plant, "gain:a"), [0.5]), (site_of(plant, "offset:b"), [0.004])]
    reference = _distorted(toy_log(seed=5))
    r = D.diagnose(plant, _distorted(toy_log(truth)), reference).result
    floor = r["calibration"]["reference_gap"]["total"]
    tried = {f"{t['effect']}:{t['site']}": t for t in r["combination_tried"]}
    t = tried["offset:b"]
    assert t["shrink_of_remaining"] < D.MIN_SHRINK  # the plain rule would leave it out
    assert floor > 0.5 * t["gap_after"]["total"]
    assert t["kept"] and _keys(r["verdict"]["effects"]) == ["gain:a", "offset:b"]


def test_the_second_effect_is_chosen_from_more_than_the_grids_single_best(plant):
    """A delay of all joints and joint a's rate at 0.6: with the delay in, the grid's single best
    addition by the whole error is a's viscous friction (a slower a looks damped), and refined
    alone it passes; refining the grid's three best, the gain is among them and leaves less."""
    truth = [(site_of(plant, "delay:all"), [0.04]), (site_of(plant, "gain:a"), [0.6])]
    r = D.diagnose(plant, toy_log(truth, noise=(0, 0, 0.003))).result
    tried = {f"{t['effect']}:{t['site']}" for t in r["combination_tried"] if t["added_to"] == ["delay:all"]}
    assert {"gain:a", "viscous_friction:a"} <= tried
    assert _keys(r["verdict"]["effects"]) == ["delay:all", "gain:a"]
