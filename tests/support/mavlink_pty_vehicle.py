#!/usr/bin/env python3
"""A pymavlink vehicle on a pseudo-terminal, to test the serial transport without hardware.

Opens a pty, prints {"event": "pty", "path": SLAVE} as a JSON line, then writes a PX4
heartbeat (plus a little line noise) to the master every 0.2 s and prints one JSON line
per MAVLink message it reads back (type and, for COMMAND_LONG, the command). Exits after
the timeout (argv[1], default 20 s).
"""
import json
import os
import select
import sys
import time
import tty

os.environ["MAVLINK20"] = "1"
os.environ["MAVLINK_DIALECT"] = "common"
from pymavlink.dialects.v20 import common as mav  # noqa: E402


def emit(**kw):
    sys.stdout.write(json.dumps(kw) + "\n")
    sys.stdout.flush()


def main():
    timeout = float(sys.argv[1]) if len(sys.argv) > 1 else 20.0
    master, slave = os.openpty()
    tty.setraw(master)
    tty.setraw(slave)
    emit(event="pty", path=os.ttyname(slave))
    link = mav.MAVLink(None, srcSystem=1, srcComponent=1)
    start = time.monotonic()
    next_hb = 0.0
    while time.monotonic() - start < timeout:
        now = time.monotonic()
        if now >= next_hb:
            next_hb = now + 0.2
            hb = link.heartbeat_encode(
                mav.MAV_TYPE_QUADROTOR, mav.MAV_AUTOPILOT_PX4,
                mav.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, 3 << 16, mav.MAV_STATE_STANDBY,
            ).pack(link)
            # Line noise before every other frame: the reader must count it and resync.
            noise = b"\x00\xfd\x13garbage" if int(now * 5) % 2 == 0 else b""
            try:
                os.write(master, noise + hb)
            except OSError:
                pass
        r, _, _ = select.select([master], [], [], 0.02)
        if not r:
            continue
        try:
            data = os.read(master, 1024)
        except OSError:
            continue
        for m in link.parse_buffer(data) or []:
            kw = {"event": "msg", "type": m.get_type()}
            if m.get_type() == "COMMAND_LONG":
                kw["command"] = m.command
                kw["params"] = [m.param1, m.param2]
            emit(**kw)


if __name__ == "__main__":
    main()
