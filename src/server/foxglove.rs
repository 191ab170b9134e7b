//! The Foxglove live view: the Foxglove WebSocket protocol (subprotocol `foxglove.sdk.v1`,
//! in the message types of Foxglove's SDK), with the channels a mission's MCAP recording
//! has ([`crate::foxglove::Publisher`]), published at the control rate.
//!
//! Owns: the listener, who may view, each viewer's connection, and the task that feeds
//! the channels. Must not touch: the mission logic (it only reads the lines missions
//! record).
//!
//! Access follows the API. A `Host` that does not name this server (against DNS
//! rebinding) and an `Origin` of another site get 403, so that no web page in the
//! operator's browser can read the view; `[server] foxglove_origins` names the web apps
//! that may (Foxglove's own by default). With a token (required beyond loopback) every
//! viewer must carry it, as `?token=` in its URL or `Authorization: Bearer`. At most
//! [`MAX_VIEWERS`] viewers that passed those checks are served; a connection that has not
//! yet sent its upgrade request holds no viewer's place: it must send it within
//! [`HEAD_TIMEOUT`], and when [`MAX_WAITING`] are waiting the one that has waited longest
//! makes way (see `accept::WaitingRoom`).
//!
//! The SDK's own WebSocket server has no hook for any of that, and behind a front of ours
//! it would listen on a loopback port of its own that anyone on the machine (any web page
//! in a browser there included) could reach without the front. So the connections are
//! served here: each viewer is a sink of the SDK's `Context`, as the SDK server's clients
//! are (`foxglove::Sink`, `Context::add_sink`), and only this listener exists.

use std::collections::{HashMap, HashSet};
use std::net::SocketAddr;
use std::sync::atomic::{AtomicBool, AtomicUsize, Ordering};
use std::sync::{Arc, Mutex};
use std::time::Duration;

use foxglove::websocket::ws_protocol::client::ClientMessage;
use foxglove::websocket::ws_protocol::server::{
    advertise::advertise_channels, MessageData, ServerInfo, Unadvertise,
};
use foxglove::{ChannelId, FoxgloveError, Metadata, RawChannel, Sink, SinkId};
use futures_util::{SinkExt, StreamExt};
use serde_json::{json, Value};
use tokio::net::{TcpListener, TcpStream};
use tokio::sync::broadcast::error::RecvError;
use tokio::sync::{mpsc, OwnedSemaphorePermit, Semaphore};
use tokio_tungstenite::tungstenite::handshake::server::{ErrorResponse, Request, Response};
use tokio_tungstenite::tungstenite::protocol::WebSocketConfig;
use tokio_tungstenite::tungstenite::Message;

use super::accept::WaitingRoom;
use super::views::drone_view;
use super::{constant_time_eq, lock, percent_decode, Allowed, App, ServerError};
use crate::foxglove::unix_ns_now;

/// Viewers served at once (that passed the checks); more get 503.
pub const MAX_VIEWERS: usize = 16;
/// Connections that may wait for their upgrade request at once.
pub const MAX_WAITING: usize = 32;
/// How long a connection may take to send its upgrade request (and get its answer).
pub const HEAD_TIMEOUT: Duration = Duration::from_secs(2);
/// The subprotocol served (the SDK's `foxglove.sdk.v1`: advertisements carry their
/// schemas).
pub const SUBPROTOCOL: &str = "foxglove.sdk.v1";
/// Messages queued for one viewer; beyond it data is dropped (a slow viewer misses
/// messages, it never slows the feed), and a viewer that cannot take an advertisement is
/// closed.
const QUEUE: usize = 1024;
/// The largest message a viewer may send (its subscriptions), bytes.
const MAX_CLIENT_MESSAGE: usize = 256 * 1024;
/// A send to a viewer that takes longer closes it.
const SEND_TIMEOUT: Duration = Duration::from_secs(10);
/// How often the arena scene is sent again, for viewers that connected since.
const ARENA_EVERY: Duration = Duration::from_secs(2);
/// After this long without a mission line, the view falls back to the fleet's poses.
const MISSION_QUIET: Duration = Duration::from_millis(500);

/// Viewers connected now (the feed translates nothing while there are none).
#[derive(Default)]
struct Viewers(AtomicUsize);

impl Viewers {
    fn any(&self) -> bool {
        self.0.load(Ordering::SeqCst) > 0
    }
}

/// A running live view.
pub struct FoxgloveLive {
    /// Where viewers connect (`ws://{addr}`).
    pub addr: SocketAddr,
    tasks: Vec<tokio::task::JoinHandle<()>>,
}

impl FoxgloveLive {
    /// Stops serving: viewers are disconnected.
    pub async fn stop(self) {
        for t in &self.tasks {
            t.abort();
        }
        for t in self.tasks {
            let _ = t.await;
        }
    }
}

/// Who may view: the checks of every upgrade request.
struct Door {
    allowed: Allowed,
    /// Origins of web apps that may connect besides this server's own (lower case).
    origins: Vec<String>,
    token: Option<String>,
    viewers: Arc<Semaphore>,
}

/// Starts the live view on `bind` for `app`'s fleet, with `app`'s token.
pub async fn start(app: Arc<App>, bind: SocketAddr) -> Result<FoxgloveLive, ServerError> {
    if !bind.ip().is_loopback() && app.token.is_none() {
        return Err(ServerError::NoFoxgloveToken(bind));
    }
    let listener = TcpListener::bind(bind)
        .await
        .map_err(|source| ServerError::Bind { addr: bind, source })?;
    let addr = listener
        .local_addr()
        .map_err(|source| ServerError::Bind { addr: bind, source })?;
    let ctx = foxglove::Context::new();
    let viewers = Arc::new(Viewers::default());
    let door = Arc::new(Door {
        allowed: Allowed::for_bind(addr, &app.cfg.server.hosts),
        origins: app
            .cfg
            .server
            .foxglove_origins
            .iter()
            .map(|o| o.trim_end_matches('/').to_ascii_lowercase())
            .collect(),
        token: app.token.clone(),
        viewers: Arc::new(Semaphore::new(MAX_VIEWERS)),
    });
    let tasks = vec![
        tokio::spawn(accept_loop(listener, door, ctx.clone(), viewers.clone())),
        tokio::spawn(feed(app, ctx, viewers)),
    ];
    Ok(FoxgloveLive { addr, tasks })
}

/// Publishes the missions' lines as they are recorded, the fleet's poses between
/// missions (at the control rate), and the arena now and then.
async fn feed(app: Arc<App>, ctx: Arc<foxglove::Context>, viewers: Arc<Viewers>) {
    let drones: Vec<(String, crate::control::Role)> = app
        .cfg
        .drones
        .iter()
        .map(|d| (d.name.clone(), d.role))
        .collect();
    let mut publisher = crate::foxglove::Publisher::new(&ctx, &app.arena, &drones);
    let mut lines = app.lines.subscribe();
    let period = Duration::from_secs_f64(1.0 / app.cfg.rate_hz.max(1.0));
    let mut idle = tokio::time::interval(period);
    idle.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Skip);
    let mut arena = tokio::time::interval(ARENA_EVERY);
    // Unix ns of the current mission's t_s = 0, and when its last line came.
    let mut base: Option<u64> = None;
    let mut last_line = tokio::time::Instant::now() - MISSION_QUIET;
    let started = tokio::time::Instant::now();
    let idle_base = unix_ns_now();
    let mut watched = false;
    loop {
        tokio::select! {
            line = lines.recv() => match line {
                Ok(line) => {
                    let summary = line["kind"] == "summary";
                    let watching = viewers.any();
                    // The mission's own clock, as its MCAP file has it; a viewer that
                    // came in mid-mission places t_s = 0 by the first line it sees.
                    if let Some(ms) = line["started_unix_ms"].as_u64() {
                        base = Some(ms.saturating_mul(1_000_000));
                    } else if watching && base.is_none() {
                        let t_s = line["t_s"].as_f64().unwrap_or(0.0);
                        base = Some(unix_ns_now().saturating_sub((t_s * 1e9) as u64));
                    }
                    if watching {
                        publisher.line(&line, base.unwrap_or(0));
                        let now = tokio::time::Instant::now();
                        last_line = if summary { now - MISSION_QUIET } else { now };
                    }
                    if summary {
                        base = None;
                    }
                }
                Err(RecvError::Lagged(_)) => continue,
                Err(RecvError::Closed) => return,
            },
            _ = idle.tick() => {
                // A first viewer gets the arena at once.
                if viewers.any() && !watched {
                    publisher.arena(unix_ns_now());
                }
                watched = viewers.any();
                if watched && last_line.elapsed() >= MISSION_QUIET {
                    let t_s = started.elapsed().as_secs_f64();
                    publisher.line(&idle_line(&app, t_s), idle_base);
                }
            }
            _ = arena.tick() => if viewers.any() {
                publisher.arena(unix_ns_now())
            },
        }
    }
}

/// The fleet's poses as a recording-shaped line (`kind: idle`).
fn idle_line(app: &App, t_s: f64) -> Value {
    let drones: Vec<Value> = (0..app.cfg.drones.len())
        .map(|i| {
            let v = drone_view(app, i);
            json!({"name": v.name, "position": v.position, "pose_age_ms": v.pose_age_ms})
        })
        .collect();
    json!({"kind": "idle", "t_s": t_s, "drones": drones})
}

/// Accepts viewers: each is checked, then served, on a task of its own (aborted with
/// this one).
async fn accept_loop(
    listener: TcpListener,
    door: Arc<Door>,
    ctx: Arc<foxglove::Context>,
    viewers: Arc<Viewers>,
) {
    let waiting = WaitingRoom::new(MAX_WAITING);
    let mut conns = tokio::task::JoinSet::new();
    loop {
        let Ok((sock, peer)) = listener.accept().await else {
            tokio::time::sleep(Duration::from_millis(50)).await;
            continue;
        };
        while conns.try_join_next().is_some() {}
        let place = waiting.enter();
        let (door, ctx, viewers) = (door.clone(), ctx.clone(), viewers.clone());
        conns.spawn(async move {
            let mut place = place;
            let handshake = tokio::time::timeout(HEAD_TIMEOUT, handshake(sock, &door));
            let admitted = tokio::select! {
                h = handshake => h,
                _ = &mut place.replaced => {
                    tracing::debug!(%peer, "Foxglove connection closed: newer ones are waiting");
                    return;
                }
            };
            drop(place);
            match admitted {
                Ok(Ok((ws, permit))) => serve_viewer(ws, permit, &ctx, &viewers).await,
                Ok(Err(e)) => tracing::debug!(%peer, error = %e, "Foxglove viewer refused"),
                Err(_) => tracing::debug!(%peer, "Foxglove connection closed: no upgrade in time"),
            }
        });
    }
}

type Ws = tokio_tungstenite::WebSocketStream<TcpStream>;

/// The WebSocket handshake, with the door's checks; a refusal is answered with its status
/// and a line saying why.
async fn handshake(
    sock: TcpStream,
    door: &Door,
) -> Result<(Ws, OwnedSemaphorePermit), tokio_tungstenite::tungstenite::Error> {
    let mut permit = None;
    let check = |req: &Request, mut resp: Response| -> Result<Response, ErrorResponse> {
        let p = door.admit(req)?;
        permit = Some(p);
        resp.headers_mut().insert(
            "sec-websocket-protocol",
            tokio_tungstenite::tungstenite::http::HeaderValue::from_static(SUBPROTOCOL),
        );
        Ok(resp)
    };
    let config = WebSocketConfig::default()
        .max_message_size(Some(MAX_CLIENT_MESSAGE))
        .max_frame_size(Some(MAX_CLIENT_MESSAGE));
    let ws = tokio_tungstenite::accept_hdr_async_with_config(sock, check, Some(config)).await?;
    match permit {
        Some(p) => Ok((ws, p)),
        None => Err(tokio_tungstenite::tungstenite::Error::ConnectionClosed),
    }
}

fn refusal(status: u16, why: &str) -> ErrorResponse {
    let mut r = ErrorResponse::new(Some(format!("{why}\n")));
    *r.status_mut() = tokio_tungstenite::tungstenite::http::StatusCode::from_u16(status)
        .unwrap_or(tokio_tungstenite::tungstenite::http::StatusCode::FORBIDDEN);
    r
}

impl Door {
    /// The checks, in the API's order: `Host`, `Origin`, the token; then the subprotocol,
    /// and a viewer's place.
    fn admit(&self, req: &Request) -> Result<OwnedSemaphorePermit, ErrorResponse> {
        let h = req.headers();
        let text = |name: &str| h.get(name).map(|v| v.to_str().unwrap_or("\u{fffd}"));
        match text("host") {
            Some(v) if self.allowed.host(v) => {}
            Some(v) => {
                return Err(refusal(
                    403,
                    &format!("Host '{v}' is not this server (add the name to [server] hosts)"),
                ))
            }
            None => return Err(refusal(403, "the request has no Host header")),
        }
        if let Some(o) = text("origin") {
            let own = self.allowed.origin(o);
            let listed = self
                .origins
                .iter()
                .any(|a| *a == o.trim_end_matches('/').to_ascii_lowercase());
            if !(own || listed) {
                return Err(refusal(
                    403,
                    &format!(
                        "Origin '{o}' may not open the live view (list it in [server] \
                         foxglove_origins)"
                    ),
                ));
            }
        }
        if let Some(token) = &self.token {
            if !authorised(req, token) {
                return Err(refusal(
                    401,
                    "this connection needs the server's token: ws://HOST:PORT/?token=<token> \
                     or Authorization: Bearer <token>",
                ));
            }
        }
        let offered = h
            .get_all("sec-websocket-protocol")
            .iter()
            .flat_map(|v| v.to_str().unwrap_or_default().split(','))
            .any(|p| p.trim() == SUBPROTOCOL);
        if !offered {
            return Err(refusal(
                400,
                &format!("the live view speaks the WebSocket subprotocol {SUBPROTOCOL} only"),
            ));
        }
        self.viewers
            .clone()
            .try_acquire_owned()
            .map_err(|_| refusal(503, &format!("{MAX_VIEWERS} Foxglove viewers already")))
    }
}

/// Whether an upgrade request carries `token` (`?token=` or `Authorization: Bearer`).
fn authorised(req: &Request, token: &str) -> bool {
    let from_query = req.uri().query().and_then(|q| {
        q.split('&')
            .find_map(|kv| kv.strip_prefix("token=").map(percent_decode))
    });
    let from_header = req
        .headers()
        .get("authorization")
        .and_then(|v| v.to_str().ok())
        .and_then(|v| v.trim().strip_prefix("Bearer "))
        .map(str::to_owned);
    [from_query, from_header]
        .iter()
        .flatten()
        .any(|t| constant_time_eq(t.as_bytes(), token.as_bytes()))
}

/// One viewer, as a sink of the live view's context: the channels advertised to it, those
/// it subscribed to, and its queue of messages.
struct Viewer {
    id: SinkId,
    /// Channel id → the viewer's subscription id.
    subscriptions: Mutex<HashMap<u64, u32>>,
    advertised: Mutex<HashSet<u64>>,
    out: mpsc::Sender<Message>,
    /// Set when an advertisement could not be queued: the viewer is closed.
    lagging: AtomicBool,
}

impl Viewer {
    fn control(&self, m: Message) {
        if self.out.try_send(m).is_err() {
            self.lagging.store(true, Ordering::SeqCst);
        }
    }
}

impl Sink for Viewer {
    fn id(&self) -> SinkId {
        self.id
    }

    fn log(
        &self,
        channel: &RawChannel,
        msg: &[u8],
        metadata: &Metadata,
    ) -> Result<(), FoxgloveError> {
        let sub = lock(&self.subscriptions)
            .get(&u64::from(channel.id()))
            .copied();
        if let Some(sub) = sub {
            // Lossy: a full queue drops this message.
            let _ = self.out.try_send(Message::from(&MessageData::new(
                sub,
                metadata.log_time,
                msg,
            )));
        }
        Ok(())
    }

    fn add_channels(&self, channels: &[&Arc<RawChannel>]) -> Option<Vec<ChannelId>> {
        let adv = advertise_channels(channels.iter().copied());
        lock(&self.advertised).extend(adv.channels.iter().map(|c| c.id));
        if !adv.channels.is_empty() {
            self.control(Message::from(&adv));
        }
        // The viewer subscribes when it wants to.
        None
    }

    fn remove_channel(&self, channel: &RawChannel) {
        let id = u64::from(channel.id());
        lock(&self.subscriptions).remove(&id);
        if lock(&self.advertised).remove(&id) {
            self.control(Message::from(&Unadvertise::new([id])));
        }
    }

    fn auto_subscribe(&self) -> bool {
        false
    }
}

/// Serves one admitted viewer until it leaves, lags too far, or the view stops.
async fn serve_viewer(
    ws: Ws,
    _permit: OwnedSemaphorePermit,
    ctx: &Arc<foxglove::Context>,
    viewers: &Viewers,
) {
    let (mut tx, mut rx) = ws.split();
    let info = ServerInfo::new("dacoop").with_session_id(unix_ns_now().to_string());
    if tx.send(Message::from(&info)).await.is_err() {
        return;
    }
    let (out, mut queue) = mpsc::channel(QUEUE);
    let viewer = Arc::new(Viewer {
        id: SinkId::next(),
        subscriptions: Mutex::default(),
        advertised: Mutex::default(),
        out,
        lagging: AtomicBool::new(false),
    });
    // Advertises every channel (queued, sent below).
    ctx.add_sink(viewer.clone());
    viewers.0.fetch_add(1, Ordering::SeqCst);
    loop {
        tokio::select! {
            m = queue.recv() => {
                let Some(m) = m else { break };
                match tokio::time::timeout(SEND_TIMEOUT, tx.send(m)).await {
                    Ok(Ok(())) => {}
                    _ => break,
                }
            }
            m = rx.next() => match m {
                Some(Ok(Message::Text(t))) => on_message(ctx, &viewer, &t),
                Some(Ok(Message::Close(_))) | Some(Err(_)) | None => break,
                Some(Ok(_)) => {}
            },
        }
        if viewer.lagging.load(Ordering::SeqCst) {
            tracing::debug!("Foxglove viewer closed: it fell too far behind");
            break;
        }
    }
    ctx.remove_sink(viewer.id);
    viewers.0.fetch_sub(1, Ordering::SeqCst);
}

/// A viewer's subscribe or unsubscribe (anything else is ignored).
fn on_message(ctx: &foxglove::Context, viewer: &Viewer, text: &str) {
    match ClientMessage::parse_json(text) {
        Ok(ClientMessage::Subscribe(s)) => {
            let known = lock(&viewer.advertised).clone();
            let mut ids = Vec::new();
            {
                let mut subs = lock(&viewer.subscriptions);
                for sub in s.subscriptions {
                    if known.contains(&sub.channel_id) {
                        subs.insert(sub.channel_id, sub.id);
                        ids.push(ChannelId::new(sub.channel_id));
                    }
                }
            }
            ctx.subscribe_channels(viewer.id, &ids);
        }
        Ok(ClientMessage::Unsubscribe(u)) => {
            let mut ids = Vec::new();
            {
                let mut subs = lock(&viewer.subscriptions);
                subs.retain(|channel, sub| {
                    let drop = u.subscription_ids.contains(sub);
                    if drop {
                        ids.push(ChannelId::new(*channel));
                    }
                    !drop
                });
            }
            ctx.unsubscribe_channels(viewer.id, &ids);
        }
        Ok(_) => {}
        Err(e) => tracing::debug!(error = %e, "a Foxglove viewer's message was not understood"),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn request(target: &str, headers: &[(&str, &str)]) -> Request {
        let mut b = Request::builder().uri(target);
        for (k, v) in headers {
            b = b.header(*k, *v);
        }
        b.body(()).unwrap()
    }

    fn door(token: Option<&str>, viewers: usize) -> Door {
        Door {
            allowed: Allowed::for_bind("127.0.0.1:8765".parse().unwrap(), &[]),
            origins: vec!["https://app.foxglove.dev".into()],
            token: token.map(String::from),
            viewers: Arc::new(Semaphore::new(viewers)),
        }
    }

    fn status(r: Result<OwnedSemaphorePermit, ErrorResponse>) -> u16 {
        r.map_or_else(|e| e.status().as_u16(), |_| 101)
    }

    const SUB: (&str, &str) = ("sec-websocket-protocol", SUBPROTOCOL);
    const HOST: (&str, &str) = ("host", "127.0.0.1:8765");

    #[test]
    fn the_token_is_taken_from_the_query_or_the_bearer_header() {
        let r = |t, h: &[(&str, &str)]| authorised(&request(t, h), "s t");
        assert!(r("/?token=s%20t", &[]));
        assert!(r("/?a=1&token=s%20t", &[]));
        assert!(r("/", &[("authorization", "Bearer s t")]));
        assert!(!r("/?token=sx", &[]));
        assert!(!r("/", &[("authorization", "Basic s t")]));
        assert!(!r("/", &[]));
    }

    #[test]
    fn foreign_hosts_and_origins_are_refused_before_the_token() {
        let d = door(Some("st"), 4);
        let ok = [HOST, SUB, ("authorization", "Bearer st")];
        assert_eq!(status(d.admit(&request("/", &ok))), 101);
        let with = |extra: (&'static str, &'static str)| {
            let mut h = ok.to_vec();
            h.push(extra);
            status(d.admit(&request("/", &h)))
        };
        assert_eq!(with(("origin", "http://evil.example")), 403);
        assert_eq!(with(("origin", "null")), 403);
        assert_eq!(with(("origin", "http://127.0.0.1:8765")), 101, "its own");
        assert_eq!(with(("origin", "https://app.foxglove.dev")), 101, "listed");
        assert_eq!(
            status(d.admit(&request("/", &[("host", "evil.example:8765"), SUB]))),
            403,
            "rebinding"
        );
        assert_eq!(status(d.admit(&request("/", &[HOST, SUB]))), 401);
        assert_eq!(
            status(d.admit(&request("/?token=st", &[HOST]))),
            400,
            "no subprotocol"
        );
    }

    #[test]
    fn only_viewers_that_passed_the_checks_take_a_place() {
        let d = door(Some("st"), 2);
        // Refused requests take nothing.
        for _ in 0..10 {
            assert_eq!(status(d.admit(&request("/", &[HOST, SUB]))), 401);
        }
        let ok = request("/?token=st", &[HOST, SUB]);
        let a = d.admit(&ok).unwrap();
        let _b = d.admit(&ok).unwrap();
        assert_eq!(status(d.admit(&ok)), 503);
        drop(a);
        assert_eq!(status(d.admit(&ok)), 101);
    }
}
