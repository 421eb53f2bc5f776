"""The withheld suite draws only worlds the world can build: a sawn-off tip never removes
more of a link than the world's rod model of it can lose (the suite with 2 draws and 6 pairs
drew 27.5 g off the tibia's tip, and the world refused the log). Cheap: no world is run."""
from __future__ import annotations

from gait.robot import JOINT_NAMES, load_robot
from hal.emulator.world import Modifications
from lab.datasets import parse_effects
from lab.gap import withheld


def test_every_drawn_effect_is_one_the_world_accepts():
    robot = load_robot()
    capped = 0
    for seed in range(40):
        for case in withheld.draw_cases(seed, draws=2, pairs=6):
            Modifications.collect(robot, parse_effects(case.effects, robot))  # raises for a world it refuses
            for spec in case.effects:
                if spec.startswith("payload:"):
                    link, values = spec.split(":")[1:]
                    mass, pos = map(float, values.split(","))
                    L = robot.links[JOINT_NAMES.index(link)]
                    capped += mass < 0 and abs(mass) >= withheld.removable(L, pos) - 1e-4
    assert capped > 0  # the cap was needed somewhere in these draws (else the test shows nothing)


def test_the_cap_leaves_every_removal_the_link_can_lose_as_drawn():
    tibia = load_robot().links[2]
    assert withheld.removable(tibia, 0.04) > 0.03  # near the centre of mass: the whole range
    assert 0.005 < withheld.removable(tibia, 0.132) < 0.02  # at the tip: a part of it


def test_a_cached_log_of_another_draw_under_the_same_name_is_not_reused(tmp_path):
    """The suite's logs are kept and reused by name (case and seed), and the link offset is
    drawn after the pairs, so `--pairs 6` names another offset than `--pairs 3` under the same
    file name: a log is reused only if its header says it was made for this case."""
    import numpy as np

    from lab.datasets import GENERATOR_VERSION, DatasetSpec, write_dataset
    from lab.logio import JointLog

    def log(**meta):
        n = 5
        base = {"period": "0.01", "source": "test", "dataset": "offset#0", "seed": "3001",
                "generator": str(GENERATOR_VERSION), "targets": str(withheld.TARGETS)}
        return JointLog({**base, **meta}, np.arange(n) * 0.01, np.full(n, "LF"), ("coxa", "femur", "tibia"),
                        np.zeros((n, 3)), np.zeros((n, 3)))

    path = tmp_path / "offset_0-3001.csv"
    spec = DatasetSpec("offset#0", targets=withheld.TARGETS, seed=3001, effects=("offset:femur:0.1140",))
    write_dataset(path, log(effects="offset:femur:0.114"))
    assert withheld._made_for(path, spec, None)
    write_dataset(path, log(effects="offset:tibia:0.1953"))  # another draw's log under that name
    assert not withheld._made_for(path, spec, None)
    write_dataset(path, log(effects="offset:femur:0.114", generator="1"))  # an older world
    assert not withheld._made_for(path, spec, None)
    path.write_text("# scarab-log v1 period=0.01\nt,leg\n0.0")  # cut short
    assert not withheld._made_for(path, spec, None)
    assert not withheld._made_for(tmp_path / "none.csv", spec, None)
