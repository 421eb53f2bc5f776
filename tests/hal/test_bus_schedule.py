"""The tick's read schedule: pure, so every property is checked tick by tick without a bus."""
import pytest

from gait.patterns import GAIT_NAMES, gait_pattern
from gait.robot import load_robot
from hal.bus_schedule import FTDI, HEALTH, POSITION, PTY, BusSchedule, BusTiming, worst_case_cycle_s

LEFT = {0: [0, 1, 2], 1: [3, 4, 5], 2: [6, 7, 8]}  # LF LM LR
RIGHT = {3: [9, 10, 11], 4: [12, 13, 14], 5: [15, 16, 17]}  # RF RM RR


def run(schedule, ticks, swinging=(), lost=(), urgent_at=None):
    plans = []
    for tick in range(1, ticks + 1):
        urgent = urgent_at.get(tick, ()) if urgent_at else ()
        plans.append(schedule.plan(tick, swinging, lost, urgent))
    return plans


def test_a_fast_bus_reads_every_joint_every_tick_and_health_about_once_a_second():
    s = BusSchedule(LEFT, PTY)
    plans = run(s, 300)
    for p in plans:
        assert sorted(p.joints()) == list(range(9)) and p.deferred == ()
        assert len(p.joints(HEALTH)) <= 1
    health = [j for p in plans for j in p.joints(HEALTH)]
    # 300 ticks = 3 s: each of the 9 servos checked 3 times, give or take the first round
    assert {j: health.count(j) for j in range(9)} == {j: pytest.approx(3, abs=1) for j in range(9)}
    assert plans[0].joints(HEALTH) == (0,)  # the first tick already checks one servo


def test_plans_never_exceed_the_budget_and_swinging_legs_are_read_every_tick():
    s = BusSchedule(LEFT, FTDI)
    assert s.capacity == 7  # 7.5 ms of a 10 ms tick at ~1 ms per READ, beside the goal write
    for swinging in [(), (0,), (1,), (0, 2), (0, 1), (2,)]:
        for p in run(s, 50, swinging):
            assert p.estimated_s <= s.budget_s + 1e-12
            assert set(p.joints()) >= {j for leg in swinging for j in LEFT[leg]}
            assert p.deferred == ()


def test_two_swinging_legs_leave_room_for_the_stance_leg_of_their_bus():
    s = BusSchedule(LEFT, FTDI)
    last = {j: 0 for j in range(9)}
    for p in run(s, 100, swinging=(0, 2)):  # a tripod frame: LF and LR swing, LM stands
        assert set(p.joints()) >= {0, 1, 2, 6, 7, 8} and p.deferred == ()
        for j in p.joints():
            last[j] = p.tick
        assert max(p.tick - last[j] for j in (3, 4, 5)) <= 3


def test_stance_joints_are_read_round_robin():
    s = BusSchedule(LEFT, FTDI)
    last = {j: 0 for j in range(9)}
    worst = 0
    for p in run(s, 200, swinging=(0,)):
        for j in p.joints():
            last[j] = p.tick
        worst = max(worst, max(p.tick - t for t in last.values()))
    # 3 swing reads + 6 stance joints in the ~4 remaining reads a tick: none waits > 2 ticks
    assert worst <= 2


def test_reads_cut_by_a_late_bus_are_served_first_next_tick_and_swing_reads_are_never_cut():
    s = BusSchedule(LEFT, FTDI)
    run(s, 10, swinging=(0,))
    p = s.plan(11, (0,))
    assert p.must == 3 and set(p.joints()[:3]) == {0, 1, 2}  # the swinging leg leads the plan
    not_read = set(p.joints()[4:])
    s.cut(not_read)  # a timeout ate the tick after the swing reads and one stance read
    assert not_read and not_read <= set(s.plan(12, (0,)).joints())  # still due: read next tick


def test_swing_reads_that_do_not_fit_are_deferred_and_served_first_next_tick():
    s = BusSchedule(LEFT, FTDI)
    p1, p2 = run(s, 2, swinging=(0, 1, 2))
    assert len(p1.joints()) == s.capacity and len(p1.deferred) == 9 - s.capacity
    assert set(p2.joints()) >= set(p1.deferred)  # least recently read first
    assert p1.estimated_s <= s.budget_s and p2.estimated_s <= s.budget_s


def test_lost_servos_are_skipped_and_reprobed_one_at_a_time():
    s = BusSchedule(LEFT, PTY, reprobe_every=10)
    plans = run(s, 40, lost={4, 7})
    probes = [(p.tick, r.joint) for p in plans for r in p.reads if r.reprobe]
    assert all(4 not in p.joints() and 7 not in p.joints() for p in plans if not any(r.reprobe for r in p.reads))
    # never read before: both due at once, but one probe per tick; then every 10 ticks each
    assert probes[:2] == [(1, 4), (2, 7)]
    assert all(b - a >= 10 for (a, j), (b, k) in zip(probes, probes[2:]) if j == k) and len(probes) >= 6
    for p in plans:
        probe = [r for r in p.reads if r.reprobe]
        assert len(probe) <= 1 and all(r.kind is POSITION for r in probe)


def test_a_reprobe_costs_a_timeout_and_only_runs_when_that_fits():
    slow = BusTiming(transaction_s=1e-3, timeout_s=4e-3)
    s = BusSchedule(LEFT, slow, reprobe_every=1)
    full = s.plan(1, swinging=(0, 1), lost={8})  # 6 swing reads leave 1.2 ms: no probe
    assert not any(r.reprobe for r in full.reads)
    light = s.plan(2, swinging=(), lost={8})
    probe = [r for r in light.reads if r.reprobe]
    assert probe and probe[0].joint == 8 and light.reads[-1] is probe[0]  # performed last
    assert light.estimated_s <= s.budget_s
    assert len(light.joints(POSITION)) == 1 + 3  # the probe took 4 ms of the stance reads


def test_an_urgent_servo_gets_its_health_read_next_tick_in_place_of_its_position_read():
    s = BusSchedule(LEFT, PTY, health_period_s=1000.0)
    plans = run(s, 10, swinging=(1,), urgent_at={5: {4}})
    assert plans[4].joints(HEALTH) == (4,)
    assert plans[4].joints().count(4) == 1
    assert [p.tick for p in plans if p.joints(HEALTH)] == [1, 5]  # tick 1: the first routine check


def test_a_timing_that_cannot_hold_a_read_is_refused():
    with pytest.raises(ValueError, match="cannot hold one read"):
        BusSchedule(LEFT, BusTiming(transaction_s=8e-3))
    with pytest.raises(ValueError, match="distinct joints"):
        BusSchedule({0: [0, 1], 1: [1, 2]})
    with pytest.raises(ValueError):
        BusTiming(transaction_s=0)


@pytest.mark.parametrize("gait", GAIT_NAMES)
def test_two_ftdi_buses_in_parallel_fit_a_10ms_tick_for_every_gait(gait):
    """Reference §4.3: ~1 ms per READ; the robot description splits the legs over two buses."""
    robot = load_robot()
    buses = {}
    for leg in robot.legs:
        buses.setdefault(leg.bus, {})[leg.index] = [leg.index * 3 + j for j in range(3)]
    schedules = {name: BusSchedule(legs, FTDI) for name, legs in buses.items()}
    pattern = gait_pattern(gait)
    for tick in range(1, 201):
        swinging = pattern.swinging(tick // 20)
        cycle = max(s.plan(tick, swinging).estimated_s for s in schedules.values())
        assert cycle <= 0.0075
        # what the swinging legs need alone fits with a health read, on every bus
        for s in schedules.values():
            assert worst_case_cycle_s(s, swinging) <= 0.0085


def test_the_bench_model_puts_every_gait_within_the_budget_and_one_bus_holds_all_servos():
    from lab.bench.bus import one_bus, schedule_model

    robot = load_robot()
    m = schedule_model(robot, ticks=120)
    assert m["buses"] == 2 and m["budget_ms"] == pytest.approx(7.5)
    assert all(g["fits_tick"] and g["max_ms"] <= 7.5 for g in m["gaits"].values())
    assert m["every_servo_every_tick_ms"] > 9.0  # why the schedule exists (reference §4.3: ~9.4 ms)
    single = one_bus(robot)
    assert [b.name for b in single.buses] == ["left"] and {leg.bus for leg in single.legs} == {"left"}
