#!/usr/bin/env python3
"""A minimal PX4-like vehicle written with pymavlink (common dialect, MAVLink 2).

Listens on udpin:127.0.0.1:0 and prints one JSON object per line on stdout: first
{"event": "listening", "port": N}, then what it sees (setpoints, commands, heartbeats)
and does (armed, offboard, landed). It heartbeats at 1 Hz as MAV_AUTOPILOT_PX4, acks
every COMMAND_LONG, accepts arming on the ground, OFFBOARD only after recent setpoints,
climbs/descends with the setpoints' vz and lands on MAV_CMD_NAV_LAND. Exits after landing
or after --timeout seconds.

Usage: mavlink_vehicle.py [TIMEOUT_S] [PILOT_AFTER_S]. With PILOT_AFTER_S, the safety
pilot takes it that long after it climbed through 0.3 m in OFFBOARD: an RC mode switch to
POSCTL (heartbeat at once, event "pilot_takeover"); it holds its altitude and exits 4 s
later ("done").
"""
import json
import os
import sys
import time

os.environ["MAVLINK20"] = "1"
os.environ["MAVLINK_DIALECT"] = "common"
from pymavlink import mavutil  # noqa: E402

mav = mavutil.mavlink  # the common dialect module

PX4_OFFBOARD = 6 << 16
PX4_LOITER = (4 << 16) | (3 << 24)
PX4_LAND = (4 << 16) | (6 << 24)
PX4_POSCTL = 3 << 16


def emit(**kw):
    kw["t"] = time.monotonic()
    sys.stdout.write(json.dumps(kw) + "\n")
    sys.stdout.flush()


def main():
    timeout = float(sys.argv[1]) if len(sys.argv) > 1 else 60.0
    pilot_after = float(sys.argv[2]) if len(sys.argv) > 2 else None
    offboard_at = None
    pilot_at = None
    conn = mavutil.mavlink_connection(
        "udpin:127.0.0.1:0", source_system=1, source_component=1, dialect="common"
    )
    emit(event="listening", port=conn.port.getsockname()[1])
    armed = False
    mode = PX4_LOITER
    z = 0.0  # altitude, up
    vz_up = 0.0
    last_sp = None
    landed_at = None
    saw_gcs = False
    start = time.monotonic()
    next_hb = 0.0
    next_pos = 0.0
    last_step = time.monotonic()
    while time.monotonic() - start < timeout:
        now = time.monotonic()
        dt, last_step = now - last_step, now
        if armed and mode == PX4_OFFBOARD and last_sp is not None and now - last_sp < 0.5:
            z = max(0.0, z + vz_up * dt)
        elif armed and mode == PX4_LAND:
            z = max(0.0, z - 0.5 * dt)
            if z == 0.0:
                armed = False
                landed_at = now
                emit(event="landed")
        if offboard_at is None and mode == PX4_OFFBOARD and armed and z > 0.3:
            offboard_at = now
        if pilot_after is not None and pilot_at is None and offboard_at is not None \
                and now - offboard_at >= pilot_after:
            mode = PX4_POSCTL
            pilot_at = now
            next_hb = now  # the mode switch is told at once
            emit(event="pilot_takeover")
        if pilot_at is not None and now - pilot_at > 4.0:
            emit(event="done")
            return
        if now >= next_hb:
            next_hb = now + 1.0
            base = mav.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
            if armed:
                base |= mav.MAV_MODE_FLAG_SAFETY_ARMED
            conn.mav.heartbeat_send(
                mav.MAV_TYPE_QUADROTOR, mav.MAV_AUTOPILOT_PX4, base, mode,
                mav.MAV_STATE_ACTIVE if armed else mav.MAV_STATE_STANDBY,
            )
            conn.mav.sys_status_send(0, 0, 0, 0, 15800, -1, -1, 0, 0, 0, 0, 0, 0)
        if now >= next_pos and getattr(conn, "clients", None):
            next_pos = now + 0.1
            conn.mav.local_position_ned_send(int((now - start) * 1000), 0.0, 0.0, -z, 0.0, 0.0, 0.0)
            state = mav.MAV_LANDED_STATE_IN_AIR if z > 0.1 else mav.MAV_LANDED_STATE_ON_GROUND
            conn.mav.extended_sys_state_send(mav.MAV_VTOL_STATE_MC, state)
        if landed_at is not None and now - landed_at > 1.5:
            emit(event="done")
            return
        msg = conn.recv_match(blocking=True, timeout=0.02)
        if msg is None:
            continue
        kind = msg.get_type()
        if kind == "BAD_DATA":
            emit(event="bad_data")
        elif kind == "HEARTBEAT":
            if not saw_gcs and msg.type == mav.MAV_TYPE_GCS:
                saw_gcs = True
                emit(event="gcs_heartbeat", sysid=msg.get_srcSystem())
        elif kind == "SET_POSITION_TARGET_LOCAL_NED":
            last_sp = now
            vz_up = -msg.vz
            emit(event="setpoint", type_mask=msg.type_mask, frame=msg.coordinate_frame,
                 vx=msg.vx, vy=msg.vy, vz=msg.vz, yaw=msg.yaw,
                 target=[msg.target_system, msg.target_component])
        elif kind == "VISION_POSITION_ESTIMATE":
            emit(event="vision", x=msg.x, y=msg.y, z=msg.z)
        elif kind == "COMMAND_LONG":
            p = [msg.param1, msg.param2, msg.param3, msg.param4, msg.param5, msg.param6, msg.param7]
            emit(event="command", command=msg.command, params=p)
            result = mav.MAV_RESULT_UNSUPPORTED
            if msg.command == mav.MAV_CMD_COMPONENT_ARM_DISARM:
                if p[0] == 1.0 and z < 0.1:
                    armed = True
                    result = mav.MAV_RESULT_ACCEPTED
                    emit(event="armed")
                elif p[0] == 0.0:
                    armed = False
                    result = mav.MAV_RESULT_ACCEPTED
                else:
                    result = mav.MAV_RESULT_DENIED
            elif msg.command == mav.MAV_CMD_DO_SET_MODE:
                if int(p[1]) == 6:
                    if last_sp is not None and now - last_sp < 0.5:
                        mode = PX4_OFFBOARD
                        result = mav.MAV_RESULT_ACCEPTED
                        emit(event="offboard")
                    else:
                        result = mav.MAV_RESULT_TEMPORARILY_REJECTED
                else:
                    result = mav.MAV_RESULT_ACCEPTED
            elif msg.command == mav.MAV_CMD_NAV_LAND:
                mode = PX4_LAND
                result = mav.MAV_RESULT_ACCEPTED
            conn.mav.command_ack_send(msg.command, result)
    emit(event="timeout")


if __name__ == "__main__":
    main()
