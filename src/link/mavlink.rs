//! MAVLink links (PX4, ArduPilot) over UDP (`udpin:`, `udpout:`) and serial (`serial:`).
//!
//! The link owns four tokio tasks: a reader (decode, count, update [`VehicleState`]), a
//! writer (encode and send), a 1 Hz heartbeat and the controller (the latest [`Command`]
//! turned into setpoints and commands at the control rate). Framing lives in [`codec`],
//! the command logic in [`control`] and who is believed in [`peer`], all pure; this file
//! is only the I/O shell.
//!
//! Only the vehicle is believed: `udpout:` accepts frames from the address it sends to,
//! `udpin:` locks onto the first vehicle it hears (or the `peer=` its URI names), and both
//! lock onto the vehicle's system id. Frames from anyone else are counted in
//! [`Telemetry::packets_rejected`] and never touch the vehicle state, the liveness clock or
//! the address the link sends to.

pub mod codec;
pub mod control;
pub mod peer;

use std::net::SocketAddr;
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use ::mavlink::dialects::common::*;
use ::mavlink::MavHeader;
use tokio::net::UdpSocket;
use tokio::sync::{mpsc, watch};
use tokio::task::JoinHandle;

use self::codec::Frame;
use self::control::{Controller, VehicleState};
use self::peer::PeerFilter;
use super::{Command, DroneLink, LinkError, LinkOptions, Telemetry};
use crate::frames::Arena3;

/// Our component id (MAV_COMP_ID_MISSIONPLANNER, what ground stations use).
pub const GCS_COMPONENT_ID: u8 = 190;

/// Where the link's bytes go.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum Endpoint {
    /// Bind here and talk to the first vehicle heard, or to `peer` only when named.
    UdpIn { bind: String, peer: Option<String> },
    /// Send to a vehicle listening here, and hear it only from here.
    UdpOut(String),
    /// A serial device and baud rate.
    Serial { device: String, baud: u32 },
}

/// A parsed link URI: the endpoint and, optionally, the vehicle's system id.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct LinkUri {
    pub endpoint: Endpoint,
    /// `sysid=N`: believe only this system id (else the first vehicle heartbeat's).
    pub sysid: Option<u8>,
}

/// Parses `udpin:HOST:PORT`, `udpout:HOST:PORT` or `serial:DEVICE:BAUD`, each optionally
/// followed by `?sysid=N` (the vehicle's system id); `udpin:` also takes `peer=HOST:PORT`
/// (the vehicle's address, instead of the first one heard), e.g.
/// `udpin:0.0.0.0:14540?peer=10.0.0.7:14580&sysid=1`.
pub fn parse_uri(uri: &str) -> Result<LinkUri, LinkError> {
    let bad = |why: &str| LinkError::BadUri {
        uri: uri.to_string(),
        why: why.to_string(),
    };
    let (scheme, rest) = uri.split_once(':').ok_or_else(|| bad("no scheme"))?;
    let (rest, query) = rest.split_once('?').unwrap_or((rest, ""));
    let mut sysid = None;
    let mut peer = None;
    for kv in query.split('&').filter(|s| !s.is_empty()) {
        let (k, v) = kv
            .split_once('=')
            .ok_or_else(|| bad("query item without '='"))?;
        match k {
            "sysid" => {
                sysid = Some(
                    v.parse::<u8>()
                        .ok()
                        .filter(|s| *s > 0)
                        .ok_or_else(|| bad("sysid must be a number 1..255"))?,
                )
            }
            "peer" if scheme == "udpin" => {
                let (h, p) = v
                    .rsplit_once(':')
                    .ok_or_else(|| bad("peer must be HOST:PORT"))?;
                if h.is_empty() || p.parse::<u16>().ok().filter(|p| *p > 0).is_none() {
                    return Err(bad("peer must be HOST:PORT with a port 1..65535"));
                }
                peer = Some(v.to_string());
            }
            "peer" => return Err(bad("only udpin: takes peer=")),
            _ => return Err(bad("unknown parameter (expected sysid= or peer=)")),
        }
    }
    let endpoint = match scheme {
        "udpin" | "udpout" => {
            let (host, port) = rest
                .rsplit_once(':')
                .ok_or_else(|| bad("expected HOST:PORT"))?;
            if host.is_empty() {
                return Err(bad("empty host"));
            }
            port.parse::<u16>()
                .map_err(|_| bad("port must be a number 0..65535"))?;
            if scheme == "udpin" {
                Endpoint::UdpIn {
                    bind: rest.to_string(),
                    peer,
                }
            } else {
                Endpoint::UdpOut(rest.to_string())
            }
        }
        "serial" => {
            let (device, baud) = rest
                .rsplit_once(':')
                .ok_or_else(|| bad("expected DEVICE:BAUD"))?;
            if device.is_empty() {
                return Err(bad("empty device"));
            }
            let baud = baud
                .parse::<u32>()
                .ok()
                .filter(|b| *b > 0)
                .ok_or_else(|| bad("baud must be a positive number"))?;
            Endpoint::Serial {
                device: device.to_string(),
                baud,
            }
        }
        _ => return Err(bad("expected udpin:, udpout: or serial:")),
    };
    Ok(LinkUri { endpoint, sysid })
}

/// Counters and vehicle state shared by the tasks and the handle.
#[derive(Debug)]
struct Shared {
    vehicle: Mutex<VehicleState>,
    /// Who the vehicle is; also where UDP frames are sent.
    filter: Mutex<PeerFilter>,
    packets_in: AtomicU64,
    packets_dropped: AtomicU64,
    packets_rejected: AtomicU64,
    packets_out: AtomicU64,
    /// Whether a rejection was logged at warn level yet (later ones go to debug).
    warned_rejected: std::sync::atomic::AtomicBool,
    /// The controller's verdict that the vehicle left the gateway's hands.
    takeover: Mutex<Option<crate::link::Takeover>>,
    /// Bumped by every takeoff command, which gives a lost vehicle back to the gateway
    /// (counted apart from the latest-wins command channel, so none is missed).
    releases: AtomicU64,
}

impl Shared {
    fn vehicle(&self) -> std::sync::MutexGuard<'_, VehicleState> {
        self.vehicle.lock().unwrap_or_else(|p| p.into_inner())
    }

    fn filter(&self) -> std::sync::MutexGuard<'_, PeerFilter> {
        self.filter.lock().unwrap_or_else(|p| p.into_inner())
    }

    /// A decoded frame from `from` (None on serial): applied if it is the vehicle's,
    /// counted as rejected otherwise.
    fn on_frame(&self, from: Option<SocketAddr>, f: &Frame) {
        if let Err(r) = self.filter().admit(from, f) {
            self.packets_rejected.fetch_add(1, Ordering::Relaxed);
            let msgid = ::mavlink::Message::message_id(&f.msg);
            if self.warned_rejected.swap(true, Ordering::Relaxed) {
                tracing::debug!(?r, msgid, "MAVLink frame from a stranger rejected");
            } else {
                tracing::warn!(
                    ?r,
                    msgid,
                    "MAVLink frame from a stranger rejected (further ones are logged at debug)"
                );
            }
            return;
        }
        self.packets_in.fetch_add(1, Ordering::Relaxed);
        let sys = u8::try_from(f.header.system_id).unwrap_or(0);
        self.vehicle()
            .apply(sys, f.header.component_id, &f.msg, Instant::now());
    }

    fn on_error(&self, e: &codec::DecodeError) {
        self.packets_dropped.fetch_add(1, Ordering::Relaxed);
        tracing::debug!(error = %e, "dropped MAVLink bytes");
    }
}

/// Sends encoded frames on the link's transport (UDP: to the filter's peer).
enum Sink {
    Udp(Arc<UdpSocket>),
    Serial(std::sync::mpsc::Sender<Vec<u8>>),
}

/// A MAVLink vehicle.
pub struct MavlinkLink {
    uri: String,
    loss_timeout: Duration,
    shared: Arc<Shared>,
    cmd_tx: watch::Sender<Option<Command>>,
    out_tx: mpsc::Sender<MavMessage>,
    epoch: Instant,
    local_addr: Option<SocketAddr>,
    tasks: Mutex<Vec<JoinHandle<()>>>,
    stop_serial: Arc<std::sync::atomic::AtomicBool>,
}

impl MavlinkLink {
    /// Opens `udpin:HOST:PORT`, `udpout:HOST:PORT` or `serial:DEVICE:BAUD`.
    pub async fn connect(uri: &str, opts: &LinkOptions) -> Result<MavlinkLink, LinkError> {
        let LinkUri { endpoint, sysid } = parse_uri(uri)?;
        if !(opts.rate_hz.is_finite() && opts.rate_hz > 0.0 && opts.rate_hz <= 1000.0) {
            return Err(LinkError::BadUri {
                uri: uri.to_string(),
                why: format!("control rate {} Hz is not in (0, 1000]", opts.rate_hz),
            });
        }
        let io = |source: std::io::Error| LinkError::Io {
            uri: uri.to_string(),
            source,
        };
        let resolve = |addr: String| async move {
            tokio::net::lookup_host(addr.as_str())
                .await
                .map_err(io)?
                .next()
                .ok_or_else(|| LinkError::BadUri {
                    uri: uri.to_string(),
                    why: format!("'{addr}' does not resolve"),
                })
        };
        enum Transport {
            Udp(UdpSocket),
            Serial(String, u32),
        }
        let (transport, filter) = match endpoint {
            Endpoint::UdpIn { bind, peer } => {
                let sock = UdpSocket::bind(bind.as_str()).await.map_err(io)?;
                let filter = match peer {
                    Some(p) => PeerFilter::fixed(resolve(p).await?, sysid),
                    None => PeerFilter::learn(sysid),
                };
                (Transport::Udp(sock), filter)
            }
            Endpoint::UdpOut(addr) => {
                let target = resolve(addr).await?;
                let any: SocketAddr = if target.is_ipv4() {
                    ([0, 0, 0, 0], 0).into()
                } else {
                    (std::net::Ipv6Addr::UNSPECIFIED, 0).into()
                };
                let sock = UdpSocket::bind(any).await.map_err(io)?;
                (Transport::Udp(sock), PeerFilter::fixed(target, sysid))
            }
            Endpoint::Serial { device, baud } => {
                (Transport::Serial(device, baud), PeerFilter::serial(sysid))
            }
        };
        let shared = Arc::new(Shared {
            vehicle: Mutex::new(VehicleState::default()),
            filter: Mutex::new(filter),
            packets_in: AtomicU64::new(0),
            packets_dropped: AtomicU64::new(0),
            packets_rejected: AtomicU64::new(0),
            packets_out: AtomicU64::new(0),
            warned_rejected: std::sync::atomic::AtomicBool::new(false),
            takeover: Mutex::new(None),
            releases: AtomicU64::new(0),
        });
        let stop_serial = Arc::new(std::sync::atomic::AtomicBool::new(false));
        let mut tasks = Vec::new();
        let (sink, local_addr) = match transport {
            Transport::Udp(sock) => {
                let local = sock.local_addr().map_err(io)?;
                let sock = Arc::new(sock);
                tasks.push(tokio::spawn(udp_reader(sock.clone(), shared.clone())));
                (Sink::Udp(sock), Some(local))
            }
            Transport::Serial(device, baud) => {
                let (tx, rx) = std::sync::mpsc::channel::<Vec<u8>>();
                let (in_tx, in_rx) = mpsc::channel::<Vec<u8>>(64);
                open_serial(&device, baud, rx, in_tx, stop_serial.clone())
                    .await
                    .map_err(io)?;
                tasks.push(tokio::spawn(serial_reader(in_rx, shared.clone())));
                (Sink::Serial(tx), None)
            }
        };
        let (out_tx, out_rx) = mpsc::channel::<MavMessage>(256);
        let header = MavHeader {
            system_id: opts.gcs_system_id.into(),
            component_id: GCS_COMPONENT_ID,
            sequence: 0,
        };
        tasks.push(tokio::spawn(writer(sink, header, out_rx, shared.clone())));
        tasks.push(tokio::spawn(heartbeat(out_tx.clone())));
        let (cmd_tx, cmd_rx) = watch::channel(None);
        let period = Duration::from_secs_f64(1.0 / opts.rate_hz);
        tasks.push(tokio::spawn(controller(
            cmd_rx,
            out_tx.clone(),
            shared.clone(),
            period,
        )));
        tracing::info!(uri, ?local_addr, "MAVLink link open");
        Ok(MavlinkLink {
            uri: uri.to_string(),
            loss_timeout: opts.loss_timeout,
            shared,
            cmd_tx,
            out_tx,
            epoch: Instant::now(),
            local_addr,
            tasks: Mutex::new(tasks),
            stop_serial,
        })
    }

    /// The local UDP address (for `udpin:` with port 0, where the vehicle must send).
    pub fn local_addr(&self) -> Option<SocketAddr> {
        self.local_addr
    }
}

impl DroneLink for MavlinkLink {
    fn command(&self, cmd: Command) {
        if matches!(cmd, Command::Takeoff { .. }) {
            // Seen at once in the telemetry: a fleet that reads it next finds the vehicle
            // the gateway's again.
            self.shared.releases.fetch_add(1, Ordering::SeqCst);
            *self
                .shared
                .takeover
                .lock()
                .unwrap_or_else(|p| p.into_inner()) = None;
        }
        self.cmd_tx.send_replace(Some(cmd));
    }

    fn forward_pose(&self, position: Arena3, orientation: [f64; 4], at: Instant) {
        if ![position.x, position.y, position.z]
            .iter()
            .all(|v| v.is_finite())
        {
            tracing::debug!(uri = %self.uri, "non-finite pose not forwarded");
            return;
        }
        let ned = position.to_ned();
        let rpy = control::ned_euler(orientation);
        {
            let mut v = self.shared.vehicle();
            v.mocap_z = Some((position.z, at));
            v.mocap_yaw = Some(rpy[2]);
        }
        let usec = at.saturating_duration_since(self.epoch).as_micros() as u64;
        let msg = MavMessage::VISION_POSITION_ESTIMATE(VISION_POSITION_ESTIMATE_DATA {
            usec,
            x: ned.n as f32,
            y: ned.e as f32,
            z: ned.d as f32,
            roll: rpy[0],
            pitch: rpy[1],
            yaw: rpy[2],
        });
        if self.out_tx.try_send(msg).is_err() {
            tracing::debug!(uri = %self.uri, "outgoing queue full: pose not forwarded");
        }
    }

    fn telemetry(&self) -> Telemetry {
        let now = Instant::now();
        let v = self.shared.vehicle();
        let since = v.last_message.map(|t| now.saturating_duration_since(t));
        Telemetry {
            uri: self.uri.clone(),
            connected: since.is_some_and(|d| d < self.loss_timeout),
            last_heard_s: since.map(|d| d.as_secs_f64()),
            armed: v.armed,
            mode: v.mode(),
            airborne: v.airborne(now),
            battery_v: v.battery_v,
            packets_in: self.shared.packets_in.load(Ordering::Relaxed),
            packets_dropped: self.shared.packets_dropped.load(Ordering::Relaxed),
            packets_rejected: self.shared.packets_rejected.load(Ordering::Relaxed),
            packets_out: self.shared.packets_out.load(Ordering::Relaxed),
            takeover: self
                .shared
                .takeover
                .lock()
                .unwrap_or_else(|p| p.into_inner())
                .clone(),
        }
    }

    fn close(&self) {
        self.stop_serial.store(true, Ordering::Relaxed);
        for t in self
            .tasks
            .lock()
            .unwrap_or_else(|p| p.into_inner())
            .drain(..)
        {
            t.abort();
        }
    }
}

impl Drop for MavlinkLink {
    fn drop(&mut self) {
        self.close();
    }
}

async fn udp_reader(sock: Arc<UdpSocket>, shared: Arc<Shared>) {
    let mut buf = vec![0u8; 65536];
    loop {
        let (n, from) = match sock.recv_from(&mut buf).await {
            Ok(x) => x,
            Err(e) => {
                // ICMP port unreachable surfaces here on some systems; keep listening.
                tracing::debug!(error = %e, "MAVLink UDP receive error");
                tokio::time::sleep(Duration::from_millis(10)).await;
                continue;
            }
        };
        let d = codec::decode_datagram(buf.get(..n).unwrap_or(&[]));
        for e in &d.errors {
            shared.on_error(e);
        }
        for f in &d.frames {
            shared.on_frame(Some(from), f);
        }
    }
}

async fn serial_reader(mut rx: mpsc::Receiver<Vec<u8>>, shared: Arc<Shared>) {
    let mut dec = codec::Decoder::new();
    while let Some(bytes) = rx.recv().await {
        dec.push(&bytes);
        while let Some(r) = dec.next_frame() {
            match r {
                Ok(f) => shared.on_frame(None, &f),
                Err(e) => shared.on_error(&e),
            }
        }
    }
    tracing::warn!("serial port closed");
}

/// Opens the serial device on a blocking thread and starts its reader and writer threads.
async fn open_serial(
    device: &str,
    baud: u32,
    out_rx: std::sync::mpsc::Receiver<Vec<u8>>,
    in_tx: mpsc::Sender<Vec<u8>>,
    stop: Arc<std::sync::atomic::AtomicBool>,
) -> std::io::Result<()> {
    let dev = device.to_string();
    let port = tokio::task::spawn_blocking(move || {
        serialport::new(&dev, baud)
            .timeout(Duration::from_millis(100))
            .open()
            .map_err(|e| {
                std::io::Error::other(format!(
                    "cannot open serial device {dev} at {baud} baud: {e}"
                ))
            })
    })
    .await
    .map_err(std::io::Error::other)??;
    let mut reader = port
        .try_clone()
        .map_err(|e| std::io::Error::other(format!("serial device {device}: {e}")))?;
    let mut writer = port;
    std::thread::spawn(move || {
        let mut buf = [0u8; 512];
        while !stop.load(Ordering::Relaxed) {
            match reader.read(&mut buf) {
                Ok(0) => {}
                Ok(n) => {
                    if in_tx.blocking_send(buf[..n].to_vec()).is_err() {
                        break;
                    }
                }
                Err(e) if e.kind() == std::io::ErrorKind::TimedOut => {}
                Err(e) if e.kind() == std::io::ErrorKind::Interrupted => {}
                Err(e) => {
                    tracing::warn!(error = %e, "serial read failed");
                    break;
                }
            }
        }
    });
    std::thread::spawn(move || {
        while let Ok(bytes) = out_rx.recv() {
            if let Err(e) = writer.write_all(&bytes) {
                tracing::warn!(error = %e, "serial write failed");
                break;
            }
        }
    });
    Ok(())
}

async fn writer(
    sink: Sink,
    mut header: MavHeader,
    mut rx: mpsc::Receiver<MavMessage>,
    shared: Arc<Shared>,
) {
    while let Some(msg) = rx.recv().await {
        let bytes = codec::encode(header, &msg);
        header.sequence = header.sequence.wrapping_add(1);
        let sent = match &sink {
            Sink::Udp(sock) => {
                let to = shared.filter().peer();
                match to {
                    Some(to) => sock.send_to(&bytes, to).await.is_ok(),
                    None => false,
                }
            }
            Sink::Serial(tx) => tx.send(bytes).is_ok(),
        };
        if sent {
            shared.packets_out.fetch_add(1, Ordering::Relaxed);
        }
    }
}

async fn heartbeat(out: mpsc::Sender<MavMessage>) {
    let mut tick = tokio::time::interval(Duration::from_secs(1));
    loop {
        tick.tick().await;
        let hb = MavMessage::HEARTBEAT(HEARTBEAT_DATA {
            custom_mode: 0,
            mavtype: MavType::MAV_TYPE_GCS,
            autopilot: MavAutopilot::MAV_AUTOPILOT_INVALID,
            base_mode: MavModeFlag::empty(),
            system_status: MavState::MAV_STATE_ACTIVE,
            mavlink_version: 3,
        });
        if out.send(hb).await.is_err() {
            return;
        }
    }
}

async fn controller(
    mut cmd_rx: watch::Receiver<Option<Command>>,
    out: mpsc::Sender<MavMessage>,
    shared: Arc<Shared>,
    period: Duration,
) {
    let mut ctl = Controller::new(Instant::now());
    let mut tick = tokio::time::interval(period);
    tick.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Delay);
    let mut released = 0;
    loop {
        tokio::select! {
            changed = cmd_rx.changed() => {
                if changed.is_err() {
                    return;
                }
                let cmd = *cmd_rx.borrow_and_update();
                if let Some(cmd) = cmd {
                    tracing::info!(?cmd, "MAVLink command");
                    ctl.set_command(cmd, Instant::now());
                }
            }
            _ = tick.tick() => {}
        }
        let r = shared.releases.load(Ordering::SeqCst);
        if r != released {
            released = r;
            ctl.release(Instant::now());
        }
        let msgs = {
            let v = shared.vehicle();
            ctl.tick(&v, Instant::now())
        };
        {
            // Published unless a takeoff came since this tick read the releases: that
            // takeoff's release is the newer word.
            let mut t = shared.takeover.lock().unwrap_or_else(|p| p.into_inner());
            if shared.releases.load(Ordering::SeqCst) == released && t.as_ref() != ctl.takeover() {
                *t = ctl.takeover().cloned();
            }
        }
        for m in msgs {
            if out.send(m).await.is_err() {
                return;
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn uris_parse_in_the_ecosystem_spelling() {
        let ep = |uri: &str| parse_uri(uri).ok().map(|u| u.endpoint);
        assert_eq!(
            ep("udpin:0.0.0.0:14540"),
            Some(Endpoint::UdpIn {
                bind: "0.0.0.0:14540".into(),
                peer: None
            })
        );
        assert_eq!(
            ep("udpout:127.0.0.1:14580"),
            Some(Endpoint::UdpOut("127.0.0.1:14580".into()))
        );
        assert_eq!(
            ep("serial:/dev/ttyUSB0:57600"),
            Some(Endpoint::Serial {
                device: "/dev/ttyUSB0".into(),
                baud: 57600
            })
        );
        assert_eq!(
            parse_uri("udpin:0.0.0.0:14540?peer=10.0.0.7:14580&sysid=3").ok(),
            Some(LinkUri {
                endpoint: Endpoint::UdpIn {
                    bind: "0.0.0.0:14540".into(),
                    peer: Some("10.0.0.7:14580".into())
                },
                sysid: Some(3)
            })
        );
        assert_eq!(
            parse_uri("udpout:127.0.0.1:14580?sysid=1")
                .map(|u| u.sysid)
                .ok(),
            Some(Some(1))
        );
        assert_eq!(
            parse_uri("udpout:127.0.0.1:14580").map(|u| u.sysid).ok(),
            Some(None)
        );
        for bad in [
            "udpin:",
            "udpout:host",
            "serial:/dev/x:fast",
            "tcp:1:2",
            "udpin:h:99999",
            "udpin:h:1?peer=nohostport",
            "udpin:h:1?peer=h:0",
            "udpout:h:1?peer=h:2",
            "udpin:h:1?sysid=0",
            "udpin:h:1?sysid=300",
            "udpin:h:1?color=red",
            "udpin:h:1?sysid",
        ] {
            assert!(
                matches!(parse_uri(bad), Err(LinkError::BadUri { .. })),
                "{bad}"
            );
        }
    }

    #[tokio::test]
    async fn a_missing_serial_device_fails_with_a_clear_error() {
        let uri = "serial:/dev/does-not-exist-mavlink:57600";
        match MavlinkLink::connect(uri, &LinkOptions::default()).await {
            Err(LinkError::Io { source, .. }) => {
                assert!(
                    source.to_string().contains("/dev/does-not-exist-mavlink"),
                    "{source}"
                )
            }
            Err(e) => panic!("wrong error {e}"),
            Ok(_) => panic!("opened a device that does not exist"),
        }
    }
}
