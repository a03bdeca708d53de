"""SimRobot: trapezoid timing, stop, safety box, protective / emergency stops, the vacuum's physics."""

from __future__ import annotations

import asyncio
import math

import numpy as np
import pytest
from sim_scenes import DOWN, demo_twins, run, tcp

from drivers.errors import EmergencyStop, MotionRejected, ProtectiveStop
from drivers.types import SafetyState
from sim_drivers.faults import EstopEvent
from sim_drivers.robot import UNLOCK_REFUSAL
from sim_drivers.world import PartState, make_pose, rotation_about, trapezoid_duration

HOME = (300.0, 0.0, 300.0)


async def _ready(twins):
    await twins.robot.connect()
    await twins.robot.enable()
    return twins.robot


@pytest.mark.parametrize("speed", [1.0, 100.0])
def test_move_l_duration_follows_the_trapezoid(speed):
    twins = demo_twins(speed=speed)
    distance = 60.0 if speed == 1.0 else 600.0  # 0.22 s at speed 1, ~1 s at speed 100
    v, a = 500.0, 5000.0

    async def go():
        robot = await _ready(twins)
        clock = twins.world.clock
        t0, lag0 = clock.now(), clock.lag_s
        res = await robot.move_l(tcp(np.add(HOME, np.multiply(distance, (0.0, 0.96, -0.28)))), v, a, 20.0)
        return res, clock.now() - t0, clock.lag_s - lag0

    res, elapsed, lag = run(go())
    expected = trapezoid_duration(distance, v, a)
    assert res.duration_s == pytest.approx(expected, rel=1e-6)
    # measured on the sim clock: never early; late only by the host lag the clock recorded
    # (plus a little unslept host work)
    assert expected - 1e-6 <= elapsed <= expected + lag + 0.03 + 0.005 * speed
    assert np.allclose(res.T_base_tcp[:3, 3], np.add(HOME, np.multiply(distance, (0.0, 0.96, -0.28))))


def test_rotation_can_dominate_the_duration():
    twins = demo_twins(speed=200.0)

    async def go():
        robot = await _ready(twins)
        target = tcp(HOME, rotation_about((0, 0, 1), math.pi / 2)[:3, :3] @ DOWN)
        return await robot.move_l(target, 500.0, 5000.0, 20.0)

    res = run(go())
    p = twins.world.params.robot
    assert res.duration_s == pytest.approx(trapezoid_duration(math.pi / 2, p.rot_speed_rad_s, p.rot_accel_rad_s2))


def test_status_mid_move_shows_the_tcp_moving_and_stop_interrupts():
    twins = demo_twins(speed=20.0)  # mid-move observations need host-lag margin: 1.5 sim-s = 75 ms

    async def go():
        robot = await _ready(twins)
        task = asyncio.create_task(robot.move_l(tcp((300.0, 0.0, -0.0 + 100.0)), 100.0, 1000.0, 20.0))
        await twins.world.sleep(0.6)  # 2.1 s planned: 200 mm at 100 mm/s
        mid = await robot.status(1.0)
        await robot.stop()
        res = await task
        after = await robot.status(1.0)
        return mid, res, after

    mid, res, after = run(go())
    assert mid.moving and 100.0 < mid.T_base_tcp[2, 3] < 300.0
    z = res.T_base_tcp[2, 3]
    assert 100.0 < z < mid.T_base_tcp[2, 3]  # stopped between, after braking a little
    assert res.duration_s < trapezoid_duration(200.0, 100.0, 1000.0)
    assert not after.moving and after.T_base_tcp[2, 3] == pytest.approx(z)


def test_moves_outside_the_safety_box_or_too_fast_are_rejected():
    twins = demo_twins()

    async def go():
        robot = await _ready(twins)
        assert await robot.pose_within_safety_limits(tcp(HOME))
        assert not await robot.pose_within_safety_limits(tcp((900.0, 0.0, 300.0)))
        with pytest.raises(MotionRejected, match="safety limits"):
            await robot.move_l(tcp((900.0, 0.0, 300.0)), 100.0, 1000.0, 5.0)
        with pytest.raises(MotionRejected, match="speed"):
            await robot.move_l(tcp(HOME), 5000.0, 1000.0, 5.0)
        with pytest.raises(MotionRejected, match="rigid"):
            await robot.move_l(np.ones((4, 4)), 100.0, 1000.0, 5.0)
        return (await robot.status(1.0)).T_base_tcp

    T = run(go())
    assert np.allclose(T[:3, 3], HOME)  # nothing moved


def test_move_j_tracks_joints_and_moves_the_tcp_continuously():
    twins = demo_twins()

    async def go():
        robot = await _ready(twins)
        q0 = (await robot.status(1.0)).joints_rad
        q1 = q0 + np.array([0.3, 0.0, 0.0, 0.0, 0.0, 0.0])
        res = await robot.move_j(q1, 1.0, 4.0, 5.0)
        return q1, res, await robot.status(1.0)

    q1, res, st = run(go())
    assert res.duration_s == pytest.approx(trapezoid_duration(0.3, 1.0, 4.0))
    assert np.allclose(st.joints_rad, q1)
    # base joint +0.3 rad swings the TCP about the base z axis
    assert np.allclose(st.T_base_tcp[:3, 3], rotation_about((0, 0, 1), 0.3)[:3, :3] @ np.array(HOME), atol=1e-6)


def test_scripted_protective_stop_mid_move_and_unlock_after_5_s():
    # at 10x: the refused unlock must come within 5 sim-s of the stop, 50 ms of wall time at 100x
    twins = demo_twins(speed=10.0, faults=[{"device": "robot", "fault": "protective_stop", "call": 1}])

    async def go():
        robot = await _ready(twins)
        start = (await robot.status(1.0)).T_base_tcp[:3, 3]
        target = (300.0, 300.0, 300.0)
        with pytest.raises(ProtectiveStop):
            await robot.move_l(tcp(target), 500.0, 5000.0, 10.0)
        st = await robot.status(1.0)
        assert st.safety is SafetyState.PROTECTIVE_STOP and not st.program_running
        y = st.T_base_tcp[1, 3]
        assert start[1] < y < target[1]
        with pytest.raises(ProtectiveStop):  # every move, until unlocked
            await robot.move_l(tcp(HOME), 500.0, 5000.0, 10.0)
        with pytest.raises(ProtectiveStop) as refused:
            await robot.unlock_protective_stop()
        assert refused.value.message == UNLOCK_REFUSAL
        await twins.world.sleep(5.0)
        await robot.unlock_protective_stop()
        st2 = await robot.status(1.0)
        assert st2.safety is SafetyState.NORMAL and st2.program_running
        await robot.move_l(tcp(target), 500.0, 5000.0, 10.0)
        return y

    y = run(go())
    assert 100.0 < y < 200.0  # half the duration of a symmetric trapezoid is half the path


def test_pushing_the_cup_into_a_part_protective_stops():
    twins = demo_twins()
    w = twins.world

    async def go():
        robot = await _ready(twins)
        pick = w.ground_truth.true_pick_pose(1)
        above = pick @ make_pose(t=(0, 0, -40.0))
        await robot.move_l(above, 500.0, 5000.0, 10.0)
        with pytest.raises(ProtectiveStop, match="pushed"):
            await robot.move_l(pick @ make_pose(t=(0, 0, 15.0)), 100.0, 1000.0, 10.0)
        return (await robot.status(1.0)), pick

    st, pick = run(go())
    assert st.safety is SafetyState.PROTECTIVE_STOP
    pushed = (st.T_base_tcp[:3, 3] - pick[:3, 3]) @ pick[:3, 2]
    limit = w.params.robot.cup_compliance_mm + w.params.robot.pstop_margin_mm
    assert limit < pushed < limit + 1.5  # stopped as the push passed the limit
    assert w.parts[1].state is PartState.ON_BELT


def test_small_overtravel_within_the_bellows_is_fine():
    twins = demo_twins()
    w = twins.world

    async def go():
        robot = await _ready(twins)
        pick = w.ground_truth.true_pick_pose(1)
        await robot.move_l(pick @ make_pose(t=(0, 0, -40.0)), 500.0, 5000.0, 10.0)
        await robot.move_l(pick @ make_pose(t=(0, 0, 1.5)), 100.0, 1000.0, 10.0)
        await robot.vacuum_on()
        await twins.world.sleep(0.1)
        return await robot.vacuum_sensed(1.0)

    assert run(go())


async def _try_pick(twins, pid: int, offset_part=(0.0, 0.0, 0.0)) -> bool:
    """Put the cup on the part at pick point + offset (part frame), vacuum on, lift; sealed?"""
    w = twins.world
    robot = twins.robot
    pick = w.ground_truth.true_pick_pose(pid)
    T_part = w.T_world_part(pid)
    cup = pick.copy()
    cup[:3, 3] = pick[:3, 3] + T_part[:3, :3] @ np.asarray(offset_part)
    await robot.move_l(cup @ make_pose(t=(0, 0, -40.0)), 500.0, 5000.0, 10.0)
    await robot.move_l(cup, 100.0, 1000.0, 10.0)
    await robot.vacuum_on()
    await w.sleep(0.1)
    sensed = await robot.vacuum_sensed(1.0)
    await robot.move_l(cup @ make_pose(t=(0, 0, -60.0)), 500.0, 5000.0, 10.0)
    return sensed


def _blank_at_station(twins) -> int:
    w = twins.world
    return w.add_part("blank_100x100x5", make_pose(t=(450.0, 0.0, 2.5)) @ rotation_about((0, 0, 1), 0.4))


def test_vacuum_seals_on_the_true_pick_point_and_the_part_follows():
    twins = demo_twins()
    w = twins.world

    async def go():
        await _ready(twins)
        pid = _blank_at_station(twins)
        z0 = w.T_world_part(pid)[2, 3]
        sealed = await _try_pick(twins, pid)
        return pid, z0, sealed

    pid, z0, sealed = run(go())
    assert sealed
    assert w.parts[pid].state is PartState.GRIPPED
    assert w.T_world_part(pid)[2, 3] == pytest.approx(z0 + 60.0)


@pytest.mark.parametrize(
    "offset, seals",
    [
        ((40.0, -25.0, 0.0), True),  # cup centre at part (40, 0): the rim reaches x = 48, inside the edge
        ((45.0, -25.0, 0.0), False),  # cup centre at part (45, 0): the rim overhangs the edge by 3 mm
    ],
)
def test_vacuum_fails_3_mm_off_the_edge(offset, seals):
    twins = demo_twins()

    async def go():
        await _ready(twins)
        return await _try_pick(twins, _blank_at_station(twins), offset)

    assert run(go()) is seals
    assert (twins.world.parts[4].state is PartState.GRIPPED) is seals


def test_vacuum_fails_over_a_hole():
    twins = demo_twins()

    async def go():
        await _ready(twins)
        pid = _blank_at_station(twins)
        centre_hole = await _try_pick(twins, pid, (0.0, -25.0, 0.0))  # pick (0, 25) -> (0, 0)
        judgement = twins.world.judge_seal()
        corner_hole = await _try_pick(twins, pid, (35.0, 10.0, 0.0))  # (35, 35): a corner hole
        return centre_hole, corner_hole, judgement

    centre_hole, corner_hole, _ = run(go())
    assert not centre_hole and not corner_hole


def test_vacuum_leak_fault_and_vacuum_off_drops_on_the_belt():
    twins = demo_twins(faults=[{"device": "robot", "fault": "vacuum_leak", "method": "vacuum_on", "call": 1}])
    w = twins.world

    async def go():
        await _ready(twins)
        pid = _blank_at_station(twins)
        first = await _try_pick(twins, pid)  # leak: no seal
        second = await _try_pick(twins, pid)
        assert w.parts[pid].state is PartState.GRIPPED
        await twins.robot.vacuum_off()
        return pid, first, second

    pid, first, second = run(go())
    assert not first and second
    assert w.parts[pid].state is PartState.ON_BELT  # released 60 mm above the belt: falls back onto it
    assert w.T_world_part(pid)[2, 3] == pytest.approx(2.5)


def test_emergency_stop_blocks_every_command_until_released_and_reenabled():
    twins = demo_twins(speed=100.0, faults=[{"device": "robot", "fault": "emergency_stop", "call": 1}])
    w = twins.world

    async def go():
        robot = await _ready(twins)
        with pytest.raises(EmergencyStop):
            await robot.move_l(tcp((300.0, 300.0, 300.0)), 500.0, 5000.0, 10.0)
        st = await robot.status(1.0)  # still readable
        assert st.safety is SafetyState.EMERGENCY_STOP and 0 < st.T_base_tcp[1, 3] < 300
        for cmd in (robot.move_l(tcp(HOME), 100.0, 1000.0, 5.0), robot.vacuum_on(),
                    robot.unlock_protective_stop(), robot.enable()):
            with pytest.raises(EmergencyStop):
                await cmd
        assert not (await robot.health()).ok
        w.release_estop()
        with pytest.raises(MotionRejected, match="powered off"):
            await robot.move_l(tcp(HOME), 100.0, 1000.0, 5.0)
        await robot.enable()
        await robot.move_l(tcp(HOME), 100.0, 1000.0, 5.0)
        return await robot.health()

    assert run(go()).ok


def test_scenario_estop_at_a_sim_time_stops_a_move():
    twins = demo_twins(speed=20.0)
    w = twins.world

    async def go():
        robot = await _ready(twins)
        t_estop = w.clock.now() + 1.0
        w.faults.estops = (EstopEvent(t_estop),)  # as {device: world, fault: estop, at_s: ...}
        with pytest.raises(EmergencyStop):
            await robot.move_l(tcp((300.0, 400.0, 300.0)), 200.0, 2000.0, 10.0)
        inputs = await _inputs(twins)
        return t_estop, inputs

    t_estop, inputs = run(go())
    assert inputs.estop
    assert w.robot.safety is SafetyState.EMERGENCY_STOP
    # the move started a few host instructions after t_estop was taken: at most 1 s of it ran
    assert 0.0 < w.robot.T_static[1, 3] <= _y_at(1.0, 400.0, 200.0, 2000.0) + 1e-6


def _y_at(t: float, d: float, v: float, a: float) -> float:
    from sim_drivers.world import Profile

    return Profile.trapezoid(d, v, a).position(t)


async def _inputs(twins):
    await twins.trigger.connect()
    return await twins.trigger.read_inputs(1.0)


def test_a_move_longer_than_its_timeout_stops_and_raises():
    from drivers.errors import DriverTimeout

    twins = demo_twins()

    async def go():
        robot = await _ready(twins)
        lag0 = twins.world.clock.lag_s
        with pytest.raises(DriverTimeout):
            await robot.move_l(tcp((300.0, 400.0, 300.0)), 100.0, 1000.0, 1.0)  # needs 4.1 s
        return await robot.status(1.0), twins.world.clock.lag_s - lag0

    st, lag = run(go())
    # Stopped at the 1 s deadline the arm halts ~100 mm along. At 200x a host hiccup of a few
    # milliseconds wakes the driver late by as many hundred sim milliseconds, and the arm runs on
    # at 100 mm/s until then: the clock records that lag, and the bound allows exactly it.
    assert not st.moving and 50.0 < st.T_base_tcp[1, 3] < 150.0 + 100.0 * lag


def test_a_second_concurrent_move_is_rejected():
    twins = demo_twins(speed=20.0)

    async def go():
        robot = await _ready(twins)
        first = asyncio.create_task(robot.move_l(tcp((300.0, 200.0, 300.0)), 200.0, 2000.0, 10.0))
        await asyncio.sleep(0)
        with pytest.raises(MotionRejected, match="in progress"):
            await robot.move_l(tcp(HOME), 200.0, 2000.0, 10.0)
        return await first

    assert np.allclose(run(go()).T_base_tcp[:3, 3], (300.0, 200.0, 300.0))


@pytest.mark.parametrize(
    "where, state",
    [((-100.0, -450.0, 80.0), PartState.OUTPUT), ((150.0, -450.0, 80.0), PartState.REJECTED_BIN),
     ((-400.0, 300.0, 200.0), PartState.DROPPED)],
)
def test_released_parts_land_in_the_tray_the_bin_or_on_the_floor(where, state):
    twins = demo_twins()
    w = twins.world

    async def go():
        await _ready(twins)
        pid = _blank_at_station(twins)
        assert await _try_pick(twins, pid)
        await twins.robot.move_l(tcp(where), 800.0, 3000.0, 10.0)
        await twins.robot.vacuum_off()
        return pid

    pid = run(go())
    assert w.parts[pid].state is state
    assert w.summary()["by_state"][state.value] == 1


def test_pushing_a_held_part_into_the_die_floor_protective_stops():
    twins = demo_twins()
    w = twins.world

    async def go():
        await _ready(twins)
        pid = _blank_at_station(twins)
        assert await _try_pick(twins, pid)
        pt = w.part_types["blank_100x100x5"]
        place = pt.T_die_part @ pt.pick_point().T_part_tcp()
        await twins.robot.move_l(place @ make_pose(t=(0, 0, -60.0)), 800.0, 3000.0, 10.0)
        with pytest.raises(ProtectiveStop, match="held part"):
            await twins.robot.move_l(place @ make_pose(t=(0, 0, 10.0)), 120.0, 3000.0, 10.0)
        return pid

    pid = run(go())
    assert w.parts[pid].state is PartState.GRIPPED
