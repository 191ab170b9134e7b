"""The asyncio twin of :mod:`dacoop_client.client`: the same names, awaited, and
``async for frame in client.live()``, for scripts that watch the stream while they
command."""

from __future__ import annotations

import asyncio
import json
import time
from pathlib import Path
from typing import Any, AsyncIterator, List, Optional, Union

import httpx

from . import _api
from ._api import ApiError, WaitTimeout, call
from .client import mission_body
from .models import (
    CampaignBrief,
    CampaignData,
    Drone,
    Fleet,
    Health,
    LiveFrame,
    MissionData,
    Policy,
    Preflight,
    Recording,
    parse,
)


class AsyncClient:
    """As :class:`dacoop_client.Client`, for asyncio.

    >>> async with AsyncClient("http://127.0.0.1:8080") as gw:
    ...     m = await (await gw.create_mission()).start()
    ...     async for frame in gw.live(hz=5):
    ...         ...
    """

    def __init__(self, url: str = "http://127.0.0.1:8080", token: Optional[str] = None,
                 timeout: float = 10.0, poll_interval: float = 0.25):
        self.url = url.rstrip("/")
        self.token = token
        self.timeout = timeout
        self.poll_interval = poll_interval
        self._http = httpx.AsyncClient(base_url=self.url, timeout=timeout)

    async def aclose(self) -> None:
        await self._http.aclose()

    async def __aenter__(self) -> "AsyncClient":
        return self

    async def __aexit__(self, *exc: Any) -> None:
        await self.aclose()

    async def _send(self, c: _api.Call, stream: bool = False) -> httpx.Response:
        req = self._http.build_request(
            c.method, c.path, content=_api.body_of(c), params=c.params,
            headers=_api.headers(self.token),
        )
        r = await self._http.send(req, stream=stream)
        if r.status_code >= 400 and stream:
            await r.aread()
            await r.aclose()
        return _api.checked(r, c)

    async def _json(self, c: _api.Call) -> Any:
        return (await self._send(c)).json()

    async def health(self) -> Health:
        return parse(Health, await self._json(call("health")))

    async def policy(self) -> Policy:
        return parse(Policy, await self._json(call("policy")))

    async def fleet(self) -> Fleet:
        return parse(Fleet, await self._json(call("fleet")))

    async def drone(self, name: str) -> Drone:
        return parse(Drone, await self._json(call("drone", name=name)))

    async def preflight(self) -> Preflight:
        return parse(Preflight, await self._json(call("preflight")))

    async def takeoff(self, drone: Optional[str] = None,
                      altitude_m: Optional[float] = None) -> List[str]:
        body = _api.drop_none({"altitude_m": altitude_m})
        c = call("drone_takeoff", body, name=drone) if drone else call("takeoff_all", body)
        return list((await self._json(c))["drones"])

    async def land(self, drone: Optional[str] = None) -> List[str]:
        c = call("drone_land", name=drone) if drone else call("land_all")
        return list((await self._json(c))["drones"])

    async def emergency_stop(self) -> List[str]:
        return list((await self._json(call("emergency_stop")))["stopped"])

    async def release_emergency_stop(self) -> bool:
        return bool((await self._json(call("release_emergency_stop")))["emergency_stop_latched"])

    async def release_landing_hold(self) -> None:
        await self._send(call("release_landing_hold"))

    async def create_mission(self, **params: Any) -> "AsyncMission":
        data = await self._json(call("create_mission", mission_body(params)))
        return AsyncMission(self, parse(MissionData, data))

    async def mission(self, id: str) -> "AsyncMission":
        return AsyncMission(self, parse(MissionData, await self._json(call("mission", id=id))))

    async def missions(self) -> List["AsyncMission"]:
        data = (await self._json(call("missions")))["missions"]
        return [AsyncMission(self, parse(MissionData, m)) for m in data]

    async def create_campaign(self, trials: Optional[int] = None, seed: Optional[int] = None,
                              policy: Optional[str] = None,
                              vehicle: Optional[str] = None) -> "AsyncCampaign":
        body = _api.drop_none({"trials": trials, "seed": seed, "policy": policy,
                               "vehicle": vehicle})
        data = await self._json(call("create_campaign", body))
        return AsyncCampaign(self, parse(CampaignData, data))

    async def campaign(self, id: str) -> "AsyncCampaign":
        data = await self._json(call("campaign", id=id))
        return AsyncCampaign(self, parse(CampaignData, data))

    async def campaigns(self) -> List[CampaignBrief]:
        data = (await self._json(call("campaigns")))["campaigns"]
        return [parse(CampaignBrief, c) for c in data]

    async def recordings(self) -> List[Recording]:
        data = (await self._json(call("recordings")))["recordings"]
        return [parse(Recording, r) for r in data]

    async def download_recording(self, id: str, dir: Union[str, Path] = ".",
                                 format: str = "jsonl") -> Path:
        c = call(_api.recording_route(format), id=id)
        path = Path(dir) / f"{id}.{format}"
        part = path.with_name(path.name + ".part")
        try:
            r = await self._send(c, stream=True)
            try:
                with open(part, "wb") as f:
                    async for chunk in r.aiter_bytes():
                        f.write(chunk)
            finally:
                await r.aclose()
            part.replace(path)
        finally:
            part.unlink(missing_ok=True)
        return path

    async def delete_recording(self, id: str) -> None:
        await self._send(call("delete_recording", id=id))

    async def live(self, hz: Optional[int] = None,
                   reconnect: bool = True) -> AsyncIterator[LiveFrame]:
        """As :meth:`dacoop_client.Client.live`: ``async for frame in client.live()``."""
        sse = _api.Sse()
        params = _api.drop_none({"hz": hz})
        while True:
            try:
                r = await self._send(call("live", params=params), stream=True)
                try:
                    async for line in r.aiter_lines():
                        ev = sse.line(line)
                        if ev and ev[0] == "frame":
                            yield parse(LiveFrame, json.loads(ev[1]))
                finally:
                    await r.aclose()
            except ApiError as e:
                if e.status != 503 or not reconnect:
                    raise
            except (httpx.TransportError, httpx.StreamError):
                if not reconnect:
                    raise
            if not reconnect:
                return
            await asyncio.sleep(sse.retry_s or _api.DEFAULT_RETRY_S)


class AsyncMission:
    """As :class:`dacoop_client.Mission`, awaited."""

    def __init__(self, client: AsyncClient, data: MissionData):
        self._client = client
        self.data = data

    def __getattr__(self, name: str) -> Any:
        return getattr(self.__dict__["data"], name)

    def __repr__(self) -> str:
        return f"AsyncMission(id={self.data.id!r}, phase={self.data.phase!r}, outcome={self.data.outcome!r})"

    async def refresh(self) -> "AsyncMission":
        data = await self._client._json(call("mission", id=self.data.id))
        self.data = parse(MissionData, data)
        return self

    async def start(self) -> "AsyncMission":
        data = await self._client._json(call("start_mission", id=self.data.id))
        self.data = parse(MissionData, data)
        return self

    async def abort(self) -> "AsyncMission":
        await self._client._send(call("abort_mission", id=self.data.id))
        return await self.refresh()

    async def wait(self, timeout: Optional[float] = None) -> "AsyncMission":
        deadline = None if timeout is None else time.monotonic() + timeout
        while not (await self.refresh()).ended:
            if deadline is not None and time.monotonic() >= deadline:
                raise WaitTimeout(f"mission {self.data.id}", timeout, self.data)
            await asyncio.sleep(self._client.poll_interval)
        return self

    async def download_recording(self, dir: Union[str, Path] = ".",
                                 format: str = "jsonl") -> Path:
        if not self.data.recording:
            raise ValueError(f"mission {self.data.id} has no recording (it was not started)")
        return await self._client.download_recording(self.data.recording, dir, format)


class AsyncCampaign:
    """As :class:`dacoop_client.Campaign`, awaited."""

    def __init__(self, client: AsyncClient, data: CampaignData):
        self._client = client
        self.data = data

    def __getattr__(self, name: str) -> Any:
        return getattr(self.__dict__["data"], name)

    def __repr__(self) -> str:
        return f"AsyncCampaign(id={self.data.id!r}, status={self.data.status!r})"

    async def refresh(self) -> "AsyncCampaign":
        data = await self._client._json(call("campaign", id=self.data.id))
        self.data = parse(CampaignData, data)
        return self

    async def abort(self) -> "AsyncCampaign":
        await self._client._send(call("abort_campaign", id=self.data.id))
        return await self.refresh()

    async def wait(self, timeout: Optional[float] = None) -> "AsyncCampaign":
        deadline = None if timeout is None else time.monotonic() + timeout
        while not (await self.refresh()).ended:
            if deadline is not None and time.monotonic() >= deadline:
                raise WaitTimeout(f"campaign {self.data.id}", timeout, self.data)
            await asyncio.sleep(self._client.poll_interval)
        return self


__all__ = ["AsyncClient", "AsyncMission", "AsyncCampaign", "ApiError", "WaitTimeout"]
