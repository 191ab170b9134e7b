//! Radio links to the drones: one trait, [`DroneLink`], whatever the protocol.
//!
//! Owns: the commands the gateway gives a drone, the telemetry it reads back, and the
//! protocol implementations (MAVLink for PX4/ArduPilot, CRTP for Crazyflies), each chosen
//! by URI in the ecosystem's own spelling. Must not touch: the pursuit model, mocap
//! parsing, the mission logic. Real hardware and the simulated fleet speak the same wire
//! protocols, so the gateway cannot tell them apart except by URI.
//!
//! A link runs its own tokio tasks (reading, heartbeats, streaming setpoints at the
//! control rate); [`DroneLink`] methods only hand it the latest command and never block.

pub mod crtp;
pub mod mavlink;

use std::time::{Duration, Instant};

use serde::Serialize;

use crate::frames::Arena3;

/// What the gateway asks of a drone. Velocities are in the arena frame (m/s, z up).
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Command {
    /// Arm and take off to `altitude` metres, then hold.
    Takeoff { altitude: f64 },
    /// Fly this velocity (arena frame) and hold `altitude`; `yaw_rate` in deg/s.
    Velocity { velocity: Arena3, altitude: f64 },
    /// Hold position (zero velocity).
    Hover,
    /// Land where it is, then disarm.
    Land,
    /// Cut the motors now.
    EmergencyStop,
}

/// Link health and what the drone reports.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Telemetry {
    /// The link URI.
    pub uri: String,
    /// Whether the drone was heard within the link-loss timeout.
    pub connected: bool,
    /// Seconds since the drone was last heard; None before it ever was.
    pub last_heard_s: Option<f64>,
    pub armed: bool,
    /// Flight mode as the drone names it (e.g. "OFFBOARD", "GUIDED", "hl-commander").
    pub mode: String,
    /// Whether the drone reports being in the air.
    pub airborne: bool,
    /// Battery voltage, where reported.
    pub battery_v: Option<f64>,
    /// Packets received, and received-but-malformed packets dropped.
    pub packets_in: u64,
    pub packets_dropped: u64,
    /// Well-formed packets from someone other than the drone (another address, or
    /// another MAVLink system id), counted and ignored: they never count as the drone
    /// being heard.
    pub packets_rejected: u64,
    pub packets_out: u64,
}

impl Telemetry {
    /// Telemetry of a link that has heard nothing yet.
    pub fn new(uri: &str) -> Telemetry {
        Telemetry {
            uri: uri.to_string(),
            connected: false,
            last_heard_s: None,
            armed: false,
            mode: String::new(),
            airborne: false,
            battery_v: None,
            packets_in: 0,
            packets_dropped: 0,
            packets_rejected: 0,
            packets_out: 0,
        }
    }
}

/// Why a link could not be opened or used.
#[derive(Debug, thiserror::Error)]
pub enum LinkError {
    #[error("link URI '{uri}': {why}")]
    BadUri { uri: String, why: String },
    #[error("link {uri}: {source}")]
    Io { uri: String, source: std::io::Error },
    #[error("link {uri}: {why}")]
    Closed { uri: String, why: String },
}

/// Options every link needs.
#[derive(Debug, Clone)]
pub struct LinkOptions {
    /// Setpoint stream rate (Hz); the control rate.
    pub rate_hz: f64,
    /// A drone unheard for this long is lost.
    pub loss_timeout: Duration,
    /// MAVLink: our system id (a ground station's is usually 255).
    pub gcs_system_id: u8,
}

impl Default for LinkOptions {
    fn default() -> Self {
        LinkOptions {
            rate_hz: 10.0,
            loss_timeout: Duration::from_millis(4500),
            gcs_system_id: 255,
        }
    }
}

/// A drone at the other end of a radio link.
pub trait DroneLink: Send + Sync {
    /// Replaces the command the link streams (latest wins). Never blocks.
    fn command(&self, cmd: Command);
    /// Forwards the drone's mocap pose (arena frame, metres; quaternion x, y, z, w) for its
    /// onboard estimator.
    fn forward_pose(&self, position: Arena3, orientation: [f64; 4], at: Instant);
    /// A snapshot of the link's health and the drone's state.
    fn telemetry(&self) -> Telemetry;
    /// Stops the link's tasks.
    fn close(&self);
}

/// Opens a link by URI: `udpin:`/`udpout:`/`serial:` for MAVLink, `radio://` or `udp://`
/// for CRTP.
pub async fn connect(uri: &str, opts: &LinkOptions) -> Result<Box<dyn DroneLink>, LinkError> {
    if uri.starts_with("udpin:") || uri.starts_with("udpout:") || uri.starts_with("serial:") {
        Ok(Box::new(mavlink::MavlinkLink::connect(uri, opts).await?))
    } else if uri.starts_with("radio://") || uri.starts_with("udp://") {
        Ok(Box::new(crtp::CrtpLink::connect(uri, opts).await?))
    } else {
        Err(LinkError::BadUri {
            uri: uri.to_string(),
            why: "expected udpin:, udpout:, serial: (MAVLink) or radio://, udp:// (CRTP)".into(),
        })
    }
}
