//! VRPN: a tracker client (TCP direct and UDP call-back connections) and a server for the
//! simulated fleet. (Stub: being written.)

use std::net::SocketAddr;

use super::{MocapError, MocapFrame, MocapStats, RigidBody};

/// A VRPN tracker client.
pub struct VrpnClient {
    uri: String,
}

impl VrpnClient {
    /// `vrpn://host[:port]` (UDP call-back connection, all trackers), `vrpn+tcp://…`
    /// (direct TCP), optionally `vrpn://Tracker0@host:port` for one tracker.
    pub async fn connect(uri: &str) -> Result<VrpnClient, MocapError> {
        Err(MocapError::BadUri {
            uri: uri.to_string(),
            why: "VRPN is not built yet".into(),
        })
    }
    /// The next batch of tracker reports.
    pub async fn next_frame(&mut self) -> Result<MocapFrame, MocapError> {
        Err(MocapError::Protocol {
            uri: self.uri.clone(),
            why: "not built".into(),
        })
    }
    pub fn stats(&self) -> MocapStats {
        MocapStats::default()
    }
}

/// A VRPN server publishing one tracker (sender) per rigid body.
pub struct VrpnServer {
    pub addr: SocketAddr,
}

impl VrpnServer {
    /// Listens on TCP and UDP at `bind` (port 0 for any; both get the same port).
    pub async fn bind(bind: SocketAddr) -> std::io::Result<VrpnServer> {
        Ok(VrpnServer { addr: bind })
    }
    /// Sends every connected client one Pos_Quat report per body.
    pub async fn publish(&self, _bodies: &[RigidBody]) {}
    pub fn stats(&self) -> MocapStats {
        MocapStats::default()
    }
}
