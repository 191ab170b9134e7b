"""The live stream through the client: frames at the rate asked for, reconnecting when the
stream drops."""

import time

import httpx

import pytest

from dacoop_client import ApiError, Client
from dacoop_client._api import Sse


def test_live_frames_carry_the_fleet_at_the_rate_asked_for(server):
    with Client(server.url) as gw:
        frames = []
        t0 = time.monotonic()
        for f in gw.live(hz=5):
            frames.append(f)
            if len(frames) == 6:
                break
        took = time.monotonic() - t0
        assert {d.name for d in frames[-1].drones} == {"p1", "p2", "p3", "evader"}
        assert all(b.t_s > a.t_s for a, b in zip(frames, frames[1:]))
        # Five frames apart at 5 Hz is a second of the server's clock (20 Hz would be 0.25).
        span = frames[-1].t_s - frames[0].t_s
        assert 0.8 < span < 1.6, span
        assert took >= 0.8


def test_an_out_of_range_rate_is_the_apis_error_not_a_reconnect_loop(server):
    with Client(server.url) as gw:
        with pytest.raises(ApiError) as e:
            next(iter(gw.live(hz=500)))
        assert (e.value.status, e.value.code) == (400, "bad_request")


def test_the_sse_parser_joins_data_lines_and_takes_the_streams_retry():
    p = Sse()
    got = [p.line(x) for x in [": keep-alive", "retry: 2500", "event: frame", "data: {\"a\":",
                               "data: 1}", ""]]
    assert got[:-1] == [None] * 5
    assert got[-1] == ("frame", "{\"a\":\n1}")
    assert p.retry_s == 2.5
    # A blank line with no data dispatches nothing; the event name does not leak on.
    assert p.line("event: other") is None and p.line("") is None
    assert p.line("data: x") is None and p.line("") == ("message", "x")


def test_the_first_frame_names_the_streams_reconnection_delay(server):
    lines = []
    with httpx.stream("GET", server.url + "/api/v1/live?hz=5", timeout=10) as r:
        for line in r.iter_lines():
            lines.append(line)
            if line.startswith("data:"):
                break
    assert "retry: 1000" in lines, lines
    p = Sse()
    for line in lines:
        p.line(line)
    assert p.retry_s == 1.0
