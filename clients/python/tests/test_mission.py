"""A mission flown to its outcome through the client, on the real gateway and its
simulated fleet; and what the fleet reports meanwhile."""

import json

import pytest

from dacoop_client import ApiError, Client, WaitTimeout


def test_a_mission_flies_to_its_outcome_and_leaves_its_recording(server, tmp_path):
    with Client(server.url) as gw:
        assert gw.health().status == "ok"
        m = gw.create_mission(max_duration_s=25, seed=4)
        assert m.phase == "created" and not m.ended
        assert m.params.max_duration_s == 25 and m.params.seed == 4
        m.start()
        assert m.phase != "created"
        m.wait(timeout=150)
        assert m.ended and m.phase == "landed", m
        # Outcome and summary come with the terminal phase, never after it.
        assert m.outcome in ("captured", "timeout", "collision"), m
        assert m.summary["outcome"] == m.outcome
        assert m.summary["pursuit_steps"] > 0
        phases = [p for p, _ in m.history]
        assert phases[0] == "connecting" and "pursuing" in phases and phases[-1] == "landed"
        # The same mission, read fresh, is the same.
        again = gw.mission(m.id)
        assert (again.phase, again.outcome) == (m.phase, m.outcome)
        assert m.id in [x.id for x in gw.missions()]
        path = m.download_recording(tmp_path)
        assert path.name == f"{m.recording}.jsonl" and not list(tmp_path.glob("*.part"))
        lines = [json.loads(x) for x in path.read_text().splitlines()]
        assert lines[0]["kind"] == "header" and lines[-1]["kind"] == "summary", lines[-1]
        assert lines[-1]["summary"]["outcome"] == m.outcome
        assert any(r.id == m.recording for r in gw.recordings())
        # Nothing left in the air.
        fleet = gw.fleet()
        assert {d.name for d in fleet.drones} == {"p1", "p2", "p3", "evader"}
        assert not any(d.airborne for d in fleet.drones), fleet
        assert fleet["p3"].role == "pursuer"


def test_a_wait_that_times_out_leaves_the_mission_flying(server):
    with Client(server.url) as gw:
        m = gw.create_mission(max_duration_s=20).start()
        with pytest.raises(WaitTimeout) as e:
            m.wait(timeout=0.5)
        assert e.value.last.id == m.id
        # Not aborted on the user's behalf: it is still going.
        assert not m.refresh().ended and m.outcome is None
        m.abort().wait(timeout=90)
        assert m.outcome == "aborted" and m.phase == "landed", m


def test_an_unknown_mission_parameter_is_refused_before_anything_is_sent(server):
    with Client(server.url) as gw:
        before = len(gw.missions())
        with pytest.raises(TypeError, match="max_duration"):
            gw.create_mission(max_duraton_s=10)
        assert len(gw.missions()) == before


def test_a_refusal_carries_the_apis_status_code_and_message(server):
    with Client(server.url) as gw:
        with pytest.raises(ApiError) as e:
            gw.mission("mission-that-never-was")
        assert (e.value.status, e.value.code) == (404, "not_found")
        assert "mission-that-never-was" in e.value.message
        with pytest.raises(ApiError) as e:
            gw.create_mission(max_duration_s=-3)
        assert (e.value.status, e.value.code) == (400, "bad_request")
        assert "max_duration_s" in e.value.message
        m = gw.create_mission(max_duration_s=10)
        with pytest.raises(ApiError) as e:
            m.abort()
        assert e.value.status == 409 and e.value.code == "conflict", e.value


def test_the_emergency_stop_latches_until_released(own_server):
    with Client(own_server.url) as gw:
        stopped = gw.emergency_stop()
        assert set(stopped) == {"p1", "p2", "p3", "evader"}
        assert gw.fleet().emergency_stop_latched
        with pytest.raises(ApiError) as e:
            gw.takeoff()
        assert (e.value.status, e.value.code) == (409, "emergency_stop_latched")
        m = gw.create_mission(max_duration_s=10)
        with pytest.raises(ApiError) as e:
            m.start()
        assert e.value.code == "emergency_stop_latched"
        assert gw.release_emergency_stop() is False
        assert not gw.fleet().emergency_stop_latched


def test_the_preflight_table_passes_for_a_ready_fleet(server):
    import time

    with Client(server.url) as gw:
        deadline = time.monotonic() + 30
        while not (p := gw.preflight()).ok:
            assert time.monotonic() < deadline, p
            time.sleep(0.1)
        assert {d.name for d in p.drones} == {"p1", "p2", "p3", "evader"}
        assert all(c.ok for d in p.drones for c in d.checks)
        assert "tracked" in {c.check for c in p.drones[0].checks}
