//! CRTP links (Crazyflie) over Crazyradio (`radio://`, via `crazyflie-link`) and UDP
//! (`udp://host:port`, cflib's simulator convention: one CRTP packet per datagram).
//!
//! Owns: turning [`Command`]s into the Crazyflie's own packets at the control rate (generic
//! setpoints, high-level commander, localization), forwarding mocap positions, link
//! health (echo keepalive, loss timeout, packet counters), and what the Crazyflie says
//! about itself (its supervisor's state bits and battery, from a log block). The byte
//! layouts live in [`packet`], pure and socket-free; the rule that turns the vehicle's
//! word into `armed` / `airborne` lives in [`supervisor`], pure too. Must not touch:
//! mission logic, mocap parsing.
//!
//! Four tasks per link: a writer draining a bounded outbox onto the transport, a reader
//! counting what comes back, a control loop streaming the current command, and a log
//! session: Bitcraze's `crazyflie-lib` on the same transport ([`lib_link`]) downloads the
//! log and parameter TOCs and streams `supervisor.info` and `pm.vbat` every 100 ms.
//! [`DroneLink`] methods only update shared state or `try_send` to the outbox: they
//! never block.
//!
//! Landed is confirmed by the vehicle, never inferred from the last command sent: see
//! [`supervisor`] for the rule (the vehicle's fresh report, else fresh mocap, else the
//! unsafe value: armed and airborne once a flight was commanded).

pub mod lib_link;
pub mod packet;
mod radio;
pub mod supervisor;

use std::net::SocketAddr;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use tokio::net::UdpSocket;
use tokio::sync::{mpsc, watch};

use super::{Command, DroneLink, LinkError, LinkOptions, Takeover, Telemetry};
use crate::frames::Arena3;
use packet::PackedPosition;
use supervisor::{Evidence, Report, SupervisorBits};

/// Climb/descent speed used to size high-level takeoff and land durations (m/s).
pub const HL_SPEED: f64 = 0.3;
/// Altitude-hold gain for velocity setpoints (1/s) and its output clamp (m/s).
pub const ALT_KP: f64 = 1.0;
pub const ALT_VZ_MAX: f64 = 0.5;
/// How many control ticks one-shot commands (takeoff, land, stop) are repeated: UDP and
/// the radio's broadcast mode have no acknowledgements.
const REPEATS: u32 = 5;
/// Link echo period (UDP keepalive). Over UDP the echo replies are all the drone sends,
/// so they alone keep the link alive: at 20 % loss each way a round trip fails 36 % of the
/// time, and a 1.5 s loss timeout would see all six of its 250 ms echoes fail once in 450
/// windows — a false "link lost" every few missions. All fifteen 100 ms echoes fail once in
/// 4 million windows.
const ECHO_PERIOD: Duration = Duration::from_millis(100);
/// Emergency-stop watchdog refresh period (the firmware trips after 1 s).
const ESTOP_WATCHDOG_PERIOD: Duration = Duration::from_millis(500);
/// A forwarded pose older than this is not used for altitude hold.
const POSE_STALE: Duration = Duration::from_secs(1);
/// Outbox capacity (packets).
const OUTBOX: usize = 256;
/// How long crazyflie-lib may take to connect (protocol version, memories, log and
/// parameter TOCs) and to set up the log block.
const LIB_CONNECT_TIMEOUT: Duration = Duration::from_secs(20);
/// Pause before a new log session after one failed or ended.
const LIB_RETRY: Duration = Duration::from_secs(2);
/// The log block's period (ms): five samples per [`supervisor::REPORT_STALE`].
const LOG_PERIOD_MS: u64 = 100;
/// A log block silent this long ends its session (and a new one starts).
const LOG_SILENCE: Duration = Duration::from_secs(3);

enum Transport {
    Udp { sock: UdpSocket, peer: SocketAddr },
    Radio(Box<radio::Radio>),
}

/// What the reader got.
enum Received {
    /// A datagram from the drone.
    Packet(Vec<u8>),
    /// A datagram from someone else (UDP only).
    Foreign,
}

impl Transport {
    async fn send(&self, bytes: &[u8]) -> Result<(), String> {
        match self {
            Transport::Udp { sock, peer } => sock
                .send_to(bytes, peer)
                .await
                .map(|_| ())
                .map_err(|e| e.to_string()),
            Transport::Radio(r) => r.send(bytes).await,
        }
    }

    async fn recv(&self) -> Result<Received, String> {
        match self {
            Transport::Udp { sock, peer } => {
                let mut buf = [0u8; 2048];
                let (n, src) = sock.recv_from(&mut buf).await.map_err(|e| e.to_string())?;
                if src != *peer {
                    return Ok(Received::Foreign);
                }
                Ok(Received::Packet(buf.get(..n).unwrap_or_default().to_vec()))
            }
            Transport::Radio(r) => r.recv().await.map(Received::Packet),
        }
    }
}

/// Link state shared by the tasks and the [`DroneLink`] methods.
#[derive(Debug)]
struct State {
    cmd: Option<Command>,
    /// Bumped on every command, so the control loop restarts its repeats.
    cmd_seq: u64,
    /// Altitude velocity setpoints hold (from the last Takeoff / Velocity).
    hold_alt: Option<f64>,
    pose: Option<(Arena3, Instant)>,
    last_heard: Option<Instant>,
    packets_in: u64,
    packets_out: u64,
    packets_dropped: u64,
    warned_no_pose: bool,
    /// The Crazyflie's latest supervisor report (log block), however old.
    report: Option<Report>,
    /// When a flight command (takeoff, velocity, hover) was last given.
    last_flight_command: Option<Instant>,
    /// When the current run of flight commands began (None: not flying under the gateway).
    flight_since: Option<Instant>,
    /// The vehicle's word that it is no longer the gateway's (see
    /// [`supervisor::takeover`]): latched; nothing but the emergency stop is sent until an
    /// operator's takeoff.
    takeover: Option<Takeover>,
}

struct Shared {
    uri: String,
    opts: LinkOptions,
    state: Mutex<State>,
    outbox: mpsc::Sender<Vec<u8>>,
    shutdown: watch::Sender<bool>,
    estop_watchdog: AtomicBool,
    /// Wakes the control task when a new command arrives, so a setpoint goes out at once
    /// rather than at the next tick.
    wake: tokio::sync::Notify,
    /// The running log session's inbox, fed by the reader.
    lib_inbox: lib_link::LibInbox,
}

impl Shared {
    fn lock(&self) -> std::sync::MutexGuard<'_, State> {
        self.state.lock().unwrap_or_else(|p| p.into_inner())
    }

    /// Queues a packet; a full outbox drops it (the next tick sends a fresh one).
    fn push(&self, pk: Vec<u8>) {
        if *self.shutdown.borrow() {
            return;
        }
        if self.outbox.try_send(pk).is_err() {
            tracing::warn!(uri = %self.uri, "CRTP outbox full or closed; packet dropped");
        }
    }
}

/// A Crazyflie.
pub struct CrtpLink {
    shared: Arc<Shared>,
    /// The local UDP address (None over the radio).
    local: Option<SocketAddr>,
}

fn mode_of(cmd: Option<Command>) -> &'static str {
    match cmd {
        None => "idle",
        Some(Command::Takeoff { .. }) => "hl-takeoff",
        Some(Command::Velocity { .. }) | Some(Command::Hover) => "setpoint",
        Some(Command::Land) => "hl-land",
        Some(Command::EmergencyStop) => "stopped",
    }
}

impl CrtpLink {
    /// Opens `radio://DONGLE/CHANNEL/RATE/ADDRESS` or `udp://HOST:PORT`.
    pub async fn connect(uri: &str, opts: &LinkOptions) -> Result<CrtpLink, LinkError> {
        let transport = if let Some(rest) = uri.strip_prefix("udp://") {
            let bad = |why: String| LinkError::BadUri {
                uri: uri.to_string(),
                why,
            };
            let hostport = rest.trim_end_matches('/');
            let peer = tokio::net::lookup_host(hostport)
                .await
                .map_err(|e| {
                    bad(format!(
                        "cannot resolve '{hostport}' (want udp://HOST:PORT): {e}"
                    ))
                })?
                .next()
                .ok_or_else(|| bad(format!("'{hostport}' resolves to no address")))?;
            let bind: SocketAddr = if peer.is_ipv4() {
                SocketAddr::from(([0, 0, 0, 0], 0))
            } else {
                SocketAddr::from(([0u16; 8], 0))
            };
            let sock = UdpSocket::bind(bind)
                .await
                .map_err(|source| LinkError::Io {
                    uri: uri.to_string(),
                    source,
                })?;
            Transport::Udp { sock, peer }
        } else if uri.starts_with("radio://") {
            Transport::Radio(Box::new(radio::Radio::open(uri).await?))
        } else {
            return Err(LinkError::BadUri {
                uri: uri.to_string(),
                why: "expected radio://DONGLE/CHANNEL/RATE/ADDRESS or udp://HOST:PORT".into(),
            });
        };
        if !(opts.rate_hz.is_finite() && opts.rate_hz > 0.0) {
            return Err(LinkError::BadUri {
                uri: uri.to_string(),
                why: format!("setpoint rate {} Hz must be positive", opts.rate_hz),
            });
        }
        let (outbox, rx) = mpsc::channel(OUTBOX);
        let (shutdown, _) = watch::channel(false);
        let shared = Arc::new(Shared {
            wake: tokio::sync::Notify::new(),
            uri: uri.to_string(),
            opts: opts.clone(),
            state: Mutex::new(State {
                cmd: None,
                cmd_seq: 0,
                hold_alt: None,
                pose: None,
                last_heard: None,
                packets_in: 0,
                packets_out: 0,
                packets_dropped: 0,
                warned_no_pose: false,
                report: None,
                last_flight_command: None,
                flight_since: None,
                takeover: None,
            }),
            outbox,
            shutdown,
            estop_watchdog: AtomicBool::new(false),
            lib_inbox: Default::default(),
        });
        let local = match &transport {
            Transport::Udp { sock, .. } => sock.local_addr().ok(),
            Transport::Radio(_) => None,
        };
        let transport = Arc::new(transport);
        // cflib's UDP driver probes a simulator with the null packet.
        if matches!(*transport, Transport::Udp { .. }) {
            shared.push(vec![packet::NULL_PROBE]);
        }
        tokio::spawn(writer(shared.clone(), transport.clone(), rx));
        tokio::spawn(reader(shared.clone(), transport));
        tokio::spawn(control(shared.clone()));
        tokio::spawn(vehicle_log(shared.clone()));
        tracing::info!(uri, "CRTP link open");
        Ok(CrtpLink { shared, local })
    }

    /// Enables (or disables) the emergency-stop watchdog: localization type-4 packets
    /// every 0.5 s until an emergency stop, so a Crazyflie that stops hearing the gateway
    /// cuts its motors after 1 s.
    pub fn with_estop_watchdog(self, enabled: bool) -> CrtpLink {
        self.shared.estop_watchdog.store(enabled, Ordering::Relaxed);
        self
    }

    /// The local address of a `udp://` link's socket (where the drone's replies go).
    pub fn local_addr(&self) -> Option<SocketAddr> {
        self.local
    }

    /// Sends packed external positions (localization channel 2) for many drones, four per
    /// packet: for broadcasting a whole fleet's mocap positions on one radio link.
    pub fn send_packed_positions(&self, items: &[PackedPosition]) {
        for pk in packet::packed_ext_pos(items) {
            self.shared.push(pk);
        }
    }
}

/// Resolves once the link is closed.
async fn until_stopped(mut rx: watch::Receiver<bool>) {
    let _ = rx.wait_for(|s| *s).await.map(|_| ());
}

async fn writer(shared: Arc<Shared>, transport: Arc<Transport>, mut rx: mpsc::Receiver<Vec<u8>>) {
    let stop = until_stopped(shared.shutdown.subscribe());
    tokio::pin!(stop);
    loop {
        tokio::select! {
            _ = &mut stop => break,
            pk = rx.recv() => {
                let Some(pk) = pk else { break };
                match transport.send(&pk).await {
                    Ok(()) => shared.lock().packets_out += 1,
                    Err(e) => tracing::warn!(uri = %shared.uri, error = %e, "CRTP send failed"),
                }
            }
        }
    }
    if let Transport::Radio(r) = &*transport {
        r.close().await;
    }
}

async fn reader(shared: Arc<Shared>, transport: Arc<Transport>) {
    let stop = until_stopped(shared.shutdown.subscribe());
    tokio::pin!(stop);
    loop {
        let got = tokio::select! {
            _ = &mut stop => break,
            got = transport.recv() => got,
        };
        match got {
            Ok(Received::Packet(bytes)) if packet::well_formed(&bytes) => {
                {
                    let mut s = shared.lock();
                    s.packets_in += 1;
                    s.last_heard = Some(Instant::now());
                }
                to_lib(&shared, bytes);
            }
            Ok(Received::Packet(bytes)) => {
                tracing::debug!(uri = %shared.uri, len = bytes.len(), "malformed CRTP packet dropped");
                shared.lock().packets_dropped += 1;
            }
            Ok(Received::Foreign) => {
                tracing::debug!(uri = %shared.uri, "datagram from a stranger dropped");
                shared.lock().packets_dropped += 1;
            }
            Err(e) => {
                // ICMP port-unreachable and the like surface here on UDP: not fatal.
                tracing::debug!(uri = %shared.uri, error = %e, "CRTP receive error");
                if matches!(*transport, Transport::Radio(_)) {
                    tracing::warn!(uri = %shared.uri, error = %e, "Crazyradio link lost");
                    break;
                }
                tokio::time::sleep(Duration::from_millis(10)).await;
            }
        }
    }
}

/// The packets one control tick sends for `cmd`; `repeat` is true while a one-shot
/// command is still being repeated.
fn tick_packets(cmd: Option<Command>, repeat: bool, s: &mut State, uri: &str) -> Vec<Vec<u8>> {
    let now = Instant::now();
    let z = s
        .pose
        .filter(|(_, at)| now.saturating_duration_since(*at) < POSE_STALE)
        .map(|(p, _)| p.z);
    match cmd {
        None => vec![],
        Some(Command::Takeoff { altitude }) if repeat => {
            let climb = (altitude - z.unwrap_or(0.0)).max(0.0);
            let duration = (climb / HL_SPEED).max(1.0);
            vec![packet::hl_takeoff(0, altitude, 0.0, true, duration)]
        }
        Some(Command::Land) if repeat => {
            let from = z.or(s.hold_alt).unwrap_or(1.0).max(0.0);
            let duration = (from / HL_SPEED).max(1.0);
            vec![
                packet::notify_setpoint_stop(0),
                packet::hl_land(0, 0.0, 0.0, true, duration),
            ]
        }
        Some(Command::EmergencyStop) if repeat => vec![packet::emergency_stop()],
        Some(Command::Velocity { velocity, .. }) => {
            let vz = alt_hold(z, s.hold_alt, s, uri);
            vec![packet::velocity_world(velocity.x, velocity.y, vz, 0.0)]
        }
        Some(Command::Hover) => {
            let vz = alt_hold(z, s.hold_alt, s, uri);
            vec![packet::velocity_world(0.0, 0.0, vz, 0.0)]
        }
        Some(_) => vec![],
    }
}

/// Vertical velocity holding `alt` from the mocap height `z`.
fn alt_hold(z: Option<f64>, alt: Option<f64>, s: &mut State, uri: &str) -> f64 {
    match (z, alt) {
        (Some(z), Some(alt)) => (ALT_KP * (alt - z)).clamp(-ALT_VZ_MAX, ALT_VZ_MAX),
        _ => {
            if !s.warned_no_pose {
                s.warned_no_pose = true;
                tracing::warn!(
                    uri,
                    "no fresh mocap pose: velocity setpoints hold no altitude"
                );
            }
            0.0
        }
    }
}

async fn control(shared: Arc<Shared>) {
    let stop = until_stopped(shared.shutdown.subscribe());
    tokio::pin!(stop);
    let period = Duration::from_secs_f64(1.0 / shared.opts.rate_hz);
    let mut tick = tokio::time::interval(period);
    tick.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Delay);
    let mut seen_seq = 0;
    let mut repeats_left = 0;
    // The echo has its own clock: tied to the control tick it would slip to every other
    // tick whenever the tick came a hair early.
    let mut echo = tokio::time::interval(ECHO_PERIOD);
    echo.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Delay);
    let mut last_wd: Option<Instant> = None;
    loop {
        tokio::select! {
            _ = &mut stop => break,
            _ = tick.tick() => {}
            _ = shared.wake.notified() => {}
            _ = echo.tick() => {
                shared.push(packet::link_echo());
                continue;
            }
        }
        let now = Instant::now();
        let mut out = Vec::new();
        {
            let mut s = shared.lock();
            if s.cmd_seq != seen_seq {
                seen_seq = s.cmd_seq;
                repeats_left = REPEATS;
            }
            let cmd = s.cmd;
            out.extend(tick_packets(cmd, repeats_left > 0, &mut s, &shared.uri));
            repeats_left = repeats_left.saturating_sub(1);
            let stopped = matches!(cmd, Some(Command::EmergencyStop));
            if shared.estop_watchdog.load(Ordering::Relaxed)
                && !stopped
                && last_wd.is_none_or(|t| now.duration_since(t) >= ESTOP_WATCHDOG_PERIOD)
            {
                last_wd = Some(now);
                out.push(packet::emergency_stop_watchdog());
            }
        }
        for pk in out {
            shared.push(pk);
        }
    }
}

/// Whether `cmd` keeps the motors running (takeoff, velocity, hover).
fn is_flight(cmd: Option<Command>) -> bool {
    matches!(
        cmd,
        Some(Command::Takeoff { .. } | Command::Velocity { .. } | Command::Hover)
    )
}

/// Hands a packet from the drone to the running log session, if it serves its port and
/// the library can take it; a full inbox drops it (the library re-asks what it needs).
fn to_lib(shared: &Shared, bytes: Vec<u8>) {
    let port = bytes.first().map(|h| packet::split_header(*h).0);
    if !port.is_some_and(|p| lib_link::LIB_PORTS.contains(&p)) {
        return;
    }
    if !lib_link::lib_safe(&bytes) {
        tracing::debug!(uri = %shared.uri, len = bytes.len(), "CRTP reply too short for crazyflie-lib: dropped");
        shared.lock().packets_dropped += 1;
        return;
    }
    let inbox = shared.lib_inbox.lock().unwrap_or_else(|p| p.into_inner());
    if let Some(tx) = inbox.as_ref() {
        let _ = tx.try_send(bytes);
    }
}

/// Runs log sessions one after another until the link closes: each in a task of its
/// own, so that a panic inside crazyflie-lib ends the session, not the link.
async fn vehicle_log(shared: Arc<Shared>) {
    let mut stop = shared.shutdown.subscribe();
    let mut warned = false;
    loop {
        let session = tokio::spawn(log_session(shared.clone()));
        let abort = session.abort_handle();
        let ended = tokio::select! {
            r = session => r,
            _ = stop.wait_for(|s| *s) => {
                abort.abort();
                break;
            }
        };
        *shared.lib_inbox.lock().unwrap_or_else(|p| p.into_inner()) = None;
        let why = match ended {
            Ok(Ok(())) => "the log stream ended".to_string(),
            Ok(Err(e)) => e,
            Err(e) => format!("crazyflie-lib failed: {e}"),
        };
        if warned {
            tracing::debug!(uri = %shared.uri, why, "Crazyflie log session ended; retrying");
        } else {
            warned = true;
            tracing::warn!(uri = %shared.uri, why,
                "no supervisor state from the Crazyflie (landings stay unconfirmed without fresh mocap); retrying");
        }
        tokio::select! {
            _ = tokio::time::sleep(LIB_RETRY) => {}
            _ = stop.wait_for(|s| *s) => break,
        }
    }
    *shared.lib_inbox.lock().unwrap_or_else(|p| p.into_inner()) = None;
}

/// One crazyflie-lib connection over the link: connect, start a log block of
/// `supervisor.info` and `pm.vbat`, and record every sample as the vehicle's report.
async fn log_session(shared: Arc<Shared>) -> Result<(), String> {
    use crazyflie_lib::subsystems::log::LogPeriod;
    let (tap, feed) = lib_link::Tap::new(shared.outbox.clone(), shared.shutdown.subscribe());
    *shared.lib_inbox.lock().unwrap_or_else(|p| p.into_inner()) = Some(feed);
    let setup = async {
        let cf = crazyflie_lib::Crazyflie::connect_from_link(
            tap.into_connection(),
            crazyflie_lib::NoTocCache,
        )
        .await?;
        let mut block = cf.log.create_block().await?;
        block.add_variable("supervisor.info").await?;
        block.add_variable("pm.vbat").await?;
        let period = LogPeriod::from_millis(LOG_PERIOD_MS)?;
        let stream = block.start(period).await?;
        Ok::<_, crazyflie_lib::Error>((cf, stream))
    };
    let (_cf, stream) = tokio::time::timeout(LIB_CONNECT_TIMEOUT, setup)
        .await
        .map_err(|_| format!("crazyflie-lib did not connect within {LIB_CONNECT_TIMEOUT:?}"))?
        .map_err(|e| format!("crazyflie-lib: {e}"))?;
    tracing::info!(uri = %shared.uri, "logging the Crazyflie's supervisor.info and pm.vbat");
    loop {
        let sample = tokio::time::timeout(LOG_SILENCE, stream.next())
            .await
            .map_err(|_| format!("no log sample for {LOG_SILENCE:?}"))?
            .map_err(|e| format!("log stream: {e}"))?;
        let bits = sample
            .data
            .get("supervisor.info")
            .map(|v| v.to_f64_lossy())
            .filter(|b| (0.0..=f64::from(u16::MAX)).contains(b))
            .map(|b| SupervisorBits(b as u16));
        let vbat = sample
            .data
            .get("pm.vbat")
            .map(|v| v.to_f64_lossy())
            .filter(|v| v.is_finite());
        if let Some(bits) = bits {
            let r = Report {
                bits,
                vbat,
                at: Instant::now(),
            };
            let mut s = shared.lock();
            s.report = Some(r);
            if s.takeover.is_none() {
                if let Some(t) = supervisor::takeover(&r, s.flight_since) {
                    tracing::error!(uri = %shared.uri, reason = %t.reason, words = %t.words,
                        "the Crazyflie left the gateway's hands: sending it nothing more");
                    s.takeover = Some(t);
                    s.flight_since = None;
                    s.cmd = None;
                }
            }
        }
    }
}

impl DroneLink for CrtpLink {
    fn command(&self, cmd: Command) {
        let mut s = self.shared.lock();
        let now = Instant::now();
        if matches!(cmd, Command::Takeoff { .. }) && s.takeover.take().is_some() {
            tracing::warn!(uri = %self.shared.uri,
                "takeoff after the vehicle's takeover: the gateway flies it again");
        }
        if s.takeover.is_some() && cmd != Command::EmergencyStop {
            // The vehicle's word stands: nothing but the emergency stop until a takeoff.
            return;
        }
        if is_flight(Some(cmd)) {
            s.last_flight_command = Some(now);
            if !is_flight(s.cmd) {
                s.flight_since = Some(now);
            }
        } else {
            s.flight_since = None;
        }
        match cmd {
            Command::Takeoff { altitude } | Command::Velocity { altitude, .. } => {
                s.hold_alt = Some(altitude)
            }
            Command::Hover if s.hold_alt.is_none() => s.hold_alt = s.pose.map(|(p, _)| p.z),
            _ => {}
        }
        let changed =
            s.cmd.map(|c| std::mem::discriminant(&c)) != Some(std::mem::discriminant(&cmd));
        s.cmd = Some(cmd);
        // A new kind of command restarts the one-shot repeats; a new velocity does not.
        if changed || matches!(cmd, Command::Takeoff { .. }) {
            s.cmd_seq += 1;
        }
        drop(s);
        self.shared.wake.notify_one();
        if cmd == Command::EmergencyStop {
            // Now, not at the next tick; the control loop repeats it.
            for _ in 0..REPEATS {
                self.shared.push(packet::emergency_stop());
            }
            tracing::warn!(uri = %self.shared.uri, "emergency stop sent");
        }
    }

    fn forward_pose(&self, position: Arena3, _orientation: [f64; 4], at: Instant) {
        self.shared.lock().pose = Some((position, at));
        self.shared
            .push(packet::ext_pos(position.x, position.y, position.z));
    }

    fn telemetry(&self) -> Telemetry {
        let s = self.shared.lock();
        let now = Instant::now();
        let mut t = Telemetry::new(&self.shared.uri);
        t.last_heard_s = s
            .last_heard
            .map(|h| now.saturating_duration_since(h).as_secs_f64());
        t.connected = s
            .last_heard
            .is_some_and(|h| now.saturating_duration_since(h) < self.shared.opts.loss_timeout);
        let fresh = s
            .report
            .filter(|r| now.saturating_duration_since(r.at) < supervisor::REPORT_STALE);
        t.mode = fresh
            .and_then(|r| r.bits.mode())
            .unwrap_or(mode_of(s.cmd))
            .to_string();
        let mocap_z = s
            .pose
            .filter(|(_, at)| now.saturating_duration_since(*at) < POSE_STALE)
            .map(|(p, _)| p.z);
        // The vehicle's word, else fresh mocap, else the unsafe value (supervisor.rs).
        let evidence = Evidence {
            report: s.report,
            mocap_z,
            flying_command: is_flight(s.cmd),
            last_flight_command: s.last_flight_command,
        };
        (t.armed, t.airborne) = supervisor::confirm(&evidence, now);
        t.battery_v = s.report.and_then(|r| r.vbat);
        t.takeover = s.takeover.clone();
        t.packets_in = s.packets_in;
        t.packets_out = s.packets_out;
        t.packets_dropped = s.packets_dropped;
        t
    }

    fn close(&self) {
        self.shared.shutdown.send_replace(true);
    }
}

impl Drop for CrtpLink {
    fn drop(&mut self) {
        self.shared.shutdown.send_replace(true);
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[tokio::test]
    async fn bad_uris_are_refused_with_a_reason() {
        let opts = LinkOptions::default();
        for uri in ["udp://", "udp://nohostport", "tcp://1.2.3.4:5"] {
            let e = CrtpLink::connect(uri, &opts).await.err().expect(uri);
            assert!(matches!(e, LinkError::BadUri { .. }), "{uri}: {e}");
        }
    }

    #[tokio::test]
    async fn a_radio_uri_without_a_crazyradio_fails_cleanly() {
        // No dongle on the build machines; with one plugged in this would connect.
        if std::env::var_os("CRAZYRADIO_PRESENT").is_some() {
            return;
        }
        let r = CrtpLink::connect("radio://0/80/2M/E7E7E7E701", &LinkOptions::default()).await;
        let e = r.err().expect("no Crazyradio here");
        assert!(e.to_string().contains("radio"), "{e}");
    }

    #[test]
    fn altitude_hold_is_a_clamped_p_term() {
        let mut s = State {
            cmd: None,
            cmd_seq: 0,
            hold_alt: Some(1.0),
            pose: None,
            last_heard: None,
            packets_in: 0,
            packets_out: 0,
            packets_dropped: 0,
            warned_no_pose: false,
            report: None,
            last_flight_command: None,
            flight_since: None,
            takeover: None,
        };
        assert!((alt_hold(Some(0.8), Some(1.0), &mut s, "t") - 0.2).abs() < 1e-12);
        assert_eq!(alt_hold(Some(0.0), Some(3.0), &mut s, "t"), ALT_VZ_MAX);
        assert_eq!(alt_hold(Some(3.0), Some(0.0), &mut s, "t"), -ALT_VZ_MAX);
        assert_eq!(alt_hold(None, Some(1.0), &mut s, "t"), 0.0);
        assert!(s.warned_no_pose);
    }
}
