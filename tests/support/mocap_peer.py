#!/usr/bin/env python3
"""A third-party mocap client reading one of our simulated servers.

Usage:
  mocap_peer.py motioncapture-vrpn HOST PORT NAMES...
  mocap_peer.py motioncapture-optitrack HOST COMMAND_PORT NAMES...
  mocap_peer.py natnet HOST COMMAND_PORT NAMES...

Reads until every body in NAMES was seen (or 15 s pass), then prints one JSON object to
stdout: {"bodies": {name: {"position": [x, y, z], "rotation": [x, y, z, w]}}}.
Exit code 3 when the package is missing (the Rust test decides whether that is a skip).
"""

import json
import sys
import threading
import time

DEADLINE = 15.0


def emit(bodies):
    print(json.dumps({"bodies": bodies}), flush=True)


def run_motioncapture(kind, host, port, names):
    try:
        import motioncapture
    except ImportError as e:
        print(f"missing package motioncapture: {e}", file=sys.stderr)
        sys.exit(3)
    if kind == "vrpn":
        # libmotioncapture hands the hostname to vrpn_get_connection_by_name: "host:port"
        # is a UDP call-back connection; one rigid body per sender the server describes.
        mc = motioncapture.connect("vrpn", {"hostname": f"{host}:{port}"})
    else:
        mc = motioncapture.connect(
            "optitrack", {"hostname": host, "port_command": str(port)}
        )
    seen = {}
    start = time.time()
    while time.time() - start < DEADLINE:
        mc.waitForNextFrame()
        for name, obj in mc.rigidBodies.items():
            p = [float(v) for v in obj.position]
            q = obj.rotation
            seen[name] = {
                "position": p,
                "rotation": [float(q.x), float(q.y), float(q.z), float(q.w)],
            }
        if all(n in seen for n in names):
            break
    emit(seen)


def run_natnet(host, port, names):
    try:
        import natnet
    except ImportError as e:
        print(f"missing package natnet: {e}", file=sys.stderr)
        sys.exit(3)
    seen = {}
    ids = {}
    lock = threading.Lock()
    done = threading.Event()

    def on_desc(descs):
        with lock:
            for rb in descs.rigid_bodies:
                ids[rb.id_num] = rb.name

    def on_frame(frame):
        with lock:
            for rb in frame.rigid_bodies or ():
                if rb.id_num in ids and rb.tracking_valid:
                    seen[ids[rb.id_num]] = {
                        "position": list(rb.pos),
                        "rotation": list(rb.rot),
                    }
            if all(n in seen for n in names):
                done.set()

    client = natnet.NatNetClient(
        server_ip_address=host,
        local_ip_address="127.0.0.1",
        command_port=port,
        use_multicast=False,
    )
    client.on_data_description_received_event.handlers.append(on_desc)
    client.on_data_frame_received_event.handlers.append(on_frame)
    with client:
        client.request_modeldef()
        client.run_async()
        done.wait(DEADLINE)
        client.stop_async()
    with lock:
        emit(dict(seen))


def main():
    if len(sys.argv) < 4:
        print(__doc__, file=sys.stderr)
        sys.exit(2)
    mode, host, port, names = sys.argv[1], sys.argv[2], int(sys.argv[3]), sys.argv[4:]
    if mode == "motioncapture-vrpn":
        run_motioncapture("vrpn", host, port, names)
    elif mode == "motioncapture-optitrack":
        run_motioncapture("optitrack", host, port, names)
    elif mode == "natnet":
        run_natnet(host, port, names)
    else:
        print(f"unknown mode {mode}", file=sys.stderr)
        sys.exit(2)


if __name__ == "__main__":
    main()
