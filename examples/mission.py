#!/usr/bin/env python3
"""Fly one mission over the REST API with the Python client, and download its recording.

    pip install ./clients/python
    python3 examples/mission.py --url http://127.0.0.1:8080 --max-duration 30
"""
import argparse

from dacoop_client import ApiError, Client


def main():
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--url", default="http://127.0.0.1:8080")
    p.add_argument("--token", help="the server's token, when it is bound beyond loopback")
    p.add_argument("--max-duration", type=float, default=60.0)
    p.add_argument("--policy", help="default, apf, or a model in the server's policies directory")
    p.add_argument("--out", default=".", help="directory for the recording")
    a = p.parse_args()
    with Client(a.url, token=a.token) as gw:
        try:
            m = gw.create_mission(max_duration_s=a.max_duration, policy=a.policy).start()
            print(f"mission {m.id} started")
            m.wait(timeout=a.max_duration + 120)
        except ApiError as e:
            raise SystemExit(f"{e.status} {e.code}: {e.message}")
        s = m.summary or {}
        print(f"{m.phase}: outcome {m.outcome}, capture time {s.get('capture_time_s')}, "
              f"{s.get('pursuit_steps')} steps")
        print(f"recording {m.download_recording(a.out)}")


if __name__ == "__main__":
    main()
