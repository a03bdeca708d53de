"""Rigs for the robot tests: the SimRobot twin, or URRobot + its child + the fake ur_rtde backed by a
SimRobot on the same kind of world. Both are async context managers yielding a `RobotRig`."""

from __future__ import annotations

import asyncio
import contextlib
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE.parent / "sim"))

from fake_ur_sdk import FakeURServer  # noqa: E402
from sim_scenes import DOWN, demo_twins, run, tcp  # noqa: E402

from drivers.robot import URRobot  # noqa: E402
from sim_drivers.faults import FaultEntry  # noqa: E402
from sim_drivers.world import SimWorld  # noqa: E402

FAKE_SDK = str(HERE / "fake_ur_sdk.py")
HOME = (300.0, 0.0, 300.0)
__all__ = ["DOWN", "HOME", "RobotRig", "rig", "run", "tcp", "ur_robot", "wait_until"]


@dataclass
class RobotRig:
    kind: str  # "sim" | "ur"
    robot: Any
    world: SimWorld
    server: FakeURServer | None = None

    def stall_stream(self) -> None:
        """From the next status call on, the twin's RTDE timestamp stops advancing."""
        plan = self.world.faults
        for method in ("status", "vacuum_sensed"):
            n = plan.calls("robot", method)
            plan.entries.append(FaultEntry(index=900, device="robot", fault="stale_data",
                                           method=method, call=n + 1, repeat=10**9))

    def twin_pstop(self, reason: str = "test: protective stop") -> None:
        """The twin protective-stops now, outside any move."""
        twin = self.server.robot if self.server is not None else self.robot
        twin._protective_stop(self.world.clock.now(), reason)

    def unstall_stream(self) -> None:
        plan = self.world.faults
        plan.entries[:] = [e for e in plan.entries if e.index != 900]


# The fake stream is served from the test's own event loop, which a loaded machine stalls for more
# than the driver's 0.1 s (a real controller streams at 500 Hz from its own hardware): 0.122 s in a
# CI run, during a move, raising StaleData in tests about something else. The freshness test sets
# the driver's limit itself.
RIG_FRESHNESS_S = 0.5


def ur_robot(server: FakeURServer, world: SimWorld, **kw: Any) -> URRobot:
    """URRobot configured as the world's robot: same workspace and limits, the fake SDK."""
    p = world.params.robot
    args: dict[str, Any] = dict(
        vacuum_output=server.vacuum_output, vacuum_input=server.vacuum_input,
        workspace_min_mm=p.workspace.min, workspace_max_mm=p.workspace.max,
        max_tcp_speed_mm_s=p.max_tcp_speed_mm_s, max_tcp_accel_mm_s2=p.max_tcp_accel_mm_s2,
        max_joint_speed_rad_s=p.max_joint_speed_rad_s,
        max_joint_accel_rad_s2=p.max_joint_accel_rad_s2,
        sdk_module=FAKE_SDK, request_timeout_s=2.0, connect_timeout_s=5.0, freshness_s=RIG_FRESHNESS_S,
    )
    args.update(kw)
    return URRobot(server.host, **args)


_warm = False


async def warm_up() -> None:
    """The sim's first move in a process builds its collision caches (about 1 s of host time on the
    event loop); do it once, outside any request timeout."""
    global _warm
    if _warm:
        return
    twins = demo_twins(speed=1000.0)
    await twins.robot.connect()
    await twins.robot.enable()
    await twins.robot.move_l(tcp((300.0, 50.0, 280.0)), 500.0, 5000.0, 10.0)
    await twins.robot.close()
    _warm = True


@contextlib.asynccontextmanager
async def rig(kind: str, speed: float = 50.0, faults=None, vacuum_output: int = 1,
              vacuum_input: int = 0, **robot_kw: Any):
    await warm_up()
    twins = demo_twins(speed=speed, faults=faults)
    if kind == "sim":
        try:
            yield RobotRig("sim", twins.robot, twins.world)
        finally:
            await twins.robot.close()
        return
    server = FakeURServer(twins.robot, vacuum_output=vacuum_output, vacuum_input=vacuum_input)
    await server.start()
    robot = ur_robot(server, twins.world, **robot_kw)
    try:
        yield RobotRig("ur", robot, twins.world, server)
    finally:
        await robot.close()
        await server.close()


async def wait_until(pred, timeout_s: float = 5.0, step_s: float = 0.002) -> bool:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        value = pred()
        if asyncio.iscoroutine(value):
            value = await value
        if value:
            return True
        await asyncio.sleep(step_s)
    return False
