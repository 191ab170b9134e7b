//! What the server's route files share: the request extractors whose rejections are JSON
//! errors, and the views of a drone and of the mocap that the REST API, the live stream and
//! the Foxglove live view all show.
//!
//! Owns: those types. Must not touch: routes (each route file owns its own).

use std::time::Instant;

use axum::body::Bytes;
use axum::extract::{FromRequest, FromRequestParts, Request};
use axum::http::request::Parts;
use serde::de::DeserializeOwned;
use serde::Serialize;
use utoipa::ToSchema;

use super::{lock, ApiError, App};
use crate::control::Role;

type ApiResult<T> = Result<T, ApiError>;

/// A request body: empty, or JSON (the content type was checked before the handler, in
/// `callers`).
pub(super) struct Body(Bytes);

impl<S: Send + Sync> FromRequest<S> for Body {
    type Rejection = ApiError;
    async fn from_request(req: Request, state: &S) -> Result<Self, ApiError> {
        let bytes = Bytes::from_request(req, state)
            .await
            .map_err(|r| ApiError::new(r.status(), r.body_text()))?;
        Ok(Body(bytes))
    }
}

impl Body {
    /// The body as `T`; an empty body is `T::default()`.
    pub(super) fn parse<T: DeserializeOwned + Default>(&self) -> ApiResult<T> {
        if self.0.iter().all(u8::is_ascii_whitespace) {
            return Ok(T::default());
        }
        let de = &mut serde_json::Deserializer::from_slice(&self.0);
        let v: T = serde_path_to_error::deserialize(de).map_err(|e| {
            let path = e.path().to_string();
            let inner = e.into_inner();
            if path == "." || path.is_empty() {
                ApiError::bad_request(format!("body: {inner}"))
            } else {
                ApiError::bad_request(format!("body: {path}: {inner}"))
            }
        })?;
        Ok(v)
    }

    /// A body the handler does not use: empty, or JSON.
    pub(super) fn check(&self) -> ApiResult<()> {
        self.parse::<Option<serde_json::Value>>().map(|_| ())
    }
}

/// The last path segment's parameter (a drone name, mission or recording id).
pub(super) struct Id(pub(super) String);

impl<S: Send + Sync> FromRequestParts<S> for Id {
    type Rejection = ApiError;
    async fn from_request_parts(parts: &mut Parts, state: &S) -> Result<Self, ApiError> {
        let axum::extract::Path(v) =
            axum::extract::Path::<String>::from_request_parts(parts, state)
                .await
                .map_err(|r| ApiError::bad_request(r.body_text()))?;
        Ok(Id(v))
    }
}

/// One drone: its link and its mocap body.
#[derive(Serialize, ToSchema)]
pub struct DroneView {
    pub(super) name: String,
    /// `pursuer`, `evader` or `evader-tracked`.
    pub(super) role: String,
    pub(super) link: Option<String>,
    pub(super) body: String,
    pub(super) connected: bool,
    /// 1 when heard within 0.2 s, falling to 0 at the link-loss timeout.
    pub(super) link_quality: f64,
    pub(super) battery_v: Option<f64>,
    pub(super) mode: Option<String>,
    pub(super) armed: Option<bool>,
    pub(super) airborne: Option<bool>,
    pub(super) position: Option<[f64; 3]>,
    pub(super) pose_age_ms: Option<f64>,
    pub(super) pose_rate_hz: f64,
    pub(super) packets_in: u64,
    pub(super) packets_out: u64,
    pub(super) packets_dropped: u64,
    /// Well-formed packets from someone other than this drone, ignored.
    pub(super) packets_rejected: u64,
    /// Set while the drone is lost to the mission (its vehicle failsafed, disarmed,
    /// landed on its own, or its safety pilot took it): the gateway sends it nothing
    /// until an operator takes it off on its own.
    pub(super) lost: Option<LostView>,
}

/// Why a drone is lost to the mission, in its vehicle's words.
#[derive(Serialize, ToSchema)]
pub struct LostView {
    /// `pilot_takeover`, `failsafe` (a Crazyflie's tumble too), `disarmed`, `landed`,
    /// `motors_cut`, `crashed`, or `battery` (below `[safety] land_battery_v` in flight:
    /// the gateway landed it).
    pub(super) kind: String,
    /// As an operator reads it: `pilot_takeover`, `failsafe: offboard loss`, ...
    pub(super) reason: String,
    /// What the vehicle itself said: its mode and last warning, or its supervisor's state.
    pub(super) words: String,
}

#[derive(Serialize, ToSchema)]
pub struct MocapView {
    pub(super) uri: String,
    pub(super) frames: u64,
    pub(super) rate_hz: f64,
    /// Malformed packets and refused poses (NaN, out of range), counted and dropped.
    pub(super) dropped: u64,
    /// Well-formed packets from a source other than the mocap server, ignored.
    pub(super) rejected: u64,
}

pub(super) fn drone_view(app: &App, i: usize) -> DroneView {
    let d = &app.cfg.drones[i];
    let tel = app.fleet.link(&d.name).map(|l| l.telemetry());
    let pose = app.fleet.pose(&d.name);
    let now = Instant::now();
    let loss = app.cfg.safety.link_loss_s;
    let quality = tel.as_ref().map_or(0.0, |t| t.quality(loss));
    let tracked = d.role == Role::EvaderTracked;
    DroneView {
        name: d.name.clone(),
        role: crate::gateway::serde_name(d.role),
        link: d.link.clone(),
        body: d.body().to_string(),
        connected: tel.as_ref().is_some_and(|t| t.connected) || tracked,
        link_quality: if tracked { 1.0 } else { quality },
        battery_v: tel.as_ref().and_then(|t| t.battery_v),
        mode: tel
            .as_ref()
            .map(|t| t.mode.clone())
            .filter(|m| !m.is_empty()),
        armed: tel.as_ref().map(|t| t.armed),
        airborne: tel.as_ref().map(|t| t.airborne),
        position: pose.map(|p| [p.position.x, p.position.y, p.position.z]),
        pose_age_ms: pose.map(|p| now.duration_since(p.received).as_secs_f64() * 1000.0),
        pose_rate_hz: lock(&app.rates).get(&d.name).copied().unwrap_or(0.0),
        packets_in: tel.as_ref().map_or(0, |t| t.packets_in),
        packets_out: tel.as_ref().map_or(0, |t| t.packets_out),
        packets_dropped: tel.as_ref().map_or(0, |t| t.packets_dropped),
        packets_rejected: tel.as_ref().map_or(0, |t| t.packets_rejected),
        lost: app.fleet.lost(&d.name).map(|t| LostView {
            kind: crate::gateway::serde_name(t.kind),
            reason: t.reason,
            words: t.words,
        }),
    }
}

pub(super) fn mocap_view(app: &App) -> MocapView {
    let (frames, _, stats) = app.fleet.board.frames();
    MocapView {
        uri: app.cfg.mocap.uri.clone(),
        frames,
        rate_hz: lock(&app.rates).get("").copied().unwrap_or(0.0),
        dropped: stats.dropped,
        rejected: stats.rejected,
    }
}
