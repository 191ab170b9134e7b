"""A server with a token refuses a client without it, and serves one with it."""

import pytest

from dacoop_client import ApiError, Client


def test_a_token_server_refuses_commands_and_the_stream_without_its_token(token_server):
    with Client(token_server.url) as anon:
        # Reads of state need no token.
        assert anon.health().status == "ok"
        for command in (anon.takeoff, anon.land, lambda: anon.create_mission(max_duration_s=5),
                        lambda: next(iter(anon.live(hz=1)))):
            with pytest.raises(ApiError) as e:
                command()
            assert (e.value.status, e.value.code) == (401, "unauthorized")
    with Client(token_server.url, token="wrong") as wrong:
        with pytest.raises(ApiError) as e:
            wrong.create_mission(max_duration_s=5)
        assert e.value.status == 401
    with Client(token_server.url, token="s3cret-token") as gw:
        m = gw.create_mission(max_duration_s=5)
        assert m.phase == "created"
        frame = next(iter(gw.live(hz=2)))
        assert len(frame.drones) == 4
