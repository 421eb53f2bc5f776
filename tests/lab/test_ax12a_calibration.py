"""Our AX-12 against a real AX-12A (lab.gap.ax12a_step, `scarab gap ax12a-step`): the simulated
bench is the world's servo joint, the calibrated description steps like the real bare-horn
runs, and the inertial bar is named. The real recordings are read where they lie (no license
to copy them into the repository); the tests that need them skip without them."""
from __future__ import annotations

import re
import tomllib
from dataclasses import replace
from importlib import resources
from pathlib import Path

import numpy as np
import pytest

from gait.robot import load_robot
from lab.gap import ax12a_step as A

REPO = Path(__file__).resolve().parents[2]
DEFAULT = REPO / "gait" / "robots" / "scarab.toml"  # the world's servo: the calibrated one
SEED = REPO / "gait" / "robots" / "scarab-seed-servo.toml"  # the seed's, the study's start


@pytest.fixture(scope="module")
def seed():
    return load_robot(SEED).servo


@pytest.fixture(scope="module")
def calibrated():
    return load_robot().servo


@pytest.fixture(scope="module")
def runs():
    folder = A.default_realdata()
    try:
        return A.load_runs(folder)
    except A.RealDataMissing:
        pytest.skip(f"the real AX-12A recordings are not at {folder} (not in the repository: no license; "
                    "set SCARAB_REALDATA to the folder holding ax12a-step/)")


# --- without the recordings ----------------------------------------------------------------------


def test_the_world_as_it_was_steps_as_the_issue_measured_it(seed):
    """1.6 % overshoot, peak 515 ms after the reading first changes, at the robot's 11.1 V."""
    sim = A.simulate_step(seed, 0, 500)
    m = A.issue_style(sim, 0)
    assert m["overshoot_pct"] == pytest.approx(1.6, abs=0.05)
    assert m["peak_time"] == pytest.approx(0.515, abs=0.002)
    twelve = A.issue_style(A.simulate_step(replace(seed, supply_voltage=12.0), 0, 500), 0)
    assert 0.90 < twelve["peak_time"] / m["peak_time"] < 0.95  # "about 8 % faster" at 12 V


def test_the_bench_joint_is_made_as_the_world_makes_a_leg_joint(seed):
    from hal.emulator.terrain import Flat
    from hal.emulator.world import PHYSICS_TIMESTEP, Modifications, build_mjcf

    robot = load_robot()
    world = build_mjcf(robot, Flat(), True, Modifications.collect(robot, ()), PHYSICS_TIMESTEP)
    bench = A.bench_mjcf(robot.servo)
    joint = re.compile(r'armature="([^"]+)" damping="([^"]+)" frictionloss="([^"]+)"')
    assert joint.search(world).groups() == joint.search(bench).groups()
    option = re.compile(r'integrator="(\w+)" cone="(\w+)"\s+solver="(\w+)" iterations="(\d+)" '
                        r'ls_iterations="(\d+)" tolerance="([^"]+)"')
    assert option.search(world).groups() == option.search(bench).groups()
    assert A.TIMESTEP == PHYSICS_TIMESTEP


def test_servo_with_writes_the_output_side_constants_back_exactly(seed):
    from hal.emulator.servo_model import MotorConstants

    values = {"drive": 1.6, "damping": 0.19, "friction": 0.05, "inertia": 0.009}
    servo = A.servo_with(seed, values, 12.0)
    back = A.output_side(servo, 12.0)
    assert back == pytest.approx(values, rel=1e-12)
    assert servo.supply_voltage == seed.supply_voltage  # the description keeps the robot's supply
    m = MotorConstants.from_servo(servo)  # the firmware's motor line has exactly that total damping
    assert m.drive_gain * m.back_emf + servo.reflected_damping == pytest.approx(0.19, rel=1e-12)
    assert servo.reflected_damping / 0.19 == pytest.approx(seed.reflected_damping / A.output_side(seed)["damping"])


def test_the_seed_servo_description_differs_from_the_default_only_in_its_servo_constants():
    """The default description carries the calibrated servo; the seed's file is the same robot
    with Table 2's constants, so nothing but the servo can drift between them."""
    assert A.seed_servo_path().read_text() == SEED.read_text()
    calibrated = tomllib.loads(resources.files("gait").joinpath("robots", "scarab.toml").read_text())
    seed = tomllib.loads(SEED.read_text())
    assert {k: v for k, v in calibrated.items() if k != "servo"} == {k: v for k, v in seed.items() if k != "servo"}
    changed = {k for k in seed["servo"] if seed["servo"][k] != calibrated["servo"][k]}
    assert changed == {"rotor_inertia", "viscous_friction", "static_friction", "no_load_speed"}
    assert calibrated["servo"]["stall_torque"] == seed["servo"]["stall_torque"]
    assert calibrated["servo"]["supply_voltage"] == seed["servo"]["supply_voltage"]
    assert "meiosis_dev" in DEFAULT.read_text()  # it says where its numbers come from
    assert seed["servo"]["rotor_inertia"] == 1.032e-7 and seed["servo"]["no_load_speed"] == 6.18  # Table 2


def test_the_bench_plant_runs_the_ax12_compliance_firmware_as_the_world_does(seed):
    from hal.ax12 import RAD_PER_TICK
    from lab.gap.bench_plant import load_bench_plant
    from lab.gap.plant import Segment, nominal_calibration
    from lab.gap.step_response import measure_step

    plant = load_bench_plant(A.PLANT_TOML)
    assert plant.firmware == "ax12-compliance" and plant.compliance == (1, 32, 32, 1023)
    n, k0 = 200, 20
    ticks = np.where(np.arange(n) < k0, 0.0, 499.0)
    seg = Segment(((ticks - 512) * RAD_PER_TICK)[:, None], np.full((n, 1), -512 * RAD_PER_TICK), 0.0)
    y = plant.simulate([seg], nominal_calibration(plant), [])[0][:, 0] / RAD_PER_TICK + 512
    world = A.simulate_step(replace(seed, supply_voltage=plant.vin), 0, 499)
    t = np.arange(n) * plant.period - k0 * plant.period
    x = np.interp(t[k0:], world.t, world.position)
    assert np.sqrt(np.mean((y[k0:] - x) ** 2)) < 1.0  # ticks: the same curve, motor line and friction
    bench = measure_step(np.arange(n) * plant.period, np.floor(y + 0.5))
    ours = measure_step(*world.with_rest(0))
    assert bench.overshoot_pct == pytest.approx(ours.overshoot_pct, abs=0.45)
    assert bench.peak_time == pytest.approx(ours.peak_time, abs=0.012)


def test_the_bench_plant_firmware_choice_is_checked(tmp_path):
    from lab.gap.bench_plant import BenchPlantError, load_bench_plant

    text = A.PLANT_TOML.read_text()
    bad = tmp_path / "bad.toml"
    bad.write_text(text.replace('firmware = "ax12-compliance"', 'firmware = "pid"'))
    with pytest.raises(BenchPlantError, match="firmware must be one of p-duty, ax12-compliance"):
        load_bench_plant(bad)
    bad.write_text(text.replace("compliance_slope = 32", "compliance_slope = 0"))
    with pytest.raises(BenchPlantError, match="compliance_slope must be an integer in"):
        load_bench_plant(bad)
    pendulum = load_bench_plant(A.PLANT_TOML.parent / "xl330-pendulum.toml")
    assert pendulum.firmware == "p-duty"  # the default: BAM's servos, as before


def test_scarab_gap_ax12a_step_without_the_recordings_is_one_line_and_exit_2(tmp_path, scarab, error_line):
    assert scarab("gap", "ax12a-step", "--realdata", tmp_path, "--json", tmp_path / "r.json") == 2
    assert "no AX12A_NOLOAD_1.csv" in error_line()
    assert not (tmp_path / "r.json").exists()
    assert scarab("gap", "ax12a-step", "--realdata", tmp_path, "--doc", tmp_path / "missing.md") == 2
    assert "--doc" in error_line()
    assert scarab("gap", "some.csv", "--realdata", tmp_path) == 2
    assert "only with TARGET ax12a-step" in error_line()


def test_the_docs_section_is_replaced_in_place_and_the_rest_kept(tmp_path):
    doc = tmp_path / "gap.md"
    doc.write_text("# gap\n\nbefore\n\n## Limitations\n\nafter\n")
    first = f"{A.SECTION_TITLE}\n\n{A.DOC_BEGIN}\n\none\n\n{A.DOC_END}\n"
    A.update_doc(doc, first)
    assert doc.read_text() == "# gap\n\nbefore\n\n## Limitations\n\nafter\n\n" + first
    doc.write_text(doc.read_text() + "\n## Later\n\nkept\n")
    A.update_doc(doc, first.replace("one", "two"))
    text = doc.read_text()
    assert text.count(A.SECTION_TITLE) == 1 and "two" in text and "one" not in text
    assert text.endswith("## Later\n\nkept\n") and text.startswith("# gap\n\nbefore\n\n## Limitations")


# --- with the recordings -------------------------------------------------------------------------


def test_the_calibrated_servo_steps_like_every_real_bare_horn_run(runs, seed, calibrated):
    """Within 0.5 % of overshoot and 20 ms of peak time of each run, at the recording's supply;
    the world's servo as it was is not (the check can fail)."""
    for name in A.NOLOAD:
        run = runs[name]
        after = A.compare(A.at_supply(calibrated, A.RECORDING_SUPPLY), run)
        assert abs(after["d_overshoot_pct"]) <= A.OVERSHOOT_TOLERANCE, (name, after)
        assert abs(after["d_peak_time"]) <= A.PEAK_TOLERANCE, (name, after)
        assert after["rms_ticks"] < 5.0
        before = A.compare(A.at_supply(seed, A.RECORDING_SUPPLY), run)
        assert abs(before["d_overshoot_pct"]) > 1.0 and abs(before["d_peak_time"]) > 0.020
        assert before["rms_ticks"] > 1.5 * after["rms_ticks"]


def test_the_bar_is_named_as_an_added_inertia(runs, calibrated):
    """With the calibrated servo, the heavier bar's inertia explains the LOAD1 rise and peak
    (not the lighter bar's, not none): trace RMS and peak time."""
    bench = A.at_supply(calibrated, A.RECORDING_SUPPLY)
    heavy, light = (A.bar_inertia(*A.BARS[k]) for k in A.BARS)
    assert heavy > 4 * light
    for name in A.LOAD1:
        run = runs[name]
        rows = {label: A.compare(bench, run, j, A.bar_window(run)) for label, j in
                (("heavy", heavy), ("light", light), ("none", 0.0))}
        assert rows["heavy"]["rms_ticks"] < rows["light"]["rms_ticks"] < rows["none"]["rms_ticks"], (name, rows)
        assert abs(rows["heavy"]["d_peak_time"]) <= A.PEAK_TOLERANCE, (name, rows["heavy"])
        assert rows["none"]["d_peak_time"] < -A.PEAK_TOLERANCE and rows["light"]["d_peak_time"] < -A.PEAK_TOLERANCE
        assert rows["heavy"]["d_overshoot_pct"] > rows["light"]["d_overshoot_pct"]


@pytest.mark.slow
def test_the_fitted_bar_inertia_is_the_heavier_bar_within_ten_percent(runs, calibrated):
    fit = A.fit_load_inertia(calibrated, [runs[n] for n in A.LOAD1], 2e-3)
    heavy = A.bar_inertia(*A.BARS["0.146 kg x 0.613 m"])
    assert fit.values["load_inertia"] == pytest.approx(heavy, rel=0.10)


@pytest.mark.slow
def test_a_fit_on_two_bare_horn_runs_holds_on_the_third(runs, seed):
    held, fit_on = runs[A.NOLOAD[2]], [runs[n] for n in A.NOLOAD[:2]]
    fit = A.fit_constants(seed, fit_on)
    row = A.compare(A.at_supply(fit.servo, A.RECORDING_SUPPLY), held)
    assert abs(row["d_overshoot_pct"]) <= A.OVERSHOOT_TOLERANCE and abs(row["d_peak_time"]) <= A.PEAK_TOLERANCE
    assert row["rms_ticks"] < 5.0
    assert fit.servo.stall_torque == seed.stall_torque  # held at the datasheet's


@pytest.mark.slow
def test_scarab_gap_ax12a_step_writes_every_output(runs, tmp_path, scarab):
    import json

    doc = tmp_path / "gap.md"
    doc.write_text("# gap\n\nText before.\n")
    args = ("gap", "ax12a-step", "--realdata", A.default_realdata(), "--json", tmp_path / "r.json",
            "--doc", doc, "--figure", tmp_path / "fig.png", "--robot-out", tmp_path / "robot.toml")
    assert scarab(*args) == 0
    r = json.loads((tmp_path / "r.json").read_text())
    assert r["schema"] == A.SCHEMA
    assert r["verdict"]["calibrated_within_tolerance"] and r["verdict"]["held_out_within_tolerance"]
    assert r["verdict"]["bar"] == "0.146 kg x 0.613 m"
    text = doc.read_text()
    assert text.startswith("# gap\n\nText before.\n") and A.SECTION_TITLE in text and "](fig.png)" in text
    assert text.count(A.SECTION_TITLE) == 1 and "0.146 kg x 0.613 m** bar" in text
    written, default = load_robot(tmp_path / "robot.toml").servo, load_robot().servo
    for key in A.servo_table(default):  # the default description is this fit's, to its rounding and the host's
        assert getattr(written, key) == pytest.approx(getattr(default, key), rel=0.01), key
    assert (tmp_path / "fig.png").stat().st_size > 10_000
