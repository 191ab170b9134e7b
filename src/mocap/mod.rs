//! Motion-capture ingest: a VRPN tracker client and a NatNet client behind one type, and
//! the servers the simulated fleet runs.
//!
//! Owns: the VRPN and NatNet wire formats (both directions), connection handling, and
//! per-source counters of packets received and dropped. Must not touch: frames other than
//! the mocap system's own (conversion to the arena frame is the gateway's, with
//! [`crate::frames::AxisConvention`]).

pub mod natnet;
pub mod vrpn;
pub mod watch;

use std::time::Instant;

/// One rigid body as the mocap system reports it: metres in the system's own axes,
/// quaternion x, y, z, w.
#[derive(Debug, Clone, PartialEq)]
pub struct RigidBody {
    pub name: String,
    pub position: [f64; 3],
    pub orientation: [f64; 4],
}

/// Bodies received together, time-stamped on arrival.
#[derive(Debug, Clone)]
pub struct MocapFrame {
    pub bodies: Vec<RigidBody>,
    pub received: Instant,
}

/// Why a mocap source failed.
#[derive(Debug, thiserror::Error)]
pub enum MocapError {
    #[error("mocap URI '{uri}': {why}")]
    BadUri { uri: String, why: String },
    #[error("mocap {uri}: {source}")]
    Io { uri: String, source: std::io::Error },
    #[error("mocap {uri}: {why}")]
    Protocol { uri: String, why: String },
}

/// Counters every source keeps.
#[derive(Debug, Clone, Copy, Default, PartialEq, serde::Serialize)]
pub struct MocapStats {
    pub packets: u64,
    /// Malformed, truncated or oversized packets, counted and dropped.
    pub dropped: u64,
    pub frames: u64,
}

/// A mocap source chosen by URI: `vrpn://`, `vrpn+tcp://` or `natnet://`.
pub enum MocapClient {
    Vrpn(vrpn::VrpnClient),
    NatNet(natnet::NatNetClient),
}

impl MocapClient {
    /// Connects to the source named by `uri`.
    pub async fn connect(uri: &str) -> Result<MocapClient, MocapError> {
        if uri.starts_with("vrpn://") || uri.starts_with("vrpn+tcp://") {
            Ok(MocapClient::Vrpn(vrpn::VrpnClient::connect(uri).await?))
        } else if uri.starts_with("natnet://") {
            Ok(MocapClient::NatNet(
                natnet::NatNetClient::connect(uri).await?,
            ))
        } else {
            Err(MocapError::BadUri {
                uri: uri.to_string(),
                why: "expected vrpn://, vrpn+tcp:// or natnet://".into(),
            })
        }
    }
    /// The next frame of bodies.
    pub async fn next_frame(&mut self) -> Result<MocapFrame, MocapError> {
        match self {
            MocapClient::Vrpn(c) => c.next_frame().await,
            MocapClient::NatNet(c) => c.next_frame().await,
        }
    }
    pub fn stats(&self) -> MocapStats {
        match self {
            MocapClient::Vrpn(c) => c.stats(),
            MocapClient::NatNet(c) => c.stats(),
        }
    }
}
