"""dacoop-client: script a dacoop gateway's missions and campaigns from Python.

    from dacoop_client import Client

    with Client("http://127.0.0.1:8080") as gw:
        mission = gw.create_mission(max_duration_s=30).start().wait(timeout=120)
        print(mission.outcome, mission.summary["capture_time_s"])
        mission.download_recording(".")

:class:`AsyncClient` is the asyncio twin. Every 4xx/5xx raises :class:`ApiError` with the
API's ``status``, ``code`` and ``message``.
"""

from ._api import ApiError, WaitTimeout
from .aio import AsyncCampaign, AsyncClient, AsyncMission
from .client import Campaign, Client, Mission
from .models import TERMINAL_PHASES

__version__ = "0.1.0"

__all__ = [
    "ApiError",
    "AsyncCampaign",
    "AsyncClient",
    "AsyncMission",
    "Campaign",
    "Client",
    "Mission",
    "TERMINAL_PHASES",
    "WaitTimeout",
]
