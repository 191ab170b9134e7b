//! The Foxglove live view: the Foxglove WebSocket protocol (Foxglove's SDK server), with
//! the channels a mission's MCAP recording has ([`crate::foxglove::Publisher`]),
//! published at the control rate.
//!
//! Owns: the SDK server, the token check in front of it, and the task that feeds it.
//! Must not touch: the mission logic (it only reads the lines missions record).
//!
//! Access follows the API's live stream: on loopback without a token anyone may connect;
//! with a token (required when bound beyond loopback), every connection must carry it as
//! `?token=` in its URL or `Authorization: Bearer`. The SDK server has no hook for that,
//! so with a token it listens on a loopback port of its own and the address users connect
//! to is a small front that reads each upgrade request, checks the token and then relays
//! the connection's bytes.

use std::net::SocketAddr;
use std::sync::atomic::{AtomicUsize, Ordering};
use std::sync::Arc;
use std::time::Duration;

use serde_json::{json, Value};
use tokio::io::{AsyncReadExt, AsyncWriteExt};
use tokio::net::{TcpListener, TcpStream};
use tokio::sync::broadcast::error::RecvError;
use tokio::sync::Semaphore;

use super::api::drone_view;
use super::{constant_time_eq, percent_decode, App, ServerError};
use crate::foxglove::unix_ns_now;

/// Connections the front relays at once; more get 503.
const MAX_CLIENTS: usize = 16;
/// How long a connection may take to send its upgrade request, and its largest size.
const HEAD_TIMEOUT: Duration = Duration::from_secs(5);
const HEAD_MAX: usize = 16 * 1024;
/// How often the arena scene is sent again, for viewers that connected since.
const ARENA_EVERY: Duration = Duration::from_secs(2);
/// After this long without a mission line, the view falls back to the fleet's poses.
const MISSION_QUIET: Duration = Duration::from_millis(500);

/// Viewers connected now (the feed translates nothing while there are none).
#[derive(Default)]
struct Viewers(AtomicUsize);

impl foxglove::websocket::ServerListener for Viewers {
    fn on_client_connect(&self) {
        self.0.fetch_add(1, Ordering::SeqCst);
    }
    fn on_client_disconnect(&self) {
        self.0.fetch_sub(1, Ordering::SeqCst);
    }
}

impl Viewers {
    fn any(&self) -> bool {
        self.0.load(Ordering::SeqCst) > 0
    }
}

/// A running live view.
pub struct FoxgloveLive {
    /// Where viewers connect (`ws://{addr}`).
    pub addr: SocketAddr,
    server: foxglove::WebSocketServerHandle,
    tasks: Vec<tokio::task::JoinHandle<()>>,
}

impl FoxgloveLive {
    /// Stops serving: viewers are disconnected.
    pub async fn stop(self) {
        for t in &self.tasks {
            t.abort();
        }
        self.server.stop().wait().await;
    }
}

/// Starts the live view on `bind` for `app`'s fleet, with `app`'s token.
pub async fn start(app: Arc<App>, bind: SocketAddr) -> Result<FoxgloveLive, ServerError> {
    if !bind.ip().is_loopback() && app.token.is_none() {
        return Err(ServerError::NoFoxgloveToken(bind));
    }
    let ctx = foxglove::Context::new();
    let bind_err = |addr: SocketAddr, e: foxglove::FoxgloveError| ServerError::Bind {
        addr,
        source: std::io::Error::other(e.to_string()),
    };
    // Without a token the SDK server is the front; with one it hides behind ours.
    let (sdk_host, sdk_port, front) = match &app.token {
        None => (bind.ip().to_string(), bind.port(), None),
        Some(_) => {
            let listener = TcpListener::bind(bind)
                .await
                .map_err(|source| ServerError::Bind { addr: bind, source })?;
            ("127.0.0.1".to_string(), 0, Some(listener))
        }
    };
    let viewers = Arc::new(Viewers::default());
    let server = foxglove::WebSocketServer::new()
        .name("dacoop")
        .context(&ctx)
        .listener(viewers.clone())
        .bind(sdk_host, sdk_port)
        .start()
        .await
        .map_err(|e| bind_err(bind, e))?;
    let inner = SocketAddr::from(([127, 0, 0, 1], server.port()));
    let mut tasks = Vec::new();
    let addr = match front {
        None => SocketAddr::new(bind.ip(), server.port()),
        Some(listener) => {
            let addr = listener
                .local_addr()
                .map_err(|source| ServerError::Bind { addr: bind, source })?;
            let token = app.token.clone().unwrap_or_default();
            tasks.push(tokio::spawn(front_loop(listener, inner, token)));
            addr
        }
    };
    tasks.push(tokio::spawn(feed(app, ctx, viewers)));
    Ok(FoxgloveLive {
        addr,
        server,
        tasks,
    })
}

/// Publishes the missions' lines as they are recorded, the fleet's poses between
/// missions (at the control rate), and the arena now and then.
async fn feed(app: Arc<App>, ctx: Arc<foxglove::Context>, viewers: Arc<Viewers>) {
    let drones: Vec<(String, crate::gateway::config::Role)> = app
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

/// Accepts viewers, checks their token and relays them to the SDK server at `inner`.
async fn front_loop(listener: TcpListener, inner: SocketAddr, token: String) {
    let permits = Arc::new(Semaphore::new(MAX_CLIENTS));
    let token: Arc<str> = token.into();
    loop {
        let Ok((sock, _peer)) = listener.accept().await else {
            tokio::time::sleep(Duration::from_millis(50)).await;
            continue;
        };
        let permit = permits.clone().try_acquire_owned();
        let token = token.clone();
        tokio::spawn(async move {
            let mut sock = sock;
            let Ok(_permit) = permit else {
                let _ = refuse(&mut sock, 503, "too many Foxglove viewers").await;
                return;
            };
            let head = match tokio::time::timeout(HEAD_TIMEOUT, read_head(&mut sock)).await {
                Ok(Ok(h)) => h,
                _ => return,
            };
            if !authorised(&head, &token) {
                let _ = refuse(
                    &mut sock,
                    401,
                    "this connection needs the server's token: ws://HOST:PORT/?token=<token> \
                     or Authorization: Bearer <token>",
                )
                .await;
                return;
            }
            let Ok(mut up) = TcpStream::connect(inner).await else {
                let _ = refuse(&mut sock, 503, "the Foxglove server is not running").await;
                return;
            };
            if up.write_all(&head).await.is_ok() {
                let _ = tokio::io::copy_bidirectional(&mut sock, &mut up).await;
            }
        });
    }
}

/// Reads up to the end of the request's head (and whatever came with it).
async fn read_head(sock: &mut TcpStream) -> std::io::Result<Vec<u8>> {
    let mut buf = Vec::with_capacity(1024);
    let mut chunk = [0u8; 2048];
    loop {
        let n = sock.read(&mut chunk).await?;
        if n == 0 {
            return Err(std::io::ErrorKind::UnexpectedEof.into());
        }
        buf.extend_from_slice(&chunk[..n]);
        if buf.windows(4).any(|w| w == b"\r\n\r\n") {
            return Ok(buf);
        }
        if buf.len() > HEAD_MAX {
            return Err(std::io::ErrorKind::InvalidData.into());
        }
    }
}

/// Whether an upgrade request carries `token` (`?token=` or `Authorization: Bearer`).
fn authorised(head: &[u8], token: &str) -> bool {
    let end = head
        .windows(4)
        .position(|w| w == b"\r\n\r\n")
        .unwrap_or(head.len());
    let Ok(text) = std::str::from_utf8(&head[..end]) else {
        return false;
    };
    let mut lines = text.split("\r\n");
    let target = lines
        .next()
        .and_then(|l| l.split(' ').nth(1))
        .unwrap_or_default();
    let query = target.split_once('?').map(|(_, q)| q).unwrap_or_default();
    let from_query = query
        .split('&')
        .find_map(|kv| kv.strip_prefix("token=").map(percent_decode));
    let from_header = lines.find_map(|l| {
        let (name, value) = l.split_once(':')?;
        name.trim()
            .eq_ignore_ascii_case("authorization")
            .then(|| value.trim().strip_prefix("Bearer ").map(str::to_owned))
            .flatten()
    });
    [from_query, from_header]
        .iter()
        .flatten()
        .any(|t| constant_time_eq(t.as_bytes(), token.as_bytes()))
}

/// Answers a plain HTTP error and closes.
async fn refuse(sock: &mut TcpStream, status: u16, why: &str) -> std::io::Result<()> {
    let reason = match status {
        401 => "Unauthorized",
        _ => "Service Unavailable",
    };
    let body = format!("{why}\n");
    let resp = format!(
        "HTTP/1.1 {status} {reason}\r\ncontent-type: text/plain\r\ncontent-length: {}\r\nconnection: close\r\n\r\n{body}",
        body.len()
    );
    sock.write_all(resp.as_bytes()).await?;
    sock.shutdown().await
}

#[cfg(test)]
mod tests {
    use super::*;

    fn head(target: &str, extra: &str) -> Vec<u8> {
        format!("GET {target} HTTP/1.1\r\nHost: x\r\nUpgrade: websocket\r\n{extra}\r\n")
            .into_bytes()
    }

    #[test]
    fn the_token_is_taken_from_the_query_or_the_bearer_header() {
        assert!(authorised(&head("/?token=s%20t", ""), "s t"));
        assert!(authorised(&head("/?a=1&token=st", ""), "st"));
        assert!(authorised(&head("/", "authorization: Bearer st\r\n"), "st"));
        assert!(!authorised(&head("/?token=sx", ""), "st"));
        assert!(!authorised(&head("/", "Authorization: Basic st\r\n"), "st"));
        assert!(!authorised(&head("/", ""), "st"));
        // A token after the head is not in the request.
        let mut h = head("/", "");
        h.extend_from_slice(b"authorization: Bearer st\r\n");
        assert!(!authorised(&h, "st"));
    }
}
