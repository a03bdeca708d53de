"""One test body, two robots: the SimRobot twin, and the production URRobot (its child process and a
fake ur_rtde) driving a SimRobot on the same kind of world. Whatever the cell may rely on about a
robot is asserted here, so the twin and the real driver cannot drift apart.

Durations are sim seconds; nothing asserts wall-clock performance."""

from __future__ import annotations

import asyncio
import inspect
import sys
from pathlib import Path

import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "robot"))

from ur_rigs import DOWN, HOME, rig, run, tcp, wait_until  # noqa: E402

from drivers.errors import (  # noqa: E402
    EmergencyStop,
    MotionRejected,
    NotConnected,
    ProtectiveStop,
    StaleData,
)
from drivers.protocols import Robot  # noqa: E402
from drivers.robot import URRobot  # noqa: E402
from drivers.types import DeviceState, RobotMode, SafetyState  # noqa: E402
from sim_drivers.robot import UNLOCK_REFUSAL  # noqa: E402
from sim_drivers.world import PartState, make_pose, rotation_about  # noqa: E402

KINDS = ["sim", "ur"]
DRIVER_FRESHNESS_S = inspect.signature(URRobot).parameters["freshness_s"].default
PSTOP_MID_MOVE = [{"device": "robot", "fault": "protective_stop", "call": 1}]
ESTOP_MID_MOVE = [{"device": "robot", "fault": "emergency_stop", "method": "move_l", "call": 1}]


async def ready(r):
    await r.robot.connect()
    await r.robot.enable()
    return r.robot


@pytest.mark.parametrize("kind", KINDS)
def test_lifecycle_is_idempotent_and_nothing_moves_before_enable(kind):
    async def body():
        async with rig(kind) as r:
            robot = r.robot
            assert isinstance(robot, Robot)
            assert (await robot.health()).state is DeviceState.CLOSED
            with pytest.raises(NotConnected):
                await robot.status(1.0)
            with pytest.raises(NotConnected):
                await robot.move_l(tcp(HOME), 100.0, 1000.0, 5.0)
            await robot.connect()
            await robot.connect()
            h = await robot.health()
            assert h.ok and h.state is DeviceState.CONNECTED, h
            before = (await robot.status(1.0)).T_base_tcp
            with pytest.raises(MotionRejected, match="not enabled"):
                await robot.move_l(tcp((300.0, 100.0, 300.0)), 100.0, 1000.0, 5.0)
            with pytest.raises(MotionRejected, match="not enabled"):
                await robot.move_j(np.zeros(6), 0.5, 1.0, 5.0)
            with pytest.raises(MotionRejected, match="not enabled"):
                await robot.vacuum_on()
            await robot.stop()  # safe at any time
            st = await robot.status(1.0)
            assert np.allclose(st.T_base_tcp, before) and not st.moving and not st.vacuum_on
            if r.server is not None:
                assert r.server.sent("moveL") == r.server.sent("moveJ") == 0
            await robot.enable()
            await robot.enable()
            assert (await robot.health()).state is DeviceState.ENABLED
            assert (await robot.status(1.0)).program_running
            await robot.move_l(tcp((300.0, 100.0, 300.0)), 500.0, 5000.0, 5.0)
            await robot.disable()
            await robot.disable()
            with pytest.raises(MotionRejected):
                await robot.move_l(tcp(HOME), 100.0, 1000.0, 5.0)
            assert (await robot.status(1.0)).T_base_tcp[1, 3] == pytest.approx(100.0)
            await robot.close()
            await robot.close()
            assert (await robot.health()).state is DeviceState.CLOSED
            with pytest.raises(NotConnected):
                await robot.status(1.0)
            await robot.connect()  # and back
            await robot.enable()
            await robot.move_l(tcp(HOME), 500.0, 5000.0, 5.0)

    run(body())


@pytest.mark.parametrize("kind", KINDS)
def test_units_round_trip_mm_and_matrices(kind):
    async def body():
        async with rig(kind) as r:
            robot = await ready(r)
            target = tcp((412.5, -123.25, 201.0), rotation_about((0, 0, 1), 0.7)[:3, :3] @ DOWN)
            res = await robot.move_l(target, 500.0, 5000.0, 10.0)
            st = await robot.status(1.0)
            q1 = st.joints_rad + np.array([0.2, 0.0, 0.0, 0.0, 0.0, 0.0])
            resj = await robot.move_j(q1, 1.0, 4.0, 10.0)
            stj = await robot.status(1.0)
            return target, res, st, q1, resj, stj

    target, res, st, q1, resj, stj = run(body())
    assert np.allclose(res.T_base_tcp, target, atol=1e-6)
    assert np.allclose(st.T_base_tcp, target, atol=1e-6)
    assert res.duration_s > 0
    assert np.allclose(stj.joints_rad, q1, atol=1e-9)
    assert np.allclose(resj.T_base_tcp, stj.T_base_tcp, atol=1e-6)
    # base joint +0.2 rad swings the TCP about the base z axis
    swung = rotation_about((0, 0, 1), 0.2)[:3, :3] @ target[:3, 3]
    assert np.allclose(stj.T_base_tcp[:3, 3], swung, atol=1e-6)


@pytest.mark.parametrize("kind", KINDS)
def test_stop_interrupts_a_move(kind):
    async def body():
        async with rig(kind, speed=10.0) as r:
            robot = await ready(r)
            task = asyncio.create_task(robot.move_l(tcp((300.0, 0.0, 100.0)), 100.0, 1000.0, 30.0))

            async def moving_down():
                st = await robot.status(1.0)
                return st.moving and st.T_base_tcp[2, 3] < 280.0

            assert await wait_until(moving_down, 10.0)
            await robot.stop()
            res = await task
            after = await robot.status(1.0)
            return res, after

    res, after = run(body())
    z = res.T_base_tcp[2, 3]
    assert 100.0 < z < 280.0  # stopped between start and target
    assert not after.moving and after.T_base_tcp[2, 3] == pytest.approx(z, abs=1e-6)


@pytest.mark.parametrize("kind", KINDS)
def test_protective_stop_mid_move_and_unlock_only_after_5_s(kind):
    async def body():
        # at 5x, not the rigs' 50x: the refused unlock must come within 5 sim-s of the stop, and at
        # 50x that is 0.1 s of wall time for four calls through the UR driver's child process (a
        # loaded CI machine took longer, and the unlock went through)
        async with rig(kind, speed=5.0, faults=PSTOP_MID_MOVE) as r:
            robot = await ready(r)
            target = (300.0, 300.0, 300.0)
            with pytest.raises(ProtectiveStop):
                await robot.move_l(tcp(target), 500.0, 5000.0, 10.0)
            st = await robot.status(1.0)
            assert st.safety is SafetyState.PROTECTIVE_STOP and not st.program_running
            assert 0.0 < st.T_base_tcp[1, 3] < 300.0
            with pytest.raises(ProtectiveStop):  # every move, until unlocked
                await robot.move_l(tcp(HOME), 500.0, 5000.0, 10.0)
            assert not (await robot.health()).ok
            with pytest.raises(ProtectiveStop) as refused:
                await robot.unlock_protective_stop()
            assert refused.value.message == UNLOCK_REFUSAL
            await robot.vacuum_off()  # tool I/O works in a protective stop
            await r.world.sleep(5.0)
            await robot.unlock_protective_stop()
            st2 = await robot.status(1.0)
            assert st2.safety is SafetyState.NORMAL and st2.program_running
            res = await robot.move_l(tcp(target), 500.0, 5000.0, 10.0)
            assert np.allclose(res.T_base_tcp[:3, 3], target)
            await robot.unlock_protective_stop()  # nothing to unlock: a no-op

    run(body())


@pytest.mark.parametrize("kind", KINDS)
def test_emergency_stop_until_released_and_reenabled(kind):
    async def body():
        async with rig(kind, faults=ESTOP_MID_MOVE) as r:
            robot = await ready(r)
            with pytest.raises(EmergencyStop):
                await robot.move_l(tcp((300.0, 300.0, 300.0)), 500.0, 5000.0, 10.0)
            st = await robot.status(1.0)
            assert st.safety is SafetyState.EMERGENCY_STOP and st.mode is RobotMode.POWER_OFF
            with pytest.raises(EmergencyStop):
                await robot.move_l(tcp(HOME), 500.0, 5000.0, 10.0)
            with pytest.raises(EmergencyStop):
                await robot.vacuum_on()
            with pytest.raises(EmergencyStop):
                await robot.enable()
            assert not (await robot.health()).ok
            r.world.release_estop()

            async def released():  # the UR driver sees the release with its next RTDE sample
                return (await robot.status(1.0)).safety is not SafetyState.EMERGENCY_STOP

            assert await wait_until(released, timeout_s=5.0)
            with pytest.raises(MotionRejected, match="powered off"):
                await robot.move_l(tcp(HOME), 500.0, 5000.0, 10.0)
            with pytest.raises(MotionRejected, match="powered off"):
                await robot.vacuum_on()
            await robot.enable()
            st = await robot.status(1.0)
            assert st.mode is RobotMode.RUNNING and st.program_running
            res = await robot.move_l(tcp(HOME), 500.0, 5000.0, 10.0)
            assert np.allclose(res.T_base_tcp[:3, 3], HOME)

    run(body())


@pytest.mark.parametrize("kind", KINDS)
def test_workspace_and_speed_limits_are_rejected_before_anything_is_sent(kind):
    async def body():
        async with rig(kind) as r:
            robot = await ready(r)
            assert await robot.pose_within_safety_limits(tcp(HOME))
            assert not await robot.pose_within_safety_limits(tcp((900.0, 0.0, 300.0)))
            sent_before = r.server.sent("moveL") if r.server else 0
            with pytest.raises(MotionRejected, match="safety limits"):
                await robot.move_l(tcp((900.0, 0.0, 300.0)), 100.0, 1000.0, 5.0)
            with pytest.raises(MotionRejected, match="speed"):
                await robot.move_l(tcp(HOME), 5000.0, 1000.0, 5.0)
            with pytest.raises(MotionRejected, match="acceleration"):
                await robot.move_l(tcp(HOME), 100.0, 1e6, 5.0)
            with pytest.raises(MotionRejected, match="speed"):
                await robot.move_l(tcp(HOME), 0.0, 1000.0, 5.0)
            with pytest.raises(MotionRejected, match="rigid"):
                await robot.move_l(np.ones((4, 4)), 100.0, 1000.0, 5.0)
            with pytest.raises(MotionRejected, match="speed"):
                await robot.move_j(np.zeros(6), 10.0, 1.0, 5.0)
            with pytest.raises(MotionRejected, match="joint"):
                await robot.move_j(np.full(6, 7.0), 1.0, 1.0, 5.0)
            q = (await robot.status(1.0)).joints_rad.copy()
            q[1] -= 1.5  # the shoulder swings the TCP down to z = -127 mm, below the box
            with pytest.raises(MotionRejected, match="safety limits"):
                await robot.move_j(q, 1.0, 1.0, 5.0)
            if r.server is not None:
                assert r.server.sent("moveL") == sent_before == 0
                assert r.server.sent("moveJ") == 0
            st = await robot.status(1.0)
            assert np.allclose(st.T_base_tcp[:3, 3], HOME) and not st.moving

    run(body())


@pytest.mark.parametrize("kind", KINDS)
def test_stale_data_raises_until_the_stream_moves_again(kind):
    async def body():
        # the driver's own freshness limit, not the rigs' looser one (ur_rigs.RIG_FRESHNESS_S)
        async with rig(kind, freshness_s=DRIVER_FRESHNESS_S) as r:
            robot = await ready(r)
            await robot.status(1.0)
            r.stall_stream()
            await asyncio.sleep(2 * DRIVER_FRESHNESS_S)  # wall time: beyond it
            with pytest.raises(StaleData):
                await robot.status(1.0)
            with pytest.raises(StaleData):
                await robot.vacuum_sensed(1.0)
            if r.kind == "ur":  # the twin's health() does not read the stream
                assert not (await robot.health()).ok
            r.unstall_stream()
            st = await robot.status(1.0)
            assert st.safety is SafetyState.NORMAL
            await robot.move_l(tcp((300.0, 50.0, 300.0)), 500.0, 5000.0, 10.0)

    run(body())


@pytest.mark.parametrize("kind", KINDS)
def test_vacuum_seals_on_a_part_and_the_part_follows(kind):
    async def body():
        async with rig(kind) as r:
            robot = await ready(r)
            w = r.world
            pid = w.add_part("blank_100x100x5",
                             make_pose(t=(450.0, 0.0, 2.5)) @ rotation_about((0, 0, 1), 0.4))
            cup = w.ground_truth.true_pick_pose(pid)
            z0 = w.T_world_part(pid)[2, 3]
            await robot.move_l(cup @ make_pose(t=(0, 0, -40.0)), 500.0, 5000.0, 10.0)
            await robot.move_l(cup, 100.0, 1000.0, 10.0)
            assert not await robot.vacuum_sensed(1.0)
            await robot.vacuum_on()
            await w.sleep(0.1)
            assert await robot.vacuum_sensed(1.0)
            st = await robot.status(1.0)
            assert st.vacuum_on and st.vacuum_sensed
            await robot.move_l(cup @ make_pose(t=(0, 0, -60.0)), 500.0, 5000.0, 10.0)
            assert w.parts[pid].state is PartState.GRIPPED
            assert w.T_world_part(pid)[2, 3] == pytest.approx(z0 + 60.0)
            await robot.vacuum_off()
            st = await robot.status(1.0)
            assert not st.vacuum_on and not st.vacuum_sensed
            assert w.parts[pid].state is not PartState.GRIPPED

    run(body())


@pytest.mark.parametrize("kind", KINDS)
def test_a_move_longer_than_its_timeout_stops_and_raises(kind):
    from drivers.errors import DriverTimeout

    async def body():
        async with rig(kind, speed=20.0) as r:
            robot = await ready(r)
            # 400 mm at 50 mm/s is 8 sim-s (0.4 s wall); the timeout (sim-s for the twin, s for
            # URRobot) is too short for either
            with pytest.raises(DriverTimeout):
                await robot.move_l(tcp((300.0, 400.0, 300.0)), 50.0, 500.0, 0.2)
            st = await robot.status(1.0)
            assert not st.moving and 0.0 < st.T_base_tcp[1, 3] < 400.0

    run(body())

