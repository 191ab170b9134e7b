"""What the API answers, as dataclasses named after the OpenAPI document's schemas.

Each model's ``SCHEMA`` names its schema in ``GET /api/v1/openapi.json``; the drift check
(:mod:`dacoop_client.drift`) holds every model's fields to that schema's properties, so a
field renamed, added or dropped on either side fails CI.
"""

from __future__ import annotations

import dataclasses
import sys
import typing
from dataclasses import dataclass
from typing import Any, ClassVar, Dict, List, Optional, Tuple, Type, TypeVar

T = TypeVar("T")

# The phases after which nothing follows (`Phase::is_terminal` on the server).
TERMINAL_PHASES = frozenset(
    {"landed", "hovering", "failed", "landing_timeout", "emergency_stopped"}
)
# A campaign's final statuses (`Status::is_final`).
FINAL_STATUSES = frozenset({"completed", "aborted", "failed", "emergency_stopped"})


def parse(cls: Type[T], data: Any) -> T:
    """Builds ``cls`` (a model of this module) from decoded JSON.

    Nested models, lists, tuples and optionals are built from the type hints; fields the
    server sent that the model does not know are ignored here (the drift check is where
    they are caught), and fields it left out take their defaults.
    """
    return _convert(cls, data)


def _convert(tp: Any, value: Any) -> Any:
    if value is None:
        return None
    origin = typing.get_origin(tp)
    args = typing.get_args(tp)
    if origin is typing.Union:
        inner = [a for a in args if a is not type(None)]
        return _convert(inner[0], value) if len(inner) == 1 else value
    if origin in (list, List):
        return [_convert(args[0], v) for v in value]
    if origin in (tuple, Tuple):
        if len(args) == 2 and args[1] is Ellipsis:
            return tuple(_convert(args[0], v) for v in value)
        return tuple(_convert(a, v) for a, v in zip(args, value))
    if dataclasses.is_dataclass(tp) and isinstance(value, dict):
        hints = _hints(tp)
        kwargs = {
            f.name: _convert(hints[f.name], value[f.name])
            for f in dataclasses.fields(tp)
            if f.init and not f.name.startswith("_") and f.name in value
        }
        return tp(**kwargs)
    return value


_HINTS: Dict[type, Dict[str, Any]] = {}


def _hints(tp: type) -> Dict[str, Any]:
    if tp not in _HINTS:
        _HINTS[tp] = typing.get_type_hints(tp, vars(sys.modules[tp.__module__]))
    return _HINTS[tp]


def api_fields(cls: type) -> List[str]:
    """The fields of a model that mirror its schema's properties (not the client's own)."""
    return [f.name for f in dataclasses.fields(cls) if not f.name.startswith("_")]


@dataclass
class Health:
    SCHEMA: ClassVar[str] = "Health"
    status: str
    version: str
    uptime_s: float


@dataclass
class Lost:
    """Why a drone is lost to the mission: its vehicle failsafed, disarmed, landed, cut its
    motors or was taken by its safety pilot. Only an operator's takeoff of that drone gives
    it back to the gateway."""

    SCHEMA: ClassVar[str] = "LostView"
    kind: str
    reason: str
    words: str


@dataclass
class Drone:
    SCHEMA: ClassVar[str] = "DroneView"
    name: str
    role: str
    body: str
    connected: bool
    link_quality: float
    pose_rate_hz: float
    packets_in: int
    packets_out: int
    packets_dropped: int
    packets_rejected: int
    link: Optional[str] = None
    position: Optional[List[float]] = None
    pose_age_ms: Optional[float] = None
    armed: Optional[bool] = None
    airborne: Optional[bool] = None
    mode: Optional[str] = None
    battery_v: Optional[float] = None
    lost: Optional[Lost] = None


@dataclass
class Mocap:
    SCHEMA: ClassVar[str] = "MocapView"
    uri: str
    frames: int
    rate_hz: float
    dropped: int
    rejected: int


@dataclass
class Fleet:
    SCHEMA: ClassVar[str] = "FleetView"
    drones: List[Drone]
    mocap: Mocap
    emergency_stop_latched: bool
    landing_hold: Optional[str] = None

    def __getitem__(self, name: str) -> Drone:
        for d in self.drones:
            if d.name == name:
                return d
        raise KeyError(name)


@dataclass
class PreflightCheck:
    SCHEMA: ClassVar[str] = "PreflightCheck"
    check: str
    ok: bool
    detail: str


@dataclass
class PreflightDrone:
    SCHEMA: ClassVar[str] = "PreflightDrone"
    name: str
    ok: bool
    checks: List[PreflightCheck]


@dataclass
class Preflight:
    """The pre-flight table: a takeoff or start is refused (``preflight_failed``) while a
    drone fails a check."""

    SCHEMA: ClassVar[str] = "PreflightView"
    ok: bool
    drones: List[PreflightDrone]


@dataclass
class MissionParams:
    """A mission's parameters; ``None`` takes the server's configured value."""

    SCHEMA: ClassVar[str] = "MissionParams"
    policy: Optional[str] = None
    max_duration_s: Optional[float] = None
    pursuer_speed_mps: Optional[float] = None
    evader_speed_mps: Optional[float] = None
    altitude_m: Optional[float] = None
    rate_hz: Optional[float] = None
    seed: Optional[int] = None
    start: Optional[str] = None
    episode: Optional[int] = None


@dataclass
class MissionData:
    """A mission as ``GET /api/v1/missions/{id}`` answers it."""

    SCHEMA: ClassVar[str] = "MissionView"
    id: str
    params: MissionParams
    phase: str
    history: List[Tuple[str, float]]
    outcome: Optional[str] = None
    error: Optional[str] = None
    summary: Optional[Dict[str, Any]] = None
    recording: Optional[str] = None
    campaign: Optional[str] = None

    @property
    def ended(self) -> bool:
        """Nothing follows this phase: ``phase``, ``outcome`` and ``summary`` are final
        (the server publishes them together)."""
        return self.phase in TERMINAL_PHASES


@dataclass
class CampaignBrief:
    SCHEMA: ClassVar[str] = "CampaignBrief"
    id: str
    status: str
    trials_planned: int
    trials: int
    successes: int
    current_trial: Optional[int] = None


@dataclass
class Prediction:
    SCHEMA: ClassVar[str] = "Prediction"
    outcome: str
    steps: int
    capture_time_s: Optional[float] = None


@dataclass
class Predicted:
    SCHEMA: ClassVar[str] = "Predicted"
    ideal: Prediction
    lagged: Prediction


@dataclass
class Trial:
    """One trial of a campaign: trial k flies from the start of validation episode k."""

    SCHEMA: ClassVar[str] = "Trial"
    trial: int
    mission: str
    outcome: Optional[str] = None
    reason: Optional[str] = None
    capture_time_s: Optional[float] = None
    pursuit_steps: Optional[int] = None
    positioning_s: Optional[float] = None
    recording: Optional[str] = None
    predicted: Optional[Predicted] = None


@dataclass
class EndedBy:
    SCHEMA: ClassVar[str] = "EndedBy"
    trial: int
    outcome: str
    reason: Optional[str] = None


@dataclass
class PredictionRates:
    """A prediction's rates over the trials flown, and how often it was right."""

    SCHEMA: ClassVar[str] = "PredictionRates"
    counted: int
    successes: int
    collisions: int
    timeouts: int
    success_rate: float
    collision_rate: float
    timeout_rate: float
    success_ci95: List[float]
    collision_ci95: List[float]
    timeout_ci95: List[float]
    mean_capture_time_s: Optional[float] = None
    agreement: Optional[float] = None


@dataclass
class Predictions:
    SCHEMA: ClassVar[str] = "Predictions"
    ideal: PredictionRates
    lagged: PredictionRates


@dataclass
class CampaignData:
    """A campaign's report, as ``GET /api/v1/campaigns/{id}`` answers it."""

    SCHEMA: ClassVar[str] = "CampaignReport"
    id: str
    status: str
    policy: str
    seed: int
    vehicle: Dict[str, Any]
    trials_planned: int
    trials: List[Trial]
    counted: int
    successes: int
    collisions: int
    timeouts: int
    success_rate: float
    collision_rate: float
    timeout_rate: float
    success_ci95: List[float]
    collision_ci95: List[float]
    timeout_ci95: List[float]
    predictions: Predictions
    duration_s: float
    mean_capture_time_s: Optional[float] = None
    ended_by: Optional[EndedBy] = None
    landing: Optional[str] = None
    report_path: Optional[str] = None

    @property
    def ended(self) -> bool:
        return self.status in FINAL_STATUSES


@dataclass
class Recording:
    SCHEMA: ClassVar[str] = "RecordingView"
    id: str
    bytes: int
    modified_unix_s: float
    mission: Optional[str] = None
    mcap_bytes: Optional[int] = None


@dataclass
class Policy:
    SCHEMA: ClassVar[str] = "PolicyView"
    spec: str
    kind: str
    description: str


@dataclass
class LiveDrone:
    SCHEMA: ClassVar[str] = "LiveDrone"
    name: str
    role: str
    connected: bool
    link_quality: float
    packets_rejected: int
    position: Optional[List[float]] = None
    pose_age_ms: Optional[float] = None
    setpoint: Optional[List[float]] = None
    command: Optional[str] = None
    start: Optional[List[float]] = None
    armed: Optional[bool] = None


@dataclass
class LiveMission:
    SCHEMA: ClassVar[str] = "LiveMission"
    id: str
    phase: str
    step: int
    stage: Optional[List[int]] = None


@dataclass
class LiveMocap:
    SCHEMA: ClassVar[str] = "LiveMocap"
    frames: int
    rate_hz: float
    stale: List[str]
    rejected: int


@dataclass
class LiveFrame:
    """One frame of the live stream (``event: frame``)."""

    SCHEMA: ClassVar[str] = "LiveFrame"
    t_s: float
    drones: List[LiveDrone]
    pursuers: List[Dict[str, Any]]
    mocap: LiveMocap
    mission: Optional[LiveMission] = None
    campaign: Optional[CampaignBrief] = None


# Every model the drift check holds to its schema.
MODELS: Tuple[type, ...] = (
    Health,
    Lost,
    Drone,
    Mocap,
    Fleet,
    PreflightCheck,
    PreflightDrone,
    Preflight,
    MissionParams,
    MissionData,
    CampaignBrief,
    Prediction,
    Predicted,
    Trial,
    EndedBy,
    PredictionRates,
    Predictions,
    CampaignData,
    Recording,
    Policy,
    LiveDrone,
    LiveMission,
    LiveMocap,
    LiveFrame,
)


__all__ = [m.__name__ for m in MODELS] + ["parse", "TERMINAL_PHASES", "FINAL_STATUSES"]
