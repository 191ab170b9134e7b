"""The synchronous client: :class:`Client`, with :class:`Mission` and :class:`Campaign`
handles that act on what they name."""

from __future__ import annotations

import dataclasses
import json
import time
from pathlib import Path
from typing import Any, Iterator, List, Optional, Union

import httpx

from . import _api
from ._api import ApiError, WaitTimeout, call
from .models import (
    CampaignBrief,
    CampaignData,
    Drone,
    Fleet,
    Health,
    LiveFrame,
    MissionData,
    MissionParams,
    Policy,
    Preflight,
    Recording,
    parse,
)

MISSION_PARAMS = frozenset(f.name for f in dataclasses.fields(MissionParams))


def mission_body(params: dict) -> dict:
    unknown = sorted(set(params) - MISSION_PARAMS)
    if unknown:
        raise TypeError(
            f"create_mission() got unknown parameter(s) {', '.join(unknown)}; "
            f"a mission takes {', '.join(sorted(MISSION_PARAMS))}"
        )
    return _api.drop_none(params)


class Client:
    """A dacoop gateway's REST API.

    >>> from dacoop_client import Client
    >>> with Client("http://127.0.0.1:8080") as gw:
    ...     m = gw.create_mission(max_duration_s=30).start().wait(timeout=120)
    ...     print(m.outcome, m.summary["capture_time_s"])

    ``token`` is the server's (``--token``); it is needed for every command and the live
    stream when the server is bound beyond loopback. ``timeout`` bounds each request (s).
    """

    def __init__(self, url: str = "http://127.0.0.1:8080", token: Optional[str] = None,
                 timeout: float = 10.0, poll_interval: float = 0.25):
        self.url = url.rstrip("/")
        self.token = token
        self.timeout = timeout
        self.poll_interval = poll_interval
        self._http = httpx.Client(base_url=self.url, timeout=timeout)

    def close(self) -> None:
        self._http.close()

    def __enter__(self) -> "Client":
        return self

    def __exit__(self, *exc: Any) -> None:
        self.close()

    def _send(self, c: _api.Call, stream: bool = False) -> httpx.Response:
        req = self._http.build_request(
            c.method, c.path, content=_api.body_of(c), params=c.params,
            headers=_api.headers(self.token),
        )
        r = self._http.send(req, stream=stream)
        if r.status_code >= 400 and stream:
            r.read()
            r.close()
        return _api.checked(r, c)

    def _json(self, c: _api.Call) -> Any:
        return self._send(c).json()

    # The server and its fleet.
    def health(self) -> Health:
        return parse(Health, self._json(call("health")))

    def policy(self) -> Policy:
        return parse(Policy, self._json(call("policy")))

    def fleet(self) -> Fleet:
        return parse(Fleet, self._json(call("fleet")))

    def drone(self, name: str) -> Drone:
        return parse(Drone, self._json(call("drone", name=name)))

    def preflight(self) -> Preflight:
        """The pre-flight checks of every drone, as they stand now."""
        return parse(Preflight, self._json(call("preflight")))

    def takeoff(self, drone: Optional[str] = None, altitude_m: Optional[float] = None) -> List[str]:
        """Takes off the whole fleet, or one drone (the operator's word that gives back a
        drone lost to the mission); returns the drones the command went to."""
        body = _api.drop_none({"altitude_m": altitude_m})
        c = call("drone_takeoff", body, name=drone) if drone else call("takeoff_all", body)
        return list(self._json(c)["drones"])

    def land(self, drone: Optional[str] = None) -> List[str]:
        """Lands the whole fleet (ending any mission) or one drone."""
        c = call("drone_land", name=drone) if drone else call("land_all")
        return list(self._json(c)["drones"])

    def emergency_stop(self) -> List[str]:
        """Cuts every drone's motors at once, wherever it is, and latches: nothing takes
        off until :meth:`release_emergency_stop`. Returns the drones stopped."""
        return list(self._json(call("emergency_stop"))["stopped"])

    def release_emergency_stop(self) -> bool:
        """Releases the latch once the operator has checked the arena; returns whether a
        stop is still latched (False)."""
        return bool(self._json(call("release_emergency_stop"))["emergency_stop_latched"])

    def release_landing_hold(self) -> None:
        """Releases the hold a landing nobody confirmed left (every drone seen down)."""
        self._send(call("release_landing_hold"))

    # Missions.
    def create_mission(self, **params: Any) -> "Mission":
        """Creates a mission (it flies once started); ``params`` are
        :class:`~dacoop_client.models.MissionParams`' fields."""
        data = self._json(call("create_mission", mission_body(params)))
        return Mission(self, parse(MissionData, data))

    def mission(self, id: str) -> "Mission":
        return Mission(self, parse(MissionData, self._json(call("mission", id=id))))

    def missions(self) -> List["Mission"]:
        """Every mission the server knows, newest first (campaign trials among them)."""
        data = self._json(call("missions"))["missions"]
        return [Mission(self, parse(MissionData, m)) for m in data]

    # Campaigns.
    def create_campaign(self, trials: Optional[int] = None, seed: Optional[int] = None,
                        policy: Optional[str] = None, vehicle: Optional[str] = None) -> "Campaign":
        """Starts a campaign: ``trials`` missions from the validator's reset starts of
        ``seed``, beside their predictions."""
        body = _api.drop_none({"trials": trials, "seed": seed, "policy": policy,
                               "vehicle": vehicle})
        return Campaign(self, parse(CampaignData, self._json(call("create_campaign", body))))

    def campaign(self, id: str) -> "Campaign":
        return Campaign(self, parse(CampaignData, self._json(call("campaign", id=id))))

    def campaigns(self) -> List[CampaignBrief]:
        data = self._json(call("campaigns"))["campaigns"]
        return [parse(CampaignBrief, c) for c in data]

    # Recordings.
    def recordings(self) -> List[Recording]:
        return [parse(Recording, r) for r in self._json(call("recordings"))["recordings"]]

    def download_recording(self, id: str, dir: Union[str, Path] = ".",
                           format: str = "jsonl") -> Path:
        """Writes the recording to ``dir`` as ``<id>.jsonl`` (or ``<id>.mcap`` with
        ``format="mcap"``, for Foxglove); returns its path. Nothing is left behind when
        the download fails."""
        c = call(_api.recording_route(format), id=id)
        path = Path(dir) / f"{id}.{format}"
        part = path.with_name(path.name + ".part")
        try:
            r = self._send(c, stream=True)
            try:
                with open(part, "wb") as f:
                    for chunk in r.iter_bytes():
                        f.write(chunk)
            finally:
                r.close()
            part.replace(path)
        finally:
            part.unlink(missing_ok=True)
        return path

    def delete_recording(self, id: str) -> None:
        self._send(call("delete_recording", id=id))

    # The live stream.
    def live(self, hz: Optional[int] = None, reconnect: bool = True) -> Iterator[LiveFrame]:
        """The live stream's frames (20 Hz, or ``hz`` of them a second), for as long as
        the caller iterates. A dropped stream is reopened after the stream's own ``retry``
        (or a second); an API error (e.g. 401) is raised."""
        sse = _api.Sse()
        params = _api.drop_none({"hz": hz})
        while True:
            try:
                r = self._send(call("live", params=params), stream=True)
                try:
                    for line in r.iter_lines():
                        ev = sse.line(line)
                        if ev and ev[0] == "frame":
                            yield parse(LiveFrame, json.loads(ev[1]))
                finally:
                    r.close()
            except ApiError as e:
                if e.status != 503 or not reconnect:
                    raise
            except (httpx.TransportError, httpx.StreamError):
                if not reconnect:
                    raise
            if not reconnect:
                return
            time.sleep(sse.retry_s or _api.DEFAULT_RETRY_S)


class Mission:
    """A mission on the server. Its attributes are those of
    :class:`~dacoop_client.models.MissionData` as last seen (``refresh`` reads again)."""

    def __init__(self, client: Client, data: MissionData):
        self._client = client
        self.data = data

    def __getattr__(self, name: str) -> Any:
        return getattr(self.__dict__["data"], name)

    def __repr__(self) -> str:
        return f"Mission(id={self.data.id!r}, phase={self.data.phase!r}, outcome={self.data.outcome!r})"

    def refresh(self) -> "Mission":
        self.data = parse(MissionData, self._client._json(call("mission", id=self.data.id)))
        return self

    def start(self) -> "Mission":
        """Starts it: the fleet connects, takes off and pursues."""
        self.data = parse(MissionData, self._client._json(call("start_mission", id=self.data.id)))
        return self

    def abort(self) -> "Mission":
        """Aborts it: the fleet lands."""
        self._client._send(call("abort_mission", id=self.data.id))
        return self.refresh()

    def wait(self, timeout: Optional[float] = None) -> "Mission":
        """Returns once the mission has ended (``phase``, ``outcome`` and ``summary``
        final). Past ``timeout`` it raises :class:`WaitTimeout` and leaves the mission
        flying: abort it yourself if that is what you want."""
        deadline = None if timeout is None else time.monotonic() + timeout
        while not self.refresh().ended:
            if deadline is not None and time.monotonic() >= deadline:
                raise WaitTimeout(f"mission {self.data.id}", timeout, self.data)
            time.sleep(self._client.poll_interval)
        return self

    def download_recording(self, dir: Union[str, Path] = ".", format: str = "jsonl") -> Path:
        if not self.data.recording:
            raise ValueError(f"mission {self.data.id} has no recording (it was not started)")
        return self._client.download_recording(self.data.recording, dir, format)


class Campaign:
    """A campaign on the server; its attributes are its report's
    (:class:`~dacoop_client.models.CampaignData`) as last seen."""

    def __init__(self, client: Client, data: CampaignData):
        self._client = client
        self.data = data

    def __getattr__(self, name: str) -> Any:
        return getattr(self.__dict__["data"], name)

    def __repr__(self) -> str:
        return f"Campaign(id={self.data.id!r}, status={self.data.status!r})"

    def refresh(self) -> "Campaign":
        self.data = parse(CampaignData, self._client._json(call("campaign", id=self.data.id)))
        return self

    def abort(self) -> "Campaign":
        self._client._send(call("abort_campaign", id=self.data.id))
        return self.refresh()

    def wait(self, timeout: Optional[float] = None) -> "Campaign":
        """Returns once the campaign is over (completed, aborted, failed or emergency
        stopped); past ``timeout`` raises :class:`WaitTimeout` and leaves it running."""
        deadline = None if timeout is None else time.monotonic() + timeout
        while not self.refresh().ended:
            if deadline is not None and time.monotonic() >= deadline:
                raise WaitTimeout(f"campaign {self.data.id}", timeout, self.data)
            time.sleep(self._client.poll_interval)
        return self

    def missions(self) -> List[Mission]:
        """The trials flown so far, as missions."""
        return [self._client.mission(t.mission) for t in self.data.trials if t.outcome]


__all__ = ["Client", "Mission", "Campaign", "ApiError", "WaitTimeout"]
