#!/usr/bin/env python3
"""MAVSDK (PyPI mavsdk-grpc, with its bundled mavsdk_server) flies a simulated vehicle.

Usage: mavsdk_flight.py VEHICLE_PORT px4|ardupilot TAKEOFF_ALT SPEED

It connects with udpout://127.0.0.1:VEHICLE_PORT and prints one JSON object per line:
{"event": "step", "step": ..., ...} as each step of the flight completes, telemetry
events ("mode", "landed", "armed" when they change), and finally {"event": "done"} or
{"event": "error", "step": ..., "error": ...}. Every wait polls telemetry against a
deadline; nothing sleeps for synchronisation.

px4: connect, read the vehicle's version (AUTOPILOT_VERSION), parameters, set the
takeoff altitude, arm, take off to it, offboard velocity north at SPEED, offboard stop,
land, disarmed. ardupilot: connect, arm, take off, land, disarmed.
"""

import asyncio
import json
import logging
import math
import socket
import sys
import time

import mavsdk_grpc as mavsdk
from mavsdk_grpc.offboard import VelocityNedYaw

T0 = time.monotonic()


def emit(event, **kw):
    kw["event"] = event
    kw["t"] = round(time.monotonic() - T0, 3)
    print(json.dumps(kw), flush=True)


def free_port():
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class Watch:
    """The latest value of each telemetry stream, updated by background tasks."""

    def __init__(self):
        self.mode = None
        self.landed = None
        self.armed = None
        self.in_air = None
        self.pv = None
        self.battery = None
        self.home = None

    async def follow(self, stream, field, name=None):
        async for v in stream:
            old = getattr(self, field)
            setattr(self, field, v)
            if name and str(v) != str(old):
                emit(name, value=str(v))


async def until(what, cond, timeout):
    end = time.monotonic() + timeout
    while not cond():
        if time.monotonic() > end:
            raise TimeoutError(f"{what}: not within {timeout} s")
        await asyncio.sleep(0.02)


async def first(stream, timeout):
    async def get():
        async for v in stream:
            return v

    return await asyncio.wait_for(get(), timeout)


def ned(pv):
    p, v = pv.position, pv.velocity
    return {
        "n": p.north_m,
        "e": p.east_m,
        "d": p.down_m,
        "vn": v.north_m_s,
        "ve": v.east_m_s,
        "vd": v.down_m_s,
    }


def die_with_parent():
    """In the child: SIGTERM when this script dies, however it dies (Linux)."""
    try:
        import ctypes
        import signal

        ctypes.CDLL("libc.so.6", use_errno=True).prctl(1, signal.SIGTERM)  # PR_SET_PDEATHSIG
    except Exception:  # noqa: BLE001 - not Linux: the finally below still stops it
        pass


def start_server(port, grpc_port, log):
    """mavsdk_server from the mavsdk-grpc package, on our own terms: its output to `log`
    (not our JSON stdout), and stopped with this script even when the test kills it."""
    import os
    import subprocess

    exe = os.path.join(os.path.dirname(mavsdk.bin.__file__), "mavsdk_server")
    return subprocess.Popen(
        [exe, "-p", str(grpc_port), f"udpout://127.0.0.1:{port}"],
        stdout=log,
        stderr=subprocess.STDOUT,
        preexec_fn=die_with_parent,
    )


def tail(log):
    log.flush()
    log.seek(0)
    return log.read().decode("utf-8", "replace")[-3000:]


async def fly(port, flavour, alt, speed):
    import tempfile

    step = "connect"
    grpc_port = free_port()
    log = tempfile.TemporaryFile()
    server = start_server(port, grpc_port, log)
    drone = mavsdk.System(mavsdk_server_address="127.0.0.1", port=grpc_port)
    try:
        # mavsdk_server opens its gRPC port only once it has heard the vehicle.
        await asyncio.wait_for(drone.connect(), 30)
        w = Watch()

        async def connected():
            async for s in drone.core.connection_state():
                if s.is_connected:
                    return

        await asyncio.wait_for(connected(), 20)
        emit("step", step=step)
        t = drone.telemetry
        tasks = [
            asyncio.ensure_future(w.follow(t.flight_mode(), "mode", "mode")),
            asyncio.ensure_future(w.follow(t.landed_state(), "landed", "landed")),
            asyncio.ensure_future(w.follow(t.armed(), "armed", "armed")),
            asyncio.ensure_future(w.follow(t.in_air(), "in_air", "in_air")),
            asyncio.ensure_future(w.follow(t.position_velocity_ned(), "pv")),
            asyncio.ensure_future(w.follow(t.battery(), "battery")),
        ]
        step = "telemetry"
        await until("position and mode", lambda: w.pv and w.mode and w.landed, 10)
        await until("battery", lambda: w.battery is not None, 10)
        emit(
            "step",
            step=step,
            mode=str(w.mode),
            landed=str(w.landed),
            battery_v=w.battery.voltage_v,
            **ned(w.pv),
        )

        if flavour == "px4":
            step = "version"
            # MAVSDK answers INFORMATION_NOT_RECEIVED_YET until AUTOPILOT_VERSION came.
            end = time.monotonic() + 10
            while True:
                try:
                    v = await asyncio.wait_for(drone.info.get_version(), 5)
                    break
                except mavsdk.info.InfoError:
                    if time.monotonic() > end:
                        raise
                    await asyncio.sleep(0.05)
            emit(
                "step",
                step=step,
                flight_sw=[v.flight_sw_major, v.flight_sw_minor, v.flight_sw_patch],
            )
            step = "home"
            h = await first(t.home(), 10)
            emit(
                "step",
                step=step,
                lat=h.latitude_deg,
                lon=h.longitude_deg,
                rel_alt=h.relative_altitude_m,
            )
            step = "rates"
            await asyncio.wait_for(t.set_rate_position_velocity_ned(30.0), 10)
            await asyncio.wait_for(t.set_rate_landed_state(5.0), 10)
            emit("step", step=step)
            step = "params"
            loss = await asyncio.wait_for(drone.param.get_param_float("COM_OF_LOSS_T"), 10)
            act = await asyncio.wait_for(drone.param.get_param_int("COM_OBL_RC_ACT"), 10)
            await asyncio.wait_for(drone.param.set_param_float("COM_OF_LOSS_T", 1.0), 10)
            loss2 = await asyncio.wait_for(drone.param.get_param_float("COM_OF_LOSS_T"), 10)
            await asyncio.wait_for(drone.param.set_param_float("COM_OF_LOSS_T", loss), 10)
            emit(
                "step",
                step=step,
                com_of_loss_t=loss,
                com_obl_rc_act=act,
                com_of_loss_t_after_set=loss2,
            )
            step = "all_params"
            allp = await asyncio.wait_for(drone.param.get_all_params(), 20)
            names = [p.name for p in allp.int_params] + [p.name for p in allp.float_params]
            emit("step", step=step, names=sorted(names))
            step = "set_takeoff_altitude"
            await asyncio.wait_for(drone.action.set_takeoff_altitude(alt), 10)
            got = await asyncio.wait_for(drone.action.get_takeoff_altitude(), 10)
            mis = await asyncio.wait_for(drone.param.get_param_float("MIS_TAKEOFF_ALT"), 10)
            emit("step", step=step, takeoff_altitude=got, mis_takeoff_alt=mis)

        if flavour == "ardupilot":
            # MAVSDK keeps ArduPilot's takeoff altitude itself or in a parameter,
            # depending on its version: record what it did.
            step = "set_takeoff_altitude"
            try:
                await asyncio.wait_for(drone.action.set_takeoff_altitude(alt), 10)
                emit("step", step=step, ok=True)
            except Exception as e:  # noqa: BLE001 - reported to the Rust test
                emit("step", step=step, ok=False, error=f"{type(e).__name__}: {e}")

        step = "arm"
        await asyncio.wait_for(drone.action.arm(), 10)
        await until("armed", lambda: w.armed, 5)
        emit("step", step=step)

        step = "takeoff"
        await asyncio.wait_for(drone.action.takeoff(), 10)
        await until("in air", lambda: w.in_air, 10)
        target = alt if flavour == "px4" else None
        if target is None:
            target = await asyncio.wait_for(drone.action.get_takeoff_altitude(), 10)
        # Climbed to the takeoff altitude and settled there (no longer climbing).
        await until(
            "takeoff altitude",
            lambda: -w.pv.position.down_m > target - 0.1 and abs(w.pv.velocity.down_m_s) < 0.05,
            30,
        )
        emit("step", step=step, mode=str(w.mode), target=target, **ned(w.pv))

        if flavour == "px4":
            step = "offboard_start"
            await asyncio.wait_for(
                drone.offboard.set_velocity_ned(VelocityNedYaw(0.0, 0.0, 0.0, 0.0)), 5
            )
            await asyncio.wait_for(drone.offboard.start(), 10)
            await until("OFFBOARD mode", lambda: str(w.mode) == "OFFBOARD", 5)
            emit("step", step=step, mode=str(w.mode))

            step = "offboard_velocity"
            await asyncio.wait_for(
                drone.offboard.set_velocity_ned(VelocityNedYaw(speed, 0.0, 0.0, 0.0)), 5
            )
            n0 = w.pv.position.north_m
            # Past the acceleration, sample the velocity the vehicle reports while it
            # covers the next metre.
            await until("moving north", lambda: w.pv.position.north_m - n0 > 0.3, 15)
            samples = []
            last = None
            end = time.monotonic() + 15
            while w.pv.position.north_m - n0 < 1.3:
                if time.monotonic() > end:
                    raise TimeoutError("did not cover 1.3 m north")
                if w.pv is not last:
                    last = w.pv
                    samples.append(ned(last))
                await asyncio.sleep(0.02)
            if not samples:
                raise RuntimeError("no velocity samples")
            mean_vn = sum(s["vn"] for s in samples) / len(samples)
            mean_ve = sum(s["ve"] for s in samples) / len(samples)
            mean_vd = sum(s["vd"] for s in samples) / len(samples)
            emit(
                "step",
                step=step,
                mode=str(w.mode),
                samples=len(samples),
                mean_vn=mean_vn,
                mean_ve=mean_ve,
                mean_vd=mean_vd,
                moved_n=w.pv.position.north_m - n0,
                **ned(w.pv),
            )

            step = "offboard_stop"
            await asyncio.wait_for(drone.offboard.stop(), 10)
            await until("left OFFBOARD", lambda: str(w.mode) != "OFFBOARD", 5)
            await until(
                "stopped",
                lambda: math.hypot(w.pv.velocity.north_m_s, w.pv.velocity.east_m_s) < 0.05,
                10,
            )
            emit("step", step=step, mode=str(w.mode), **ned(w.pv))

        step = "land"
        await asyncio.wait_for(drone.action.land(), 10)
        await until("landing", lambda: str(w.mode) == "LAND", 5)
        await until("landed", lambda: str(w.landed) == "ON_GROUND" and not w.in_air, 30)
        emit("step", step=step, **ned(w.pv))

        step = "disarmed"
        await until("disarmed", lambda: w.armed is False, 10)
        emit("step", step=step, mode=str(w.mode), **ned(w.pv))
        for task in tasks:
            task.cancel()
        emit("done")
    except Exception as e:  # noqa: BLE001 - reported to the Rust test
        emit("error", step=step, error=f"{type(e).__name__}: {e}", mavsdk_server=tail(log))
        raise
    finally:
        server.kill()
        server.wait()


def main():
    logging.basicConfig(level=logging.WARNING, stream=sys.stderr)
    port = int(sys.argv[1])
    flavour = sys.argv[2]
    alt = float(sys.argv[3])
    speed = float(sys.argv[4])
    try:
        asyncio.run(fly(port, flavour, alt, speed))
    except Exception:  # noqa: BLE001 - already reported as an event
        sys.exit(1)


if __name__ == "__main__":
    main()
