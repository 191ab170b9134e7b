//! The campaign endpoints: start a campaign (N trials back to back from reset starts),
//! list them, follow one's report, abort it. The flying is `campaign::run`'s.

use std::sync::Arc;

use axum::extract::State;
use axum::http::{header, StatusCode};
use axum::response::{IntoResponse, Response};
use axum::Json;
use serde::{Deserialize, Serialize};
use utoipa::ToSchema;

use super::views::{Body, Id};
use super::{lock, ApiError, App};
use crate::campaign::{self, CampaignHandle, Report, Spec, Status};
use crate::control::Role;
use crate::validate::VehicleModel;

type AppState = State<Arc<App>>;
type ApiResult<T> = Result<T, ApiError>;

/// A campaign to fly.
#[derive(Debug, Clone, Deserialize, Default, ToSchema)]
#[serde(deny_unknown_fields)]
pub struct CampaignParams {
    /// How many trials (1 to 1000); trial k flies from the start of `dacoop validate
    /// --seed SEED` episode k.
    pub trials: Option<u32>,
    /// Default: the configuration's `seed`.
    pub seed: Option<u64>,
    /// As a mission's `policy`.
    pub policy: Option<String>,
    /// The vehicle model of the second prediction: `lagged` (default: the simulated
    /// fleet's vehicles) or `ideal`.
    pub vehicle: Option<String>,
}

/// A campaign as listed: where it is and its counts so far.
#[derive(Serialize, ToSchema)]
pub struct CampaignBrief {
    id: String,
    /// `predicting`, `flying`, `landing`, then `completed`, `aborted`, `failed` or
    /// `emergency_stopped`.
    status: String,
    trials_planned: u32,
    /// Trials flown to an outcome, and of those, captured.
    trials: usize,
    successes: usize,
    /// The trial flying now, while flying.
    current_trial: Option<u32>,
}

#[derive(Serialize, ToSchema)]
pub struct CampaignList {
    campaigns: Vec<CampaignBrief>,
}

/// A campaign the server started: its handle, and the parameters its trials fly with
/// (each its own episode).
#[derive(Clone)]
pub(crate) struct CampaignEntry {
    pub handle: CampaignHandle,
    pub trial_params: super::api::MissionParams,
}

/// The campaign not yet over, if any (at most one flies: it holds the fleet).
pub(super) fn flying(app: &App) -> Option<CampaignBrief> {
    lock(&app.campaigns)
        .iter()
        .rev()
        .map(|c| &c.handle)
        .find(|h| !h.status().is_final())
        .map(brief)
}

fn brief(h: &CampaignHandle) -> CampaignBrief {
    h.with_report(|r| CampaignBrief {
        id: r.id.clone(),
        status: crate::gateway::serde_name(r.status),
        trials_planned: r.trials_planned,
        trials: r.rates.counted,
        successes: r.rates.successes,
        current_trial: (r.status == Status::Flying)
            .then(|| {
                r.trials
                    .iter()
                    .find(|t| t.outcome.is_none())
                    .map(|t| t.trial)
            })
            .flatten(),
    })
}

pub(super) fn routes(
    r: utoipa_axum::router::OpenApiRouter<Arc<App>>,
) -> utoipa_axum::router::OpenApiRouter<Arc<App>> {
    use utoipa_axum::routes;
    r.routes(routes!(campaigns, create_campaign))
        .routes(routes!(campaign))
        .routes(routes!(abort_campaign))
}

#[utoipa::path(get, path = "/api/v1/campaigns", responses((status = 200, body = CampaignList)))]
async fn campaigns(State(app): AppState) -> Json<CampaignList> {
    let c = lock(&app.campaigns);
    Json(CampaignList {
        campaigns: c.iter().rev().map(|c| brief(&c.handle)).collect(),
    })
}

static COUNTER: std::sync::atomic::AtomicU64 = std::sync::atomic::AtomicU64::new(0);

/// Starts a campaign: the validator predicts every trial (ideal and modelled vehicles),
/// then the fleet flies them back to back (position, pursue, hover, next) and lands.
/// Refused while a mission or another campaign flies, or a hold is latched.
#[utoipa::path(post, path = "/api/v1/campaigns", request_body(content = CampaignParams),
    responses((status = 202, description = "the report so far (see GET /campaigns/{id})", body = Report),
        (status = 400, body = super::ErrorBody), (status = 409, body = super::ErrorBody)))]
async fn create_campaign(State(app): AppState, body: Body) -> ApiResult<Response> {
    let p: CampaignParams = body.parse()?;
    let trials = p
        .trials
        .ok_or_else(|| ApiError::bad_request("body: trials: missing (how many trials to fly)"))?;
    let mut cfg = app.cfg.clone();
    if let Some(v) = &p.policy {
        cfg.policy = v.clone();
    }
    if let Some(s) = p.seed {
        cfg.seed = s;
    }
    let vehicle = match p.vehicle.as_deref().unwrap_or("lagged") {
        "lagged" => VehicleModel::lagged(&crate::loopback::tuning(&cfg)),
        "ideal" => VehicleModel::ideal(),
        other => {
            return Err(ApiError::bad_request(format!(
                "body: vehicle: '{other}' is not a vehicle model (lagged or ideal)"
            )))
        }
    };
    let spec = Spec {
        trials,
        seed: cfg.seed,
        vehicle,
    };
    campaign::check(&app.arena, &cfg, &spec).map_err(|e| ApiError::bad_request(e.to_string()))?;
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
    let now = std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .unwrap_or_default();
    let n = COUNTER.fetch_add(1, std::sync::atomic::Ordering::Relaxed);
    let id = format!("campaign-{}-{:03}-{n}", now.as_secs(), now.subsec_millis());
    let handle = CampaignHandle::new(&id, &policy.describe(), &spec).with_lines(app.lines.clone());
    // The claim is made here, so that a busy fleet is a 409 now, not a failed campaign.
    app.fleet.check_preflight()?;
    let slot = app
        .fleet
        .begin_mission(&campaign::report::trial_id(&id, 0), handle.first_trial())?;
    // Each trial flies from its own reset start (its episode is set where it is shown).
    let trial_params = super::api::MissionParams {
        start: Some(crate::gateway::config::Start::Reset),
        episode: None,
        ..super::api::MissionParams::resolved(&cfg)
    };
    {
        let mut c = lock(&app.campaigns);
        c.push(CampaignEntry {
            handle: handle.clone(),
            trial_params,
        });
        let keep = app.cfg.server.max_missions_kept;
        while c.len() > keep {
            match c.iter().position(|c| c.handle.status().is_final()) {
                Some(i) => {
                    c.remove(i);
                }
                None => break,
            }
        }
    }
    let arena = app.arena.clone();
    let h = handle.clone();
    tokio::spawn(async move {
        campaign::run(slot, cfg, arena, policy, spec, h, |_| {}).await;
    });
    let report = handle.report();
    Ok((
        StatusCode::ACCEPTED,
        [(header::LOCATION, format!("/api/v1/campaigns/{id}"))],
        Json(report),
    )
        .into_response())
}

fn find(app: &App, id: &str) -> ApiResult<CampaignHandle> {
    lock(&app.campaigns)
        .iter()
        .find(|c| c.handle.id() == id)
        .map(|c| c.handle.clone())
        .ok_or_else(|| ApiError::not_found(format!("no campaign '{id}'")))
}

/// A campaign's report: every trial (flown, or planned) beside its two predictions, the
/// rates of the trials flown with 95 % intervals, and the predictions' rates over the
/// same trials.
#[utoipa::path(get, path = "/api/v1/campaigns/{id}",
    params(("id" = String, Path, description = "campaign id")),
    responses((status = 200, body = Report), (status = 404, body = super::ErrorBody)))]
async fn campaign(State(app): AppState, Id(id): Id) -> ApiResult<Json<Report>> {
    Ok(Json(find(&app, &id)?.report()))
}

/// Ends a campaign: the trial flying now is aborted and the fleet lands; no other trial
/// starts.
#[utoipa::path(post, path = "/api/v1/campaigns/{id}/abort",
    params(("id" = String, Path, description = "campaign id")),
    responses((status = 202, body = Object), (status = 404, body = super::ErrorBody),
        (status = 409, body = super::ErrorBody)))]
async fn abort_campaign(State(app): AppState, Id(id): Id, body: Body) -> ApiResult<Response> {
    body.check()?;
    let h = find(&app, &id)?;
    if h.status().is_final() {
        return Err(ApiError::conflict(format!("campaign '{id}' is over")));
    }
    h.abort();
    Ok((StatusCode::ACCEPTED, Json(h.report())).into_response())
}
