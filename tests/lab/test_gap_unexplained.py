"""A verdict that can say `unexplained` (issue 15 item 2): when the best the vocabulary does
leaves most of a large gap, the answer is where the residual sits (joint, regime) and what it
goes with (speed, load, position, a lagged set-point), never `none`. The analysis is pure
(lab/gap/residual_structure.py) and checked here on residuals whose answer is known."""
from __future__ import annotations

import json

import numpy as np
import pytest

from gap_synth import bench_log, bench_plant, site_of
from lab.gap import residual_structure as rs
from lab.gap.diagnose import EXPLAINED_SHARE, MIN_GAP_QUANTA, UNEXPLAINED_GAP, diagnose
from lab.gap.plant import Segment
from lab.gap.report import write_report

PERIOD = 0.01
JOINTS = ("coxa", "femur", "tibia")


@pytest.fixture(scope="module")
def motion():
    """Three joints' simulated motion with its features: (feats, deltas, set-points)."""
    n = 6000
    t = np.arange(n) * PERIOD
    q = np.column_stack([0.5 * np.sin(1.3 * t) + 0.3 * np.sin(3.1 * t + 1),
                         -0.4 + 0.4 * np.sin(0.9 * t + 2) + 0.1 * np.sin(5.3 * t),
                         0.8 + 0.5 * np.sin(1.7 * t + 0.5) + 0.2 * np.sin(4.4 * t)])
    v = np.gradient(q, PERIOD, axis=0)
    # gravity on femur and tibia from both angles (as a leg's), so a joint's angle alone does not give it
    load = np.column_stack([np.zeros(n), np.cos(q[:, 1]) + 0.5 * np.cos(q[:, 1] + q[:, 2]),
                            0.5 * np.cos(q[:, 1] + q[:, 2])])
    deltas = [q - np.r_[np.repeat(q[:1], lag, axis=0), q[:-lag]] for lag in range(1, rs.MAX_LAG + 1)]
    return {"speed": v, "load": load, "position": q}, deltas, q


def _residual(motion, joint: int, law, noise=0.2, seed=0):
    feats, deltas, q = motion
    r = np.random.default_rng(seed).normal(0, 2e-4, q.shape)  # every joint: a little noise
    x = law(feats, deltas, joint)
    r[:, joint] = x / np.std(x) * 1e-3 + np.random.default_rng(seed + 1).normal(0, noise * 1e-3, len(x))
    return r


LAWS = {
    # friction: sign(velocity) with a hump at low speed (Stribeck)
    "speed": lambda f, d, j: np.sign(f["speed"][:, j]) * (1 + 2 * np.exp(-(f["speed"][:, j] / 0.1) ** 2)),
    "load": lambda f, d, j: f["load"][:, j],  # a torque error in proportion to the gravity load
    "position": lambda f, d, j: np.cos(4 * f["position"][:, j]),  # a sensor's nonlinearity
    "lag": lambda f, d, j: d[3][:, j],  # 4 rows of transport delay
}


@pytest.mark.parametrize("law,joint", [("speed", 1), ("load", 2), ("position", 0), ("lag", 1), ("speed", 2)])
def test_the_structure_points_at_what_the_residual_goes_with_and_where(motion, law, joint):
    feats, deltas, _ = motion
    r = _residual(motion, joint, LAWS[law])
    out = rs.structure(r, feats, deltas, JOINTS, period=PERIOD)
    s = out["summary"]
    assert s["joint"] == JOINTS[joint] and s["energy_share"] > 0.8
    assert s["goes_with"][0] == law or (law == "lag" and "lag" in s["goes_with"]), s
    assert s["explained"][law] > 0.8
    if law == "lag":
        assert s["lag_rows"] == 4 and s["lag_s"] == pytest.approx(0.04)
    else:
        assert s["lag_rows"] is None
    assert "lag" not in s["goes_with"] or law in ("lag",)
    # the other joints' noise has no structure
    for other in set(range(3)) - {joint}:
        assert rs.goes_with(out["joints"][JOINTS[other]]["explained"]) == []


def test_a_delay_is_told_from_friction_by_the_lag(motion):
    """A Stribeck-like residual is not a delay: the lagged set-point explains far less of it
    than the speed does, and `lag` is not named."""
    feats, deltas, _ = motion
    s = rs.structure(_residual(motion, 1, LAWS["speed"]), feats, deltas, JOINTS)["summary"]
    assert s["goes_with"] == ["speed"] and s["explained"]["lag"] < s["explained"]["speed"] - 0.2


def test_noise_and_a_constant_bias_are_named_as_such(motion):
    feats, deltas, q = motion
    noise = np.random.default_rng(4).normal(0, 1e-3, q.shape)
    out = rs.structure(noise, feats, deltas, JOINTS)
    assert all(max(j["explained"].values()) < 0.02 for j in out["joints"].values())
    assert out["summary"]["goes_with"] == [] and "noise-like" in rs.describe(out["summary"])
    bias = noise.copy()
    bias[:, 2] += 5e-3
    s = rs.structure(bias, feats, deltas, JOINTS)["summary"]
    assert s["joint"] == "tibia" and s["goes_with"] == ["bias"] and "constant bias" in rs.describe(s)


@pytest.mark.parametrize("regime", ["at rest", "moving fast", "loaded"])
def test_the_regime_where_the_residual_sits(regime):
    n = 4000
    rng = np.random.default_rng(2)
    speed = np.where(np.arange(n) % 400 < 150, 0.0, rng.uniform(0.05, 2.0, n))
    load = rng.uniform(-1, 1, n)
    on = {"at rest": np.abs(speed) < rs.STILL, "moving fast": np.abs(speed) > np.median(speed[speed > 0]),
          "loaded": np.abs(load) > np.median(np.abs(load))}[regime]
    r = rng.normal(0, 0.1, n) + 3 * on * rng.normal(0, 1, n)
    js = rs.joint_structure(r, {"speed": speed[:, None][:, 0], "load": load, "position": rng.normal(size=n)},
                            [rng.normal(size=n)])
    assert js["where"] == regime, js["regimes"]


def test_features_of_a_replay_come_from_the_replay_not_the_measurement():
    n = 50
    t = np.arange(n) * PERIOD
    set_ = np.column_stack([np.sin(t), np.cos(t)])
    seg = Segment(set_, set_ + 7.0, 0.0, {}, set_[:1] - 0.01 * np.arange(5, 0, -1)[:, None], None)
    sim = set_ * 0.9
    feats, deltas = rs.features_of([seg], [sim], PERIOD)
    assert feats["position"].shape == (n - 1, 2) and np.allclose(feats["position"], sim[1:])
    assert np.allclose(feats["load"], (set_ - sim)[1:])  # set minus *simulated* without a gravity model
    assert np.allclose(deltas[0][1:], np.diff(set_, axis=0)[1:])
    assert np.allclose(deltas[0][0], set_[1] - set_[0])
    grav = rs.features_of([seg], [sim], PERIOD, gravity_load=lambda q: 2 * q)[0]["load"]
    assert np.allclose(grav, 2 * sim[1:])


# --- the verdict --------------------------------------------------------------------------


@pytest.fixture(scope="module")
def plant():
    return bench_plant()


def test_a_large_gap_no_effect_explains_is_unexplained_with_where_and_what(plant, tmp_path):
    """An encoder nonlinearity (20 mrad x sin(5 q)) is in no vocabulary: the verdict is
    `unexplained`, the residual at the arm, going with its position (on a pendulum the gravity
    load is a function of the angle alone, so load goes with it)."""
    log = bench_log(plant, sensor=lambda y: y + 0.02 * np.sin(5 * y), seed=4)
    d = diagnose(plant, log, target_name="T")
    r = d.result
    json.dumps(r, allow_nan=False)
    v = r["verdict"]
    min_gap = MIN_GAP_QUANTA * plant.resolution
    assert r["gap_before"]["total"] > UNEXPLAINED_GAP * min_gap
    assert v["status"] == "unexplained" and v["effects"] == [] and v["shrink"] == 0.0
    assert v["best_attempt"]["explained_share"] < EXPLAINED_SHARE
    assert v["residual"]["joint"] == "arm" and "position" in v["residual"]["goes_with"]
    assert "goes with" in v["reason"] and "position" in v["reason"]
    assert r["residual_structure"]["summary"] == v["residual"]
    write_report(d, tmp_path / "rep", plant.joints, plant.period)
    md = (tmp_path / "rep" / "report.md").read_text()
    assert "**unexplained**" in md and "Best attempt" in md and "## What is left" in md


def test_a_vanilla_log_says_none_and_a_named_effect_stays_named(plant):
    vanilla = diagnose(plant, bench_log(plant, seed=5)).result
    assert vanilla["verdict"]["status"] == "none"
    assert vanilla["gap_before"]["total"] < UNEXPLAINED_GAP * MIN_GAP_QUANTA * plant.resolution
    named = diagnose(plant, bench_log(plant, effects=[(site_of(plant, "gain:arm"), [1.6])], seed=5)).result
    assert named["verdict"]["status"] == "named" and [e["effect"] for e in named["verdict"]["effects"]] == ["gain"]
    assert named["residual_structure"]["after"][0]["effect"] == "gain"


def test_the_reason_says_why_a_large_gap_is_unexplained():
    from lab.gap.diagnose import _unexplained_reason

    before, after = {"total": 0.047}, {"total": 0.035}
    low = _unexplained_reason("spring:arm", before, {"total": 0.044}, 0.29, 0.036)
    assert low.startswith("the best the vocabulary does (spring:arm) explains 29 % of the gap above the reference floor")
    # most of the part above a high floor, too little of the gap to be named
    high = _unexplained_reason("payload:arm", before, after, 1.15, 0.0366)
    assert "shrinks the gap by 26 %, under the 30 % that names an effect" in high
    assert "36.60 of 47.00 mrad is the plant's own error on the reference" in high
