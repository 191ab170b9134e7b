"""The client against the server's OpenAPI document: every route, body and model the
client uses matches it, name for name; a renamed field on either side is caught."""

import copy

import httpx

from dacoop_client import drift
from dacoop_client.models import Drone, api_fields


def openapi(server):
    return httpx.get(server.url + "/api/v1/openapi.json", timeout=10).json()


def test_the_client_matches_the_servers_openapi_document(server):
    assert drift.check(openapi(server)) == []


def test_a_field_renamed_on_the_server_is_caught(server):
    doc = copy.deepcopy(openapi(server))
    props = doc["components"]["schemas"]["DroneView"]["properties"]
    props["link_q"] = props.pop("link_quality")
    problems = drift.check(doc)
    assert any("'link_quality' is not in the server's DroneView" in p for p in problems), problems
    assert any("DroneView has 'link_q'" in p for p in problems), problems


def test_a_field_renamed_in_the_client_is_caught(server, monkeypatch):
    import dataclasses

    renamed = dataclasses.make_dataclass(
        "Drone", [(("packets_lost" if f == "packets_dropped" else f), object) for f in api_fields(Drone)])
    renamed.SCHEMA = "DroneView"
    models = tuple(renamed if m is Drone else m for m in drift.MODELS)
    monkeypatch.setattr(drift, "MODELS", models)
    problems = drift.check(openapi(server))
    assert any("'packets_lost' is not in the server's DroneView" in p for p in problems), problems


def test_a_moved_route_is_caught(server):
    doc = copy.deepcopy(openapi(server))
    doc["paths"]["/api/v1/missions/{id}/begin"] = doc["paths"].pop("/api/v1/missions/{id}/start")
    problems = drift.check(doc)
    assert any("no path /api/v1/missions/{id}/start" in p for p in problems), problems
