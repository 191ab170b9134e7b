"""The routes the client calls and what both clients (sync and async) share: building a
request, reading its answer, raising the API's errors."""

from __future__ import annotations

import json
from dataclasses import dataclass
from typing import Any, Dict, Mapping, Optional, Tuple
from urllib.parse import quote

import httpx

# name -> (method, path template, the server's operationId). The drift check holds each
# to the OpenAPI document: a route that moves or goes on the server fails CI.
ROUTES: Dict[str, Tuple[str, str, str]] = {
    "health": ("GET", "/api/v1/health", "health"),
    "policy": ("GET", "/api/v1/policy", "policy"),
    "fleet": ("GET", "/api/v1/fleet", "fleet"),
    "drone": ("GET", "/api/v1/fleet/{name}", "drone"),
    "preflight": ("GET", "/api/v1/preflight", "preflight"),
    "takeoff_all": ("POST", "/api/v1/fleet/takeoff", "takeoff_all"),
    "drone_takeoff": ("POST", "/api/v1/fleet/{name}/takeoff", "drone_takeoff"),
    "land_all": ("POST", "/api/v1/fleet/land", "land_all"),
    "drone_land": ("POST", "/api/v1/fleet/{name}/land", "drone_land"),
    "emergency_stop": ("POST", "/api/v1/emergency-stop", "emergency_stop"),
    "release_emergency_stop": ("DELETE", "/api/v1/emergency-stop", "release_emergency_stop"),
    "release_landing_hold": ("DELETE", "/api/v1/landing-timeout", "release_landing_hold"),
    "missions": ("GET", "/api/v1/missions", "missions"),
    "create_mission": ("POST", "/api/v1/missions", "create_mission"),
    "mission": ("GET", "/api/v1/missions/{id}", "mission"),
    "start_mission": ("POST", "/api/v1/missions/{id}/start", "start_mission"),
    "abort_mission": ("POST", "/api/v1/missions/{id}/abort", "abort_mission"),
    "campaigns": ("GET", "/api/v1/campaigns", "campaigns"),
    "create_campaign": ("POST", "/api/v1/campaigns", "create_campaign"),
    "campaign": ("GET", "/api/v1/campaigns/{id}", "campaign"),
    "abort_campaign": ("POST", "/api/v1/campaigns/{id}/abort", "abort_campaign"),
    "recordings": ("GET", "/api/v1/recordings", "recordings"),
    "recording": ("GET", "/api/v1/recordings/{id}", "recording"),
    "recording_mcap": ("GET", "/api/v1/recordings/{id}/mcap", "recording_mcap"),
    "delete_recording": ("DELETE", "/api/v1/recordings/{id}", "delete_recording"),
    "live": ("GET", "/api/v1/live", "live"),
}

# The request bodies the client sends: route -> (schema, the fields it may send).
BODIES: Dict[str, Tuple[str, Tuple[str, ...]]] = {
    "takeoff_all": ("TakeoffBody", ("altitude_m",)),
    "drone_takeoff": ("TakeoffBody", ("altitude_m",)),
    "create_campaign": ("CampaignParams", ("trials", "seed", "policy", "vehicle")),
}


class ApiError(Exception):
    """The server answered 4xx or 5xx.

    ``status`` is the HTTP status, ``code`` the API's ``error.code`` (``bad_request``,
    ``conflict``, ``emergency_stop_latched``, ``preflight_failed``, ``vehicle_lost``,
    ``unauthorized``, ...),
    ``message`` what the server said is wrong.
    """

    def __init__(self, status: int, code: str, message: str, method: str = "", path: str = ""):
        super().__init__(f"{method} {path}: {status} {code}: {message}".strip())
        self.status = status
        self.code = code
        self.message = message
        self.method = method
        self.path = path


class WaitTimeout(TimeoutError):
    """``wait`` gave up before the mission or campaign ended; it was left as it was (not
    aborted). ``last`` is what was last seen of it."""

    def __init__(self, what: str, timeout: float, last: Any):
        super().__init__(f"{what} did not end within {timeout} s (last seen: {_state(last)})")
        self.last = last


def _state(x: Any) -> str:
    return str(getattr(x, "phase", None) or getattr(x, "status", None) or x)


@dataclass(frozen=True)
class Call:
    method: str
    path: str
    json: Optional[Any] = None
    params: Optional[Mapping[str, Any]] = None


def call(route: str, body: Optional[Any] = None, params: Optional[Mapping[str, Any]] = None,
         **path: str) -> Call:
    method, template, _ = ROUTES[route]
    filled = template.format(**{k: quote(str(v), safe="") for k, v in path.items()})
    return Call(method, filled, body, params)


def headers(token: Optional[str]) -> Dict[str, str]:
    # The server refuses POST and DELETE that do not say JSON, even without a body.
    h = {"Content-Type": "application/json", "Accept": "application/json"}
    if token:
        h["Authorization"] = f"Bearer {token}"
    return h


def body_of(c: Call) -> Optional[bytes]:
    if c.json is None:
        return b"" if c.method in ("POST", "DELETE") else None
    return json.dumps(c.json).encode()


def error_of(r: httpx.Response, c: Call) -> ApiError:
    """The API's error from a 4xx/5xx answer (its body is ``{"error": {code, message}}``;
    anything else, e.g. a proxy's page, is reported as it came)."""
    try:
        e = r.json()["error"]
        code, message = str(e["code"]), str(e["message"])
    except (ValueError, KeyError, TypeError):
        code, message = "http_error", (r.text or r.reason_phrase)[:300]
    return ApiError(r.status_code, code, message, c.method, c.path)


def checked(r: httpx.Response, c: Call) -> httpx.Response:
    if r.status_code >= 400:
        raise error_of(r, c)
    return r


def recording_route(format: str) -> str:
    """The route of a recording in `format` (``jsonl``, or ``mcap`` for Foxglove)."""
    route = {"jsonl": "recording", "mcap": "recording_mcap"}.get(format)
    if route is None:
        raise ValueError(f"format must be 'jsonl' or 'mcap', not {format!r}")
    return route


def drop_none(d: Mapping[str, Any]) -> Dict[str, Any]:
    return {k: v for k, v in d.items() if v is not None}


class Sse:
    """An incremental parser of a Server-Sent Events stream (the WHATWG rules the live
    stream needs: ``event``, ``data`` over several lines, ``retry``, comments)."""

    def __init__(self) -> None:
        self.retry_s: Optional[float] = None
        self._event = ""
        self._data: list = []

    def line(self, line: str) -> Optional[Tuple[str, str]]:
        """Feeds one line (without its end); returns ``(event, data)`` when one is
        complete."""
        if line == "":
            if not self._data:
                self._event = ""
                return None
            out = (self._event or "message", "\n".join(self._data))
            self._event, self._data = "", []
            return out
        if line.startswith(":"):
            return None
        name, _, value = line.partition(":")
        if value.startswith(" "):
            value = value[1:]
        if name == "event":
            self._event = value
        elif name == "data":
            self._data.append(value)
        elif name == "retry" and value.isdigit():
            self.retry_s = int(value) / 1000.0
        return None


# How long to wait before reconnecting to the live stream when the server named no
# `retry` (the EventSource default is a few seconds; the stream is 20 Hz).
DEFAULT_RETRY_S = 1.0
