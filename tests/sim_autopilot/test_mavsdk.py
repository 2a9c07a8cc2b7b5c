"""A real third-party client: MAVSDK flies the PX4 flavour over real UDP on the vehicle's guidance port.

``mavsdk`` >= 4 is the native MAVSDK C++ library in-process (no gRPC, no ``mavsdk_server``); it is in
the ``test`` extra, so a missing install fails this test instead of skipping it. The whole test uses
loopback only: MAVSDK listens with ``udpin://127.0.0.1:<BASE+1>`` and the test checks that the process
has no socket on any other address and no TCP listener.

Covered: discovery and connection state, autopilot type, health (incl. ``is_armable`` from SYS_STATUS's
pre-arm bit), position, the MIS_TAKEOFF_ALT parameter, arm, takeoff (climb to the set altitude), offboard
velocity (set a setpoint, start at once, the vehicle moves), offboard stop (hold), land and auto-disarm,
and three refusals MAVSDK reports as errors: offboard start without a setpoint, disarm in the air,
arming in AUTO.LAND.
"""

from __future__ import annotations

import asyncio
import contextlib
import math
import os
import socket
import struct
import sys

import pytest

from sim_autopilot.px4 import AUTO_LAND, AUTO_LOITER, OFFBOARD
from sim_autopilot.testing import free_base_port

try:
    from mavsdk.asyncio import Autopilot, ComponentType, Configuration, Mavsdk
    from mavsdk.asyncio.plugins.action import ActionAsync, ActionError, ActionResult
    from mavsdk.asyncio.plugins.offboard import OffboardAsync, OffboardError, OffboardResult, VelocityNedYaw
    from mavsdk.asyncio.plugins.telemetry import FlightMode, LandedState, TelemetryAsync

    MISSING = None
except ImportError as err:  # not skipped: mavsdk is a test dependency (pip install -e '.[test]')
    MISSING = err

TAKEOFF_ALT_M = 4.0
VEL_N, VEL_E = 1.0, -0.5


async def _first(gen, cond, timeout: float, what: str):
    """The first item of the subscription ``gen`` with ``cond(item)``; AssertionError (with the last item
    seen) after ``timeout`` seconds. The subscription is closed either way."""
    last = []

    async def scan():
        async for x in gen:
            last[:] = [x]
            if cond(x):
                return x

    async with contextlib.aclosing(gen):
        try:
            return await asyncio.wait_for(scan(), timeout)
        except TimeoutError:
            raise AssertionError(f"{what}: not within {timeout} s (last: {last[0] if last else 'nothing'})") from None


def _inet_sockets() -> list[tuple[str, str, int, int]]:
    """(proto, local address, local port, tcp state) of every IPv4/IPv6 socket this process holds (Linux)."""
    inodes = set()
    for fd in os.listdir("/proc/self/fd"):
        with contextlib.suppress(OSError):
            link = os.readlink(f"/proc/self/fd/{fd}")
            if link.startswith("socket:["):
                inodes.add(link[8:-1])
    out = []
    for proto in ("tcp", "udp", "tcp6", "udp6"):
        with open(f"/proc/net/{proto}") as f:
            next(f)
            for line in f:
                cols = line.split()
                if cols[9] not in inodes:
                    continue
                addr_hex, port_hex = cols[1].split(":")
                raw = bytes.fromhex(addr_hex)
                if len(raw) == 4:
                    addr = socket.inet_ntop(socket.AF_INET, struct.pack("<I", int(addr_hex, 16)))
                else:
                    addr = socket.inet_ntop(socket.AF_INET6, b"".join(raw[i:i + 4][::-1] for i in range(0, 16, 4)))
                out.append((proto, addr, int(port_hex, 16), int(cols[3], 16)))
    return out


@pytest.mark.timeout(120)
@pytest.mark.skipif(sys.platform != "linux", reason="Linux only: mavsdk is installed only on Linux (manylinux wheels) and the test reads /proc")
async def test_mavsdk_flies_px4_flavour(make_emulator):
    if MISSING is not None:
        pytest.fail(f"mavsdk is not installed ({MISSING}); pip install -e '.[test]' installs it")
    base = free_base_port(4)
    emu, _ = make_emulator(n=1, flavor="px4", base=base, speedup=1.0)
    v = emu.vehicles[0]
    ap = v.ap
    port = base + v.sysid  # the vehicle's guidance port (docs/emulator.md endpoint contract)

    async with Mavsdk(Configuration.create_with_component_type(ComponentType.GROUND_STATION)) as sdk:
        await sdk.add_any_connection(f"udpin://127.0.0.1:{port}")
        drone = await sdk.first_autopilot(timeout_s=20.0)
        assert drone is not None, "MAVSDK found no autopilot on the guidance port"
        assert await drone.is_connected()
        assert await drone.get_system_id() == v.sysid
        assert await drone.autopilot_type() == Autopilot.PX4

        # Loopback only: MAVSDK's one socket is the udpin one; no TCP listener (no gRPC server).
        socks = _inet_sockets()
        assert ("udp", "127.0.0.1", port, 7) in socks, socks
        assert all(addr in ("127.0.0.1", "::1") for _, addr, _, _ in socks), socks
        assert not any(p.startswith("tcp") and state == 0x0A for p, _, _, state in socks), socks

        tel, act, off = TelemetryAsync(drone), ActionAsync(drone), OffboardAsync(drone)

        # Telemetry: health (position estimates, home, pre-arm checks) and the vehicle landed at home.
        health = await _first(tel.subscribe_health(), lambda h: h.is_global_position_ok and h.is_local_position_ok
                              and h.is_home_position_ok and h.is_armable, 15, "health all ok and armable")
        assert health.is_gyrometer_calibration_ok and health.is_accelerometer_calibration_ok
        pos = await _first(tel.subscribe_position(), lambda p: True, 5, "position")
        assert abs(pos.latitude_deg - emu.home.lat_deg) < 1e-5 and abs(pos.longitude_deg - emu.home.lon_deg) < 1e-5
        assert abs(pos.absolute_altitude_m - emu.home.alt_m) < 0.1 and abs(pos.relative_altitude_m) < 0.05
        await _first(tel.subscribe_landed_state(), lambda s: s == LandedState.ON_GROUND, 5, "landed")
        assert not await tel.armed()
        await _first(tel.subscribe_flight_mode(), lambda m: m == FlightMode.HOLD, 5, "boot mode HOLD")

        # Refused by MAVSDK itself: offboard start before any setpoint; nothing reaches the vehicle.
        with pytest.raises(OffboardError) as e:
            await off.start()
        assert e.value.result == OffboardResult.NO_SETPOINT_SET
        assert ap.custom_mode == AUTO_LOITER

        # Takeoff altitude is PX4's MIS_TAKEOFF_ALT parameter (PARAM_SET / PARAM_REQUEST_READ).
        await act.set_takeoff_altitude(TAKEOFF_ALT_M)
        assert await act.get_takeoff_altitude() == pytest.approx(TAKEOFF_ALT_M)
        assert ap.params["MIS_TAKEOFF_ALT"] == pytest.approx(TAKEOFF_ALT_M)

        await act.arm()
        await _first(tel.subscribe_armed(), bool, 5, "armed")
        await act.takeoff()
        await _first(tel.subscribe_in_air(), bool, 10, "in air")
        pos = await _first(tel.subscribe_position(), lambda p: abs(p.relative_altitude_m - TAKEOFF_ALT_M) < 0.25,
                           15, f"climbed to {TAKEOFF_ALT_M} m")
        await _first(tel.subscribe_flight_mode(), lambda m: m == FlightMode.HOLD, 10, "HOLD after takeoff")
        assert abs(emu.pos[0, 2] + TAKEOFF_ALT_M) < 0.3

        # Refused by the vehicle: disarming in the air (PX4: "Disarming denied: not landed").
        with pytest.raises(ActionError) as e:
            await act.disarm()
        assert e.value.result == ActionResult.COMMAND_DENIED
        assert ap.armed

        # Offboard velocity: one setpoint then start at once (MAVSDK then streams it at 20 Hz).
        start = await _first(tel.subscribe_position_velocity_ned(), lambda p: True, 5, "local position")
        await off.set_velocity_ned(VelocityNedYaw(VEL_N, VEL_E, 0.0, 0.0))
        await off.start()
        assert await off.is_active()
        assert ap.custom_mode == OFFBOARD
        await _first(tel.subscribe_flight_mode(), lambda m: m == FlightMode.OFFBOARD, 5, "OFFBOARD")
        await _first(tel.subscribe_velocity_ned(), lambda u: abs(u.north_m_s - VEL_N) < 0.05
                     and abs(u.east_m_s - VEL_E) < 0.05 and abs(u.down_m_s) < 0.05, 10, "flying the velocity")
        moved = await _first(tel.subscribe_position_velocity_ned(),
                             lambda p: p.position.north_m - start.position.north_m > 2.0, 10, "moved 2 m north")
        d_n, d_e = moved.position.north_m - start.position.north_m, moved.position.east_m - start.position.east_m
        assert d_e / d_n == pytest.approx(VEL_E / VEL_N, abs=0.1)  # along the commanded direction
        assert abs(moved.position.down_m + TAKEOFF_ALT_M) < 0.3

        # Offboard stop: MAVSDK selects HOLD; the vehicle brakes and stays put.
        await off.stop()
        assert not await off.is_active()
        await _first(tel.subscribe_flight_mode(), lambda m: m == FlightMode.HOLD, 5, "HOLD after offboard")
        await _first(tel.subscribe_velocity_ned(), lambda u: math.hypot(u.north_m_s, u.east_m_s) < 0.05, 10,
                     "stopped")
        held = await _first(tel.subscribe_position_velocity_ned(), lambda p: True, 5, "local position")
        await asyncio.sleep(1.0)  # a hold must still hold a second later
        now = await _first(tel.subscribe_position_velocity_ned(), lambda p: True, 5, "local position")
        assert math.dist((now.position.north_m, now.position.east_m), (held.position.north_m, held.position.east_m)) < 0.1

        # Land, touch down, auto-disarm (COM_DISARM_LAND).
        await act.land()
        await _first(tel.subscribe_flight_mode(), lambda m: m == FlightMode.LAND, 5, "LAND")
        await _first(tel.subscribe_landed_state(), lambda s: s == LandedState.ON_GROUND, 20, "touched down")
        await _first(tel.subscribe_armed(), lambda a: not a, 10, "auto-disarmed")
        assert ap.custom_mode == AUTO_LAND and emu.pos[0, 2] == 0.0

        # Refused by the vehicle: arming in AUTO.LAND (PX4 mode requirement); SYS_STATUS says so first.
        await _first(tel.subscribe_health(), lambda h: not h.is_armable, 5, "not armable in LAND")
        with pytest.raises(ActionError) as e:
            await act.arm()
        assert e.value.result == ActionResult.COMMAND_DENIED
        assert not ap.armed
