#!/usr/bin/env python3
"""Fly one mission over the REST API: create it, start it, poll until it has ended, and
download its recording. Standard library only.

    python3 examples/mission.py --url http://127.0.0.1:8080 --max-duration 30
"""
import argparse
import json
import time
import urllib.error
import urllib.request


def call(api, method, path, body=None, token=None):
    # The server refuses POST and DELETE that do not say JSON, even without a body.
    headers = {"Content-Type": "application/json"}
    if token:
        headers["Authorization"] = f"Bearer {token}"
    data = None if body is None else json.dumps(body).encode()
    req = urllib.request.Request(api + path, data=data, method=method, headers=headers)
    try:
        with urllib.request.urlopen(req, timeout=30) as r:
            return r.read()
    except urllib.error.HTTPError as e:  # the API answers errors as JSON
        err = json.loads(e.read())["error"]
        raise SystemExit(f"{method} {path}: {e.code} {err['code']}: {err['message']}")


def main():
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--url", default="http://127.0.0.1:8080")
    p.add_argument("--token", help="the server's token, when it is bound beyond loopback")
    p.add_argument("--max-duration", type=float, default=60.0)
    p.add_argument("--policy",
                   help="default, apf, or the file name of a model in the server's policies directory")
    p.add_argument("--out", default=".", help="directory for the recording")
    a = p.parse_args()
    api = a.url.rstrip("/") + "/api/v1"

    params = {"max_duration_s": a.max_duration}
    if a.policy:
        params["policy"] = a.policy
    m = json.loads(call(api, "POST", "/missions", params, a.token))
    call(api, "POST", f"/missions/{m['id']}/start", token=a.token)
    print(f"mission {m['id']} started")
    while m["phase"] not in ("landed", "emergency_stopped") and not m.get("error"):
        time.sleep(0.5)
        m = json.loads(call(api, "GET", f"/missions/{m['id']}"))
    s = m["summary"] or {}
    print(f"outcome {m['outcome']}, capture time {s.get('capture_time_s')}, "
          f"{s.get('pursuit_steps')} steps")
    path = f"{a.out}/{m['recording']}.jsonl"
    with open(path, "wb") as f:
        f.write(call(api, "GET", f"/recordings/{m['recording']}"))
    print(f"recording {path}")


if __name__ == "__main__":
    main()
