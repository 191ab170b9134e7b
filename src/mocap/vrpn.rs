//! VRPN: a tracker client (TCP direct and UDP call-back connections) and a server for the
//! simulated fleet, one tracker (sender) per rigid body, sensor 0.
//!
//! The byte layouts live in [`codec`]; this file only moves bytes between sockets and the
//! codec. Malformed input is counted in [`MocapStats::dropped`] and never stops a peer: a
//! bad UDP datagram is discarded, a TCP stream that loses framing is closed (server side)
//! or reported as an error (client side).
//!
//! The client believes only its server. The TCP connection is the server's (direct, or a
//! call-back from the server's IP); sender and type descriptions are believed only from it
//! (VRPN sends them reliably, never by UDP). UDP reports are believed from the server's IP
//! and from the one port its first report came from ([`super::SourceLock`]). Everything
//! else that is well-formed is counted in [`MocapStats::rejected`] and changes nothing.

pub mod codec;

use std::collections::HashMap;
use std::net::{IpAddr, Ipv4Addr, SocketAddr};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant, SystemTime, UNIX_EPOCH};

use tokio::io::{AsyncReadExt, AsyncWriteExt};
use tokio::net::{TcpListener, TcpStream, UdpSocket};
use tokio::sync::{mpsc, watch};

use self::codec::{Message, PosQuat};
use super::{
    check_pose, same_ip, MocapError, MocapFrame, MocapStats, RigidBody, SharedStats, SourceLock,
    WireError,
};

/// Default VRPN port (TCP and UDP).
pub const DEFAULT_PORT: u16 = 3883;
/// Highest sender or type id a peer may use (ids index a table).
const MAX_IDS: usize = 4096;
/// How often a call-back client repeats its UDP request.
const CALLBACK_PERIOD: Duration = Duration::from_secs(2);
/// How long `connect` waits for the server before giving up.
const CONNECT_TIMEOUT: Duration = Duration::from_secs(10);
/// How long either side waits for the peer's cookie.
const COOKIE_TIMEOUT: Duration = Duration::from_secs(5);
/// Ping period until a pong arrives.
const PING_PERIOD: Duration = Duration::from_secs(1);
/// Read buffer: room for two maximal messages.
const RBUF: usize = 2 * codec::MAX_MESSAGE + 64;

fn now_wall() -> (u32, u32) {
    let d = SystemTime::now()
        .duration_since(UNIX_EPOCH)
        .unwrap_or_default();
    (d.as_secs() as u32, d.subsec_micros())
}

/// What a peer's type id stands for, once described.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Kind {
    PosQuat,
    Ping,
    Pong,
    Other,
}

impl Kind {
    fn of(name: &str) -> Kind {
        match name {
            codec::POS_QUAT => Kind::PosQuat,
            codec::PING => Kind::Ping,
            codec::PONG => Kind::Pong,
            _ => Kind::Other,
        }
    }
}

/// A peer's id → name and id → kind tables, filled from its descriptions.
#[derive(Debug, Default)]
struct PeerTables {
    senders: Vec<Option<String>>,
    types: Vec<Option<Kind>>,
}

impl PeerTables {
    /// Records a description; an error when it is malformed or its id is out of range.
    fn describe(&mut self, m: &Message<'_>) -> Result<(), WireError> {
        let id = usize::try_from(m.header.sender).map_err(|_| WireError::Invalid {
            what: "negative described id",
        })?;
        if id >= MAX_IDS {
            return Err(WireError::TooLong {
                what: "described id",
                len: id,
                cap: MAX_IDS,
            });
        }
        let name = codec::decode_name(m.payload)?;
        if m.header.type_id == codec::TYPE_SENDER_DESCRIPTION {
            if self.senders.len() <= id {
                self.senders.resize(id + 1, None);
            }
            self.senders[id] = Some(name.to_string());
        } else {
            if self.types.len() <= id {
                self.types.resize(id + 1, None);
            }
            self.types[id] = Some(Kind::of(name));
        }
        Ok(())
    }
    fn kind(&self, type_id: i32) -> Option<Kind> {
        usize::try_from(type_id)
            .ok()
            .and_then(|i| self.types.get(i).copied().flatten())
    }
    fn sender(&self, id: i32) -> Option<&str> {
        usize::try_from(id)
            .ok()
            .and_then(|i| self.senders.get(i))
            .and_then(|s| s.as_deref())
    }
}

/// The parts of a `vrpn://` or `vrpn+tcp://` URI.
#[derive(Debug, Clone, PartialEq)]
struct VrpnUri {
    tcp_only: bool,
    filter: Option<String>,
    host: String,
    port: u16,
}

fn parse_uri(uri: &str) -> Result<VrpnUri, MocapError> {
    let (scheme, tcp_only) = if uri.starts_with("vrpn+tcp://") {
        ("vrpn+tcp", true)
    } else {
        ("vrpn", false)
    };
    let p = super::split_uri(uri, scheme)?;
    if !p.query.is_empty() {
        return Err(MocapError::BadUri {
            uri: uri.to_string(),
            why: "VRPN URIs take no query".into(),
        });
    }
    Ok(VrpnUri {
        tcp_only,
        filter: p.name.map(str::to_string),
        host: p.host.to_string(),
        port: p.port.unwrap_or(DEFAULT_PORT),
    })
}

/// A VRPN tracker client.
pub struct VrpnClient {
    uri: String,
    filter: Option<String>,
    tcp: TcpStream,
    /// Where the server sends lossy (tracker) messages, in call-back mode.
    udp: Option<UdpSocket>,
    /// The UDP source believed: the server's IP, and the port of its first report.
    udp_source: SourceLock,
    rbuf: Vec<u8>,
    rstart: usize,
    rend: usize,
    ubuf: Vec<u8>,
    wbuf: Vec<u8>,
    peer: PeerTables,
    stats: MocapStats,
    /// The sender name our pings come from, once known, and whether it was described.
    ping_as: Option<String>,
    ping_described: bool,
    next_ping: Instant,
    ponged: bool,
    bodies: Vec<RigidBody>,
}

fn io_err(uri: &str) -> impl Fn(std::io::Error) -> MocapError + '_ {
    move |source| MocapError::Io {
        uri: uri.to_string(),
        source,
    }
}

async fn exchange_cookies(tcp: &mut TcpStream) -> std::io::Result<Result<(), WireError>> {
    tcp.write_all(&codec::cookie()).await?;
    let mut c = [0u8; codec::COOKIE_LEN];
    match tokio::time::timeout(COOKIE_TIMEOUT, tcp.read_exact(&mut c)).await {
        Ok(r) => {
            r?;
        }
        Err(_) => {
            return Err(std::io::Error::new(
                std::io::ErrorKind::TimedOut,
                "no VRPN cookie",
            ))
        }
    }
    Ok(codec::check_cookie(&c))
}

impl VrpnClient {
    /// `vrpn://host[:port]` (UDP call-back connection, all trackers), `vrpn+tcp://…`
    /// (direct TCP), optionally `vrpn://Tracker0@host:port` for one tracker.
    pub async fn connect(uri: &str) -> Result<VrpnClient, MocapError> {
        let u = parse_uri(uri)?;
        let server = super::resolve(uri, &u.host, u.port).await?;
        let err = io_err(uri);
        let mut stats = MocapStats::default();
        let (tcp, udp) = if u.tcp_only {
            let mut tcp = tokio::time::timeout(CONNECT_TIMEOUT, TcpStream::connect(server))
                .await
                .map_err(|_| err(std::io::ErrorKind::TimedOut.into()))?
                .map_err(&err)?;
            exchange_cookies(&mut tcp)
                .await
                .map_err(&err)?
                .map_err(|e| MocapError::Protocol {
                    uri: uri.to_string(),
                    why: format!("server cookie: {e}"),
                })?;
            (tcp, None)
        } else {
            let udp = UdpSocket::bind((unspecified(server), 0))
                .await
                .map_err(&err)?;
            udp.connect(server).await.map_err(&err)?;
            let local_ip = udp.local_addr().map_err(&err)?.ip();
            // Unconnect by binding a fresh socket on that address: the server replies from
            // its own port, which a connected socket would accept, but hostile senders
            // elsewhere must be counted rather than silently filtered by the kernel.
            let udp = UdpSocket::bind((local_ip, 0)).await.map_err(&err)?;
            let listener = TcpListener::bind((local_ip, 0)).await.map_err(&err)?;
            let request = codec::encode_callback(listener.local_addr().map_err(&err)?);
            let deadline = Instant::now() + CONNECT_TIMEOUT;
            let tcp = loop {
                if Instant::now() >= deadline {
                    return Err(err(std::io::Error::new(
                        std::io::ErrorKind::TimedOut,
                        "VRPN server did not call back",
                    )));
                }
                udp.send_to(&request, server).await.map_err(&err)?;
                let resend = tokio::time::Instant::now() + CALLBACK_PERIOD;
                let mut got = None;
                while got.is_none() {
                    tokio::select! {
                        a = listener.accept() => {
                            let (mut tcp, peer) = a.map_err(&err)?;
                            if !same_ip(peer.ip(), server.ip()) {
                                // Only the server calls back; anyone else is refused
                                // before a byte is read.
                                stats.packets += 1;
                                stats.rejected += 1;
                                tracing::warn!(%peer, %server, "VRPN call-back from another host refused");
                                continue;
                            }
                            match exchange_cookies(&mut tcp).await {
                                Ok(Ok(())) => got = Some(tcp),
                                other => {
                                    stats.dropped += 1;
                                    tracing::debug!(%peer, ?other, "VRPN call-back without a valid cookie");
                                }
                            }
                        }
                        _ = tokio::time::sleep_until(resend) => break,
                    }
                }
                if let Some(t) = got {
                    break t;
                }
            };
            (tcp, Some(udp))
        };
        let mut c = VrpnClient {
            uri: uri.to_string(),
            filter: u.filter.clone(),
            tcp,
            udp,
            udp_source: SourceLock::new(server.ip()),
            rbuf: vec![0; RBUF],
            rstart: 0,
            rend: 0,
            ubuf: vec![0; codec::MAX_MESSAGE + 1],
            wbuf: Vec::with_capacity(512),
            peer: PeerTables::default(),
            stats,
            ping_as: u.filter,
            ping_described: false,
            next_ping: Instant::now(),
            ponged: false,
            bodies: Vec::new(),
        };
        if let Some(udp) = &c.udp {
            let addr = udp.local_addr().map_err(&err)?;
            let (s, us) = now_wall();
            codec::encode_udp_description(&mut c.wbuf, s, us, addr);
            c.flush().await?;
        }
        tracing::info!(uri, tcp_only = u.tcp_only, "VRPN connected");
        Ok(c)
    }

    async fn flush(&mut self) -> Result<(), MocapError> {
        if !self.wbuf.is_empty() {
            self.tcp
                .write_all(&self.wbuf)
                .await
                .map_err(io_err(&self.uri))?;
            self.wbuf.clear();
        }
        Ok(())
    }

    /// Sends a ping when one is due (until the first pong).
    async fn maybe_ping(&mut self) -> Result<(), MocapError> {
        let Some(name) = &self.ping_as else {
            return Ok(());
        };
        if self.ponged || Instant::now() < self.next_ping {
            return Ok(());
        }
        let (s, us) = now_wall();
        if !self.ping_described {
            let _ = codec::encode_description(
                &mut self.wbuf,
                s,
                us,
                codec::TYPE_SENDER_DESCRIPTION,
                0,
                name,
            );
            let _ = codec::encode_description(
                &mut self.wbuf,
                s,
                us,
                codec::TYPE_TYPE_DESCRIPTION,
                0,
                codec::PING,
            );
            self.ping_described = true;
        }
        codec::encode_message(&mut self.wbuf, s, us, 0, 0, &[]);
        self.next_ping = Instant::now() + PING_PERIOD;
        self.flush().await
    }

    /// Handles one message from the server.
    fn handle(&mut self, m: &Message<'_>) {
        self.stats.packets += 1;
        match m.header.type_id {
            codec::TYPE_SENDER_DESCRIPTION | codec::TYPE_TYPE_DESCRIPTION => {
                if let Err(e) = self.peer.describe(m) {
                    self.stats.dropped += 1;
                    tracing::debug!(uri = %self.uri, %e, "bad VRPN description");
                } else if self.ping_as.is_none()
                    && m.header.type_id == codec::TYPE_SENDER_DESCRIPTION
                {
                    self.ping_as = self.peer.sender(m.header.sender).map(str::to_string);
                }
            }
            t if t < 0 => {}
            t => match self.peer.kind(t) {
                Some(Kind::PosQuat) => {
                    let Some(name) = self.peer.sender(m.header.sender) else {
                        tracing::trace!(uri = %self.uri, "report from an undescribed sender");
                        return;
                    };
                    if matches!(&self.filter, Some(f) if f != name) {
                        return;
                    }
                    match PosQuat::decode(m.payload) {
                        Ok(pq) if pq.sensor == 0 => {
                            if let Err(e) = check_pose(pq.pos, pq.quat) {
                                self.stats.dropped += 1;
                                tracing::debug!(uri = %self.uri, body = name, %e, "VRPN pose refused");
                                return;
                            }
                            if let Some(b) = self.bodies.iter_mut().find(|b| b.name == name) {
                                b.position = pq.pos;
                                b.orientation = pq.quat;
                            } else {
                                self.bodies.push(RigidBody {
                                    name: name.to_string(),
                                    position: pq.pos,
                                    orientation: pq.quat,
                                });
                            }
                        }
                        Ok(_) => {}
                        Err(e) => {
                            self.stats.dropped += 1;
                            tracing::debug!(uri = %self.uri, %e, "bad Pos_Quat");
                        }
                    }
                }
                Some(Kind::Pong) => self.ponged = true,
                Some(_) => {}
                None => tracing::trace!(uri = %self.uri, "message of an undescribed type"),
            },
        }
    }

    /// Whether the server answered a ping.
    pub fn ponged(&self) -> bool {
        self.ponged
    }

    /// The next batch of tracker reports: every report that arrived in one read.
    pub async fn next_frame(&mut self) -> Result<MocapFrame, MocapError> {
        loop {
            self.maybe_ping().await?;
            if self.rend == self.rbuf.len() {
                self.rbuf.copy_within(self.rstart..self.rend, 0);
                self.rend -= self.rstart;
                self.rstart = 0;
            }
            let ping_at = tokio::time::Instant::from_std(self.next_ping);
            let waiting_ping = self.ping_as.is_some() && !self.ponged;
            enum Got {
                Tcp(usize),
                Udp(usize, SocketAddr),
                Tick,
            }
            let got = {
                let tcp = &mut self.tcp;
                let rbuf = &mut self.rbuf[self.rend..];
                let udp = self.udp.as_ref();
                let ubuf = &mut self.ubuf;
                tokio::select! {
                    r = tcp.read(rbuf) => Got::Tcp(r.map_err(io_err(&self.uri))?),
                    r = async {
                        match udp {
                            Some(u) => u.recv_from(ubuf).await,
                            None => std::future::pending().await,
                        }
                    } => {
                        let (n, a) = r.map_err(io_err(&self.uri))?;
                        Got::Udp(n, a)
                    }
                    _ = tokio::time::sleep_until(ping_at), if waiting_ping => Got::Tick,
                }
            };
            match got {
                Got::Tick => continue,
                Got::Tcp(0) => {
                    return Err(MocapError::Protocol {
                        uri: self.uri.clone(),
                        why: "server closed the connection".into(),
                    })
                }
                Got::Tcp(n) => {
                    self.rend += n;
                    loop {
                        let rbuf = std::mem::take(&mut self.rbuf);
                        let r = codec::decode_message(&rbuf[self.rstart..self.rend]);
                        let step = match r {
                            Ok((m, used)) => {
                                self.handle(&m);
                                Ok(used)
                            }
                            Err(e) => Err(e),
                        };
                        self.rbuf = rbuf;
                        match step {
                            Ok(used) => self.rstart += used,
                            Err(WireError::Incomplete { .. }) => break,
                            Err(e) => {
                                self.stats.dropped += 1;
                                return Err(MocapError::Protocol {
                                    uri: self.uri.clone(),
                                    why: format!("TCP stream lost framing: {e}"),
                                });
                            }
                        }
                    }
                    if self.rstart == self.rend {
                        self.rstart = 0;
                        self.rend = 0;
                    }
                }
                Got::Udp(n, from) => {
                    let ubuf = std::mem::take(&mut self.ubuf);
                    self.udp_datagram(ubuf.get(..n).unwrap_or(&[]), from);
                    self.ubuf = ubuf;
                }
            }
            if !self.bodies.is_empty() {
                self.stats.frames += 1;
                return Ok(MocapFrame {
                    bodies: std::mem::take(&mut self.bodies),
                    received: Instant::now(),
                });
            }
        }
    }

    /// Handles one UDP datagram: malformed parts are dropped (whoever sent them),
    /// well-formed messages from anyone but the server, and descriptions by UDP, are
    /// rejected; the server's reports are handled.
    fn udp_datagram(&mut self, d: &[u8], from: SocketAddr) {
        if d.is_empty() || d.len() > codec::MAX_MESSAGE {
            self.stats.packets += 1;
            self.stats.dropped += 1;
            return;
        }
        let mut msgs = Vec::new();
        let mut rest = d;
        let mut bad = None;
        while !rest.is_empty() {
            match codec::decode_message(rest) {
                Ok((m, used)) => {
                    msgs.push(m);
                    rest = rest.get(used..).unwrap_or(&[]);
                }
                Err(e) => {
                    bad = Some(e);
                    break;
                }
            }
        }
        let from_server = self.udp_source.allows(from);
        if !from_server {
            self.stats.packets += msgs.len() as u64;
            self.stats.rejected += msgs.len() as u64;
            if !msgs.is_empty() {
                tracing::debug!(uri = %self.uri, %from, messages = msgs.len(), "VRPN datagram from a stranger rejected");
            }
        } else {
            // Learn the server's port from its first clean datagram of reports only: a
            // description by UDP is never the server's.
            if bad.is_none() && msgs.iter().all(|m| m.header.type_id >= 0) {
                self.udp_source.learn(from);
            }
            for m in &msgs {
                if m.header.type_id < 0 {
                    self.stats.packets += 1;
                    self.stats.rejected += 1;
                    tracing::debug!(uri = %self.uri, %from, type_id = m.header.type_id, "VRPN system message by UDP rejected");
                } else {
                    self.handle(m);
                }
            }
        }
        if let Some(e) = bad {
            self.stats.packets += 1;
            self.stats.dropped += 1;
            tracing::debug!(uri = %self.uri, %from, %e, "bad VRPN datagram");
        }
    }

    /// Counters: messages received, malformed ones (and refused poses) dropped, messages
    /// from strangers rejected, frames returned.
    pub fn stats(&self) -> MocapStats {
        self.stats
    }

    /// The server's UDP source port, once its first report arrived (call-back mode).
    pub fn server_udp_port(&self) -> Option<u16> {
        self.udp_source.port()
    }

    /// The local UDP address the server sends tracker reports to (call-back mode only).
    pub fn udp_addr(&self) -> Option<SocketAddr> {
        self.udp.as_ref().and_then(|u| u.local_addr().ok())
    }
}

fn unspecified(a: SocketAddr) -> IpAddr {
    match a {
        SocketAddr::V4(_) => IpAddr::V4(Ipv4Addr::UNSPECIFIED),
        SocketAddr::V6(_) => IpAddr::V6(std::net::Ipv6Addr::UNSPECIFIED),
    }
}

/// Bytes queued for one client, sent in order.
struct Outgoing {
    bytes: Vec<u8>,
    /// Send by UDP to this address instead of the TCP stream.
    udp: Option<SocketAddr>,
}

/// Per-connection state the publisher and the reader share.
#[derive(Debug, Default)]
struct ConnState {
    /// How many of the server's senders this client has been described.
    described: usize,
    /// Whether the server's type descriptions went out.
    types_sent: bool,
    /// Where to send lossy messages (the client's UDP description).
    udp: Option<SocketAddr>,
}

struct Conn {
    tx: mpsc::Sender<Outgoing>,
    state: Mutex<ConnState>,
}

/// Server-side sender (body) names, numbered in order of first use.
#[derive(Debug, Default)]
struct Names {
    list: Vec<String>,
    ids: HashMap<String, i32>,
}

impl Names {
    fn id(&mut self, name: &str) -> Option<i32> {
        if let Some(&i) = self.ids.get(name) {
            return Some(i);
        }
        if name.is_empty() || name.len() > codec::MAX_NAME || self.list.len() >= MAX_IDS {
            return None;
        }
        let i = self.list.len() as i32;
        self.list.push(name.to_string());
        self.ids.insert(name.to_string(), i);
        Some(i)
    }
}

/// The server's type ids.
const SERVER_POS_QUAT: i32 = 0;
const SERVER_PONG: i32 = 1;

struct ServerInner {
    stats: SharedStats,
    names: Mutex<Names>,
    conns: Mutex<Vec<Arc<Conn>>>,
    udp: Arc<UdpSocket>,
    callbacks: Mutex<HashMap<SocketAddr, Instant>>,
}

fn lock<T>(m: &Mutex<T>) -> std::sync::MutexGuard<'_, T> {
    m.lock().unwrap_or_else(|p| p.into_inner())
}

impl ServerInner {
    /// Appends descriptions of types (on first use) and of senders not yet described.
    fn pending_descriptions(&self, st: &mut ConnState, out: &mut Vec<u8>) {
        let (s, us) = now_wall();
        if !st.types_sent {
            st.types_sent = true;
            for (id, name) in [
                (SERVER_POS_QUAT, codec::POS_QUAT),
                (SERVER_PONG, codec::PONG),
            ] {
                let _ =
                    codec::encode_description(out, s, us, codec::TYPE_TYPE_DESCRIPTION, id, name);
            }
        }
        let names = lock(&self.names);
        for (i, name) in names.list.iter().enumerate().skip(st.described) {
            let _ = codec::encode_description(
                out,
                s,
                us,
                codec::TYPE_SENDER_DESCRIPTION,
                i as i32,
                name,
            );
        }
        st.described = names.list.len();
    }
}

/// A VRPN server publishing one tracker (sender) per rigid body.
pub struct VrpnServer {
    /// TCP and UDP address (same port).
    pub addr: SocketAddr,
    inner: Arc<ServerInner>,
    /// Dropping the server drops this and every task stops.
    _shutdown: watch::Sender<()>,
}

impl VrpnServer {
    /// Listens on TCP and UDP at `bind` (port 0 for any; both get the same port).
    pub async fn bind(bind: SocketAddr) -> std::io::Result<VrpnServer> {
        let (listener, udp) = bind_pair(bind).await?;
        let addr = listener.local_addr()?;
        let inner = Arc::new(ServerInner {
            stats: SharedStats::default(),
            names: Mutex::new(Names::default()),
            conns: Mutex::new(Vec::new()),
            udp: Arc::new(udp),
            callbacks: Mutex::new(HashMap::new()),
        });
        let (tx, rx) = watch::channel(());
        tokio::spawn(accept_loop(inner.clone(), listener, rx.clone()));
        tokio::spawn(udp_loop(inner.clone(), rx));
        tracing::info!(%addr, "VRPN server listening");
        Ok(VrpnServer {
            addr,
            inner,
            _shutdown: tx,
        })
    }

    /// Number of connected clients.
    pub fn clients(&self) -> usize {
        lock(&self.inner.conns).len()
    }

    /// Sends every connected client one Pos_Quat report per body (descriptions first).
    pub async fn publish(&self, bodies: &[RigidBody]) {
        let ids: Vec<Option<i32>> = {
            let mut names = lock(&self.inner.names);
            bodies.iter().map(|b| names.id(&b.name)).collect()
        };
        let conns: Vec<Arc<Conn>> = lock(&self.inner.conns).clone();
        let (s, us) = now_wall();
        for c in conns {
            let mut desc = Vec::new();
            let udp = {
                let mut st = lock(&c.state);
                self.inner.pending_descriptions(&mut st, &mut desc);
                st.udp
            };
            let mut reports = Vec::with_capacity(bodies.len() * 88);
            for (b, id) in bodies.iter().zip(&ids) {
                let Some(id) = *id else { continue };
                let pq = PosQuat {
                    sensor: 0,
                    pos: b.position,
                    quat: b.orientation,
                };
                codec::encode_message(&mut reports, s, us, id, SERVER_POS_QUAT, &pq.encode());
            }
            if !desc.is_empty() {
                let _ = c.tx.try_send(Outgoing {
                    bytes: desc,
                    udp: None,
                });
            }
            if !reports.is_empty()
                && c.tx
                    .try_send(Outgoing {
                        bytes: reports,
                        udp,
                    })
                    .is_err()
            {
                tracing::debug!("VRPN client queue full; reports dropped");
            }
        }
        self.inner.stats.frame();
    }

    /// Counters: messages and datagrams received, hostile ones dropped, frames published.
    pub fn stats(&self) -> MocapStats {
        self.inner.stats.snapshot()
    }
}

/// Binds TCP and UDP on the same port (retrying when port 0 gave a UDP-busy port).
async fn bind_pair(bind: SocketAddr) -> std::io::Result<(TcpListener, UdpSocket)> {
    let mut last = None;
    for _ in 0..16 {
        let listener = TcpListener::bind(bind).await?;
        let addr = listener.local_addr()?;
        match UdpSocket::bind(addr).await {
            Ok(u) => return Ok((listener, u)),
            Err(e) if bind.port() == 0 => last = Some(e),
            Err(e) => return Err(e),
        }
    }
    Err(last.unwrap_or_else(|| std::io::ErrorKind::AddrInUse.into()))
}

async fn accept_loop(
    inner: Arc<ServerInner>,
    listener: TcpListener,
    mut stop: watch::Receiver<()>,
) {
    loop {
        tokio::select! {
            _ = stop.changed() => return,
            a = listener.accept() => match a {
                Ok((tcp, peer)) => {
                    tokio::spawn(serve_conn(inner.clone(), tcp, peer, stop.clone()));
                }
                Err(e) => {
                    tracing::warn!(%e, "VRPN accept failed");
                    tokio::time::sleep(Duration::from_millis(50)).await;
                }
            }
        }
    }
}

async fn udp_loop(inner: Arc<ServerInner>, mut stop: watch::Receiver<()>) {
    let mut buf = vec![0u8; codec::MAX_MESSAGE + 1];
    loop {
        let r = tokio::select! {
            _ = stop.changed() => return,
            r = inner.udp.recv_from(&mut buf) => r,
        };
        let (n, from) = match r {
            Ok(x) => x,
            Err(e) => {
                // ICMP port-unreachable from a closed client shows up here; keep going.
                tracing::trace!(%e, "VRPN UDP receive error");
                continue;
            }
        };
        inner.stats.packet();
        let target = match codec::decode_callback(buf.get(..n).unwrap_or(&[])) {
            Ok(t) => t,
            Err(e) => {
                inner.stats.drop_one();
                tracing::debug!(%from, %e, "bad VRPN call-back request");
                continue;
            }
        };
        {
            let mut seen = lock(&inner.callbacks);
            let now = Instant::now();
            seen.retain(|_, t| now.duration_since(*t) < Duration::from_secs(10));
            if seen.contains_key(&target) || seen.len() > 256 {
                continue;
            }
            seen.insert(target, now);
        }
        let inner2 = inner.clone();
        let stop2 = stop.clone();
        tokio::spawn(async move {
            match tokio::time::timeout(Duration::from_secs(3), TcpStream::connect(target)).await {
                Ok(Ok(tcp)) => serve_conn(inner2, tcp, target, stop2).await,
                other => tracing::debug!(%target, ?other, "VRPN call-back failed"),
            }
        });
    }
}

/// Runs one client connection: cookie, descriptions, then reads its messages (pings,
/// descriptions, UDP description) until it closes or misbehaves.
async fn serve_conn(
    inner: Arc<ServerInner>,
    mut tcp: TcpStream,
    peer: SocketAddr,
    mut stop: watch::Receiver<()>,
) {
    let _ = tcp.set_nodelay(true);
    match exchange_cookies(&mut tcp).await {
        Ok(Ok(())) => {}
        other => {
            inner.stats.packet();
            inner.stats.drop_one();
            tracing::debug!(%peer, ?other, "VRPN client without a valid cookie");
            return;
        }
    }
    let (mut rd, mut wr) = tcp.into_split();
    let (tx, mut rx) = mpsc::channel::<Outgoing>(256);
    let conn = Arc::new(Conn {
        tx,
        state: Mutex::new(ConnState::default()),
    });
    {
        let mut first = Vec::new();
        inner.pending_descriptions(&mut lock(&conn.state), &mut first);
        let _ = conn.tx.try_send(Outgoing {
            bytes: first,
            udp: None,
        });
    }
    lock(&inner.conns).push(conn.clone());
    let udp = inner.udp.clone();
    let mut wstop = stop.clone();
    let writer = tokio::spawn(async move {
        loop {
            let o = tokio::select! {
                _ = wstop.changed() => return,
                o = rx.recv() => match o { Some(o) => o, None => return },
            };
            let r = match o.udp {
                Some(a) => udp.send_to(&o.bytes, a).await.map(|_| ()),
                None => wr.write_all(&o.bytes).await,
            };
            if let Err(e) = r {
                tracing::debug!(%e, "VRPN send failed");
                if o.udp.is_none() {
                    return;
                }
            }
        }
    });
    tracing::info!(%peer, "VRPN client connected");
    let mut buf = vec![0u8; RBUF];
    let (mut start, mut end) = (0usize, 0usize);
    let mut tables = PeerTables::default();
    'conn: loop {
        if end == buf.len() {
            buf.copy_within(start..end, 0);
            end -= start;
            start = 0;
        }
        let n = tokio::select! {
            _ = stop.changed() => break,
            r = rd.read(&mut buf[end..]) => match r { Ok(0) | Err(_) => break, Ok(n) => n },
        };
        end += n;
        loop {
            let (m, used) = match codec::decode_message(&buf[start..end]) {
                Ok(x) => x,
                Err(WireError::Incomplete { .. }) => break,
                Err(e) => {
                    inner.stats.packet();
                    inner.stats.drop_one();
                    tracing::debug!(%peer, %e, "VRPN client stream lost framing; closing");
                    break 'conn;
                }
            };
            inner.stats.packet();
            match m.header.type_id {
                codec::TYPE_SENDER_DESCRIPTION | codec::TYPE_TYPE_DESCRIPTION => {
                    let _ = tables.describe(&m).map_err(|_| inner.stats.drop_one());
                }
                codec::TYPE_UDP_DESCRIPTION => match codec::decode_udp_description(&m) {
                    Ok(mut a) => {
                        if a.ip().is_unspecified() {
                            a.set_ip(peer.ip());
                        }
                        lock(&conn.state).udp = Some(a);
                    }
                    Err(_) => inner.stats.drop_one(),
                },
                t if t >= 0 && tables.kind(t) == Some(Kind::Ping) => {
                    let id = tables
                        .sender(m.header.sender)
                        .and_then(|n| lock(&inner.names).ids.get(n).copied());
                    if let Some(id) = id {
                        let mut out = Vec::new();
                        inner.pending_descriptions(&mut lock(&conn.state), &mut out);
                        let (s, us) = now_wall();
                        codec::encode_message(&mut out, s, us, id, SERVER_PONG, &[]);
                        let _ = conn.tx.try_send(Outgoing {
                            bytes: out,
                            udp: None,
                        });
                    }
                }
                _ => {}
            }
            start += used;
        }
        if start == end {
            start = 0;
            end = 0;
        }
    }
    lock(&inner.conns).retain(|c| !Arc::ptr_eq(c, &conn));
    drop(conn);
    writer.abort();
    tracing::info!(%peer, "VRPN client gone");
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn uris() {
        let u = parse_uri("vrpn://Tracker0@10.0.0.2:3884").unwrap();
        assert_eq!(
            u,
            VrpnUri {
                tcp_only: false,
                filter: Some("Tracker0".into()),
                host: "10.0.0.2".into(),
                port: 3884
            }
        );
        let u = parse_uri("vrpn+tcp://localhost").unwrap();
        assert!(u.tcp_only);
        assert_eq!(u.port, DEFAULT_PORT);
        assert!(parse_uri("vrpn://").is_err());
        assert!(parse_uri("vrpn://h:notaport").is_err());
        assert!(parse_uri("vrpn://@h").is_err());
    }

    #[test]
    fn tables_refuse_huge_ids() {
        let mut t = PeerTables::default();
        let mut out = Vec::new();
        codec::encode_description(
            &mut out,
            0,
            0,
            codec::TYPE_SENDER_DESCRIPTION,
            1_000_000,
            "x",
        )
        .unwrap();
        let (m, _) = codec::decode_message(&out).unwrap();
        assert!(t.describe(&m).is_err());
        assert!(t.senders.is_empty());
    }
}
