"""`scarab export urdf|mjcf`: the files it writes, and one-line errors with exit 2."""
import subprocess
import sys
import xml.etree.ElementTree as ET
from importlib import resources

import pytest

from gait.robot import load_robot
from gait.urdf import robot_urdf
from lab.cli.toolbox import build_parser, main

mujoco = pytest.importorskip("mujoco")

SCARAB = [sys.executable, "-m", "lab.cli.toolbox"]
DEFAULT_TOML = resources.files("gait").joinpath("robots/scarab.toml").read_text()


def export(capsys, *args):
    code = main(["export", *args])
    out, err = capsys.readouterr()
    return code, out, err


def write_robot(tmp_path, text, name="robot.toml"):
    path = tmp_path / name
    path.write_text(text)
    return str(path)


def test_urdf_is_the_descriptions_and_nothing_else_is_left(tmp_path, capsys):
    out = tmp_path / "scarab.urdf"
    code, _, err = export(capsys, "urdf", "-o", str(out))
    assert code == 0, err
    assert out.read_text() == robot_urdf(load_robot())
    assert [p.name for p in tmp_path.iterdir()] == ["scarab.urdf"]  # no temporary file left
    assert "scarab.urdf" in err and len(err.splitlines()) == 1


def test_urdf_follows_the_robot_option(tmp_path, capsys):
    text = DEFAULT_TOML.replace('name = "SCARAB"', 'name = "SCARAB-long"').replace("length = 0.132", "length = 0.150")
    robot_file = write_robot(tmp_path, text)
    out = tmp_path / "long.urdf"
    code, _, err = export(capsys, "urdf", "--robot", robot_file, "-o", str(out))
    assert code == 0, err
    root = ET.fromstring(out.read_text())
    assert root.get("name") == "SCARAB-long"
    feet = [j for j in root.findall("joint") if j.get("type") == "fixed"]
    assert all(j.find("origin").get("xyz") == "0.0 0.0 -0.15" for j in feet)


def test_urdf_to_stdout(capsys):
    code, out, _ = export(capsys, "urdf", "-o", "-")
    assert code == 0 and out == robot_urdf(load_robot())


def test_mjcf_is_the_worlds_model_and_compiles(tmp_path, capsys):
    from hal.emulator.terrain import parse_terrain
    from hal.emulator.world import World

    out = tmp_path / "scarab.xml"
    code, _, err = export(capsys, "mjcf", "--terrain", "steps", "-o", str(out))
    assert code == 0, err
    text = out.read_text()
    assert text == World(load_robot(), terrain=parse_terrain("steps")).mjcf
    model = mujoco.MjModel.from_xml_string(text)
    assert model.nu == 18 and mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, "trunk") >= 0
    assert model.jnt_type[0] == mujoco.mjtJoint.mjJNT_FREE


def test_mjcf_on_the_block_has_no_free_joint(tmp_path, capsys):
    out = tmp_path / "block.xml"
    code, _, err = export(capsys, "mjcf", "--block", "-o", str(out))
    assert code == 0, err
    model = mujoco.MjModel.from_xml_string(out.read_text())
    assert model.njnt == 18 and mujoco.mjtJoint.mjJNT_FREE not in set(model.jnt_type)


@pytest.mark.parametrize("case", ["not-toml", "bad-key", "missing-file", "missing-dir", "output-is-dir",
                                  "mjcf-option-on-urdf", "negative-seed"])
def test_bad_input_is_one_line_and_exit_2(tmp_path, capsys, case):
    out = tmp_path / "never.urdf"
    args = {
        "not-toml": ["urdf", "--robot", write_robot(tmp_path, "this is [not toml"), "-o", str(out)],
        "bad-key": ["urdf", "--robot", write_robot(tmp_path, DEFAULT_TOML.replace("body_mass = 1.1", "body_mass = -1")),
                    "-o", str(out)],
        "missing-file": ["urdf", "--robot", str(tmp_path / "nope.toml"), "-o", str(out)],
        "missing-dir": ["urdf", "-o", str(tmp_path / "no-such-dir" / "x.urdf")],
        "output-is-dir": ["urdf", "-o", str(tmp_path)],
        "mjcf-option-on-urdf": ["urdf", "--terrain", "rough", "-o", str(out)],
        "negative-seed": ["mjcf", "--seed", "-1", "-o", str(out)],
    }[case]
    code, stdout, err = export(capsys, *args)
    assert code == 2
    assert len(err.strip().splitlines()) == 1 and err.startswith("scarab export: "), err
    assert "Traceback" not in err and stdout == ""
    assert not out.exists() and not list(tmp_path.glob(".never*"))
    if case == "bad-key":
        assert "robot.body_mass" in err


def test_help_names_both_targets():
    parser = build_parser()
    sub = next(a for a in parser._actions if a.__class__.__name__ == "_SubParsersAction").choices["export"]
    text = sub.format_help()
    assert "urdf" in text and "mjcf" in text and "--robot" in text and "mjcf only" in text


def test_the_scarab_entry_point_exports_and_refuses(tmp_path):
    out = tmp_path / "scarab.urdf"
    r = subprocess.run([*SCARAB, "export", "urdf", "-o", str(out)], capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr
    assert ET.fromstring(out.read_text()).get("name") == "SCARAB"
    r = subprocess.run([*SCARAB, "export", "urdf", "--robot", str(tmp_path / "nope.toml"), "-o", str(out)],
                       capture_output=True, text=True, timeout=120)
    assert r.returncode == 2 and len(r.stderr.strip().splitlines()) == 1


def test_urdf_needs_no_lab_extra(tmp_path):
    """A robot install (no MuJoCo, matplotlib, ...) exports the URDF; the MJCF names the extra."""
    block = "import sys\nfor m in ('mujoco', 'matplotlib', 'sklearn', 'scipy'): sys.modules[m] = None\n"
    run = block + "from lab.cli.toolbox import main\nsys.exit(main(sys.argv[1:]))\n"
    out = tmp_path / "robot.urdf"
    r = subprocess.run([sys.executable, "-c", run, "export", "urdf", "-o", str(out)], capture_output=True, text=True,
                       timeout=120)
    assert r.returncode == 0, r.stderr
    assert out.read_text() == robot_urdf(load_robot())
    r = subprocess.run([sys.executable, "-c", run, "export", "mjcf", "-o", str(tmp_path / "x.xml")],
                       capture_output=True, text=True, timeout=120)
    assert r.returncode == 2 and "lab extra" in r.stderr and len(r.stderr.strip().splitlines()) == 1
