//! CRTP links (Crazyflie) over Crazyradio and UDP. (Stub: being written.)

use std::time::Instant;

use super::{Command, DroneLink, LinkError, LinkOptions, Telemetry};
use crate::frames::Arena3;

/// A Crazyflie.
pub struct CrtpLink {
    uri: String,
}

impl CrtpLink {
    /// Opens `radio://DONGLE/CHANNEL/RATE/ADDRESS` or `udp://HOST:PORT`.
    pub async fn connect(uri: &str, _opts: &LinkOptions) -> Result<CrtpLink, LinkError> {
        Err(LinkError::BadUri {
            uri: uri.to_string(),
            why: "CRTP links are not built yet".into(),
        })
    }
}

impl DroneLink for CrtpLink {
    fn command(&self, _cmd: Command) {}
    fn forward_pose(&self, _position: Arena3, _orientation: [f64; 4], _at: Instant) {}
    fn telemetry(&self) -> Telemetry {
        Telemetry::new(&self.uri)
    }
    fn close(&self) {}
}
