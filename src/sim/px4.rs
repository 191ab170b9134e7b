//! A simulated PX4-like MAVLink vehicle on loopback. (Stub: being written.)

use std::net::SocketAddr;
use std::sync::Arc;

use super::{Faults, Registry};
use crate::frames::Arena3;

/// Options of a simulated MAVLink vehicle.
#[derive(Debug, Clone)]
pub struct SimMavOptions {
    /// Mocap body name it registers under.
    pub name: String,
    /// MAVLink system id.
    pub system_id: u8,
    /// Where it starts (on the ground).
    pub start: Arena3,
    /// Behave like ArduPilot (GUIDED) instead of PX4 (OFFBOARD).
    pub ardupilot: bool,
}

/// A running simulated vehicle.
pub struct SimMav {
    /// The UDP address it listens on (give the gateway `udpout:` this address).
    pub addr: SocketAddr,
    pub faults: Arc<Faults>,
}

impl SimMav {
    /// Binds `bind` (port 0 for any) and starts the vehicle's tasks.
    pub async fn spawn(
        bind: SocketAddr,
        _opts: SimMavOptions,
        _registry: Registry,
    ) -> std::io::Result<SimMav> {
        let sock = tokio::net::UdpSocket::bind(bind).await?;
        Ok(SimMav {
            addr: sock.local_addr()?,
            faults: Faults::new(),
        })
    }
}
