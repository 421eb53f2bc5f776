"""Every candidate's bounds keep its plant physical, and a candidate the plant cannot replay
is refused with the plant's reason while the diagnosis (and the BAM study) goes on without it:
a bench log of another servo than the plant's once ended `scarab gap` in a traceback from the
payload candidate (an arm left with negative inertia)."""
from __future__ import annotations

import itertools
import json
import tomllib
from pathlib import Path

import numpy as np
import pytest

from lab.gap import bench_study
from lab.gap.bam import runs_to_log
from lab.gap.bench_plant import parse_bench_plant
from lab.gap.diagnose import diagnose
from lab.gap.leg_plant import LegPlant
from lab.gap.plant import EffectSite, ParamSpec, Segment
from lab.gap.report import write_report

PLANT_TOML = Path(__file__).parents[2] / "lab" / "gap" / "plants" / "xl330-pendulum.toml"


def _bench(mass=None, length=None, arm_mass=None):
    doc = tomllib.loads(PLANT_TOML.read_text())
    for key, value in (("mass", mass), ("length", length), ("arm_mass", arm_mass)):
        if value is not None:
            doc["load"][key] = value
    return parse_bench_plant(doc, "test.toml")


def _corners(site: EffectSite):
    return [list(c) for c in itertools.product(*[(p.lo, p.hi) for p in site.params])]


def _lowest(specs) -> dict:
    """The calibration at its lower bounds: the least inertia, friction and damping."""
    return {p.name: p.lo for p in specs}


@pytest.mark.parametrize("mass,length,arm_mass", [(None, None, None),  # the XL-330 bench
                                                  (0.259, 0.05, 0.0),  # a Feetech STS3032 bench
                                                  (0.02, 0.03, 0.01)])  # a light arm
def test_every_bench_candidate_inside_its_bounds_is_a_physical_plant(mass, length, arm_mass):
    plant = _bench(mass, length, arm_mass)
    t = np.arange(200) * plant.period
    seg = Segment(np.sin(3 * t)[:, None], np.sin(3 * t)[:, None], 0.0, {"kp": "400"})
    for cal in ({}, _lowest(plant.calibration_params())):
        for site in plant.effect_sites():
            for corner in _corners(site):
                p = plant._resolve(cal, [(site, corner)])
                assert p["inertia"] > 0 and p["mgl"] >= 0, (site.key, corner)
                assert np.isfinite(plant.simulate([seg], cal, [(site, corner)])[0]).all(), (site.key, corner)


def test_every_leg_candidate_inside_its_bounds_is_a_physical_leg():
    plant = LegPlant()
    t = np.arange(60) * plant.period
    goal = np.column_stack([0.3 * np.sin(2 * t), -0.4 + 0.3 * np.sin(3 * t), 0.8 + 0.3 * np.cos(2 * t)])
    before = goal[:1] + np.zeros((30, 3))
    seg = Segment(goal, goal.copy(), 0.0, {}, before, before.copy())
    for cal in ({}, _lowest(plant.calibration_params())):
        sets = [[(site, corner)] for site in plant.effect_sites() for corner in _corners(site)]
        for effects, sims in zip(sets, plant.simulate_many([seg], cal, sets)):
            assert np.isfinite(sims[0]).all() and np.abs(sims[0]).max() < 10, effects


class _Overreaching:
    """A bench plant whose payload candidate asks for more mass than the arm has (1-2 kg off
    an arm of 0.49 kg): every point of it is an arm with negative inertia."""

    def __init__(self, plant):
        self._plant = plant

    def __getattr__(self, name):
        return getattr(self._plant, name)

    def effect_sites(self):
        impossible = ParamSpec("mass", -2.0, -1.0, -1.5, "kg")
        return tuple(EffectSite(s.effect, s.site, (impossible, s.params[1])) if s.effect == "payload" else s
                     for s in self._plant.effect_sites())


def test_a_bench_plant_asked_for_an_impossible_payload_refuses_it_and_the_diagnosis_completes(xl330_runs, tmp_path):
    plant = _Overreaching(_bench())
    target = runs_to_log([r for r in xl330_runs if r.kp == 800])
    diagnosis = diagnose(plant, target, target_name="kp800")
    result = diagnosis.result
    json.dumps(result)  # what `scarab gap --json` writes
    write_report(diagnosis, tmp_path / "report", plant.joints, plant.period)
    assert "payload:arm (single): the arm's inertia" in (tmp_path / "report" / "report.md").read_text()
    refused = {f"{r['effect']}:{r['site']}": r for r in result["refused"]}
    assert list(refused) == ["payload:arm"]
    assert refused["payload:arm"]["stage"] == "single"
    assert "payload too negative" in refused["payload:arm"]["reason"]
    keys = [f"{c['effect']}:{c['site']}" for c in result["candidates"]]
    assert "payload:arm" not in keys and len(keys) == len(plant.effect_sites()) - 1
    assert result["verdict"]["status"] in ("named", "named_with_warnings", "none", "ambiguous", "unexplained")


def test_the_bam_study_refuses_an_impossible_payload_and_fits_the_rest(xl330_runs):
    runs = [r for r in xl330_runs if r.meta["trajectory"] == "sin_sin"]
    result = bench_study.study(_Overreaching(_bench()), runs, 800, singles=["payload", "gain"], combine=False,
                               max_nfev=3)
    assert [r["model"] for r in result["refused"]] == ["payload"]
    assert "payload too negative" in result["refused"][0]["reason"]
    assert {m["model"] for m in result["models"]} == {"nominal", "gain"}
