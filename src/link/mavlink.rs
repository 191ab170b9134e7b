//! MAVLink links (PX4, ArduPilot) over UDP (`udpin:`, `udpout:`) and serial (`serial:`).
//!
//! The link owns four tokio tasks: a reader (decode, count, update [`VehicleState`]), a
//! writer (encode and send), a 1 Hz heartbeat and the controller (the latest [`Command`]
//! turned into setpoints and commands at the control rate). Framing lives in [`codec`]
//! and the command logic in [`control`], both pure; this file is only the I/O shell.

pub mod codec;
pub mod control;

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
use super::{Command, DroneLink, LinkError, LinkOptions, Telemetry};
use crate::frames::Arena3;

/// Our component id (MAV_COMP_ID_MISSIONPLANNER, what ground stations use).
pub const GCS_COMPONENT_ID: u8 = 190;

/// Where the link's bytes go.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum Endpoint {
    /// Bind here and talk to whoever last sent us a valid frame.
    UdpIn(String),
    /// Send to a vehicle listening here.
    UdpOut(String),
    /// A serial device and baud rate.
    Serial { device: String, baud: u32 },
}

/// Parses `udpin:HOST:PORT`, `udpout:HOST:PORT` or `serial:DEVICE:BAUD`.
pub fn parse_uri(uri: &str) -> Result<Endpoint, LinkError> {
    let bad = |why: &str| LinkError::BadUri {
        uri: uri.to_string(),
        why: why.to_string(),
    };
    let (scheme, rest) = uri.split_once(':').ok_or_else(|| bad("no scheme"))?;
    match scheme {
        "udpin" | "udpout" => {
            let (host, port) = rest
                .rsplit_once(':')
                .ok_or_else(|| bad("expected HOST:PORT"))?;
            if host.is_empty() {
                return Err(bad("empty host"));
            }
            port.parse::<u16>()
                .map_err(|_| bad("port must be a number 0..65535"))?;
            Ok(if scheme == "udpin" {
                Endpoint::UdpIn(rest.to_string())
            } else {
                Endpoint::UdpOut(rest.to_string())
            })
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
            Ok(Endpoint::Serial {
                device: device.to_string(),
                baud,
            })
        }
        _ => Err(bad("expected udpin:, udpout: or serial:")),
    }
}

/// Counters and vehicle state shared by the tasks and the handle.
#[derive(Debug)]
struct Shared {
    vehicle: Mutex<VehicleState>,
    packets_in: AtomicU64,
    packets_dropped: AtomicU64,
    packets_out: AtomicU64,
}

impl Shared {
    fn vehicle(&self) -> std::sync::MutexGuard<'_, VehicleState> {
        self.vehicle.lock().unwrap_or_else(|p| p.into_inner())
    }

    fn on_frame(&self, f: &Frame) {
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

/// Sends encoded frames on the link's transport.
enum Sink {
    Udp {
        sock: Arc<UdpSocket>,
        peer: Arc<Mutex<Option<SocketAddr>>>,
    },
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
        let endpoint = parse_uri(uri)?;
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
        let shared = Arc::new(Shared {
            vehicle: Mutex::new(VehicleState::default()),
            packets_in: AtomicU64::new(0),
            packets_dropped: AtomicU64::new(0),
            packets_out: AtomicU64::new(0),
        });
        let stop_serial = Arc::new(std::sync::atomic::AtomicBool::new(false));
        let mut tasks = Vec::new();
        let (sink, local_addr) = match &endpoint {
            Endpoint::UdpIn(addr) | Endpoint::UdpOut(addr) => {
                let udpin = matches!(endpoint, Endpoint::UdpIn(_));
                let (sock, peer) = if udpin {
                    (UdpSocket::bind(addr.as_str()).await.map_err(io)?, None)
                } else {
                    let target = tokio::net::lookup_host(addr.as_str())
                        .await
                        .map_err(io)?
                        .next()
                        .ok_or_else(|| LinkError::BadUri {
                            uri: uri.to_string(),
                            why: format!("'{addr}' does not resolve"),
                        })?;
                    let any: SocketAddr = if target.is_ipv4() {
                        ([0, 0, 0, 0], 0).into()
                    } else {
                        (std::net::Ipv6Addr::UNSPECIFIED, 0).into()
                    };
                    (UdpSocket::bind(any).await.map_err(io)?, Some(target))
                };
                let local = sock.local_addr().map_err(io)?;
                let sock = Arc::new(sock);
                let peer = Arc::new(Mutex::new(peer));
                tasks.push(tokio::spawn(udp_reader(
                    sock.clone(),
                    peer.clone(),
                    udpin,
                    shared.clone(),
                )));
                (Sink::Udp { sock, peer }, Some(local))
            }
            Endpoint::Serial { device, baud } => {
                let (tx, rx) = std::sync::mpsc::channel::<Vec<u8>>();
                let (in_tx, in_rx) = mpsc::channel::<Vec<u8>>(64);
                open_serial(device, *baud, rx, in_tx, stop_serial.clone())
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
            packets_out: self.shared.packets_out.load(Ordering::Relaxed),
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

async fn udp_reader(
    sock: Arc<UdpSocket>,
    peer: Arc<Mutex<Option<SocketAddr>>>,
    udpin: bool,
    shared: Arc<Shared>,
) {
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
        if udpin && !d.frames.is_empty() {
            *peer.lock().unwrap_or_else(|p| p.into_inner()) = Some(from);
        }
        for f in &d.frames {
            shared.on_frame(f);
        }
    }
}

async fn serial_reader(mut rx: mpsc::Receiver<Vec<u8>>, shared: Arc<Shared>) {
    let mut dec = codec::Decoder::new();
    while let Some(bytes) = rx.recv().await {
        dec.push(&bytes);
        while let Some(r) = dec.next_frame() {
            match r {
                Ok(f) => shared.on_frame(&f),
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
            Sink::Udp { sock, peer } => {
                let to = *peer.lock().unwrap_or_else(|p| p.into_inner());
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
        let msgs = {
            let v = shared.vehicle();
            ctl.tick(&v, Instant::now())
        };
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
        assert_eq!(
            parse_uri("udpin:0.0.0.0:14540").ok(),
            Some(Endpoint::UdpIn("0.0.0.0:14540".into()))
        );
        assert_eq!(
            parse_uri("udpout:127.0.0.1:14580").ok(),
            Some(Endpoint::UdpOut("127.0.0.1:14580".into()))
        );
        assert_eq!(
            parse_uri("serial:/dev/ttyUSB0:57600").ok(),
            Some(Endpoint::Serial {
                device: "/dev/ttyUSB0".into(),
                baud: 57600
            })
        );
        for bad in [
            "udpin:",
            "udpout:host",
            "serial:/dev/x:fast",
            "tcp:1:2",
            "udpin:h:99999",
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
