"""The bench plant of `scarab gap`, the BAM-run converter and the held-out study on the real
XL-330 pendulum logs (fixture: tests/data/gap/xl330-torque-on.json, see its README)."""
from __future__ import annotations

import json
import math
import re
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from lab.gap import bench_study
from lab.gap.bam import main as bam_main, parse_bam_run, runs_to_log
from lab.gap.bench_plant import BenchPlantError, load_bench_plant, parse_bench_plant
from lab.gap.fit import grid_search, least_squares_fit
from lab.gap.plant import Plant, Segment
from lab.logio import read_log, write_log

PLANT_TOML = Path(__file__).parents[2] / "lab" / "gap" / "plants" / "xl330-pendulum.toml"


@pytest.fixture(scope="module")
def plant():
    return load_bench_plant(PLANT_TOML)


def _sweep_segments(n_seg=6, n=200, period=0.005, kp=400.0, seed=0) -> list[Segment]:
    """Commanded swings of different amplitude and speed around the hanging position, and
    slow steps with holds (where static friction shows), alternating."""
    rng = np.random.default_rng(seed)
    t = np.arange(n) * period
    segs = []
    for i in range(n_seg):
        amp, f, ph = rng.uniform(0.4, 1.2), rng.uniform(0.5, 2.0), rng.uniform(0, 2 * np.pi)
        if i % 2:
            goal = amp * np.sin(2 * np.pi * f * t + ph)
        else:  # steps to random angles, each held for a quarter of the segment
            levels = rng.uniform(-1.0, 1.0, 4)
            goal = np.convolve(np.repeat(levels, n // 4), np.ones(15) / 15, mode="same")
        segs.append(Segment(goal[:, None], np.full((n, 1), goal[0]), i * 2.0, {"kp": str(kp)}))
    return segs


# near what the real logs calibrate to (docs/gap-xl330.md): a soft, slow position loop
XL330_LIKE = {"kt": 0.32, "R": 3.3, "armature": 0.002, "coulomb": 0.05, "viscous": 0.01}


def _with_meas(segs, sims):
    return [Segment(s.set, m, s.t0, s.info) for s, m in zip(segs, sims)]


def _site(plant, effect):
    return next(s for s in plant.effect_sites() if s.effect == effect)


# --- the plant ---------------------------------------------------------------------------


def test_plant_implements_the_interface_and_replays_free_run(plant):
    assert isinstance(plant, Plant)
    assert plant.joints == ("arm",) and plant.period == 0.005
    segs = _sweep_segments(n_seg=3)
    before = [s.set.copy() for s in segs]
    a = plant.simulate(segs, {}, [])
    b = plant.simulate(segs, {}, [])
    for s, x, y, s0 in zip(segs, a, b, before):
        assert x.shape == s.set.shape
        assert x[0, 0] == s.meas[0, 0]  # starts from the measured state
        np.testing.assert_array_equal(x, y)  # deterministic
        np.testing.assert_array_equal(s.set, s0)  # inputs untouched
    err = np.concatenate([x[:, 0] - s.set[:, 0] for x, s in zip(a, segs)])
    assert np.sqrt(np.mean(err ** 2)) > 0.01  # lags and sags: not a copy of the command


def test_a_held_goal_sags_under_gravity_as_the_p_loop_predicts(plant):
    goal = 0.8
    seg = Segment(np.full((600, 1), goal), np.full((600, 1), goal), 0.0, {"kp": "200"})
    cal = dict(XL330_LIKE, coulomb=0.02)
    q = plant.simulate([seg], cal, [])[0][-100:, 0]
    assert np.ptp(q) < 1e-4  # settled
    stiffness = cal["kt"] / cal["R"] * plant.vin * 200 * plant.error_gain  # N.m/rad of the P loop
    gravity = plant.mass * plant.length * 9.81 * np.sin(q[-1])
    assert q[-1] < goal  # hangs below the goal
    assert (goal - q[-1]) * stiffness == pytest.approx(gravity, abs=cal["coulomb"] + 1e-3)


def test_higher_p_gain_tracks_tighter(plant):
    def rms_error(kp):
        segs = _sweep_segments(kp=kp)
        sims = plant.simulate(segs, XL330_LIKE, [])
        return np.sqrt(np.mean(np.concatenate([(x - s.set)[:, 0] for x, s in zip(sims, segs)]) ** 2))

    assert rms_error(800) < 0.7 * rms_error(100)


def test_every_effect_changes_the_replay(plant):
    segs = _sweep_segments(n_seg=4)
    base = np.concatenate(plant.simulate(segs, XL330_LIKE, []))
    # a value well inside the bounds, away from the no-effect start (an encoder offset shows
    # only through gravity: the servo holds its own reading at the goal)
    values = {"payload": [0.2, 0.1], "spring": [0.5, 0.3], "backlash": [0.05], "coulomb_friction": [0.1],
              "viscous_friction": [0.2], "gain": [2.0], "torque_limit": [0.2], "delay": [0.02],
              "offset": [0.05], "stribeck_friction": [0.15, 0.1], "load_friction": [0.3]}
    sites = plant.effect_sites()
    assert {s.effect for s in sites} == set(values)
    for site in sites:
        moved = np.concatenate(plant.simulate(segs, XL330_LIKE, [(site, values[site.effect])]))
        assert np.sqrt(np.mean((moved - base) ** 2)) > 0.002, site.key  # > 1 encoder count


def test_bad_effects_are_refused(plant):
    from lab.gap.plant import EffectSite, ParamSpec

    segs = _sweep_segments(n_seg=1)
    with pytest.raises(ValueError, match="cannot model"):
        plant.simulate(segs, {}, [(EffectSite("gain", "tibia", (ParamSpec("factor", 0, 2, 1),)), [1.2])])
    with pytest.raises(ValueError, match="twice"):
        plant.simulate(segs, {}, [(_site(plant, "gain"), [1.2]), (_site(plant, "gain"), [1.1])])
    with pytest.raises(ValueError, match="unknown calibration"):
        plant.simulate(segs, {"kd": 1.0}, [])


@pytest.mark.parametrize("effect,truth,tol", [
    ("gain", [1.6], 0.05),
    ("delay", [0.015], 0.002),
    ("offset", [0.04], 0.005),
    ("load_friction", [0.2], 0.03),
    ("torque_limit", [0.3], 0.03),
])
def test_fitting_recovers_a_known_effect(plant, effect, truth, tol):
    """Data generated with the effect, diagnosed with the framework's grid + least squares."""
    site = _site(plant, effect)
    segs = _sweep_segments(n_seg=6, seed=3)
    data = _with_meas(segs, plant.simulate(segs, XL330_LIKE, [(site, truth)]))
    start = grid_search(plant, data, XL330_LIKE, [], [site])[0]
    fitted = least_squares_fit(plant, data, XL330_LIKE, [], [site], start.effects[0][1], max_nfev=30)
    assert fitted.effects[0][1] == pytest.approx(truth, abs=tol)


def test_segment_kp_comes_from_the_log_header(plant, xl330_runs):
    log = runs_to_log([r for r in xl330_runs if r.meta["trajectory"] == "sin_sin"])
    assert log.meta["kp"] == "mixed"
    # segments cut by the framework carry no header: the plant finds it through check_log
    plant.check_log(log)
    rows = np.flatnonzero(np.diff(log.t) > 0.5) + 1  # run starts
    kps = [plant.segment_kp(Segment(log.set[a:a + 50], log.meas[a:a + 50], float(log.t[a]), {}))
           for a in [0, *rows.tolist()]]
    assert kps == [100, 200, 400, 800]
    assert plant.segment_kp(Segment(log.set[:5].copy(), log.meas[:5].copy(), 0.0, {"kp": "200"})) == 200


def test_plant_toml_errors_are_one_clear_line(tmp_path):
    bad = tmp_path / "bad.toml"
    bad.write_text("[plant]\nperiod = [")
    with pytest.raises(BenchPlantError, match="not valid TOML"):
        load_bench_plant(bad)
    with pytest.raises(BenchPlantError, match="cannot read"):
        load_bench_plant(tmp_path / "missing.toml")
    import tomllib

    doc = tomllib.loads(PLANT_TOML.read_text())
    del doc["servo"]["kp"]
    with pytest.raises(BenchPlantError, match="missing key 'kp'"):
        parse_bench_plant(doc, "x.toml")
    doc = tomllib.loads(PLANT_TOML.read_text())
    doc["calibration"]["kt"] = [5.0, 0.3, 3.0]
    with pytest.raises(BenchPlantError, match="kt: start 5 outside"):
        parse_bench_plant(doc, "x.toml")


# --- the converter -------------------------------------------------------------------------


def _bam_doc(n=50, kp=400, off_from=None):
    t = np.arange(n) * 0.005
    return {"mass": 0.49, "length": 0.1, "kp": kp, "vin": 7.4, "motor": "xl330", "trajectory": "sin_sin", "dt": 0.005,
            "entries": [{"timestamp": float(x), "goal_position": float(np.sin(x)), "position": float(0.9 * np.sin(x)),
                         "speed": 0.0, "load": 0, "input_volts": 7.4, "temp": 30,
                         "torque_enable": off_from is None or i < off_from} for i, x in enumerate(t)]}


def test_converter_writes_a_scarab_log_and_drops_torque_off(tmp_path):
    a, b = tmp_path / "a.json", tmp_path / "b.json"
    a.write_text(json.dumps(_bam_doc(kp=100, off_from=30)))
    b.write_text(json.dumps(_bam_doc(kp=800)))
    out = tmp_path / "out.csv"
    assert bam_main([str(a), str(b), "-o", str(out)]) == 0
    text = out.read_text().splitlines()
    assert text[1] == "t,set_arm,meas_arm"
    log = read_log(out)
    assert log.joints == ("arm",) and log.leg is None and log.period == 0.005
    assert len(log) == 30 + 50 and log.meta["torque_off_dropped"] == "20"
    assert log.meta["kp"] == "mixed" and log.meta["kp_by_time"].startswith("0:100;")
    assert len(log.segment_bounds()) == 2  # the runs never share a replay segment
    np.testing.assert_allclose(log.meas[:30, 0], 0.9 * np.sin(np.arange(30) * 0.005))


def test_scarab_log_import_bam_writes_the_same_log_as_the_converter(tmp_path, scarab, error_line):
    """The user's command (`scarab log import bam`), no module path: same file, same errors."""
    a, b = tmp_path / "a.json", tmp_path / "b.json"
    a.write_text(json.dumps(_bam_doc(kp=100, off_from=30)))
    b.write_text(json.dumps(_bam_doc(kp=800)))
    assert bam_main([str(a), str(b), "-o", str(tmp_path / "module.csv")]) == 0
    assert scarab("log", "import", "bam", a, b, "-o", tmp_path / "cli.csv") == 0
    assert (tmp_path / "cli.csv").read_text() == (tmp_path / "module.csv").read_text()
    bad = tmp_path / "bad.json"
    bad.write_text("[1, 2]")
    assert scarab("log", "import", "bam", bad, "-o", tmp_path / "bad.csv") == 2
    assert "top level must be a JSON object" in error_line()
    assert not (tmp_path / "bad.csv").exists()
    assert scarab("log", "import", "bam", a, "--period", "0", "-o", tmp_path / "p.csv") == 2
    assert "--period" in error_line()


@pytest.mark.parametrize("content,message", [
    ("{\"kp\": 1", "malformed JSON"),
    ("[1, 2]", "top level must be a JSON object"),
    (json.dumps({k: v for k, v in _bam_doc().items() if k != "kp"}), "missing top-level key 'kp'"),
    (json.dumps(dict(_bam_doc(), entries=[{"timestamp": 0.0}] * 3)), "lacks 'goal_position'"),
    (json.dumps(_bam_doc(off_from=0)), "no torque-on samples"),
])
def test_converter_rejects_bad_files(tmp_path, capsys, content, message):
    src, out = tmp_path / "run.json", tmp_path / "out.csv"
    src.write_text(content)
    assert bam_main([str(src), "-o", str(out)]) == 2
    err = capsys.readouterr().err.strip()
    assert message in err and len(err.splitlines()) == 1 and "Traceback" not in err
    assert not out.exists() and not list(tmp_path.glob(".out.csv*"))


def test_converter_resamples_raw_runs():
    doc = _bam_doc(n=40)
    del doc["dt"]
    for i, e in enumerate(doc["entries"]):
        e["timestamp"] = 0.0053 * i + (0.001 if i % 2 else 0.0)  # irregular, like the raw logs
    log = runs_to_log([parse_bam_run(doc, "raw.json")], period=0.005)
    assert np.allclose(np.diff(log.t), 0.005)


# --- the BAM protocol on the real logs --------------------------------------------------------


@pytest.mark.slow  # ~7 s of CPU; 20-28 s wall on the loaded 2-core machine
def test_real_xl330_held_out_gap_shrinks_with_torque_limit_and_load_friction(plant, xl330_runs):
    """Fit on kp 100/200/400, test on kp 800 (BAM's --validation_kp): measured 7.8 deg ->
    3.1 deg (60 %) with torque_limit + load_friction, load friction alone on top of the torque
    limit 3.9 -> 3.1 deg; the margins below leave room for optimiser differences."""
    result = bench_study.study(plant, xl330_runs, 800, singles=["torque_limit", "load_friction"], max_nfev=20)
    models = {m["model"]: m for m in result["models"]}
    nominal = models["nominal"]["test_rmse_rad"]
    assert math.degrees(nominal) > 5.0  # Coulomb-viscous leaves a large held-out gap
    assert result["verdict"]["effects"] == ["torque_limit", "load_friction"]
    assert result["verdict"]["shrink"] > 0.45
    # friction beyond Coulomb-viscous: load-dependent friction cuts the rest of the gap
    assert models["torque_limit+load_friction"]["test_rmse_rad"] < 0.9 * models["torque_limit"]["test_rmse_rad"]
    # never fitted on the test runs
    assert all("800" not in str(kp) for kp in result["protocol"]["fit_kp"])


def test_study_cli_rejects_bad_input(tmp_path):
    bad = tmp_path / "run.json"
    bad.write_text("{")
    out = tmp_path / "r.json"
    p = subprocess.run([sys.executable, "-m", "lab.gap.bench_study", str(bad), "--json", str(out)],
                       capture_output=True, text=True, cwd=Path(__file__).parents[2])
    assert p.returncode == 2 and "malformed JSON" in p.stderr and len(p.stderr.strip().splitlines()) == 1
    assert not out.exists()


@pytest.mark.slow  # a whole diagnosis: ~4 s of CPU
def test_scarab_gap_diagnoses_converted_bench_logs(tmp_path, xl330_runs, capsys):
    from lab.cli.toolbox import main as scarab_main

    ref, target = tmp_path / "ref.csv", tmp_path / "target.csv"
    write_log(ref, runs_to_log([r for r in xl330_runs if r.kp != 800]))
    # the kp 800 runs with the model told kp 400 (scarab log import bam --model-kp 400): a known gain change
    write_log(target, runs_to_log([r for r in xl330_runs if r.kp == 800], model_kp=400))
    out = tmp_path / "gap.json"
    argv = ["gap", str(target), "--reference", str(ref), "--plant", str(PLANT_TOML), "--json", str(out)]
    assert scarab_main(argv) == 0
    result = json.loads(out.read_text())
    assert result["schema"] == "scarab-gap/1" and result["plant"] == "xl330-pendulum"
    ladder = result["calibration"]["ladder"]  # the nominal plant is learned on the reference (lab/gap/ladder.py)
    assert ladder["winner"]["structure"] != "M1" and ladder["provisional"] and result["verdict"]["provisional"]
    assert math.degrees(result["gap_before"]["total"]) > 3.0  # the model told the wrong gain misses kp 800
    assert result["verdict"]["effects"][0]["effect"] == "gain" and result["verdict"]["shrink"] > 0.3
    assert 1.5 < result["verdict"]["effects"][0]["params"]["factor"] < 2.6  # 800 / 400
    # a log whose segments' gains cannot be told apart is refused, not diagnosed
    text = target.read_text().splitlines()
    text[0] = re.sub(r" kp_by_time=\S+", "", text[0].replace("kp=400", "kp=mixed"))
    assert "kp_by_time" not in text[0]
    target.write_text("\n".join(text) + "\n")
    capsys.readouterr()
    assert scarab_main(argv[:-2]) == 2
    assert "kp=mixed" in capsys.readouterr().err
