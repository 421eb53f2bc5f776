"""The MuJoCo world behind the AX-12 chain: sensor and command mapping, alarms, the real-time
physics thread, and the two-bus emulated robot on ptys through the unmodified SDK."""
import time

import numpy as np
import pytest

from gait.robot import load_robot
from hal import protocol1 as p
from hal.ax12 import SPEED_UNIT
from hal.dynamixel import Comm, DynamixelBus
from hal.emulator.bus import AX12Chain, ServoCommand
from hal.emulator.emulate import EmulatedRobot, make_world, split_faults
from hal.emulator.faults import FaultSpecError, parse_faults
from hal.emulator.world import BLOCK_HEIGHT
from hal.emulator.world_backend import RealTimeWorld, WorldBackend, bus_joints, joint_servo_ids
from hal.protocol1 import Direction, ErrorBit

ROBOT = load_robot()


@pytest.fixture(scope="module")
def block_world():
    return make_world(ROBOT, "block")


def status(chain, packet):
    (reply,) = p.parse_packets(chain.feed(packet), Direction.STATUS)
    return reply


def command(**kw):
    base = dict(torque_enable=True, goal_position=512, moving_speed=0, torque_limit=1023, cw_compliance_margin=1,
                ccw_compliance_margin=1, cw_compliance_slope=32, ccw_compliance_slope=32, punch=32)
    return ServoCommand(**{**base, **kw})


def test_buses_map_to_the_joints_and_ids_of_their_legs():
    layout = bus_joints(ROBOT)
    assert layout == {"left": tuple(range(0, 9)), "right": tuple(range(9, 18))}
    assert joint_servo_ids(ROBOT, layout["left"]) == [2, 4, 6, 14, 16, 18, 8, 10, 12]
    assert joint_servo_ids(ROBOT, layout["right"]) == [1, 3, 5, 13, 15, 17, 7, 9, 11]


def test_state_reads_the_servo_model_of_the_mapped_joint(block_world):
    w = block_world
    backend = WorldBackend(w, [9, 4])
    s = w.servos
    s.present_position[4] = 700
    s.present_speed[4] = -10 * SPEED_UNIT  # 10 units clockwise
    s.present_load[4] = 0.25  # a quarter of the drive, counter-clockwise
    s.voltage[4] = 11.14
    s.temperature[4] = 41.6
    st = backend.state(1)
    assert (st.position, st.speed, st.load, st.voltage, st.temperature) == (700, 10 | 0x400, 256, 111, 42)
    s.present_speed[4], s.present_load[4] = 0.0, -0.5
    assert backend.state(1).speed == 0 and backend.state(1).load == 512 | 0x400
    s.error[4] = ErrorBit.OVERLOAD | ErrorBit.OVERHEAT
    assert backend.state(1).errors == ErrorBit.OVERLOAD  # overheat: the chain judges the temperature
    s.error[4] = 0
    with pytest.raises(ValueError, match="chain of 1 servos for 2 joints"):
        backend.attach(AX12Chain([1]))
    with pytest.raises(ValueError):
        WorldBackend(w, [18])


def test_commands_write_the_motion_registers_of_the_mapped_joint(block_world):
    w = block_world
    backend = WorldBackend(w, [0, 13])
    backend.command(1, command(goal_position=600, moving_speed=100, torque_limit=800, cw_compliance_margin=2,
                               ccw_compliance_margin=3, cw_compliance_slope=64, ccw_compliance_slope=16, punch=40))
    s = w.servos
    regs = (s.torque_enable, s.goal, s.moving_speed, s.torque_limit, s.cw_margin, s.ccw_margin, s.cw_slope,
            s.ccw_slope, s.punch)
    assert [int(r[13]) for r in regs] == [1, 600, 100, 800, 2, 3, 64, 16, 40]
    backend.command(1, command(torque_enable=False))
    assert s.torque_enable[13] == 0


def test_the_chain_reads_and_moves_the_world_by_servo_id():
    world = make_world(ROBOT, "block")
    joints = bus_joints(ROBOT)["left"]
    chain = AX12Chain(joint_servo_ids(ROBOT, joints), WorldBackend(world, joints))
    lm_femur = ROBOT.leg("LM").joints[1]  # ID 16, joint 4
    r = status(chain, p.read(lm_femur.servo_id, 36, 2))
    assert r.params[0] | r.params[1] << 8 == world.servos.present_position[4]
    goal = int(world.servos.present_position[4]) + 60
    chain.feed(p.write(lm_femur.servo_id, 30, p.u16(goal)))
    chain.feed(p.write(lm_femur.servo_id, 24, [1]))
    for _ in range(50):
        world.step(0.01)
    r = status(chain, p.read(lm_femur.servo_id, 36, 2))
    assert abs((r.params[0] | r.params[1] << 8) - goal) <= 3
    assert world.servos.present_position[4] == r.params[0] | r.params[1] << 8


def test_an_overheated_servo_shuts_down_and_the_host_can_revive_an_overload():
    world = make_world(ROBOT, "block")
    joints = bus_joints(ROBOT)["right"]
    backend = WorldBackend(world, joints)
    chain = AX12Chain(joint_servo_ids(ROBOT, joints), backend)
    backend.attach(chain)
    s = world.servos
    s.temperature[9] = 85.0  # RF coxa, ID 1, chain index 0
    r = status(chain, p.ping(1))
    assert r.code & ErrorBit.OVERHEAT
    assert chain.servo(1).get("torque_limit") == 0 and s.torque_limit[9] == 0
    # overload: latched by the servo model, dropped when the host rewrites the Torque Limit
    s.error[12] |= ErrorBit.OVERLOAD  # RM coxa, ID 13
    assert status(chain, p.ping(13)).code & ErrorBit.OVERLOAD
    assert s.torque_limit[12] == 0
    chain.feed(p.write(13, 34, p.u16(1023)))
    assert s.error[12] & ErrorBit.OVERLOAD == 0 and s.torque_limit[12] == 1023
    assert status(chain, p.ping(13)).code == 0 and chain.servo(13).get("torque_limit") == 1023


def test_the_physics_thread_steps_the_world_in_real_time():
    world = make_world(ROBOT, "flat")
    t0 = world.time
    with RealTimeWorld(world, period=0.01) as rt:
        deadline = time.monotonic() + 10
        while rt.steps < 5 and time.monotonic() < deadline:
            time.sleep(0.01)
        with rt.lock:
            assert world.time - t0 == pytest.approx(rt.steps * 0.01)
    assert rt.steps >= 5 and rt.error is None
    with pytest.raises(ValueError, match="shorter than the world timestep"):
        RealTimeWorld(world, period=1e-4)


def test_worlds_by_name_start_seated():
    world = make_world(ROBOT, "block")
    assert world.block and world.trunk_position()[2] == pytest.approx(BLOCK_HEIGHT)
    flat = make_world(ROBOT, "flat")
    assert flat.trunk_position()[2] < ROBOT.gait.stand_height
    with pytest.raises(ValueError, match="unknown world 'moon'"):
        make_world(ROBOT, "moon")


def test_faults_are_split_over_the_buses_by_servo_id():
    ids = {"left": [2, 4, 6], "right": [1, 3, 5]}
    specs = split_faults(parse_faults("drop=0.1,missing=4,overheat=1+3,brownout@2,seed=7"), ids)
    assert {e.servo_id for e in specs["left"].events} == {4, None}
    assert {e.servo_id for e in specs["right"].events} == {1, 3, None}
    assert specs["left"].drop == specs["right"].drop == 0.1
    assert specs["left"].seed != specs["right"].seed  # independent reply faults per bus
    with pytest.raises(FaultSpecError, match=r"\[9\] not on the served bus"):
        split_faults(parse_faults("missing=9"), ids)


def test_the_emulated_robot_serves_both_buses_on_ptys_to_the_sdk():
    with EmulatedRobot(world="block") as emu:
        assert set(emu.paths) == {"left", "right"} and emu.paths["left"] != emu.paths["right"]
        for name, path in emu.paths.items():
            with DynamixelBus(path, emu.ids[name], packet_timeout_ms=100) as bus:
                assert bus.ping(emu.ids[name][0]).comm is Comm.OK
                samples = bus.read_positions()
                assert all(s.ok for s in samples.values()), samples
                with emu.lock:
                    present = [int(emu.world.servos.present_position[j]) for j in emu.joints[name]]
                got = [samples[i].position for i in emu.ids[name]]
                assert np.abs(np.subtract(got, present)).max() <= 2  # the legs may settle meanwhile
                assert bus.ping(99).comm is Comm.TIMEOUT
        with emu.lock:  # commissioned: angle limits from the joint limits, return delay 0
            servo = emu.chains["left"].servo(2)
            assert (servo.get("return_delay_time"), servo.get("cw_angle_limit")) == (0, 336)
        assert emu.physics.steps > 0
    assert emu.failure() is None


def test_one_bus_can_be_served_alone_and_a_bad_bus_is_named():
    with EmulatedRobot(world="flat", buses=["right"]) as emu:
        assert list(emu.paths) == ["right"]
    with pytest.raises(ValueError, match="unknown bus 'middle'"):
        EmulatedRobot(buses=["middle"])
