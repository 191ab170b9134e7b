//! The REST handlers. Each carries its OpenAPI description (`#[utoipa::path]`), and
//! [`routes`] registers handler and description together, so the document cannot drift
//! from the routes.

use std::path::{Path as FsPath, PathBuf};
use std::sync::Arc;
use std::time::{SystemTime, UNIX_EPOCH};

use axum::extract::State;
use axum::http::{header, StatusCode};
use axum::response::{IntoResponse, Response};
use axum::Json;
use serde::{Deserialize, Serialize};
use utoipa::ToSchema;
use utoipa_axum::router::OpenApiRouter;
use utoipa_axum::routes;

use super::views::{drone_view, mocap_view, Body, DroneView, Id, MocapView};
use super::{lock, ApiError, App, ErrorBody, MissionEntry};
use crate::arena::Shape;
use crate::control::limits::{check_flight, Flight};
use crate::control::Role;
use crate::gateway::{supervise, MissionHandle, Phase, Refusal};

type AppState = State<Arc<App>>;
type ApiResult<T> = Result<T, ApiError>;

pub(super) fn routes() -> OpenApiRouter<Arc<App>> {
    let r = OpenApiRouter::with_openapi(<ApiDoc as utoipa::OpenApi>::openapi())
        .routes(routes!(health))
        .routes(routes!(config))
        .routes(routes!(arena))
        .routes(routes!(policy))
        .routes(routes!(fleet))
        .routes(routes!(drone))
        .routes(routes!(preflight))
        .routes(routes!(takeoff_all))
        .routes(routes!(land_all))
        .routes(routes!(drone_takeoff))
        .routes(routes!(drone_land))
        .routes(routes!(emergency_stop, release_emergency_stop))
        .routes(routes!(release_landing_hold))
        .routes(routes!(missions, create_mission))
        .routes(routes!(mission))
        .routes(routes!(start_mission))
        .routes(routes!(abort_mission))
        .routes(routes!(recordings))
        .routes(routes!(recording, delete_recording))
        .routes(routes!(recording_mcap))
        .routes(routes!(counterfactual));
    r
}

#[derive(utoipa::OpenApi)]
#[openapi(
    info(
        title = "dacoop gateway",
        description = "Fly DACOOP-A cooperative pursuits: fleet, missions, recordings, live stream. See docs/api.md."
    ),
    components(schemas(ErrorBody))
)]
struct ApiDoc;

// ---------------------------------------------------------------------------------------
// Views.

#[derive(Serialize, ToSchema)]
pub struct Health {
    status: String,
    version: String,
    uptime_s: f64,
}

/// The arena, in metres.
#[derive(Serialize, ToSchema)]
pub struct ArenaView {
    name: String,
    boundary: RectView,
    obstacles: Vec<ObstacleView>,
    /// The surface samples the potential field and the collision checks use.
    samples: Vec<[f64; 2]>,
}

#[derive(Serialize, ToSchema)]
pub struct RectView {
    min: [f64; 2],
    max: [f64; 2],
}

#[derive(Serialize, ToSchema)]
#[serde(tag = "kind", rename_all = "snake_case")]
pub enum ObstacleView {
    Rect { min: [f64; 2], max: [f64; 2] },
    Circle { center: [f64; 2], radius: f64 },
}

#[derive(Serialize, ToSchema)]
pub struct PolicyView {
    /// `apf` or a model path, as configured.
    spec: String,
    kind: String,
    description: String,
}

#[derive(Serialize, ToSchema)]
pub struct FleetView {
    drones: Vec<DroneView>,
    mocap: MocapView,
    /// After an emergency stop nothing takes off until an operator releases it.
    emergency_stop_latched: bool,
    /// After a landing nobody confirmed nothing takes off until an operator releases it
    /// (`DELETE /api/v1/landing-timeout`): why.
    landing_hold: Option<String>,
}

#[derive(Deserialize, Default, ToSchema)]
#[serde(deny_unknown_fields)]
pub struct TakeoffBody {
    /// Metres; default: the configured flight altitude.
    altitude_m: Option<f64>,
}

#[derive(Serialize, ToSchema)]
pub struct Accepted {
    /// The drones the command went to.
    drones: Vec<String>,
}

#[derive(Serialize, ToSchema)]
pub struct Stopped {
    stopped: Vec<String>,
}

/// Mission parameters; every field is optional and defaults to the configuration.
#[derive(Debug, Clone, Deserialize, Serialize, Default, ToSchema)]
#[serde(deny_unknown_fields)]
pub struct MissionParams {
    /// `default`, `apf`, the configured policy, or the file name of an ONNX model in the
    /// server's policies directory (`[server] policies_dir`, `serve --policies`).
    pub policy: Option<String>,
    pub max_duration_s: Option<f64>,
    pub seed: Option<u64>,
    pub pursuer_speed_mps: Option<f64>,
    pub evader_speed_mps: Option<f64>,
    pub altitude_m: Option<f64>,
    pub rate_hz: Option<f64>,
    /// Where the pursuit starts: `"current"` (where the drones are after takeoff),
    /// `"reset"` (the start of `dacoop validate --seed SEED` episode `episode`), or
    /// `{"p1": [x, y], …}` in arena metres for every commanded drone. Anything but
    /// `current` adds a `positioning` phase after takeoff.
    #[schema(value_type = Option<Value>, example = "reset")]
    pub start: Option<crate::gateway::config::Start>,
    /// With `start = "reset"`: which episode of the seed.
    pub episode: Option<u64>,
}

impl MissionParams {
    /// The parameters `cfg` flies with, every field filled in.
    pub(super) fn resolved(cfg: &crate::gateway::config::GatewayConfig) -> MissionParams {
        MissionParams {
            policy: Some(cfg.policy.clone()),
            max_duration_s: Some(cfg.max_duration_s),
            seed: Some(cfg.seed),
            pursuer_speed_mps: Some(cfg.pursuer_speed_mps),
            evader_speed_mps: Some(cfg.evader_speed_mps),
            altitude_m: Some(cfg.altitude_m),
            rate_hz: Some(cfg.rate_hz),
            start: Some(cfg.mission.start.clone()),
            episode: Some(cfg.mission.episode),
        }
    }
}

#[derive(Serialize, ToSchema)]
pub struct MissionView {
    id: String,
    /// The parameters in effect (defaults filled in).
    params: MissionParams,
    /// `created`, then the mission's phases: `connecting`, `ready`, `taking_off`,
    /// `positioning` (when `start` is not `current`), `pursuing`, `captured` | `timeout` |
    /// `collision` | `aborted`, `landing`, then one it ends in: `landed`, `hovering` (a
    /// campaign's trial, the fleet up for the next), `failed`, `landing_timeout` or
    /// `emergency_stopped` (its `outcome` and `summary` come with it).
    phase: String,
    /// Phases entered, with seconds since the start.
    history: Vec<(String, f64)>,
    /// `captured`, `timeout`, `collision` or `aborted`, once it ended.
    outcome: Option<String>,
    /// As `dacoop run` prints it, once it ended.
    #[schema(value_type = Option<Object>)]
    summary: Option<crate::gateway::MissionSummary>,
    /// The recording's id (see /recordings), once started.
    recording: Option<String>,
    /// Why it could not fly, if it could not.
    error: Option<String>,
    /// The campaign it is a trial of (see /campaigns), if it is one.
    campaign: Option<String>,
}

#[derive(Serialize, ToSchema)]
pub struct MissionList {
    missions: Vec<MissionView>,
}

#[derive(Serialize, ToSchema)]
pub struct RecordingView {
    id: String,
    bytes: u64,
    /// The size of its MCAP copy (`/recordings/{id}/mcap`), when there is one.
    mcap_bytes: Option<u64>,
    modified_unix_s: f64,
    /// The mission it records, when the server flew it.
    mission: Option<String>,
}

#[derive(Serialize, ToSchema)]
pub struct RecordingList {
    recordings: Vec<RecordingView>,
}

// ---------------------------------------------------------------------------------------
// Handlers.

#[utoipa::path(get, path = "/api/v1/health", responses((status = 200, body = Health)))]
async fn health(State(app): AppState) -> Json<Health> {
    Json(Health {
        status: "ok".into(),
        version: env!("CARGO_PKG_VERSION").into(),
        uptime_s: app.started.elapsed().as_secs_f64(),
    })
}

/// The configuration in effect (the token is never shown).
#[utoipa::path(get, path = "/api/v1/config", responses((status = 200, body = Object)))]
async fn config(State(app): AppState) -> Json<serde_json::Value> {
    Json(serde_json::to_value(&app.cfg).unwrap_or_default())
}

#[utoipa::path(get, path = "/api/v1/arena", responses((status = 200, body = ArenaView)))]
async fn arena(State(app): AppState) -> Json<ArenaView> {
    let a = &app.arena;
    let m = |v: crate::geom::Vec2| [v.x / 1000.0, v.y / 1000.0];
    Json(ArenaView {
        name: a.name.clone(),
        boundary: RectView {
            min: m(a.boundary.min),
            max: m(a.boundary.max),
        },
        obstacles: a
            .obstacles
            .iter()
            .map(|o| match o {
                Shape::Rect(r) => ObstacleView::Rect {
                    min: m(r.min),
                    max: m(r.max),
                },
                Shape::Circle(c) => ObstacleView::Circle {
                    center: m(c.center),
                    radius: c.radius / 1000.0,
                },
            })
            .collect(),
        samples: a.samples().iter().map(|&p| m(p)).collect(),
    })
}

#[utoipa::path(get, path = "/api/v1/policy", responses((status = 200, body = PolicyView)))]
async fn policy(State(app): AppState) -> Json<PolicyView> {
    let spec = app.cfg.policy.clone();
    let kind = if spec == "apf" { "apf" } else { "onnx" };
    let description = if spec == "apf" {
        format!(
            "fixed-parameter APF baseline, λ {}, η {}",
            app.cfg.apf_lambda, app.cfg.apf_eta
        )
    } else if spec == crate::policy::DEFAULT_SPEC {
        "the project's DACOOP-A policy (fixtures/policies/default.onnx)".to_string()
    } else {
        format!("ONNX model {spec}")
    };
    Json(PolicyView {
        spec,
        kind: kind.into(),
        description,
    })
}

/// One pre-flight check of one drone.
#[derive(Serialize, ToSchema)]
pub struct PreflightCheck {
    /// `tracked` (a fresh mocap pose inside the arena), `link` (heard, quality at least
    /// `[safety] min_link_quality`), `battery` (at least `[safety] min_battery_v` for its
    /// kind) or `ready` (a Crazyflie's supervisor can fly).
    check: String,
    ok: bool,
    /// What was found, against what limit.
    detail: String,
}

/// Every pre-flight check of one drone.
#[derive(Serialize, ToSchema)]
pub struct PreflightDrone {
    name: String,
    ok: bool,
    checks: Vec<PreflightCheck>,
}

/// The pre-flight table: a takeoff, a mission start or a campaign is refused (409
/// `preflight_failed`) while any drone's check fails.
#[derive(Serialize, ToSchema)]
pub struct PreflightView {
    ok: bool,
    drones: Vec<PreflightDrone>,
}

/// The pre-flight checks of every drone with a link, as they stand now.
#[utoipa::path(get, path = "/api/v1/preflight", responses((status = 200, body = PreflightView)))]
async fn preflight(State(app): AppState) -> Json<PreflightView> {
    let drones: Vec<PreflightDrone> = app
        .fleet
        .preflight()
        .into_iter()
        .map(|d| PreflightDrone {
            name: d.name,
            ok: d.ok,
            checks: d
                .checks
                .into_iter()
                .map(|c| PreflightCheck {
                    check: c.check.to_string(),
                    ok: c.ok,
                    detail: c.detail,
                })
                .collect(),
        })
        .collect();
    Json(PreflightView {
        ok: drones.iter().all(|d| d.ok),
        drones,
    })
}

#[utoipa::path(get, path = "/api/v1/fleet", responses((status = 200, body = FleetView)))]
async fn fleet(State(app): AppState) -> Json<FleetView> {
    Json(FleetView {
        drones: (0..app.cfg.drones.len())
            .map(|i| drone_view(&app, i))
            .collect(),
        mocap: mocap_view(&app),
        emergency_stop_latched: app.estop_latched(),
        landing_hold: app.fleet.landing_hold(),
    })
}

fn drone_index(app: &App, name: &str) -> ApiResult<usize> {
    app.cfg
        .drones
        .iter()
        .position(|d| d.name == name)
        .ok_or_else(|| ApiError::not_found(format!("no drone '{name}'")))
}

#[utoipa::path(get, path = "/api/v1/fleet/{name}",
    params(("name" = String, Path, description = "drone name")),
    responses((status = 200, body = DroneView), (status = 404, body = ErrorBody)))]
async fn drone(State(app): AppState, Id(name): Id) -> ApiResult<Json<DroneView>> {
    let i = drone_index(&app, &name)?;
    Ok(Json(drone_view(&app, i)))
}

/// A requested flight outside `[limits]`, as a 400 naming the field and the limit.
fn within_limits(app: &App, f: &Flight) -> ApiResult<()> {
    check_flight(&app.cfg.limits, f).map_err(|e| ApiError::bad_request(e.to_string()))
}

fn takeoff_altitude(app: &App, body: &Body) -> ApiResult<f64> {
    let b: TakeoffBody = body.parse()?;
    let alt = b.altitude_m.unwrap_or(app.cfg.altitude_m);
    within_limits(
        app,
        &Flight {
            altitude_m: Some(alt),
            ..Flight::default()
        },
    )?;
    Ok(alt)
}

impl From<Refusal> for ApiError {
    fn from(r: Refusal) -> ApiError {
        let (status, code) = match r {
            Refusal::EmergencyStopLatched => (StatusCode::CONFLICT, "emergency_stop_latched"),
            Refusal::LandingUnconfirmed(_) => (StatusCode::CONFLICT, "landing_unconfirmed"),
            Refusal::MissionRunning(_) | Refusal::MissionEnding(_) => {
                (StatusCode::CONFLICT, "conflict")
            }
            Refusal::NoDrone(_) => (StatusCode::NOT_FOUND, "not_found"),
            Refusal::NoLink(_) => (StatusCode::CONFLICT, "conflict"),
            Refusal::ShuttingDown => (StatusCode::CONFLICT, "shutting_down"),
            Refusal::VehicleLost(_) => (StatusCode::CONFLICT, "vehicle_lost"),
            Refusal::PreflightFailed(_) => (StatusCode::CONFLICT, "preflight_failed"),
        };
        ApiError {
            status,
            code,
            message: r.to_string(),
        }
    }
}

/// Every drone with a link takes off and holds.
#[utoipa::path(post, path = "/api/v1/fleet/takeoff", request_body(content = Option<TakeoffBody>),
    responses((status = 202, body = Accepted), (status = 409, body = ErrorBody)))]
async fn takeoff_all(State(app): AppState, body: Body) -> ApiResult<Response> {
    let altitude = takeoff_altitude(&app, &body)?;
    let drones = app.fleet.takeoff(None, altitude)?;
    Ok((StatusCode::ACCEPTED, Json(Accepted { drones })).into_response())
}

/// Every drone lands; a running mission is aborted first (it lands the fleet itself).
#[utoipa::path(post, path = "/api/v1/fleet/land", responses((status = 202, body = Accepted)))]
async fn land_all(State(app): AppState) -> ApiResult<Response> {
    // Any body is taken, as by the emergency stop: a body it cannot parse must not keep
    // the fleet in the air.
    let drones = app.fleet.land(None)?;
    Ok((StatusCode::ACCEPTED, Json(Accepted { drones })).into_response())
}

#[utoipa::path(post, path = "/api/v1/fleet/{name}/takeoff",
    params(("name" = String, Path, description = "drone name")),
    request_body(content = Option<TakeoffBody>),
    responses((status = 202, body = Accepted), (status = 404, body = ErrorBody), (status = 409, body = ErrorBody)))]
async fn drone_takeoff(State(app): AppState, Id(name): Id, body: Body) -> ApiResult<Response> {
    drone_index(&app, &name)?;
    let altitude = takeoff_altitude(&app, &body)?;
    let drones = app.fleet.takeoff(Some(&name), altitude)?;
    Ok((StatusCode::ACCEPTED, Json(Accepted { drones })).into_response())
}

/// One drone lands; during a mission this aborts the mission (the whole fleet lands).
#[utoipa::path(post, path = "/api/v1/fleet/{name}/land",
    params(("name" = String, Path, description = "drone name")),
    responses((status = 202, body = Accepted), (status = 404, body = ErrorBody)))]
async fn drone_land(State(app): AppState, Id(name): Id) -> ApiResult<Response> {
    drone_index(&app, &name)?;
    let drones = app.fleet.land(Some(&name))?;
    Ok((StatusCode::ACCEPTED, Json(Accepted { drones })).into_response())
}

/// Motors off on every drone at once, from any state; a running mission ends.
#[utoipa::path(post, path = "/api/v1/emergency-stop", responses((status = 200, body = Stopped)))]
async fn emergency_stop(State(app): AppState) -> Json<Stopped> {
    app.emergency_stop();
    tracing::warn!("emergency stop requested over the API");
    Json(Stopped {
        stopped: app.fleet.commanded_names(),
    })
}

#[derive(Serialize, ToSchema)]
pub struct Latch {
    emergency_stop_latched: bool,
}

/// Releases a latched emergency stop: the operator has checked the drones.
#[utoipa::path(delete, path = "/api/v1/emergency-stop",
    responses((status = 200, body = Latch), (status = 409, body = ErrorBody)))]
async fn release_emergency_stop(State(app): AppState) -> ApiResult<Json<Latch>> {
    app.fleet.release_emergency_stop()?;
    tracing::warn!("emergency stop released over the API");
    Ok(Json(Latch {
        emergency_stop_latched: false,
    }))
}

#[derive(Serialize, ToSchema)]
pub struct LandingHold {
    /// Why the last landing was not confirmed, while that holds takeoffs and starts.
    landing_hold: Option<String>,
}

/// Releases the hold a landing nobody confirmed left: the operator has seen every drone
/// down.
#[utoipa::path(delete, path = "/api/v1/landing-timeout",
    responses((status = 200, body = LandingHold), (status = 409, body = ErrorBody)))]
async fn release_landing_hold(State(app): AppState) -> ApiResult<Json<LandingHold>> {
    app.fleet.release_landing_hold()?;
    tracing::warn!("landing hold released over the API");
    Ok(Json(LandingHold { landing_hold: None }))
}

fn mission_view(e: &MissionEntry) -> MissionView {
    view_of(
        &e.id,
        &e.params,
        &e.handle,
        e.started,
        e.summary.as_ref(),
        e.error.as_ref(),
        None,
    )
}

/// A mission's view from one snapshot of its state: its terminal phase and its summary
/// were set in one update (`MissionState::ended`), so a phase that says it is over comes
/// with how.
fn view_of(
    id: &str,
    params: &MissionParams,
    handle: &MissionHandle,
    started: bool,
    stored: Option<&crate::gateway::MissionSummary>,
    error: Option<&String>,
    campaign: Option<&str>,
) -> MissionView {
    let st = handle.state();
    let phase = match (started, st.phase) {
        (false, _) => "created".into(),
        // Started, and its task about to enter the first phase.
        (true, Phase::Idle) => "connecting".into(),
        (true, p) => crate::gateway::serde_name(p),
    };
    let summary = st.summary.as_deref().or(stored).cloned();
    MissionView {
        id: id.to_string(),
        params: params.clone(),
        phase,
        history: st.history.clone(),
        outcome: summary.as_ref().map(|s| s.outcome.clone()),
        error: error
            .cloned()
            .or_else(|| summary.as_ref().and_then(|s| s.error.clone())),
        summary,
        recording: started.then(|| id.to_string()),
        campaign: campaign.map(str::to_string),
    }
}

/// The trials every campaign has started, as missions, oldest first.
fn trial_views(app: &App) -> Vec<MissionView> {
    let campaigns: Vec<_> = lock(&app.campaigns).iter().cloned().collect();
    let mut out = Vec::new();
    for c in campaigns {
        for (k, h) in c.handle.started_trials().iter().enumerate() {
            let Some(id) = h.id() else { continue };
            let params = MissionParams {
                episode: Some(k as u64),
                ..c.trial_params.clone()
            };
            out.push(view_of(
                id,
                &params,
                h,
                true,
                None,
                None,
                Some(c.handle.id()),
            ));
        }
    }
    out
}

/// A mission id's numbers (`mission-<unix s>-<ms>-<n>`, `campaign-<unix s>-<ms>-<n>-trial-<k>`),
/// which order missions and trials by when they were made.
fn made_at(id: &str) -> Vec<u64> {
    id.split('-').filter_map(|p| p.parse().ok()).collect()
}

/// Every mission, newest first: those created over the API and every campaign's trials
/// (as they fly, with their campaign's id).
#[utoipa::path(get, path = "/api/v1/missions", responses((status = 200, body = MissionList)))]
async fn missions(State(app): AppState) -> Json<MissionList> {
    let mut all: Vec<MissionView> = lock(&app.missions).iter().map(mission_view).collect();
    all.extend(trial_views(&app));
    all.sort_by_cached_key(|v| std::cmp::Reverse(made_at(&v.id)));
    Json(MissionList { missions: all })
}

static MISSION_COUNTER: std::sync::atomic::AtomicU64 = std::sync::atomic::AtomicU64::new(0);

/// Creates a mission (it does not fly until started).
#[utoipa::path(post, path = "/api/v1/missions", request_body(content = Option<MissionParams>),
    responses((status = 201, body = MissionView), (status = 400, body = ErrorBody)))]
async fn create_mission(State(app): AppState, body: Body) -> ApiResult<Response> {
    let p: MissionParams = body.parse()?;
    let mut cfg = app.cfg.clone();
    if let Some(v) = &p.policy {
        cfg.policy = v.clone();
    }
    let set = |slot: &mut f64, v: Option<f64>| {
        if let Some(v) = v {
            *slot = v;
        }
    };
    set(&mut cfg.max_duration_s, p.max_duration_s);
    set(&mut cfg.pursuer_speed_mps, p.pursuer_speed_mps);
    set(&mut cfg.evader_speed_mps, p.evader_speed_mps);
    set(&mut cfg.altitude_m, p.altitude_m);
    set(&mut cfg.rate_hz, p.rate_hz);
    if let Some(s) = p.seed {
        cfg.seed = s;
    }
    if let Some(s) = &p.start {
        cfg.mission.start = s.clone();
    }
    if let Some(k) = p.episode {
        cfg.mission.episode = k;
    }
    within_limits(
        &app,
        &Flight {
            altitude_m: Some(cfg.altitude_m),
            pursuer_speed_mps: Some(cfg.pursuer_speed_mps),
            evader_speed_mps: Some(cfg.evader_speed_mps),
            max_duration_s: Some(cfg.max_duration_s),
        },
    )?;
    cfg.validate(FsPath::new("mission parameters"))
        .map_err(|e| ApiError::bad_request(e.to_string()))?;
    crate::gateway::starts::resolve_starts(&app.arena, &cfg)
        .map_err(|e| ApiError::bad_request(e.to_string()))?;
    let k = cfg
        .drones
        .iter()
        .filter(|d| d.role == Role::Pursuer)
        .count()
        .saturating_sub(1);
    let policy = app
        .policies
        .get(&app.cfg, p.policy.as_deref(), k)
        .await
        .map_err(|e| ApiError::bad_request(e.to_string()))?;
    let policy = app.flown(policy);
    let now = SystemTime::now()
        .duration_since(UNIX_EPOCH)
        .unwrap_or_default();
    let n = MISSION_COUNTER.fetch_add(1, std::sync::atomic::Ordering::Relaxed);
    let id = format!("mission-{}-{:03}-{n}", now.as_secs(), now.subsec_millis());
    let resolved = MissionParams::resolved(&cfg);
    let entry = MissionEntry {
        id: id.clone(),
        params: resolved,
        cfg,
        policy,
        handle: MissionHandle::with_id(&id).with_lines(app.lines.clone()),
        started: false,
        summary: None,
        error: None,
    };
    let view = mission_view(&entry);
    {
        let mut m = lock(&app.missions);
        m.push(entry);
        forget_old_missions(&mut m, app.cfg.server.max_missions_kept);
    }
    Ok((
        StatusCode::CREATED,
        [(header::LOCATION, format!("/api/v1/missions/{id}"))],
        Json(view),
    )
        .into_response())
}

/// Keeps at most `keep` missions: the oldest that is not flying goes first. A mission is
/// flying from its start until its task has stored a summary or an error.
fn forget_old_missions(m: &mut Vec<MissionEntry>, keep: usize) {
    while m.len() > keep {
        let flying = |e: &MissionEntry| e.started && e.summary.is_none() && e.error.is_none();
        match m.iter().position(|e| !flying(e)) {
            Some(i) => {
                m.remove(i);
            }
            None => break,
        }
    }
}

fn find_mission<T>(
    app: &App,
    id: &str,
    f: impl FnOnce(&mut MissionEntry) -> ApiResult<T>,
) -> ApiResult<T> {
    let mut m = lock(&app.missions);
    let e = m
        .iter_mut()
        .find(|e| e.id == id)
        .ok_or_else(|| ApiError::not_found(format!("no mission '{id}'")))?;
    f(e)
}

#[utoipa::path(get, path = "/api/v1/missions/{id}",
    params(("id" = String, Path, description = "mission id")),
    responses((status = 200, body = MissionView), (status = 404, body = ErrorBody)))]
async fn mission(State(app): AppState, Id(id): Id) -> ApiResult<Json<MissionView>> {
    find_mission(&app, &id, |e| Ok(Json(mission_view(e)))).or_else(|e| {
        trial_views(&app)
            .into_iter()
            .find(|v| v.id == id)
            .map(Json)
            .ok_or(e)
    })
}

/// Starts flying a created mission: connect, take off, pursue, land.
#[utoipa::path(post, path = "/api/v1/missions/{id}/start",
    params(("id" = String, Path, description = "mission id")),
    responses((status = 202, body = MissionView), (status = 404, body = ErrorBody), (status = 409, body = ErrorBody)))]
async fn start_mission(State(app): AppState, Id(id): Id, body: Body) -> ApiResult<Response> {
    body.check()?;
    // One step under the fleet's lock: an emergency stop either refuses this start or
    // stops the mission it starts.
    let (slot, cfg, policy) = {
        let mut m = lock(&app.missions);
        let e = m
            .iter_mut()
            .find(|e| e.id == id)
            .ok_or_else(|| ApiError::not_found(format!("no mission '{id}'")))?;
        if e.started {
            return Err(ApiError::conflict(format!(
                "mission '{id}' was already started"
            )));
        }
        app.fleet.check_preflight()?;
        let slot = app.fleet.begin_mission(&id, &e.handle)?;
        e.started = true;
        (slot, e.cfg.clone(), e.policy.clone())
    };
    let app2 = app.clone();
    let id2 = id.clone();
    tokio::spawn(async move {
        let arena = app2.arena.clone();
        let s = supervise(slot, cfg, arena, policy).await;
        let mut m = lock(&app2.missions);
        if let Some(e) = m.iter_mut().find(|e| e.id == id2) {
            e.error = s.error.clone();
            e.summary = Some(s);
            e.handle.touch();
        }
    });
    let v = find_mission(&app, &id, |e| Ok(mission_view(e)))?;
    Ok((StatusCode::ACCEPTED, Json(v)).into_response())
}

/// Ends the pursuit; the fleet hovers, then lands.
#[utoipa::path(post, path = "/api/v1/missions/{id}/abort",
    params(("id" = String, Path, description = "mission id")),
    responses((status = 202, body = MissionView), (status = 404, body = ErrorBody), (status = 409, body = ErrorBody)))]
async fn abort_mission(State(app): AppState, Id(id): Id, body: Body) -> ApiResult<Response> {
    body.check()?;
    // A campaign's trial is a mission that flies without an entry here: aborting it ends
    // its campaign.
    if let Some((rid, h)) = app.running() {
        if rid == id && find_mission(&app, &id, |_| Ok(())).is_err() {
            h.abort();
            let st = h.state();
            return Ok((
                StatusCode::ACCEPTED,
                Json(
                    serde_json::json!({"id": id, "phase": crate::gateway::serde_name(st.phase),
                    "history": st.history}),
                ),
            )
                .into_response());
        }
    }
    let v = find_mission(&app, &id, |e| Ok(mission_view(e)))?;
    match app.running() {
        Some((rid, h)) if rid == id => {
            h.abort();
            Ok((StatusCode::ACCEPTED, Json(v)).into_response())
        }
        _ => Err(ApiError::conflict(format!("mission '{id}' is not flying"))),
    }
}

fn recordings_dir(app: &App) -> PathBuf {
    app.cfg.recordings_dir.clone()
}

/// A recording's file, for an id that names one; ids are file stems, never paths.
fn recording_path(app: &App, id: &str) -> ApiResult<PathBuf> {
    let ok = !id.is_empty()
        && id.len() <= 128
        && id
            .chars()
            .all(|c| c.is_ascii_alphanumeric() || matches!(c, '-' | '_' | '.'))
        && !id.starts_with('.');
    if !ok {
        return Err(ApiError::bad_request(format!(
            "'{id}' is not a recording id (letters, digits, - _ .)"
        )));
    }
    let p = recordings_dir(app).join(format!("{id}.jsonl"));
    if !p.is_file() {
        return Err(ApiError::not_found(format!("no recording '{id}'")));
    }
    Ok(p)
}

/// One pursuer's decision at one tick, as another policy would have made it.
#[derive(Serialize, ToSchema)]
pub struct CounterfactualDecision {
    step: u64,
    pursuer: String,
    action: Option<u8>,
    /// The APF-A heading that choice gives in the recorded state.
    heading: [f64; 2],
    /// Whether the flown action is the same (when both picked one).
    same_action: Option<bool>,
    heading_diff_deg: f64,
}

#[derive(Serialize, ToSchema)]
pub struct CounterfactualView {
    policy: String,
    flown_policy: Option<String>,
    action_agreement: Option<f64>,
    heading_diff_mean_deg: Option<f64>,
    heading_diff_max_deg: Option<f64>,
    decisions: Vec<CounterfactualDecision>,
}

/// What another policy would have chosen at every tick of a recording (see `dacoop
/// replay`): its action and APF-A heading beside the flown ones. Seconds of inference:
/// with a token set it needs the token, and it runs on the heavy-work thread (one at a
/// time, at a low priority, a bounded queue; beyond it 503 `busy`).
#[utoipa::path(get, path = "/api/v1/recordings/{id}/counterfactual",
    params(("id" = String, Path, description = "recording id"),
           ("policy" = String, Query, description = "a mission's `policy`: default, apf, or a model in the policies directory")),
    responses((status = 200, body = CounterfactualView), (status = 400, body = ErrorBody),
              (status = 401, body = ErrorBody, description = "a token is set and the request lacks it"),
              (status = 404, body = ErrorBody),
              (status = 503, body = ErrorBody, description = "`busy`: replays run one at a time, a few may wait")))]
async fn counterfactual(
    State(app): AppState,
    Id(id): Id,
    req: axum::extract::Request,
) -> ApiResult<Json<CounterfactualView>> {
    let path = recording_path(&app, &id)?;
    let spec = req
        .uri()
        .query()
        .unwrap_or("")
        .split('&')
        .find_map(|kv| kv.strip_prefix("policy="))
        .map(super::percent_decode)
        .ok_or_else(|| ApiError::bad_request("query: policy: missing (?policy=NAME)"))?;
    // Every policy the recording could need: its neighbour count is only known once read.
    // Reading and replaying run on the heavy-work thread (low priority, bounded queue).
    let heavy = app.heavy.ticket()?;
    let read = path.clone();
    let n = heavy
        .run(move || {
            let lines = crate::record::read(&read)?;
            Ok::<_, crate::record::RecordError>(
                lines
                    .iter()
                    .find(|l| l["kind"] == "tick")
                    .and_then(|l| l["pursuers"].as_array().map(Vec::len))
                    .unwrap_or(0),
            )
        })?
        .await?
        .map_err(|e| ApiError::bad_request(e.to_string()))?;
    let policy = app
        .policies
        .get(&app.cfg, Some(&spec), n.saturating_sub(1))
        .await
        .map_err(|e| ApiError::bad_request(e.to_string()))?;
    let (report, decisions) = heavy
        .run(move || crate::counterfactual::replay(&path, policy.as_ref(), None, 0))?
        .await?
        .map_err(|e| ApiError::bad_request(e.to_string()))?;
    Ok(Json(CounterfactualView {
        policy: report.policy,
        flown_policy: report.flown_policy,
        action_agreement: report.action_agreement,
        heading_diff_mean_deg: report.heading_diff_mean_deg,
        heading_diff_max_deg: report.heading_diff_max_deg,
        decisions: decisions
            .into_iter()
            .map(|d| CounterfactualDecision {
                step: d.step,
                pursuer: d.pursuer,
                action: d.counterfactual.action,
                heading: d.counterfactual.heading,
                same_action: d.same_action,
                heading_diff_deg: d.heading_diff_deg,
            })
            .collect(),
    }))
}

#[utoipa::path(get, path = "/api/v1/recordings", responses((status = 200, body = RecordingList)))]
async fn recordings(State(app): AppState) -> ApiResult<Json<RecordingList>> {
    let dir = recordings_dir(&app);
    let known: Vec<String> = lock(&app.missions).iter().map(|e| e.id.clone()).collect();
    let mut out = Vec::new();
    if let Ok(rd) = std::fs::read_dir(&dir) {
        for e in rd.flatten() {
            let p = e.path();
            if p.extension().and_then(|x| x.to_str()) != Some("jsonl") {
                continue;
            }
            let Some(id) = p.file_stem().and_then(|x| x.to_str()).map(String::from) else {
                continue;
            };
            let Ok(meta) = e.metadata() else { continue };
            let modified = meta
                .modified()
                .ok()
                .and_then(|t| t.duration_since(UNIX_EPOCH).ok())
                .map_or(0.0, |d| d.as_secs_f64());
            let mcap = p.with_extension("mcap");
            out.push(RecordingView {
                mission: known.contains(&id).then(|| id.clone()),
                mcap_bytes: std::fs::metadata(&mcap).ok().map(|m| m.len()),
                id,
                bytes: meta.len(),
                modified_unix_s: modified,
            });
        }
    }
    out.sort_by(|a, b| b.modified_unix_s.total_cmp(&a.modified_unix_s));
    Ok(Json(RecordingList { recordings: out }))
}

/// The recording as JSON lines.
#[utoipa::path(get, path = "/api/v1/recordings/{id}",
    params(("id" = String, Path, description = "recording id")),
    responses((status = 200, content_type = "application/x-ndjson", body = String),
              (status = 400, body = ErrorBody), (status = 404, body = ErrorBody)))]
async fn recording(State(app): AppState, Id(id): Id) -> ApiResult<Response> {
    let p = recording_path(&app, &id)?;
    let bytes = tokio::fs::read(&p)
        .await
        .map_err(|e| ApiError::not_found(format!("recording '{id}': {e}")))?;
    Ok((
        [
            (header::CONTENT_TYPE, "application/x-ndjson".to_string()),
            (
                header::CONTENT_DISPOSITION,
                format!("attachment; filename=\"{id}.jsonl\""),
            ),
        ],
        bytes,
    )
        .into_response())
}

/// The recording's MCAP copy, for Foxglove and other robotics tools (written beside the
/// lines while the mission flies; up to its last flush while it still does).
#[utoipa::path(get, path = "/api/v1/recordings/{id}/mcap",
    params(("id" = String, Path, description = "recording id")),
    responses((status = 200, content_type = "application/octet-stream", body = String),
              (status = 400, body = ErrorBody), (status = 404, body = ErrorBody)))]
async fn recording_mcap(State(app): AppState, Id(id): Id) -> ApiResult<Response> {
    let p = recording_path(&app, &id)?.with_extension("mcap");
    let bytes = tokio::fs::read(&p).await.map_err(|_| {
        ApiError::not_found(format!(
            "recording '{id}' has no MCAP copy (recorded with [recording] mcap = false, or \
             before it): `dacoop export {id}.jsonl --mcap` makes one"
        ))
    })?;
    Ok((
        [
            (header::CONTENT_TYPE, "application/octet-stream".to_string()),
            (
                header::CONTENT_DISPOSITION,
                format!("attachment; filename=\"{id}.mcap\""),
            ),
        ],
        bytes,
    )
        .into_response())
}

#[utoipa::path(delete, path = "/api/v1/recordings/{id}",
    params(("id" = String, Path, description = "recording id")),
    responses((status = 204), (status = 404, body = ErrorBody), (status = 409, body = ErrorBody)))]
async fn delete_recording(State(app): AppState, Id(id): Id) -> ApiResult<Response> {
    let p = recording_path(&app, &id)?;
    if app.running().is_some_and(|(r, _)| r == id) {
        return Err(ApiError::conflict(format!(
            "recording '{id}' belongs to the mission flying now"
        )));
    }
    std::fs::remove_file(&p).map_err(|e| {
        ApiError::new(
            StatusCode::CONFLICT,
            format!("cannot delete recording '{id}': {e}"),
        )
    })?;
    // Its MCAP copy goes with it (there may be none).
    let _ = std::fs::remove_file(p.with_extension("mcap"));
    Ok(StatusCode::NO_CONTENT.into_response())
}
