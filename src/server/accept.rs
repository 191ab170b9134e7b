//! The accept loop: which connections are served, and how, so that the emergency stop
//! gets through whoever holds the others.
//!
//! Owns: the connection limits (`[server] max_connections`, per client
//! `[server] max_connections_per_client`), the header timeout, and the connections beyond
//! the limits, which are read before they are served: only one whose request head is a
//! safety command (`POST` to the emergency stop, a land of the fleet or of one drone, a
//! mission's or a campaign's abort: the operator's lane) is served (through the same
//! router, so the `Host`, `Origin`, content-type and token checks still apply), anything
//! else gets 503. Must not
//! touch: what a request does (the router's handlers).
//!
//! Every wait here is bounded: a served connection by the header timeout, a connection
//! beyond the limits by [`SCREEN_TIMEOUT`] (and it is replaced sooner when
//! [`SCREENED_CONNECTIONS`] newer ones are waiting), a spare emergency stop by
//! [`SPARE_SERVE_TIMEOUT`].

use std::collections::VecDeque;
use std::io;
use std::net::{IpAddr, SocketAddr};
use std::pin::Pin;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex};
use std::task::{Context, Poll};
use std::time::Duration;

use axum::Router;
use hyper_util::rt::{TokioIo, TokioTimer};
use hyper_util::service::TowerToHyperService;
use tokio::io::{AsyncRead, AsyncReadExt, AsyncWrite, AsyncWriteExt, ReadBuf};
use tokio::net::{TcpListener, TcpStream};
use tokio::sync::{oneshot, Semaphore};

use super::peers::{self, Peer, PerClient};
use super::{lock, ErrorBody, ErrorDetail};

/// Emergency stops served at once beyond the connection limits (each connection one
/// request, whose head has been read already).
pub const SPARE_CONNECTIONS: usize = 8;

/// Connections beyond the limits that are being read: each must send its whole request
/// head within [`SCREEN_TIMEOUT`]. When all are taken, a new connection replaces the one
/// that has waited longest among those that sent part of a head (a slow sender), or else
/// the one that has waited longest: slow senders cannot hold them, and a client that
/// sends its request at once (the emergency stop) is read before it can be replaced.
pub const SCREENED_CONNECTIONS: usize = 64;

/// How long a connection beyond the limits may take to send its request head.
pub const SCREEN_TIMEOUT: Duration = Duration::from_secs(2);

/// The largest request head read from a connection beyond the limits (bytes).
pub(super) const HEAD_MAX: usize = 16 * 1024;

/// The longest a spare emergency-stop connection is served, from its head on.
const SPARE_SERVE_TIMEOUT: Duration = Duration::from_secs(5);

/// The connection limits, from `[server]`.
#[derive(Debug, Clone)]
pub(super) struct Limits {
    pub max: usize,
    pub per_client: usize,
    pub header_timeout: Duration,
    /// `[server] trusted_proxies`: a proxy carries many clients, so its connections count
    /// against `max` only (the live streams it forwards are capped per forwarded client).
    pub trusted_proxies: Arc<[IpAddr]>,
}

/// One connection being read.
struct Waiting {
    id: u64,
    /// Set once part of a head has come (and not all of it).
    partial: Arc<AtomicBool>,
    /// Dropping it tells the connection's task it has been replaced.
    _replaced: oneshot::Sender<()>,
}

#[derive(Default)]
struct Room {
    next: u64,
    /// Oldest first.
    waiting: VecDeque<Waiting>,
}

/// Connections whose request head is being read, at most `cap`: a new one replaces the
/// one that has waited longest among those that sent part of a head (a slow sender), or
/// else the one that has waited longest. Slow senders cannot hold the room, and a client
/// that sends its request at once is read before it can be replaced.
#[derive(Clone)]
pub(super) struct WaitingRoom {
    cap: usize,
    room: Arc<Mutex<Room>>,
}

/// A connection's place in a [`WaitingRoom`]; leaving it (drop) frees it.
pub(super) struct Waiter {
    room: Arc<Mutex<Room>>,
    id: u64,
    /// To be set once part of a head has come (see [`read_head`]).
    pub partial: Arc<AtomicBool>,
    /// Resolves (with an error) when this connection has been replaced.
    pub replaced: oneshot::Receiver<()>,
}

impl WaitingRoom {
    pub(super) fn new(cap: usize) -> WaitingRoom {
        WaitingRoom {
            cap: cap.max(1),
            room: Arc::default(),
        }
    }

    /// A place for a new connection, replacing another when all are taken.
    pub(super) fn enter(&self) -> Waiter {
        let (tx, rx) = oneshot::channel();
        let partial = Arc::new(AtomicBool::new(false));
        let mut r = lock(&self.room);
        while r.waiting.len() >= self.cap {
            let slow = r
                .waiting
                .iter()
                .position(|w| w.partial.load(Ordering::Relaxed))
                .unwrap_or(0);
            // Dropping its sender wakes it, and it closes.
            r.waiting.remove(slow);
        }
        let id = r.next;
        r.next += 1;
        r.waiting.push_back(Waiting {
            id,
            partial: partial.clone(),
            _replaced: tx,
        });
        Waiter {
            room: self.room.clone(),
            id,
            partial,
            replaced: rx,
        }
    }

    #[cfg(test)]
    fn len(&self) -> usize {
        lock(&self.room).waiting.len()
    }
}

impl Drop for Waiter {
    fn drop(&mut self) {
        lock(&self.room).waiting.retain(|w| w.id != self.id);
    }
}

/// Why a connection was not given a slot (for the 503's message).
#[derive(Debug, Clone, Copy)]
enum Beyond {
    /// The server holds `[server] max_connections`.
    Server,
    /// Its client holds `[server] max_connections_per_client`.
    Client,
}

/// Accepts connections for ever, serving `full` on a slot and `spare` (the emergency
/// stop alone) beyond the limits.
pub(super) async fn run(listener: TcpListener, limits: Limits, full: Router, spare: Router) {
    let slots = Arc::new(Semaphore::new(limits.max));
    let spares = Arc::new(Semaphore::new(SPARE_CONNECTIONS));
    let clients = Arc::new(PerClient::default());
    let screening = WaitingRoom::new(SCREENED_CONNECTIONS);
    let mut conns = tokio::task::JoinSet::new();
    loop {
        let (stream, peer) = match listener.accept().await {
            Ok(s) => s,
            Err(e) => {
                // Out of file descriptors, or a connection reset before it was accepted:
                // wait a little rather than spin.
                tracing::warn!(error = %e, "accept failed");
                tokio::time::sleep(Duration::from_millis(50)).await;
                continue;
            }
        };
        while conns.try_join_next().is_some() {}
        // A trusted proxy's connections hold no client's share (Some(None)).
        let client = if peers::is_trusted(peer.ip(), &limits.trusted_proxies) {
            Some(None)
        } else {
            clients
                .take(peers::client_of(peer.ip()), limits.per_client)
                .map(Some)
        };
        let slot = client
            .as_ref()
            .and_then(|_| slots.clone().try_acquire_owned().ok());
        match (client, slot) {
            (Some(client), Some(slot)) => {
                let conn = http1(limits.header_timeout, true)
                    .serve_connection(TokioIo::new(stream), with_peer(full.clone(), peer));
                conns.spawn(async move {
                    let _held = (slot, client);
                    if let Err(e) = conn.await {
                        tracing::debug!(error = %e, "connection ended");
                    }
                });
            }
            (client, _) => {
                let why = if client.is_none() {
                    Beyond::Client
                } else {
                    Beyond::Server
                };
                let place = screening.enter();
                let spare = spare.clone();
                let spares = spares.clone();
                let limits = limits.clone();
                conns.spawn(async move {
                    screen(stream, peer, place, why, limits, spare, spares).await
                });
                // Let the connections being read run before more are accepted.
                tokio::task::yield_now().await;
            }
        }
    }
}

/// The router as a connection's service, each request carrying the connection's peer.
fn with_peer(
    router: Router,
    peer: SocketAddr,
) -> TowerToHyperService<
    tower::util::MapRequest<Router, impl FnMut(PeerRequest) -> PeerRequest + Clone>,
> {
    TowerToHyperService::new(tower::ServiceExt::map_request(
        router,
        move |mut r: PeerRequest| {
            r.extensions_mut().insert(Peer(peer));
            r
        },
    ))
}

type PeerRequest = hyper::Request<hyper::body::Incoming>;

/// A connection builder with the header timeout.
fn http1(header_timeout: Duration, keep_alive: bool) -> hyper::server::conn::http1::Builder {
    let mut b = hyper::server::conn::http1::Builder::new();
    b.timer(TokioTimer::new())
        .header_read_timeout(header_timeout)
        .keep_alive(keep_alive);
    b
}

/// A connection beyond the limits: its head read (or it replaced, or timed out), then the
/// emergency stop served or 503.
async fn screen(
    mut stream: TcpStream,
    peer: SocketAddr,
    mut place: Waiter,
    why: Beyond,
    limits: Limits,
    spare: Router,
    spares: Arc<Semaphore>,
) {
    let partial = place.partial.clone();
    let read = read_head(&mut stream, HEAD_MAX, Some(&partial));
    let head = tokio::select! {
        h = tokio::time::timeout(SCREEN_TIMEOUT, read) => h,
        _ = &mut place.replaced => {
            tracing::debug!("connection beyond the limits closed: newer ones are waiting");
            return;
        }
    };
    drop(place);
    let head = match head {
        Ok(Ok(h)) => h,
        Ok(Err(e)) => {
            tracing::debug!(error = %e, "connection beyond the limits closed");
            return;
        }
        Err(_) => {
            tracing::debug!("connection beyond the limits closed: no request head in time");
            return;
        }
    };
    if !is_safety_command(&head) {
        let message = match why {
            Beyond::Server => format!(
                "the server is at its connection limit ([server] max_connections = {}); \
                 beyond it only the safety commands (emergency stop, land, abort) are answered",
                limits.max
            ),
            Beyond::Client => format!(
                "this client holds its share of connections ([server] \
                 max_connections_per_client = {}); beyond it only the safety commands \
                 (emergency stop, land, abort) are answered",
                limits.per_client
            ),
        };
        let _ = tokio::time::timeout(SCREEN_TIMEOUT, unavailable(&mut stream, &message)).await;
        return;
    }
    let Ok(Ok(_permit)) = tokio::time::timeout(SCREEN_TIMEOUT, spares.acquire_owned()).await else {
        let _ = tokio::time::timeout(
            SCREEN_TIMEOUT,
            unavailable(&mut stream, "too many safety commands at once; try again"),
        )
        .await;
        return;
    };
    let io = TokioIo::new(Prefixed {
        head,
        at: 0,
        inner: stream,
    });
    let conn = http1(limits.header_timeout.min(SCREEN_TIMEOUT), false)
        .serve_connection(io, with_peer(spare, peer));
    match tokio::time::timeout(SPARE_SERVE_TIMEOUT, conn).await {
        Ok(Err(e)) => tracing::debug!(error = %e, "spare connection ended"),
        Err(_) => tracing::debug!("spare connection closed: served too long"),
        Ok(Ok(())) => {}
    }
}

/// Reads up to the end of a request's head (`\r\n\r\n`), and whatever came with it, at
/// most `max` bytes; `partial` is set once part of it has come.
pub(super) async fn read_head<S: AsyncRead + Unpin>(
    s: &mut S,
    max: usize,
    partial: Option<&AtomicBool>,
) -> io::Result<Vec<u8>> {
    let mut buf = Vec::with_capacity(1024);
    let mut chunk = [0u8; 2048];
    loop {
        let n = s.read(&mut chunk).await?;
        if n == 0 {
            return Err(io::ErrorKind::UnexpectedEof.into());
        }
        // Only the new bytes (and the three before them) can complete the end.
        let from = buf.len().saturating_sub(3);
        buf.extend_from_slice(&chunk[..n]);
        if buf[from..].windows(4).any(|w| w == b"\r\n\r\n") {
            return Ok(buf);
        }
        if let Some(p) = partial {
            p.store(true, Ordering::Relaxed);
        }
        if buf.len() > max {
            return Err(io::Error::new(
                io::ErrorKind::InvalidData,
                "request head too large",
            ));
        }
    }
}

/// Whether a request head's first line is one of the operator's safety commands, served
/// beyond the limits like the emergency stop (a query is allowed; the router checks the
/// rest): `POST` to `/api/v1/emergency-stop`, `/api/v1/fleet/land`,
/// `/api/v1/fleet/{name}/land`, `/api/v1/missions/{id}/abort` or
/// `/api/v1/campaigns/{id}/abort`.
fn is_safety_command(head: &[u8]) -> bool {
    let line = head.split(|&b| b == b'\n').next().unwrap_or_default();
    let mut words = line.split(|&b| b == b' ');
    let method = words.next().unwrap_or_default();
    let target = words.next().unwrap_or_default();
    let path = target.split(|&b| b == b'?').next().unwrap_or_default();
    is_safety_route(method, path)
}

/// Whether `method` on `path` (no query) is one of the operator's safety commands (see
/// [`is_safety_command`]); the spare connections' router checks it again.
pub(super) fn is_safety_route(method: &[u8], path: &[u8]) -> bool {
    if method != b"POST" {
        return false;
    }
    let Some(rest) = path.strip_prefix(b"/api/v1/") else {
        return false;
    };
    let parts: Vec<&[u8]> = rest.split(|&b| b == b'/').collect();
    // One path segment of a name or an id: not empty.
    let named = |p: &[u8]| !p.is_empty();
    match parts.as_slice() {
        [b"emergency-stop"] => true,
        [b"fleet", b"land"] => true,
        [b"fleet", name, b"land"] => named(name),
        [b"missions" | b"campaigns", id, b"abort"] => named(id),
        _ => false,
    }
}

/// Answers 503 `unavailable` (the API's JSON error) and closes.
async fn unavailable(stream: &mut TcpStream, message: &str) -> io::Result<()> {
    let body = serde_json::to_string(&ErrorBody {
        error: ErrorDetail {
            code: "unavailable".into(),
            message: message.into(),
        },
    })
    .unwrap_or_default();
    let resp = format!(
        "HTTP/1.1 503 Service Unavailable\r\ncontent-type: application/json\r\n\
         content-length: {}\r\nconnection: close\r\n\r\n{body}",
        body.len()
    );
    stream.write_all(resp.as_bytes()).await?;
    stream.shutdown().await
}

/// A stream whose first bytes (a request head already read) are given again.
struct Prefixed<S> {
    head: Vec<u8>,
    at: usize,
    inner: S,
}

impl<S: AsyncRead + Unpin> AsyncRead for Prefixed<S> {
    fn poll_read(
        self: Pin<&mut Self>,
        cx: &mut Context<'_>,
        buf: &mut ReadBuf<'_>,
    ) -> Poll<io::Result<()>> {
        let this = self.get_mut();
        let rest = this.head.get(this.at..).unwrap_or_default();
        if !rest.is_empty() {
            let n = rest.len().min(buf.remaining());
            buf.put_slice(&rest[..n]);
            this.at += n;
            return Poll::Ready(Ok(()));
        }
        Pin::new(&mut this.inner).poll_read(cx, buf)
    }
}

impl<S: AsyncWrite + Unpin> AsyncWrite for Prefixed<S> {
    fn poll_write(
        self: Pin<&mut Self>,
        cx: &mut Context<'_>,
        buf: &[u8],
    ) -> Poll<io::Result<usize>> {
        Pin::new(&mut self.get_mut().inner).poll_write(cx, buf)
    }
    fn poll_flush(self: Pin<&mut Self>, cx: &mut Context<'_>) -> Poll<io::Result<()>> {
        Pin::new(&mut self.get_mut().inner).poll_flush(cx)
    }
    fn poll_shutdown(self: Pin<&mut Self>, cx: &mut Context<'_>) -> Poll<io::Result<()>> {
        Pin::new(&mut self.get_mut().inner).poll_shutdown(cx)
    }
    fn poll_write_vectored(
        self: Pin<&mut Self>,
        cx: &mut Context<'_>,
        bufs: &[io::IoSlice<'_>],
    ) -> Poll<io::Result<usize>> {
        Pin::new(&mut self.get_mut().inner).poll_write_vectored(cx, bufs)
    }
    fn is_write_vectored(&self) -> bool {
        self.inner.is_write_vectored()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_oldest_connection_being_read_is_replaced_by_a_new_one() {
        use oneshot::error::TryRecvError::{Closed, Empty};
        let room = WaitingRoom::new(SCREENED_CONNECTIONS);
        let mut places: Vec<_> = (0..SCREENED_CONNECTIONS).map(|_| room.enter()).collect();
        let _newest = room.enter();
        assert_eq!(room.len(), SCREENED_CONNECTIONS);
        assert_eq!(
            places[0].replaced.try_recv(),
            Err(Closed),
            "the oldest is replaced"
        );
        assert_eq!(places[1].replaced.try_recv(), Err(Empty));
        // A slow sender goes before older connections that have sent nothing yet.
        places[10].partial.store(true, Ordering::Relaxed);
        let _newer = room.enter();
        assert_eq!(places[10].replaced.try_recv(), Err(Closed));
        assert_eq!(places[1].replaced.try_recv(), Err(Empty));
        drop(places);
        assert_eq!(room.len(), 2, "leaving frees the place");
    }

    #[test]
    fn only_the_safety_commands_are_served_beyond_the_limits() {
        for (head, yes) in [
            (
                &b"POST /api/v1/emergency-stop HTTP/1.1\r\nHost: x\r\n\r\n"[..],
                true,
            ),
            (b"POST /api/v1/emergency-stop?x=1 HTTP/1.1\r\n\r\n", true),
            (b"DELETE /api/v1/emergency-stop HTTP/1.1\r\n\r\n", false),
            (b"POST /api/v1/emergency-stopx HTTP/1.1\r\n\r\n", false),
            (b"GET /api/v1/health HTTP/1.1\r\n\r\n", false),
            (b"post /api/v1/emergency-stop HTTP/1.1\r\n\r\n", false),
            (b"POST /api/v1/fleet/land HTTP/1.1\r\n\r\n", true),
            (b"POST /api/v1/fleet/p1/land HTTP/1.1\r\n\r\n", true),
            (b"POST /api/v1/fleet//land HTTP/1.1\r\n\r\n", false),
            (b"POST /api/v1/fleet/p1/takeoff HTTP/1.1\r\n\r\n", false),
            (b"POST /api/v1/fleet/takeoff HTTP/1.1\r\n\r\n", false),
            (b"POST /api/v1/missions/m-1/abort HTTP/1.1\r\n\r\n", true),
            (b"POST /api/v1/campaigns/c-1/abort?x HTTP/1.1\r\n\r\n", true),
            (b"POST /api/v1/missions/m-1/start HTTP/1.1\r\n\r\n", false),
            (b"POST /api/v1/missions/abort HTTP/1.1\r\n\r\n", false),
            (b"GET /api/v1/fleet/land HTTP/1.1\r\n\r\n", false),
            (b"DELETE /api/v1/landing-timeout HTTP/1.1\r\n\r\n", false),
            (b"POST /api/v1/fleet/p1/land/x HTTP/1.1\r\n\r\n", false),
            (b"", false),
        ] {
            assert_eq!(
                is_safety_command(head),
                yes,
                "{}",
                String::from_utf8_lossy(head)
            );
        }
    }

    #[tokio::test]
    async fn a_head_is_read_to_its_end_and_no_further_than_the_limit() {
        let (mut a, mut b) = tokio::io::duplex(64 * 1024);
        a.write_all(b"GET / HTTP/1.1\r\nHost: x\r\n\r\nbody")
            .await
            .unwrap();
        let h = read_head(&mut b, 1024, None).await.unwrap();
        assert!(h.starts_with(b"GET / HTTP/1.1") && h.ends_with(b"\r\n\r\nbody"));
        // The end split across two reads.
        let (mut a, mut b) = tokio::io::duplex(64 * 1024);
        let reader = tokio::spawn(async move { read_head(&mut b, 1024, None).await });
        a.write_all(b"GET / HTTP/1.1\r\n\r").await.unwrap();
        a.flush().await.unwrap();
        tokio::task::yield_now().await;
        a.write_all(b"\n").await.unwrap();
        assert!(reader.await.unwrap().is_ok());
        let (mut a, mut b) = tokio::io::duplex(64 * 1024);
        a.write_all(&[b'x'; 3000]).await.unwrap();
        let e = read_head(&mut b, 1024, None).await.unwrap_err();
        assert_eq!(e.kind(), io::ErrorKind::InvalidData);
        drop(a);
        let (a, mut b) = tokio::io::duplex(64);
        drop(a);
        assert!(read_head(&mut b, 1024, None).await.is_err());
    }
}
