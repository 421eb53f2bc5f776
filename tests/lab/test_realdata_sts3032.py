"""The real Feetech STS3032 pendulum set (shared/realdata/qua-sts3032-6v, the qua-robotics fork of
Rhoban/bam): `scarab log import bam` handles and counts its quirks, and a small subset goes
through the whole real-data protocol (lab/gap/realdata_report.py) in well under a minute.
The data is read where it lies (Apache-2.0, but kept out of the repository); without it the
tests skip."""
from __future__ import annotations

import json
import math
import os
from pathlib import Path

import numpy as np
import pytest

from lab.gap import realdata_report as R
from lab.gap.bam import read_bam_run, runs_to_log
from lab.logio import read_log

REALDATA = Path(os.environ.get("SCARAB_REALDATA") or Path(__file__).resolve().parents[3] / "shared" / "realdata")
STS_DIR = REALDATA / R.STS / "data_raw"

pytestmark = pytest.mark.skipif(not STS_DIR.is_dir(), reason=f"the real STS3032 runs are not at {STS_DIR} "
                                "(kept out of the repository; set SCARAB_REALDATA to the folder holding qua-sts3032-6v/)")


def _runs(**want):
    return R._pick(R._runs(STS_DIR), **want)


def test_import_handles_and_counts_the_sts_quirks(tmp_path, capsys):
    from lab.cli.toolbox import main as scarab_main

    runs = _runs(mass=0.259, length=0.05, kp=32.0)
    assert [r.trajectory for r in runs] == ["sin_sin", "lift_and_drop", "up_and_down", "sin_time_square"] or len(runs) == 4
    out = tmp_path / "ref.csv"
    assert scarab_main(["log", "import", "bam", *map(str, (r.path for r in runs)), "--period", "0.01", "-o", str(out)]) == 0
    line = capsys.readouterr().out
    assert "torque-off samples dropped" in line and "0.1V units" in line and "resampled" in line
    log = read_log(out)
    m = log.meta
    assert m["motor"] == "sts3032" and m["input_volts_unit"] == "0.1V"  # input_volts in 0.1 V units, scaled
    assert 4.5 < float(m["input_volts_median"]) < 7.0 and float(m["input_volts_max"]) < 8.0
    assert int(m["torque_off_dropped"]) > 300  # lift_and_drop: torque off after ~2 s
    assert 0.005 < float(m["raw_dt_median"]) < 0.009 and float(m["raw_dt_max"]) < 0.05  # ~150 Hz, irregular
    assert m["raw_gap_samples_dropped"] == "0" and m["position_spikes"] == "0"
    assert np.allclose(np.diff(log.t)[np.diff(log.t) < 0.5], 0.01)
    # lift_and_drop keeps only its first ~2 s (torque on)
    lad = next(r for r in runs if r.trajectory == "lift_and_drop")
    one = runs_to_log([read_bam_run(lad.path)], 0.01)
    assert 1.9 < one.t[-1] < 2.1


def test_a_position_spike_is_removed_before_resampling_and_counted(tmp_path):
    run = _runs(mass=0.259, length=0.05, kp=16.0)[0]
    doc = json.loads(run.path.read_text())
    k = len(doc["entries"]) // 3
    doc["entries"][k]["position"] = -math.pi  # the STS line's glitch: -pi for one sample
    bad = tmp_path / "spiky.json"
    bad.write_text(json.dumps(doc))
    log = runs_to_log([read_bam_run(bad)], 0.01)
    assert log.meta["position_spikes"] == "1"
    assert log.meas.min() > -2.5  # no grid sample interpolated towards -pi
    clean = runs_to_log([read_bam_run(run.path)], 0.01)
    assert np.abs(log.meas - clean.meas).max() < 0.05


def test_model_kp_hides_a_gain_change_but_keeps_the_recorded_registers(tmp_path):
    runs = _runs(mass=0.259, length=0.05, kp=4.0)
    log = runs_to_log([read_bam_run(r.path) for r in runs], 0.01, model_kp=32)
    assert log.meta["kp"] == "32" and set(v.split(":")[1] for v in log.meta["kp_by_time"].split(";")) == {"32"}
    assert set(v.split(":")[1] for v in log.meta["kp_recorded_by_time"].split(";")) == {"4"}


@pytest.mark.slow  # two ladders' worth of replays and a diagnosis: ~10 s CPU
def test_a_payload_change_goes_through_the_real_data_protocol(tmp_path):
    """L = 0.05 m, kp 16 and 32 only (8 runs each): the ladder learns more than Coulomb-viscous
    on the 0.259 kg reference, cuts M1's error on the withheld 0.457 kg runs, and `scarab gap`
    (the plant not told the mass) names a payload of about the added moment."""
    tests = [t for t in R.plan(REALDATA, sets=(R.STS,), lengths=(0.05,), kps=(16, 32)) if t.name == "sts-050-m0457"]
    assert len(tests) == 1 and len(tests[0].reference) == 8 and len(tests[0].target) == 8
    record = R.run(tests, tmp_path, progress=lambda s: None)
    json.dumps(record, allow_nan=False)
    t = record["tests"][0]
    lad = t["ladder"]
    assert lad["winner"]["structure"] != "M1" and lad["provisional"]  # far above the 12-bit floor, and said so
    assert t["withheld"]["cut"] > 0.3
    d = t["diagnosis"]
    assert d["effects"] and d["effects"][0]["effect"] == "payload" and d["provisional"]
    assert d["fitted_moment"] == pytest.approx(t["truth"]["moment"], rel=0.3)
    block = R.markdown(record)
    assert block.startswith(R.BEGIN) and block.endswith(R.END) and "sts-050" in block
    doc = tmp_path / "doc.md"
    doc.write_text("# intro\n\n" + R.BEGIN + "\nOLD BLOCK\n" + R.END + "\n\ntail\n")
    R.write_doc(doc, block)
    text = doc.read_text()
    assert text.startswith("# intro") and text.rstrip().endswith("tail") and "OLD BLOCK" not in text
    assert (tmp_path / "commands.sh").read_text().count("scarab gap") == 1
