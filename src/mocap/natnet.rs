//! NatNet (OptiTrack Motive): a client (3.x and 4.1 frames, unicast and multicast) and a
//! server for the simulated fleet. (Stub: being written.)

use std::net::SocketAddr;

use super::{MocapError, MocapFrame, MocapStats, RigidBody};

/// A NatNet client.
pub struct NatNetClient {
    uri: String,
}

impl NatNetClient {
    /// `natnet://host[:command_port]` (unicast), `natnet://host?multicast=239.255.42.99`.
    pub async fn connect(uri: &str) -> Result<NatNetClient, MocapError> {
        Err(MocapError::BadUri {
            uri: uri.to_string(),
            why: "NatNet is not built yet".into(),
        })
    }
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

/// Options of the simulated NatNet server.
#[derive(Debug, Clone)]
pub struct NatNetServerOptions {
    /// NatNet version to emulate: (3, 1) or (4, 1).
    pub version: (u8, u8),
    /// Also send frames to this multicast group:port.
    pub multicast: Option<SocketAddr>,
}

/// A NatNet server (Motive emulator).
pub struct NatNetServer {
    /// The command port address (clients connect here).
    pub addr: SocketAddr,
}

impl NatNetServer {
    /// Binds the command socket at `bind` (port 0 for any).
    pub async fn bind(
        bind: SocketAddr,
        _opts: NatNetServerOptions,
    ) -> std::io::Result<NatNetServer> {
        Ok(NatNetServer { addr: bind })
    }
    /// Sends a frame of data with these bodies to every connected client.
    pub async fn publish(&self, _bodies: &[RigidBody]) {}
    pub fn stats(&self) -> MocapStats {
        MocapStats::default()
    }
}
