//! NatNet (OptiTrack Motive): a client (3.x and 4.1 frames, unicast and multicast) and a
//! server (a Motive emulator) for the simulated fleet.
//!
//! The byte layouts live in [`codec`]; this file moves datagrams. Malformed, truncated and
//! oversized datagrams, and poses that fail [`super::check_pose`], are counted in
//! [`MocapStats::dropped`] and skipped.
//!
//! The client believes only its server: replies (server info, model definitions, …) from
//! the server's command address exactly, frames of data (unicast or multicast) from the
//! server's IP and the one port its first frame came from ([`super::SourceLock`]).
//! Well-formed packets from anywhere else are counted in [`MocapStats::rejected`] and
//! change nothing.

pub mod codec;

use std::collections::HashMap;
use std::net::{IpAddr, Ipv4Addr, SocketAddr, SocketAddrV4};
use std::sync::atomic::{AtomicBool, AtomicI32, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use tokio::net::UdpSocket;
use tokio::sync::watch;

use self::codec::{FrameBody, FrameInfo, RigidBodyDesc, ServerInfo, Version};
use super::{
    check_pose, same_ip, MocapError, MocapFrame, MocapStats, RigidBody, SharedStats, SourceLock,
};

/// Motive's default command port.
pub const COMMAND_PORT: u16 = 1510;
/// Motive's default data port.
pub const DATA_PORT: u16 = 1511;
/// Motive's default multicast group.
pub const MULTICAST_GROUP: Ipv4Addr = Ipv4Addr::new(239, 255, 42, 99);
/// Unicast keep-alive period.
const KEEPALIVE: Duration = Duration::from_secs(1);
/// How long `connect` waits for server info.
const CONNECT_TIMEOUT: Duration = Duration::from_secs(5);
/// How long `connect` waits for model definitions before going on without names.
const MODELDEF_TIMEOUT: Duration = Duration::from_secs(2);
/// Request retry period during `connect`.
const RETRY: Duration = Duration::from_millis(250);
/// Most unicast clients a server streams to.
const MAX_CLIENTS: usize = 64;

/// The parts of a `natnet://` URI.
#[derive(Debug, Clone, PartialEq)]
struct NatNetUri {
    host: String,
    command_port: u16,
    multicast: Option<Ipv4Addr>,
    data_port: Option<u16>,
    interface: Option<Ipv4Addr>,
}

fn parse_uri(uri: &str) -> Result<NatNetUri, MocapError> {
    let p = super::split_uri(uri, "natnet")?;
    let bad = |why: String| MocapError::BadUri {
        uri: uri.to_string(),
        why,
    };
    if p.name.is_some() {
        return Err(bad("NatNet URIs take no body name".into()));
    }
    let mut u = NatNetUri {
        host: p.host.to_string(),
        command_port: p.port.unwrap_or(COMMAND_PORT),
        multicast: None,
        data_port: None,
        interface: None,
    };
    for (k, v) in p.query {
        match k {
            "multicast" => {
                let g: Ipv4Addr = v.parse().map_err(|_| bad(format!("bad group '{v}'")))?;
                if !g.is_multicast() {
                    return Err(bad(format!("{g} is not a multicast group")));
                }
                u.multicast = Some(g);
            }
            "data_port" => {
                u.data_port = Some(v.parse().map_err(|_| bad(format!("bad data_port '{v}'")))?)
            }
            "interface" => {
                u.interface = Some(v.parse().map_err(|_| bad(format!("bad interface '{v}'")))?)
            }
            other => return Err(bad(format!("unknown parameter '{other}'"))),
        }
    }
    Ok(u)
}

/// A NatNet client.
pub struct NatNetClient {
    uri: String,
    server: SocketAddr,
    cmd: UdpSocket,
    /// The multicast data socket, when streaming by multicast.
    data: Option<UdpSocket>,
    version: Version,
    info: ServerInfo,
    names: HashMap<i32, String>,
    stats: MocapStats,
    /// Where frames of data are believed from: the server's IP, and the port of its
    /// first frame.
    frame_source: SourceLock,
    /// Whether a rejection was already logged at warn level (the first one is worth an
    /// operator's attention: a wrong host in the URI looks exactly like this).
    warned_rejected: bool,
    cbuf: Vec<u8>,
    dbuf: Vec<u8>,
    fbodies: Vec<FrameBody>,
    next_keepalive: tokio::time::Instant,
    last_modeldef_request: Option<Instant>,
}

fn io_err(uri: &str) -> impl Fn(std::io::Error) -> MocapError + '_ {
    move |source| MocapError::Io {
        uri: uri.to_string(),
        source,
    }
}

/// The connect payload the NatNet SDK sends: a sender block (name, versions).
fn connect_payload() -> [u8; 264] {
    let mut p = [0u8; 264];
    p[..6].copy_from_slice(b"dacoop");
    p[260..264].copy_from_slice(&[4, 1, 0, 0]);
    p
}

impl NatNetClient {
    /// `natnet://host[:command_port]` (unicast), `natnet://host?multicast=239.255.42.99`
    /// (optionally `&data_port=1511&interface=IP`).
    pub async fn connect(uri: &str) -> Result<NatNetClient, MocapError> {
        let u = parse_uri(uri)?;
        let server = super::resolve(uri, &u.host, u.command_port).await?;
        let err = io_err(uri);
        let cmd = UdpSocket::bind((Ipv4Addr::UNSPECIFIED, 0))
            .await
            .map_err(&err)?;
        let mut c = NatNetClient {
            uri: uri.to_string(),
            server,
            cmd,
            data: None,
            version: Version::V3_1,
            info: ServerInfo {
                app_name: String::new(),
                app_version: [0; 4],
                natnet_version: [0; 4],
                clock_frequency: 0,
                data_port: 0,
                multicast: false,
                group: [0; 4],
            },
            names: HashMap::new(),
            stats: MocapStats::default(),
            frame_source: SourceLock::new(server.ip()),
            warned_rejected: false,
            cbuf: vec![0; codec::MAX_PACKET + 1],
            dbuf: vec![0; codec::MAX_PACKET + 1],
            fbodies: Vec::new(),
            next_keepalive: tokio::time::Instant::now() + KEEPALIVE,
            last_modeldef_request: None,
        };
        let mut connect = Vec::new();
        codec::encode_packet(&mut connect, codec::NAT_CONNECT, &connect_payload());
        if !c
            .request_until(&connect, codec::NAT_SERVERINFO, CONNECT_TIMEOUT)
            .await?
        {
            return Err(err(std::io::Error::new(
                std::io::ErrorKind::TimedOut,
                "no NatNet server info",
            )));
        }
        if c.version.major < 3 {
            return Err(MocapError::Protocol {
                uri: uri.to_string(),
                why: format!("NatNet {:?} is older than 3.0", c.version),
            });
        }
        let mut req = Vec::new();
        codec::encode_packet(&mut req, codec::NAT_REQUEST_MODELDEF, &[]);
        if !c
            .request_until(&req, codec::NAT_MODELDEF, MODELDEF_TIMEOUT)
            .await?
        {
            tracing::warn!(
                uri,
                "no NatNet model definitions; bodies are unnamed until they come"
            );
        }
        if u.multicast.is_none() {
            // Frames come to the socket that sends keep-alives.
            let mut ka = Vec::new();
            codec::encode_packet(&mut ka, codec::NAT_KEEPALIVE, &[]);
            c.cmd.send_to(&ka, server).await.map_err(&err)?;
        }
        if let Some(group) = u.multicast {
            let port = u
                .data_port
                .or((c.info.data_port != 0).then_some(c.info.data_port))
                .unwrap_or(DATA_PORT);
            let iface = u.interface.unwrap_or(match server.ip() {
                IpAddr::V4(ip) if ip.is_loopback() => Ipv4Addr::LOCALHOST,
                _ => Ipv4Addr::UNSPECIFIED,
            });
            let data = UdpSocket::bind((Ipv4Addr::UNSPECIFIED, port))
                .await
                .map_err(&err)?;
            data.join_multicast_v4(group, iface).map_err(&err)?;
            c.data = Some(data);
        }
        tracing::info!(uri, version = ?c.version, app = %c.info.app_name, bodies = c.names.len(), "NatNet connected");
        Ok(c)
    }

    /// Sends `req` every [`RETRY`] until a packet with id `want` was handled or `timeout`.
    async fn request_until(
        &mut self,
        req: &[u8],
        want: u16,
        timeout: Duration,
    ) -> Result<bool, MocapError> {
        let deadline = Instant::now() + timeout;
        while Instant::now() < deadline {
            self.cmd
                .send_to(req, self.server)
                .await
                .map_err(io_err(&self.uri))?;
            let retry = tokio::time::Instant::now() + RETRY;
            loop {
                let r = tokio::select! {
                    r = self.cmd.recv_from(&mut self.cbuf) => r,
                    _ = tokio::time::sleep_until(retry) => break,
                };
                let (n, from) = match r {
                    Ok(x) => x,
                    // ICMP port unreachable: the server is not up yet.
                    Err(e) if e.kind() == std::io::ErrorKind::ConnectionRefused => continue,
                    Err(e) => return Err(io_err(&self.uri)(e)),
                };
                let buf = std::mem::take(&mut self.cbuf);
                let got = self.handle(buf.get(..n).unwrap_or(&[]), from);
                self.cbuf = buf;
                if got.map(|(id, _)| id) == Some(want) {
                    return Ok(true);
                }
            }
        }
        Ok(false)
    }

    /// Handles one datagram; returns its id and, for a frame, the frame.
    fn handle(&mut self, d: &[u8], from: SocketAddr) -> Option<(u16, Option<MocapFrame>)> {
        self.stats.packets += 1;
        let (id, p) = match codec::split_packet(d) {
            Ok(x) => x,
            Err(e) => {
                self.stats.dropped += 1;
                tracing::debug!(uri = %self.uri, %e, "bad NatNet datagram");
                return None;
            }
        };
        let from_command =
            same_ip(from.ip(), self.server.ip()) && from.port() == self.server.port();
        if is_reply(id) && !from_command {
            // Replies come from the server's command socket; anything else is spoofed.
            self.reject(from, id);
            return None;
        }
        match id {
            codec::NAT_SERVERINFO => match ServerInfo::decode(p) {
                Ok(info) => {
                    self.version = info.version();
                    self.info = info;
                }
                Err(_) => {
                    self.stats.dropped += 1;
                    return None;
                }
            },
            codec::NAT_MODELDEF => match codec::decode_model_defs(self.version, p) {
                Ok(descs) => {
                    for d in descs {
                        self.names.insert(d.id, d.name);
                    }
                }
                Err(e) => {
                    self.stats.dropped += 1;
                    tracing::debug!(uri = %self.uri, %e, "bad NatNet model definitions");
                    return None;
                }
            },
            codec::NAT_FRAMEOFDATA => {
                let mut fb = std::mem::take(&mut self.fbodies);
                let r = codec::decode_frame(self.version, p, &mut fb);
                let out = match r {
                    // The command address is the server's by construction; a frame from it
                    // fixes the data port too, so nobody else can claim it later.
                    Ok(_) if !(from_command || self.frame_source.allows(from)) => {
                        self.reject(from, id);
                        None
                    }
                    Ok(info) => {
                        self.frame_source.learn(from);
                        let mut unknown = info.params & 2 != 0;
                        let mut bodies = Vec::with_capacity(fb.len());
                        for b in fb.iter().filter(|b| b.tracking_valid()) {
                            let Some(name) = self.names.get(&b.id) else {
                                unknown = true;
                                continue;
                            };
                            let f = |x: f32| f64::from(x);
                            let (position, orientation) = (b.pos.map(f), b.rot.map(f));
                            if let Err(e) = check_pose(position, orientation) {
                                self.stats.dropped += 1;
                                tracing::debug!(uri = %self.uri, body = %name, %e, "NatNet pose refused");
                                continue;
                            }
                            bodies.push(RigidBody {
                                name: name.clone(),
                                position,
                                orientation,
                            });
                        }
                        if unknown {
                            self.want_model_defs();
                        }
                        self.stats.frames += 1;
                        Some(MocapFrame {
                            bodies,
                            received: Instant::now(),
                        })
                    }
                    Err(e) => {
                        self.stats.dropped += 1;
                        tracing::debug!(uri = %self.uri, %e, "bad NatNet frame");
                        None
                    }
                };
                self.fbodies = fb;
                return out.map(|f| (id, Some(f)));
            }
            codec::NAT_RESPONSE
            | codec::NAT_MESSAGESTRING
            | codec::NAT_ECHORESPONSE
            | codec::NAT_KEEPALIVE
            | codec::NAT_UNRECOGNIZED => {}
            _ => {
                self.stats.dropped += 1;
                return None;
            }
        }
        Some((id, None))
    }

    /// Counts a well-formed packet from someone other than the server.
    fn reject(&mut self, from: SocketAddr, id: u16) {
        self.stats.rejected += 1;
        if self.warned_rejected {
            tracing::debug!(uri = %self.uri, %from, id, "NatNet packet from a stranger rejected");
        } else {
            self.warned_rejected = true;
            tracing::warn!(uri = %self.uri, %from, server = %self.server, id,
                "NatNet packet from a stranger rejected (further ones are logged at debug)");
        }
    }

    /// Asks for model definitions again (at most once a second).
    fn want_model_defs(&mut self) {
        if self
            .last_modeldef_request
            .is_some_and(|t| t.elapsed() < Duration::from_secs(1))
        {
            return;
        }
        self.last_modeldef_request = Some(Instant::now());
        let mut req = [0u8; 4];
        req[..2].copy_from_slice(&codec::NAT_REQUEST_MODELDEF.to_le_bytes());
        if let Err(e) = self.cmd.try_send_to(&req, self.server) {
            tracing::debug!(uri = %self.uri, %e, "model definition request not sent");
        }
    }

    /// The next frame of tracking-valid, named rigid bodies.
    pub async fn next_frame(&mut self) -> Result<MocapFrame, MocapError> {
        loop {
            enum Got {
                Cmd(usize, SocketAddr),
                Data(usize, SocketAddr),
                Tick,
            }
            let unicast = self.data.is_none();
            let got = {
                let data = self.data.as_ref();
                let dbuf = &mut self.dbuf;
                tokio::select! {
                    r = self.cmd.recv_from(&mut self.cbuf) => match r {
                        Ok((n, a)) => Got::Cmd(n, a),
                        Err(e) if e.kind() == std::io::ErrorKind::ConnectionRefused => Got::Tick,
                        Err(e) => return Err(io_err(&self.uri)(e)),
                    },
                    r = async {
                        match data {
                            Some(d) => d.recv_from(dbuf).await,
                            None => std::future::pending().await,
                        }
                    } => { let (n, a) = r.map_err(io_err(&self.uri))?; Got::Data(n, a) }
                    _ = tokio::time::sleep_until(self.next_keepalive), if unicast => Got::Tick,
                }
            };
            let frame = match got {
                Got::Tick => {
                    if unicast && tokio::time::Instant::now() >= self.next_keepalive {
                        self.next_keepalive = tokio::time::Instant::now() + KEEPALIVE;
                        let mut ka = [0u8; 4];
                        ka[..2].copy_from_slice(&codec::NAT_KEEPALIVE.to_le_bytes());
                        let _ = self.cmd.try_send_to(&ka, self.server);
                    }
                    None
                }
                Got::Cmd(n, from) => {
                    let buf = std::mem::take(&mut self.cbuf);
                    let r = self.handle(buf.get(..n).unwrap_or(&[]), from);
                    self.cbuf = buf;
                    r.and_then(|(_, f)| f)
                }
                Got::Data(n, from) => {
                    let buf = std::mem::take(&mut self.dbuf);
                    let r = self.handle(buf.get(..n).unwrap_or(&[]), from);
                    self.dbuf = buf;
                    r.and_then(|(_, f)| f)
                }
            };
            if let Some(f) = frame {
                return Ok(f);
            }
        }
    }

    /// Counters: datagrams received, malformed ones (and refused poses) dropped, packets
    /// from strangers rejected, frames returned.
    pub fn stats(&self) -> MocapStats {
        self.stats
    }

    /// The NatNet version the server announced.
    pub fn version(&self) -> Version {
        self.version
    }

    /// The local address of the command socket (unicast frames arrive here too).
    pub fn local_addr(&self) -> Option<SocketAddr> {
        self.cmd.local_addr().ok()
    }

    /// The local address of the multicast data socket, if any.
    pub fn data_addr(&self) -> Option<SocketAddr> {
        self.data.as_ref().and_then(|d| d.local_addr().ok())
    }
}

/// Whether packets with this id are replies from the server's command socket.
fn is_reply(id: u16) -> bool {
    matches!(
        id,
        codec::NAT_SERVERINFO
            | codec::NAT_RESPONSE
            | codec::NAT_MODELDEF
            | codec::NAT_MESSAGESTRING
            | codec::NAT_ECHORESPONSE
            | codec::NAT_KEEPALIVE
            | codec::NAT_UNRECOGNIZED
    )
}

/// Options of the simulated NatNet server.
#[derive(Debug, Clone)]
pub struct NatNetServerOptions {
    /// NatNet version to emulate: (3, 1) or (4, 1).
    pub version: (u8, u8),
    /// Also send frames to this multicast group:port.
    pub multicast: Option<SocketAddr>,
}

struct ServerInner {
    sock: UdpSocket,
    mcast: Option<(UdpSocket, SocketAddr)>,
    version: Version,
    info: ServerInfo,
    stats: SharedStats,
    clients: Mutex<Vec<SocketAddr>>,
    /// Body names; the NatNet id of `names[i]` is `i + 1`.
    names: Mutex<(Vec<String>, HashMap<String, i32>)>,
    models_changed: AtomicBool,
    frame_number: AtomicI32,
    last_frame: Mutex<Vec<u8>>,
    start: Instant,
}

fn lock<T>(m: &Mutex<T>) -> std::sync::MutexGuard<'_, T> {
    m.lock().unwrap_or_else(|p| p.into_inner())
}

impl ServerInner {
    fn add_client(&self, a: SocketAddr) {
        let mut c = lock(&self.clients);
        if !c.contains(&a) {
            if c.len() >= MAX_CLIENTS {
                c.remove(0);
            }
            c.push(a);
            tracing::info!(client = %a, "NatNet client streaming");
        }
    }

    fn model_defs(&self) -> Vec<u8> {
        let descs: Vec<RigidBodyDesc> = lock(&self.names)
            .0
            .iter()
            .enumerate()
            .map(|(i, n)| RigidBodyDesc {
                name: n.clone(),
                id: i as i32 + 1,
                parent: -1,
                offset: [0.0; 3],
            })
            .collect();
        let mut out = Vec::new();
        if !codec::encode_model_defs(self.version, &descs, &mut out) {
            tracing::warn!("NatNet model definitions do not fit one packet");
        }
        out
    }

    async fn reply(&self, to: SocketAddr, bytes: &[u8]) {
        if let Err(e) = self.sock.send_to(bytes, to).await {
            tracing::debug!(%to, %e, "NatNet reply failed");
        }
    }
}

/// A NatNet server (Motive emulator).
pub struct NatNetServer {
    /// The command port address (clients connect here).
    pub addr: SocketAddr,
    inner: Arc<ServerInner>,
    _shutdown: watch::Sender<()>,
}

impl NatNetServer {
    /// Binds the command socket at `bind` (port 0 for any).
    pub async fn bind(
        bind: SocketAddr,
        opts: NatNetServerOptions,
    ) -> std::io::Result<NatNetServer> {
        let version = Version {
            major: opts.version.0,
            minor: opts.version.1,
        };
        if version != Version::V3_1 && version != Version::V4_1 {
            return Err(std::io::Error::new(
                std::io::ErrorKind::InvalidInput,
                "emulated NatNet version must be 3.1 or 4.1",
            ));
        }
        let sock = UdpSocket::bind(bind).await?;
        let addr = sock.local_addr()?;
        let mcast = match opts.multicast {
            Some(group) => {
                // Bound to the command address: on 127.0.0.1 the kernel then routes the
                // group through the loopback interface.
                let s = UdpSocket::bind(SocketAddr::new(addr.ip(), 0)).await?;
                s.set_multicast_loop_v4(true)?;
                s.set_multicast_ttl_v4(1)?;
                Some((s, group))
            }
            None => None,
        };
        // Clients such as libmotioncapture bind the advertised data port even in unicast,
        // so it must differ from the command port: Motive's layout (data = command + 1)
        // for a fixed port, else a port that was free a moment ago.
        let data_port = match opts.multicast {
            Some(m) => m.port(),
            None if bind.port() != 0 => addr.port().wrapping_add(1),
            None => std::net::UdpSocket::bind((Ipv4Addr::UNSPECIFIED, 0))?
                .local_addr()?
                .port(),
        };
        let group = match opts.multicast {
            Some(SocketAddr::V4(g)) => g.ip().octets(),
            _ => [0; 4],
        };
        let info = ServerInfo {
            app_name: "Motive".into(),
            app_version: [3, 1, 0, 0],
            natnet_version: [version.major, version.minor, 0, 0],
            clock_frequency: 1_000_000,
            data_port,
            multicast: opts.multicast.is_some(),
            group,
        };
        let inner = Arc::new(ServerInner {
            sock,
            mcast,
            version,
            info,
            stats: SharedStats::default(),
            clients: Mutex::new(Vec::new()),
            names: Mutex::new((Vec::new(), HashMap::new())),
            models_changed: AtomicBool::new(false),
            frame_number: AtomicI32::new(0),
            last_frame: Mutex::new(Vec::new()),
            start: Instant::now(),
        });
        let (tx, rx) = watch::channel(());
        tokio::spawn(command_loop(inner.clone(), rx));
        tracing::info!(%addr, ?version, "NatNet server listening");
        Ok(NatNetServer {
            addr,
            inner,
            _shutdown: tx,
        })
    }

    /// Number of unicast clients being streamed to.
    pub fn clients(&self) -> usize {
        lock(&self.inner.clients).len()
    }

    /// Sends a frame of data with these bodies to every connected client (and the
    /// multicast group, if set).
    pub async fn publish(&self, bodies: &[RigidBody]) {
        let inner = &self.inner;
        let mut fbodies = Vec::with_capacity(bodies.len());
        {
            let mut names = lock(&inner.names);
            for b in bodies {
                let id = match names.1.get(&b.name) {
                    Some(&id) => id,
                    None => {
                        if b.name.is_empty() || b.name.len() > codec::MAX_NAME {
                            continue;
                        }
                        let id = names.0.len() as i32 + 1;
                        names.0.push(b.name.clone());
                        names.1.insert(b.name.clone(), id);
                        inner.models_changed.store(true, Ordering::Relaxed);
                        id
                    }
                };
                fbodies.push(FrameBody {
                    id,
                    pos: b.position.map(|x| x as f32),
                    rot: b.orientation.map(|x| x as f32),
                    mean_error: 0.0,
                    params: 1,
                });
            }
        }
        let changed = inner.models_changed.swap(false, Ordering::Relaxed);
        let info = FrameInfo {
            frame_number: inner.frame_number.fetch_add(1, Ordering::Relaxed),
            timestamp: inner.start.elapsed().as_secs_f64(),
            params: if changed { 2 } else { 0 },
        };
        let mut out = Vec::with_capacity(128 + fbodies.len() * codec::RIGID_BODY_LEN);
        let stamp = inner.start.elapsed().as_micros() as u64;
        if !codec::encode_frame(inner.version, &info, &fbodies, stamp, &mut out) {
            tracing::warn!(
                bodies = fbodies.len(),
                "NatNet frame does not fit one packet"
            );
            return;
        }
        let mut targets: Vec<(bool, SocketAddr)> =
            lock(&inner.clients).iter().map(|c| (false, *c)).collect();
        if let Some((_, g)) = &inner.mcast {
            targets.push((true, *g));
        }
        for (mc, to) in targets {
            send_frame(inner, mc, to, &out).await;
        }
        *lock(&inner.last_frame) = out;
        inner.stats.frame();
    }

    /// Counters: command datagrams received, hostile ones dropped, frames published.
    pub fn stats(&self) -> MocapStats {
        self.inner.stats.snapshot()
    }
}

async fn send_frame(inner: &ServerInner, multicast: bool, to: SocketAddr, frame: &[u8]) {
    let sock = match (&inner.mcast, multicast) {
        (Some((s, _)), true) => s,
        _ => &inner.sock,
    };
    if let Err(e) = sock.send_to(frame, to).await {
        tracing::debug!(%to, %e, "NatNet frame not sent");
    }
}

async fn command_loop(inner: Arc<ServerInner>, mut stop: watch::Receiver<()>) {
    let mut buf = vec![0u8; codec::MAX_PACKET + 1];
    loop {
        let r = tokio::select! {
            _ = stop.changed() => return,
            r = inner.sock.recv_from(&mut buf) => r,
        };
        let (n, from) = match r {
            Ok(x) => x,
            Err(e) => {
                tracing::trace!(%e, "NatNet receive error");
                continue;
            }
        };
        inner.stats.packet();
        let (id, payload) = match codec::split_packet(buf.get(..n).unwrap_or(&[])) {
            Ok(x) => x,
            Err(e) => {
                inner.stats.drop_one();
                tracing::debug!(%from, %e, "bad NatNet command");
                continue;
            }
        };
        match id {
            codec::NAT_CONNECT => {
                // Unicast streams to the advertised data port at the client's address
                // (libmotioncapture listens there and reads model definitions on its
                // command socket, so frames must not arrive there before it asks);
                // clients that send keep-alives also get frames at the keep-alive's source
                // (the NatNet SDK, PyPI natnet, ours).
                if inner.mcast.is_none() {
                    inner.add_client(SocketAddr::new(from.ip(), inner.info.data_port));
                }
                let mut out = Vec::with_capacity(4 + codec::SERVER_INFO_LEN);
                inner.info.encode(&mut out);
                inner.reply(from, &out).await;
            }
            codec::NAT_KEEPALIVE => inner.add_client(from),
            codec::NAT_REQUEST_MODELDEF => {
                let out = inner.model_defs();
                inner.reply(from, &out).await;
            }
            codec::NAT_REQUEST_FRAMEOFDATA => {
                let f = lock(&inner.last_frame).clone();
                if !f.is_empty() {
                    inner.reply(from, &f).await;
                }
            }
            codec::NAT_ECHOREQUEST => {
                let mut out = Vec::with_capacity(payload.len() + 4);
                codec::encode_packet(&mut out, codec::NAT_ECHORESPONSE, payload);
                inner.reply(from, &out).await;
            }
            codec::NAT_REQUEST => {
                let mut out = Vec::new();
                codec::encode_packet(&mut out, codec::NAT_RESPONSE, &0i32.to_le_bytes());
                inner.reply(from, &out).await;
            }
            codec::NAT_DISCONNECT => lock(&inner.clients).retain(|c| *c != from),
            _ => inner.stats.drop_one(),
        }
    }
}

/// The default multicast destination, `239.255.42.99:1511`.
pub fn default_multicast() -> SocketAddr {
    SocketAddr::V4(SocketAddrV4::new(MULTICAST_GROUP, DATA_PORT))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn uris() {
        let u = parse_uri("natnet://10.0.0.5").unwrap();
        assert_eq!(u.command_port, COMMAND_PORT);
        assert_eq!(u.multicast, None);
        let u = parse_uri("natnet://h:1600?multicast=239.255.42.99&data_port=1601").unwrap();
        assert_eq!(u.command_port, 1600);
        assert_eq!(u.multicast, Some(MULTICAST_GROUP));
        assert_eq!(u.data_port, Some(1601));
        assert!(parse_uri("natnet://h?multicast=10.0.0.1").is_err());
        assert!(parse_uri("natnet://h?bogus=1").is_err());
        assert!(parse_uri("natnet://a@h").is_err());
    }
}
