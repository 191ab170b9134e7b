//! A simulated Crazyflie on loopback, speaking CRTP over UDP as cflib does. (Stub: being written.)

use std::net::SocketAddr;
use std::sync::Arc;

use super::{Faults, Registry};
use crate::frames::Arena3;

/// Options of a simulated Crazyflie.
#[derive(Debug, Clone)]
pub struct SimCfOptions {
    /// Mocap body name it registers under.
    pub name: String,
    /// Where it starts (on the ground).
    pub start: Arena3,
}

/// A running simulated Crazyflie.
pub struct SimCf {
    /// The UDP address it listens on (give the gateway `udp://` this address).
    pub addr: SocketAddr,
    pub faults: Arc<Faults>,
}

impl SimCf {
    /// Binds `bind` (port 0 for any) and starts the vehicle's tasks.
    pub async fn spawn(
        bind: SocketAddr,
        _opts: SimCfOptions,
        _registry: Registry,
    ) -> std::io::Result<SimCf> {
        let sock = tokio::net::UdpSocket::bind(bind).await?;
        Ok(SimCf {
            addr: sock.local_addr()?,
            faults: Faults::new(),
        })
    }
}
