"""The robot description loads, and a bad file is refused with the key named."""
import pytest

from gait.robot import LEG_NAMES, RobotConfigError, load_robot


def _default_text():
    from importlib import resources

    return resources.files("gait").joinpath("robots", "scarab.toml").read_text()


def _robots():
    from importlib import resources

    return resources.files("gait").joinpath("robots")


def test_default_robot_matches_seed_table_1():
    r = load_robot()
    assert [leg.name for leg in r.legs] == list(LEG_NAMES)
    assert (r.coxa.length, r.femur.length, r.tibia.length) == (0.052, 0.066, 0.132)
    assert (r.coxa.mass, r.femur.mass, r.tibia.mass) == (0.020, 0.115, 0.062)
    ids = sorted(j.servo_id for leg in r.legs for j in leg.joints)
    assert ids == list(range(1, 19))
    # reflected rotor inertia J N^2: fitted to a real AX-12A, a third more than seed Table 2's
    assert r.servo.reflected_inertia == pytest.approx(1.368e-7 * 254**2)
    seed = load_robot(_robots() / "scarab-seed-servo.toml")
    assert seed.servo.reflected_inertia == pytest.approx(1.032e-7 * 254**2)


@pytest.mark.parametrize(
    "old, new, key",
    [
        ("length = 0.066", "length = -0.066", "links.femur.length"),
        ("mass = 0.062", 'mass = "heavy"', "links.tibia.mass"),
        ("servo_ids = [2, 4, 6]", "servo_ids = [2, 4, 5]", "duplicate servo IDs"),
        ('name = "LM"', 'name = "XX"', "legs[1].name"),
        ("femur = [-1.6, 1.6], tibia = [-1.6, 1.6] }\n\n[[legs]]\nname = \"LM\"",
         "femur = [1.6, -1.6], tibia = [-1.6, 1.6] }\n\n[[legs]]\nname = \"LM\"", "limits.femur"),
        ('bus = "left"', 'bus = "middle"', "bus"),
        ("sign = [1, -1, 1]", "sign = [1, 2, 1]", "sign"),
        ("stand_height = 0.090", "", "gait.stand_height: missing"),
    ],
)
def test_bad_robot_file_names_the_key(tmp_path, old, new, key):
    text = _default_text()
    assert old in text
    path = tmp_path / "robot.toml"
    path.write_text(text.replace(old, new, 1))
    with pytest.raises(RobotConfigError, match=key.replace("[", r"\[").replace("]", r"\]")):
        load_robot(path)


def test_unreadable_and_invalid_toml(tmp_path):
    with pytest.raises(RobotConfigError, match="cannot read"):
        load_robot(tmp_path / "missing.toml")
    bad = tmp_path / "bad.toml"
    bad.write_text("[robot\nname=1")
    with pytest.raises(RobotConfigError, match="not valid TOML"):
        load_robot(bad)


def test_toml_errors_are_one_line_naming_the_file(tmp_path):
    from gait.toml_file import load_toml

    missing = tmp_path / "missing.toml"
    with pytest.raises(ValueError) as err:
        load_toml(missing)
    assert str(err.value) == f"{missing}: cannot read: No such file or directory"
    bad = tmp_path / "bad.toml"
    bad.write_text("[robot\nname=1")
    with pytest.raises(RobotConfigError) as err:
        load_toml(bad, RobotConfigError)
    assert str(err.value).startswith(f"{bad}: not valid TOML: ")
    good = tmp_path / "good.toml"
    good.write_text("[a]\nb = 1\n")
    assert load_toml(good) == {"a": {"b": 1}}


def test_joint_names_and_slices_follow_the_canonical_order():
    import numpy as np

    from gait.robot import JOINT_NAMES, joint_name, leg_joints

    assert joint_name(0) == "LF.coxa" and joint_name(4) == "LM.femur" and joint_name(17) == "RR.tibia"
    assert [joint_name(j) for j in range(18)] == [f"{leg}.{j}" for leg in LEG_NAMES for j in JOINT_NAMES]
    for bad in (-1, 18):
        with pytest.raises(ValueError, match="outside 0..17"):
            joint_name(bad)
    q = np.arange(18)
    assert [q[leg_joints(k)].tolist() for k in (0, 5)] == [[0, 1, 2], [15, 16, 17]]
