//! The web side of `dacoop serve`: the REST API under `/api/v1` (with its OpenAPI
//! document generated from these handlers), the live stream (Server-Sent Events) and the
//! embedded dashboard.
//!
//! Owns: HTTP, access control, the list of missions and which one runs. Must not touch:
//! the mission logic itself (`gateway::fly_mission`), wire protocols. See docs/api.md.

mod accept;
mod api;
mod callers;
mod campaigns;
pub mod foxglove;
mod heavy;
mod live;
pub mod load;
mod peers;
mod policies;
pub mod sim;
mod views;

use std::collections::HashMap;
use std::net::SocketAddr;
use std::sync::{Arc, Mutex, OnceLock};
use std::time::{Duration, Instant};

use axum::extract::{DefaultBodyLimit, Request, State};
use axum::http::{header, Method, StatusCode};
use axum::middleware::Next;
use axum::response::{IntoResponse, Response};
use axum::Router;
use serde::Serialize;
use utoipa::ToSchema;

use crate::arena::Arena;
use crate::gateway::config::GatewayConfig;
use crate::gateway::{Fleet, MissionHandle, MissionSummary};
use crate::policy::Policy;

pub use accept::{SCREENED_CONNECTIONS, SCREEN_TIMEOUT, SPARE_CONNECTIONS};
pub use api::MissionParams;
pub use callers::Allowed;
pub use live::LiveFrame;
pub use views::DroneView;

/// Largest request body accepted (bytes).
pub const MAX_BODY: usize = 64 * 1024;

/// Why the server could not start.
#[derive(Debug, thiserror::Error)]
pub enum ServerError {
    #[error(
        "refusing to serve on {0} without a token: bound beyond loopback, every mutating request \
         needs one (--token, DACOOP_TOKEN or [server] token)"
    )]
    NoToken(SocketAddr),
    #[error(
        "refusing to serve the Foxglove live view on {0} without a token: beyond loopback every \
         viewer needs one (--token, DACOOP_TOKEN or [server] token)"
    )]
    NoFoxgloveToken(SocketAddr),
    #[error("cannot listen on {addr}: {source}")]
    Bind {
        addr: SocketAddr,
        source: std::io::Error,
    },
}

/// An error answered as JSON: `{"error": {"code", "message"}}`.
#[derive(Debug)]
pub struct ApiError {
    pub status: StatusCode,
    pub code: &'static str,
    pub message: String,
}

/// The body of every error response.
#[derive(Serialize, ToSchema)]
pub struct ErrorBody {
    pub error: ErrorDetail,
}

#[derive(Serialize, ToSchema)]
pub struct ErrorDetail {
    /// `bad_request`, `unauthorized`, `forbidden` (a foreign `Host` or `Origin`),
    /// `not_found`, `method_not_allowed`, `conflict`, `emergency_stop_latched`,
    /// `landing_unconfirmed`, `shutting_down`, `vehicle_lost` (409), `payload_too_large`,
    /// `unsupported_media_type`, `unavailable` (503: the server is at its connection
    /// limit) or `busy` (503: heavy work is queued to its bound).
    pub code: String,
    pub message: String,
}

impl ApiError {
    pub fn new(status: StatusCode, message: impl Into<String>) -> ApiError {
        let code = match status {
            StatusCode::BAD_REQUEST => "bad_request",
            StatusCode::UNAUTHORIZED => "unauthorized",
            StatusCode::FORBIDDEN => "forbidden",
            StatusCode::NOT_FOUND => "not_found",
            StatusCode::METHOD_NOT_ALLOWED => "method_not_allowed",
            StatusCode::CONFLICT => "conflict",
            StatusCode::PAYLOAD_TOO_LARGE => "payload_too_large",
            StatusCode::UNSUPPORTED_MEDIA_TYPE => "unsupported_media_type",
            StatusCode::SERVICE_UNAVAILABLE => "unavailable",
            s if s.is_client_error() => "bad_request",
            _ => "internal",
        };
        ApiError {
            status,
            code,
            message: message.into(),
        }
    }
    /// An error whose code is not the status's usual one (e.g. 409
    /// `emergency_stop_latched`).
    pub fn with_code(
        status: StatusCode,
        code: &'static str,
        message: impl Into<String>,
    ) -> ApiError {
        ApiError {
            status,
            code,
            message: message.into(),
        }
    }
    pub fn bad_request(m: impl Into<String>) -> ApiError {
        ApiError::new(StatusCode::BAD_REQUEST, m)
    }
    pub fn not_found(m: impl Into<String>) -> ApiError {
        ApiError::new(StatusCode::NOT_FOUND, m)
    }
    pub fn conflict(m: impl Into<String>) -> ApiError {
        ApiError::new(StatusCode::CONFLICT, m)
    }
}

impl IntoResponse for ApiError {
    fn into_response(self) -> Response {
        let body = ErrorBody {
            error: ErrorDetail {
                code: self.code.into(),
                message: self.message,
            },
        };
        (self.status, axum::Json(body)).into_response()
    }
}

/// One mission the server knows of.
pub(crate) struct MissionEntry {
    pub id: String,
    pub params: MissionParams,
    pub cfg: GatewayConfig,
    pub policy: Arc<dyn Policy>,
    pub handle: MissionHandle,
    pub started: bool,
    pub summary: Option<MissionSummary>,
    pub error: Option<String>,
}

/// Everything the handlers share.
pub struct App {
    pub(crate) cfg: GatewayConfig,
    pub(crate) arena: Arc<Arena>,
    pub(crate) fleet: Arc<Fleet>,
    pub(crate) missions: Mutex<Vec<MissionEntry>>,
    pub(crate) token: Option<String>,
    pub(crate) started: Instant,
    pub(crate) rates: Mutex<HashMap<String, f64>>,
    pub(crate) live: tokio::sync::broadcast::Sender<Arc<str>>,
    /// The `Host`s and origins answered; set once the server listens.
    pub(crate) allowed: OnceLock<Allowed>,
    /// Policies loaded for missions, shared by every mission that names the same model.
    pub(crate) policies: policies::Cache,
    /// Campaigns started over the API, oldest first.
    pub(crate) campaigns: Mutex<Vec<campaigns::CampaignEntry>>,
    /// Every mission's recording lines as they are written (for the Foxglove live view).
    pub(crate) lines: tokio::sync::broadcast::Sender<Arc<serde_json::Value>>,
    /// `serve --sim`'s simulated fleet and fault switches (see [`sim`]).
    pub(crate) sim: OnceLock<sim::SimControl>,
    /// Where heavy GETs (counterfactual replays) run: one low-priority thread, a bounded
    /// queue.
    pub(crate) heavy: heavy::Pool,
    /// Live streams held per client (`[server] max_live_streams_per_client`).
    pub(super) streams: Arc<peers::PerClient>,
}

impl App {
    /// The server state for a connected fleet. `cfg` is the fleet's config (URIs as
    /// connected).
    pub fn new(
        cfg: GatewayConfig,
        arena: Arc<Arena>,
        fleet: Arc<Fleet>,
        token: Option<String>,
    ) -> Arc<App> {
        Arc::new(App {
            cfg,
            arena,
            fleet,
            missions: Mutex::new(Vec::new()),
            token,
            started: Instant::now(),
            rates: Mutex::new(HashMap::new()),
            live: tokio::sync::broadcast::channel(4).0,
            allowed: OnceLock::new(),
            policies: policies::Cache::default(),
            campaigns: Mutex::new(Vec::new()),
            lines: tokio::sync::broadcast::channel(256).0,
            sim: OnceLock::new(),
            heavy: heavy::Pool::new(heavy::QUEUE),
            streams: Arc::default(),
        })
    }

    /// Serves `serve --sim`'s endpoints for this simulated fleet, and wraps every
    /// mission's policy in its stall switch (`POST /api/v1/sim/faults`). Once.
    pub fn attach_sim(&self, fleet: Arc<crate::sim::fleet::SimFleet>) {
        let _ = self.sim.set(sim::SimControl {
            fleet,
            stall: crate::sim::stall::Stall::new(),
        });
    }

    /// The policy a mission flies: `policy`, in the stall switch with `--sim`.
    pub(crate) fn flown(&self, policy: Arc<dyn Policy>) -> Arc<dyn Policy> {
        match self.sim.get() {
            Some(c) => Arc::new(crate::sim::stall::Stallable {
                inner: policy,
                stall: c.stall.clone(),
            }),
            None => policy,
        }
    }

    /// Answers requests addressed to `addr` (and the configured `[server] hosts`) from
    /// now on; before this every request gets 403. [`serve`] calls it once bound; an
    /// in-process router (tests) calls it with the address its requests name.
    pub fn listening_on(&self, addr: SocketAddr) {
        let _ = self
            .allowed
            .set(Allowed::for_bind(addr, &self.cfg.server.hosts));
    }

    /// The flying mission's id and handle, if one is flying.
    pub fn running(&self) -> Option<(String, MissionHandle)> {
        self.fleet.running()
    }

    /// Motors off on every drone now, and the flying mission (if any) ends; latched.
    pub fn emergency_stop(&self) {
        self.fleet.emergency_stop();
    }

    /// Whether an emergency stop is latched (see `DELETE /api/v1/emergency-stop`).
    pub fn estop_latched(&self) -> bool {
        self.fleet.emergency_stop_latched()
    }

    /// Aborts the flying mission, if any, and waits until it has ended (landed).
    pub async fn shutdown(&self) {
        self.fleet.abort_mission().await;
    }
}

pub(crate) fn lock<T>(m: &Mutex<T>) -> std::sync::MutexGuard<'_, T> {
    m.lock().unwrap_or_else(|p| p.into_inner())
}

/// The whole HTTP service: API, live stream, dashboard; the OpenAPI document is served at
/// `/api/v1/openapi.json`.
pub fn router(app: Arc<App>) -> Router {
    let (api, doc) = routes().split_for_parts();
    let doc_json: Arc<str> = serde_json::to_string_pretty(&doc)
        .unwrap_or_else(|_| "{}".into())
        .into();
    let api = api.route(
        "/api/v1/openapi.json",
        axum::routing::get(move || {
            let d = doc_json.clone();
            async move { ([(header::CONTENT_TYPE, "application/json")], d.to_string()) }
        }),
    );
    api.route("/", axum::routing::get(dashboard_index))
        .route("/app.js", axum::routing::get(dashboard_js))
        .route("/style.css", axum::routing::get(dashboard_css))
        .fallback(fallback)
        .method_not_allowed_fallback(method_not_allowed)
        .layer(axum::middleware::from_fn_with_state(app.clone(), access))
        .layer(DefaultBodyLimit::max(MAX_BODY))
        .layer(axum::middleware::from_fn_with_state(
            app.clone(),
            callers::check,
        ))
        .with_state(app)
}

/// On a spare connection (the server at its connection limit): the operator's safety
/// commands only (the emergency stop, land, abort).
async fn spare_only(State(max): State<usize>, req: Request, next: Next) -> Response {
    if accept::is_safety_route(
        req.method().as_str().as_bytes(),
        req.uri().path().as_bytes(),
    ) {
        return next.run(req).await;
    }
    ApiError::new(
        StatusCode::SERVICE_UNAVAILABLE,
        format!(
            "the server is at its connection limit ([server] max_connections = {max}); this \
             connection answers the safety commands only (emergency stop, land, abort)"
        ),
    )
    .into_response()
}

/// Builds the live frames and the rate counters (what [`serve`] runs beside the router).
pub async fn live_producer(app: Arc<App>) {
    live::produce(app).await
}

/// One drone's state as `GET /api/v1/fleet/{name}` shows it (`i` in config order).
pub fn drone_state(app: &App, i: usize) -> DroneView {
    views::drone_view(app, i)
}

/// The OpenAPI document, as served.
pub fn openapi() -> utoipa::openapi::OpenApi {
    routes().split_for_parts().1
}

/// Every route of the API with its OpenAPI description: the REST API's own, the live
/// stream, campaigns, the simulated fleet's faults.
fn routes() -> utoipa_axum::router::OpenApiRouter<Arc<App>> {
    let r = api::routes().routes(utoipa_axum::routes!(live::live));
    sim::routes(campaigns::routes(r))
}

async fn fallback(req: Request) -> ApiError {
    ApiError::not_found(format!("no route {} {}", req.method(), req.uri().path()))
}

async fn method_not_allowed(req: Request) -> ApiError {
    ApiError::new(
        StatusCode::METHOD_NOT_ALLOWED,
        format!("{} is not allowed on {}", req.method(), req.uri().path()),
    )
}

/// GETs that cost seconds of CPU (a counterfactual replay runs a policy over a whole
/// recording): with a token set they need it, like every mutation.
fn heavy_get(path: &str) -> bool {
    path.starts_with("/api/v1/recordings/") && path.ends_with("/counterfactual")
}

/// Mutating requests, heavy GETs and the live stream need the token, when one is
/// configured.
async fn access(State(app): State<Arc<App>>, req: Request, next: Next) -> Response {
    let Some(token) = &app.token else {
        return next.run(req).await;
    };
    let path = req.uri().path();
    let live = path == "/api/v1/live";
    let reads = matches!(*req.method(), Method::GET | Method::HEAD);
    if reads && !live && !heavy_get(path) {
        return next.run(req).await;
    }
    let bearer = req
        .headers()
        .get(header::AUTHORIZATION)
        .and_then(|v| v.to_str().ok())
        .and_then(|v| v.strip_prefix("Bearer "))
        .map(str::to_owned);
    let query = live
        .then(|| {
            req.uri().query().and_then(|q| {
                q.split('&')
                    .find_map(|kv| kv.strip_prefix("token=").map(percent_decode))
            })
        })
        .flatten();
    let ok = [bearer, query]
        .iter()
        .flatten()
        .any(|t| constant_time_eq(t.as_bytes(), token.as_bytes()));
    if ok {
        next.run(req).await
    } else {
        ApiError::new(
            StatusCode::UNAUTHORIZED,
            "this request needs the server's token: Authorization: Bearer <token>",
        )
        .into_response()
    }
}

/// `%XX` escapes and `+` of a query value, decoded (invalid escapes are kept as they are).
fn percent_decode(v: &str) -> String {
    let hex = |c: u8| (c as char).to_digit(16).map(|d| d as u8);
    let b = v.as_bytes();
    let mut out = Vec::with_capacity(b.len());
    let mut i = 0;
    while i < b.len() {
        match (
            b[i],
            b.get(i + 1).copied().and_then(hex),
            b.get(i + 2).copied().and_then(hex),
        ) {
            (b'%', Some(h), Some(l)) => {
                out.push(h * 16 + l);
                i += 3;
                continue;
            }
            (b'+', _, _) => out.push(b' '),
            (c, _, _) => out.push(c),
        }
        i += 1;
    }
    String::from_utf8_lossy(&out).into_owned()
}

fn constant_time_eq(a: &[u8], b: &[u8]) -> bool {
    a.len() == b.len() && a.iter().zip(b).fold(0u8, |acc, (x, y)| acc | (x ^ y)) == 0
}

async fn dashboard_index() -> impl IntoResponse {
    (
        [
            (header::CONTENT_TYPE, "text/html; charset=utf-8"),
            (header::CACHE_CONTROL, "no-cache"),
        ],
        include_str!("../../web/index.html"),
    )
}

async fn dashboard_js() -> impl IntoResponse {
    (
        [
            (header::CONTENT_TYPE, "text/javascript; charset=utf-8"),
            (header::CACHE_CONTROL, "no-cache"),
        ],
        include_str!("../../web/app.js"),
    )
}

async fn dashboard_css() -> impl IntoResponse {
    (
        [
            (header::CONTENT_TYPE, "text/css; charset=utf-8"),
            (header::CACHE_CONTROL, "no-cache"),
        ],
        include_str!("../../web/style.css"),
    )
}

/// Binds `addr` (refusing a non-loopback address without a token) and serves until
/// `shutdown` resolves. Returns the bound address through `bound` as soon as it listens.
///
/// At most `[server] max_connections` connections are served at once, at most
/// `[server] max_connections_per_client` of them from one client, each closed when a
/// request's header takes longer than `[server] header_timeout_s`. A connection beyond
/// either limit is read first (within [`SCREEN_TIMEOUT`]) and served only if it is
/// `POST /api/v1/emergency-stop`; anything else gets 503 (see `accept`).
pub async fn serve(
    app: Arc<App>,
    addr: SocketAddr,
    bound: tokio::sync::oneshot::Sender<SocketAddr>,
    shutdown: impl std::future::Future<Output = ()> + Send + 'static,
) -> Result<(), ServerError> {
    if !addr.ip().is_loopback() && app.token.is_none() {
        return Err(ServerError::NoToken(addr));
    }
    let listener = tokio::net::TcpListener::bind(addr)
        .await
        .map_err(|source| ServerError::Bind { addr, source })?;
    let local = listener
        .local_addr()
        .map_err(|source| ServerError::Bind { addr, source })?;
    app.listening_on(local);
    let _ = bound.send(local);
    let producer = tokio::spawn(live::produce(app.clone()));
    // Live streams never end on their own, so shutting down does not wait for clients:
    // dropping the accept loop drops (aborts) every connection.
    tokio::select! {
        _ = accept_loop(app, listener) => {}
        _ = shutdown => {}
    }
    producer.abort();
    Ok(())
}

async fn accept_loop(app: Arc<App>, listener: tokio::net::TcpListener) {
    let limits = accept::Limits {
        max: app.cfg.server.max_connections,
        per_client: app.cfg.server.max_connections_per_client,
        header_timeout: Duration::from_secs_f64(app.cfg.server.header_timeout_s),
        trusted_proxies: app.cfg.server.trusted_proxies.clone().into(),
    };
    let full = router(app.clone());
    let spare = router(app).layer(axum::middleware::from_fn_with_state(limits.max, spare_only));
    accept::run(listener, limits, full, spare).await
}

#[cfg(test)]
mod tests {
    #[test]
    fn counterfactual_replays_are_the_heavy_gets() {
        assert!(super::heavy_get("/api/v1/recordings/m-1/counterfactual"));
        assert!(!super::heavy_get("/api/v1/recordings/m-1"));
        assert!(!super::heavy_get("/api/v1/recordings/m-1/mcap"));
        assert!(!super::heavy_get("/api/v1/fleet"));
    }

    #[test]
    fn query_tokens_are_percent_decoded() {
        assert_eq!(super::percent_decode("a%2Bb%20c+d"), "a+b c d");
        assert_eq!(super::percent_decode("%zz%4"), "%zz%4");
        assert_eq!(super::percent_decode("é%C3%A9"), "éé");
    }
}
