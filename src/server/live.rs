//! The live stream: one frame at 20 Hz, built once and sent to every client as a
//! Server-Sent Event.

use std::collections::HashMap;
use std::convert::Infallible;
use std::sync::Arc;
use std::time::{Duration, Instant};

use axum::extract::{Request, State};
use axum::http::StatusCode;
use axum::response::sse::{Event, KeepAlive, Sse};
use axum::response::{IntoResponse, Response};
use serde::Serialize;
use utoipa::ToSchema;

use super::views::{drone_view, mocap_view};
use super::{lock, peers, ApiError, App};
use crate::gateway::{LivePursuer, Phase};

/// Frames per second of the stream.
pub const LIVE_HZ: u32 = 20;

/// One frame of the live stream (`event: frame`).
#[derive(Serialize, ToSchema)]
pub struct LiveFrame {
    /// Seconds since the server started.
    t_s: f64,
    mission: Option<LiveMission>,
    /// The campaign flying now, if any (its missions are its trials).
    campaign: Option<super::campaigns::CampaignBrief>,
    drones: Vec<LiveDrone>,
    /// The last control tick's decisions; empty outside a pursuit.
    #[schema(value_type = Vec<Object>)]
    pursuers: Vec<LivePursuer>,
    mocap: LiveMocap,
}

#[derive(Serialize, ToSchema)]
pub struct LiveMission {
    id: String,
    phase: String,
    step: u32,
    /// While positioning: the stage flying now (0-based) and how many there are.
    stage: Option<[usize; 2]>,
}

#[derive(Serialize, ToSchema)]
pub struct LiveDrone {
    name: String,
    role: String,
    position: Option<[f64; 3]>,
    pose_age_ms: Option<f64>,
    /// Velocity setpoint (m/s) of the last tick, while positioning or pursuing.
    setpoint: Option<[f64; 2]>,
    /// `velocity` or `hover`, while positioning or pursuing.
    command: Option<String>,
    /// While positioning: where it is being flown to (arena metres).
    start: Option<[f64; 2]>,
    connected: bool,
    link_quality: f64,
    armed: Option<bool>,
    /// Link packets from someone other than this drone, ignored.
    packets_rejected: u64,
}

#[derive(Serialize, ToSchema)]
pub struct LiveMocap {
    frames: u64,
    rate_hz: f64,
    /// Bodies whose pose is older than the stale limit.
    stale: Vec<String>,
    /// Mocap packets from a source other than the server, ignored (a rising count means
    /// someone else is talking to the gateway).
    rejected: u64,
}

/// Rounds to `d` decimals: the stream carries what a display needs, not f64 noise.
fn r(x: f64, d: i32) -> f64 {
    let k = 10f64.powi(d);
    (x * k).round() / k
}

fn r2(v: [f64; 2], d: i32) -> [f64; 2] {
    [r(v[0], d), r(v[1], d)]
}

fn rounded(p: &LivePursuer) -> LivePursuer {
    let mut q = p.clone();
    q.heading = r2(p.heading, 4);
    for f in [
        &mut q.f_inter,
        &mut q.f_inter_plain,
        &mut q.f_attract,
        &mut q.f_repulse,
    ] {
        let m = f[0].abs().max(f[1].abs());
        // Four significant digits.
        let d = if m > 0.0 {
            3 - m.log10().floor() as i32
        } else {
            0
        };
        *f = r2(*f, d.clamp(0, 12));
    }
    for a in &mut q.attention {
        a.score = r(a.score, 4);
    }
    q
}

fn frame(app: &App) -> LiveFrame {
    let running = app.running();
    let tick = running
        .as_ref()
        .and_then(|(_, h)| h.live().borrow().clone());
    let phase = running.as_ref().map(|(_, h)| h.state().phase);
    let pursuing = phase == Some(Phase::Pursuing);
    let positioning = phase == Some(Phase::Positioning);
    let stale_ms = app.cfg.mocap.stale_ms as f64;
    let mut stale = Vec::new();
    let drones = (0..app.cfg.drones.len())
        .map(|i| {
            let v = drone_view(app, i);
            if v.pose_age_ms.is_none_or(|a| a > stale_ms) {
                stale.push(v.name.clone());
            }
            let t = tick.as_ref().filter(|_| pursuing || positioning);
            LiveDrone {
                start: t
                    .filter(|_| positioning)
                    .and_then(|t| t.starts.get(i).copied().flatten())
                    .map(|v| r2(v, 4)),
                setpoint: t
                    .and_then(|t| t.setpoints.get(i).copied().flatten())
                    .map(|v| r2(v, 4)),
                command: t.and_then(|t| t.commands.get(i).copied().flatten().map(String::from)),
                name: v.name,
                role: v.role,
                position: v.position.map(|p| [r(p[0], 4), r(p[1], 4), r(p[2], 4)]),
                pose_age_ms: v.pose_age_ms.map(|a| r(a, 2)),
                link_quality: r(v.link_quality, 3),
                connected: v.connected,
                armed: v.armed,
                packets_rejected: v.packets_rejected,
            }
        })
        .collect();
    let m = mocap_view(app);
    LiveFrame {
        t_s: app.started.elapsed().as_secs_f64(),
        mission: running.as_ref().map(|(id, _)| LiveMission {
            id: id.clone(),
            phase: phase.map(crate::gateway::serde_name).unwrap_or_default(),
            step: tick.as_ref().map_or(0, |t| t.step),
            stage: tick.as_ref().filter(|_| positioning).and_then(|t| t.stage),
        }),
        campaign: super::campaigns::flying(app),
        drones,
        pursuers: tick
            .filter(|_| pursuing)
            .map(|t| t.pursuers.iter().map(rounded).collect())
            .unwrap_or_default(),
        mocap: LiveMocap {
            frames: m.frames,
            rate_hz: r(m.rate_hz, 1),
            stale,
            rejected: m.rejected,
        },
    }
}

/// Builds a frame at 20 Hz while anyone listens, and refreshes the pose and mocap rates
/// once a second.
pub(super) async fn produce(app: Arc<App>) {
    let mut tick = tokio::time::interval(Duration::from_millis(1000 / LIVE_HZ as u64));
    tick.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Skip);
    let mut window = Instant::now();
    let mut seqs: HashMap<String, u64> = HashMap::new();
    let mut frames0 = app.fleet.board.frames().0;
    loop {
        tick.tick().await;
        let dt = window.elapsed().as_secs_f64();
        if dt >= 1.0 {
            let mut rates = HashMap::new();
            for n in app.fleet.names() {
                let seq = app.fleet.pose(n).map_or(0, |p| p.seq);
                let prev = seqs.insert(n.clone(), seq).unwrap_or(seq);
                rates.insert(n.clone(), (seq - prev.min(seq)) as f64 / dt);
            }
            let f = app.fleet.board.frames().0;
            rates.insert(String::new(), (f - frames0.min(f)) as f64 / dt);
            frames0 = f;
            *lock(&app.rates) = rates;
            window = Instant::now();
        }
        if app.live.receiver_count() == 0 {
            continue;
        }
        if let Ok(json) = serde_json::to_string(&frame(&app)) {
            let _ = app.live.send(json.into());
        }
    }
}

/// How soon a client whose live stream dropped should reconnect (the first frame's
/// `retry`).
pub const LIVE_RETRY: std::time::Duration = std::time::Duration::from_millis(1000);

/// The live stream as Server-Sent Events: `event: frame`, data a `LiveFrame`, at 20 Hz
/// (`?hz=N` sends every k-th frame for a lower rate, 1–20). The first frame carries
/// `retry: 1000`, the reconnection delay. A client holds at most `[server]
/// max_live_streams_per_client` streams (429 `too_many_streams` beyond).
#[utoipa::path(get, path = "/api/v1/live",
    params(("hz" = Option<u32>, Query, description = "frames per second, 1–20 (default 20)"),
           ("token" = Option<String>, Query, description = "the server's token, when it has one")),
    responses((status = 200, content_type = "text/event-stream", body = LiveFrame),
              (status = 400, body = super::ErrorBody), (status = 401, body = super::ErrorBody),
              (status = 429, body = super::ErrorBody)))]
pub(super) async fn live(State(app): State<Arc<App>>, req: Request) -> Result<Response, ApiError> {
    let mut hz = LIVE_HZ;
    for kv in req.uri().query().unwrap_or("").split('&') {
        if let Some(v) = kv.strip_prefix("hz=") {
            hz = v
                .parse()
                .ok()
                .filter(|h| (1..=LIVE_HZ).contains(h))
                .ok_or_else(|| {
                    ApiError::bad_request(format!("hz: '{v}': a whole number from 1 to 20"))
                })?;
        }
    }
    let every = (LIVE_HZ / hz).max(1) as u64;
    // Each client holds a few streams at most (its slot goes with the stream), so that
    // viewers never take the connections its commands need.
    let held = match req.extensions().get::<peers::Peer>() {
        Some(peers::Peer(peer)) => {
            let client =
                peers::request_client(peer.ip(), req.headers(), &app.cfg.server.trusted_proxies);
            let max = app.cfg.server.live_streams_per_client();
            Some(app.streams.take(client, max).ok_or_else(|| ApiError {
                status: StatusCode::TOO_MANY_REQUESTS,
                code: "too_many_streams",
                message: format!(
                    "{client} holds {max} live streams already ([server] \
                     max_live_streams_per_client); close one (a tab, a script) first"
                ),
            })?)
        }
        None => None,
    };
    let rx = app.live.subscribe();
    let stream =
        futures_util::stream::unfold((rx, 0u64, held), move |(mut rx, n, held)| async move {
            let mut n = n;
            loop {
                match rx.recv().await {
                    Ok(json) => {
                        n += 1;
                        if n % every == 0 {
                            // The first frame says first how soon to reconnect (EventSource
                            // and the Python client honour it).
                            let ev = if n == every {
                                Event::default().retry(LIVE_RETRY)
                            } else {
                                Event::default()
                            };
                            let ev = ev.event("frame").data(&*json);
                            return Some((Ok::<_, Infallible>(ev), (rx, n, held)));
                        }
                    }
                    // A slow client skips frames rather than holding the others up.
                    Err(tokio::sync::broadcast::error::RecvError::Lagged(_)) => continue,
                    Err(tokio::sync::broadcast::error::RecvError::Closed) => return None,
                }
            }
        });
    Ok(Sse::new(stream)
        .keep_alive(KeepAlive::default())
        .into_response())
}
