"""Datasets generated in the world on the block: valid logs, ground truth, effects, the cache."""
import numpy as np
import pytest

from lab import datasets as ds
from estimator.dynamic import DynamicModel
from lab.logio import read_log
from lab.metrics import prediction_score
from gait.robot import JOINT_NAMES, load_robot

ROBOT = load_robot()
SMALL = ds.DatasetSpec("small", targets=4, interp="2mm", seed=3)


@pytest.fixture(scope="module")
def small_log():
    return ds.collect(SMALL, ROBOT)


def test_collect_writes_a_valid_scarab_log_with_ground_truth(small_log, tmp_path):
    log = small_log
    assert log.joints == JOINT_NAMES and log.legs() == ("LF",)
    assert log.contact is not None and not log.contact.any()  # free motion on the block
    assert np.allclose(np.diff(log.t), 0.01)
    assert log.meta["dataset"] == "small" and log.meta["interpolation"] == "2mm"
    # the leg follows its goals: within the servo's lag, and measured in whole AX-12 ticks
    assert np.abs(log.set - log.meas).max() < 0.2
    path = tmp_path / "small.csv"
    ds.write_dataset(path, log)
    back = read_log(path)
    assert back.sha256() == log.sha256() and np.array_equal(back.contact, log.contact)


def test_collection_is_deterministic(small_log):
    assert ds.collect(SMALL, ROBOT).sha256() == small_log.sha256()
    other = ds.collect(ds.DatasetSpec("small", targets=4, interp="2mm", seed=4), ROBOT)
    assert other.sha256() != small_log.sha256()


def test_an_effect_measurably_changes_the_dynamics():
    """The same commands with and without a rubber band on the femur: the analytic model's
    free-run error, a model of the unmodified leg, grows well beyond the vanilla level."""
    vanilla = ds.collect(ds.DatasetSpec("v", targets=6, interp="1mm", seed=9), ROBOT)
    rubber = ds.collect(ds.DatasetSpec("r", targets=6, interp="1mm", seed=9, effects=("spring:femur:0.2,-1.0",)), ROBOT)
    assert np.array_equal(vanilla.set, rubber.set)  # identical commands
    model = DynamicModel.from_robot(ROBOT)
    base = prediction_score(model, vanilla, "free_run", 100).crmse
    changed = prediction_score(model, rubber, "free_run", 100)
    assert changed.crmse > 2.0 * base
    assert changed.rmse[1] > 3 * prediction_score(model, vanilla, "free_run", 100).rmse[1]  # the femur


@pytest.mark.parametrize("name, first, last", [("T3", 30, 50), ("T4", 42, 60), ("T5", 80, 95)])
def test_contact_trials_meet_their_obstacle_where_the_seed_says(name, first, last):
    spec = next(s for s in ds.contact_specs() if s.name == name)
    log = ds.collect(spec, ROBOT)
    assert len(log) == 120
    onset = int(np.flatnonzero(log.contact)[0])
    assert first <= onset <= last
    free = ds.collect(next(s for s in ds.contact_specs() if s.name == "T1"), ROBOT)
    assert not free.contact.any()
    assert np.array_equal(free.set, log.set)  # only the obstacle differs


def test_femur_obstacle_is_above_the_femur_and_foot_obstacle_below_the_foot():
    t5 = next(s for s in ds.contact_specs() if s.name == "T5")
    t3 = next(s for s in ds.contact_specs() if s.name == "T3")
    _, fix5 = ds.build(t5, ROBOT)
    beh, fix3 = ds.build(t3, ROBOT)
    from hal.emulator.world import BLOCK_HEIGHT

    foot_low = BLOCK_HEIGHT + beh.path[:, 2].min()
    assert fix3.boxes[0].center[2] + fix3.boxes[0].half[2] < foot_low + 0.045  # slab top below the circle's top
    assert fix5.boxes[0].center[2] - fix5.boxes[0].half[2] > BLOCK_HEIGHT - 0.05  # slab high, at femur level
    assert "obstacle0" in fix5.mjcf().worldbody


def test_catalogue_names_the_seed_datasets():
    cat = ds.catalogue()
    for name in ("vanilla", "halved(t)", "rubber(f,t)", "1ppcm", "10ppcm", "1-10ppcm", "T1", "T6", "triangle"):
        assert name in cat
    sizes = {d.name: ds.size_matched_targets(d) * ds.SAMPLES_PER_TARGET for d in ds.TABLE3}
    assert all(abs(sizes[d.name] / d.seed_size - 1) < 0.02 for d in ds.TABLE3)
    with pytest.raises(ValueError):
        ds.DatasetSpec("x", obstacle="head:3")
    with pytest.raises(ValueError):
        ds.DatasetSpec("x", effects=("payload:tibia:-1",))


def test_cache_generates_on_demand_and_replaces_a_damaged_file(tmp_path):
    cache = ds.DatasetCache(tmp_path, ROBOT)
    spec = ds.DatasetSpec("tiny", targets=2, interp="5mm", seed=1)
    path = cache.path(spec)
    assert not path.exists()
    log = cache.load(spec)
    assert path.is_file() and len(log) > 0
    assert cache.path(ds.DatasetSpec("tiny", targets=2, interp="5mm", seed=2)) != path  # named by content
    path.write_text("# scarab-log v1 period=0.01 source=x\nt,set_a,meas_a\n0.0,oops,1\n")
    assert cache.load(spec).sha256() == log.sha256()
