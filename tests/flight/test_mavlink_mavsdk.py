"""MAVSDK (the ``mavsdk`` wheel, v4: native libmavsdk in-process) against the MAVLink face.

A stock MAVLink API, not skyseal's sink, is the client here: it must discover the face
as a PX4 autopilot, read its telemetry, arm it and fly it in offboard. MAVSDK has no
MAVLink signing, so against a face with a key it can still read the (signed) telemetry
-- it does not verify signatures -- but every command it sends is refused.

Everything is on 127.0.0.1; every await is bounded by ``asyncio.wait_for``; the Mavsdk
instance is destroyed by its context manager (it runs in this process: there is no
mavsdk_server to kill in v4).
"""

from __future__ import annotations

import asyncio
import time
from collections.abc import AsyncIterator, Awaitable, Callable
from typing import Any, TypeVar

import pytest
from mavsdk.asyncio import ComponentType, Configuration, Mavsdk
from mavsdk.asyncio.plugins.action import ActionAsync
from mavsdk.asyncio.plugins.offboard import OffboardAsync
from mavsdk.asyncio.plugins.telemetry import TelemetryAsync
from mavsdk.plugins.action import ActionError, ActionResult
from mavsdk.plugins.offboard import PositionNedYaw
from mavsdk.plugins.telemetry import FlightMode

from skyseal.flight._mavlink_face import MavlinkVehicle
from skyseal.flight._model import Multirotor, NavState
from skyseal.lab import free_port

KEY = bytes(range(1, 33))
STEP = 10.0  # s: bound on any single await
T = TypeVar("T")


async def bounded(aw: Awaitable[T], timeout: float = STEP) -> T:
    return await asyncio.wait_for(aw, timeout)


async def first(stream: AsyncIterator[T], predicate: Callable[[T], bool],
                timeout: float = STEP) -> T:
    """The first item of an async generator that matches, within ``timeout``."""
    async def scan() -> T:
        async for item in stream:
            if predicate(item):
                return item
        raise AssertionError("stream ended")

    try:
        return await asyncio.wait_for(scan(), timeout)
    finally:
        await stream.aclose()  # type: ignore[attr-defined]  # async generators have it


async def wait_for_state(face: MavlinkVehicle, predicate: Callable[[Any], bool],
                         timeout: float = STEP) -> None:
    deadline = time.monotonic() + timeout
    while not predicate(face.state()):
        assert time.monotonic() < deadline, face.state()
        await asyncio.sleep(0.01)


def test_mavsdk_connects_reads_telemetry_arms_and_flies_offboard() -> None:
    async def scenario(face: MavlinkVehicle) -> None:
        config = Configuration.create_with_component_type(ComponentType.GROUND_STATION)
        async with Mavsdk(config) as mavsdk:
            await bounded(mavsdk.add_any_connection(f"udpout://127.0.0.1:{face.local_port}"))
            system = await bounded(mavsdk.first_autopilot(timeout_s=STEP), STEP + 1)
            assert system is not None, "MAVSDK did not discover the face as an autopilot"
            assert await bounded(system.is_connected())
            assert await bounded(system.get_system_id()) == 1
            assert (await bounded(system.autopilot_type())).name == "PX4"
            telemetry, action = TelemetryAsync(system), ActionAsync(system)
            offboard = OffboardAsync(system)

            pv = await first(telemetry.subscribe_position_velocity_ned(), lambda _: True)
            assert (pv.position.north_m, pv.position.down_m) == (0.0, 0.0)
            assert await first(telemetry.subscribe_armed(), lambda _: True) is False
            mode = await first(telemetry.subscribe_flight_mode(), lambda _: True)
            assert mode == FlightMode.HOLD

            # PX4's offboard recipe: stream setpoints first, then arm and switch.
            await bounded(offboard.set_position_ned(PositionNedYaw(0.0, 0.0, -2.0, 0.0)))
            await wait_for_state(face, lambda s: s.offboard_available)
            await bounded(action.arm())
            await bounded(offboard.start())
            assert await first(telemetry.subscribe_armed(), bool)
            await first(telemetry.subscribe_flight_mode(), lambda m: m == FlightMode.OFFBOARD)
            pv = await first(telemetry.subscribe_position_velocity_ned(),
                             lambda p: p.position.down_m < -1.9)
            att = await first(telemetry.subscribe_attitude_euler(), lambda _: True)
            assert abs(att.roll_deg) < 5
            assert abs(att.pitch_deg) < 5
            await bounded(offboard.stop())  # MAVSDK switches to Hold
            await wait_for_state(face, lambda s: s.nav_state == NavState.AUTO_LOITER)

    with MavlinkVehicle(Multirotor(), "udpin:127.0.0.1:0") as face:
        asyncio.run(scenario(face))
        state = face.state()
        metrics = face.metrics()
    assert state.armed
    assert state.altitude > 1.8
    assert metrics["setpoints"] > 10
    assert metrics["internal_error"] == 0


def test_mavsdk_without_the_key_reads_signed_telemetry_but_cannot_command() -> None:
    port = free_port(udp=True)

    async def scenario() -> MavlinkVehicle:
        config = Configuration.create_with_component_type(ComponentType.GROUND_STATION)
        async with Mavsdk(config) as mavsdk:
            await bounded(mavsdk.add_any_connection(f"udpin://127.0.0.1:{port}"))
            face = MavlinkVehicle(Multirotor(), f"udpout:127.0.0.1:{port}", signing_key=KEY)
            try:
                system = await bounded(mavsdk.first_autopilot(timeout_s=STEP), STEP + 1)
                assert system is not None
                telemetry, action = TelemetryAsync(system), ActionAsync(system)
                await first(telemetry.subscribe_position_velocity_ned(), lambda _: True)
                with pytest.raises(ActionError) as err:
                    await bounded(action.arm(), 2 * STEP)
                assert err.value.result in (ActionResult.TIMEOUT,
                                            ActionResult.COMMAND_DENIED)
            finally:
                face.close()
            return face

    face = asyncio.run(scenario())
    metrics = face.metrics()
    assert not face.state().armed
    assert metrics["unsigned_refused"] > 0
    assert metrics["accepted"] == 0
    assert metrics["commands"] == 0
