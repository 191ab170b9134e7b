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

/// How a drone stopped being the gateway's to fly.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum TakeoverKind {
    /// Its safety pilot switched its mode by RC (PX4 POSCTL, ArduPilot LOITER, ...).
    PilotTakeover,
    /// A failsafe of its own (offboard loss, low battery, geofence, ...): AUTO.LAND, RTL.
    Failsafe,
    /// It disarmed while the gateway flew it.
    Disarmed,
    /// It reports being on the ground while the gateway flew it.
    Landed,
    /// Its motors were cut (a Crazyflie's watchdog, or its supervisor locked).
    MotorsCut,
    /// A Crazyflie's supervisor reports a crash.
    Crashed,
    /// Its battery fell below `[safety] land_battery_v` in flight: the gateway landed it
    /// (the one loss the gateway itself declares, and the one it sends a Land for).
    Battery,
}

/// The vehicle's word that it is no longer the gateway's: it left the mode the link put
/// it in, disarmed, landed, or reported a failsafe, a lock, a crash. From then on the
/// link sends it nothing but an emergency stop (no setpoint, no mode change, no arming,
/// no land) until an operator's explicit takeoff of it; the fleet holds the same rule.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Takeover {
    pub kind: TakeoverKind,
    /// As an operator reads it: `pilot_takeover`, `failsafe: offboard loss`,
    /// `disarmed`, `motors cut`, ...
    pub reason: String,
    /// What the vehicle itself said: its mode and its last warning, or its supervisor's
    /// state.
    pub words: String,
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
    /// Set once the vehicle took itself (or was taken) out of the gateway's hands.
    pub takeover: Option<Takeover>,
}

impl Telemetry {
    /// The link's quality, 0 to 1: 1 when heard within 0.2 s, falling to 0 at the
    /// link-loss timeout `loss_s`; 0 when not connected.
    pub fn quality(&self, loss_s: f64) -> f64 {
        match (self.connected, self.last_heard_s) {
            (true, Some(s)) if s <= 0.2 => 1.0,
            (true, Some(s)) => (1.0 - (s - 0.2) / (loss_s - 0.2).max(1e-3)).clamp(0.0, 1.0),
            _ => 0.0,
        }
    }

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
            takeover: None,
        }
    }
}

/// A gap this long between a link's control ticks means the gateway (or the link's own
/// task) stalled: the vehicle has very likely acted on its own meanwhile (PX4's offboard
/// timeout COM_OF_LOSS_T is 1 s by default; a Crazyflie levels after 0.5 s and stops its
/// motors after 2 s). After such a gap the link sends nothing from what it held before
/// it until the vehicle has spoken afresh, and judges what it says then.
pub const STALL: Duration = Duration::from_secs(1);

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
