//! MAVLink links (PX4, ArduPilot) over UDP and serial. (Stub: being written.)

use std::time::Instant;

use super::{Command, DroneLink, LinkError, LinkOptions, Telemetry};
use crate::frames::Arena3;

/// A MAVLink vehicle.
pub struct MavlinkLink {
    uri: String,
}

impl MavlinkLink {
    /// Opens `udpin:HOST:PORT`, `udpout:HOST:PORT` or `serial:DEVICE:BAUD`.
    pub async fn connect(uri: &str, _opts: &LinkOptions) -> Result<MavlinkLink, LinkError> {
        Err(LinkError::BadUri {
            uri: uri.to_string(),
            why: "MAVLink links are not built yet".into(),
        })
    }
}

impl DroneLink for MavlinkLink {
    fn command(&self, _cmd: Command) {}
    fn forward_pose(&self, _position: Arena3, _orientation: [f64; 4], _at: Instant) {}
    fn telemetry(&self) -> Telemetry {
        Telemetry::new(&self.uri)
    }
    fn close(&self) {}
}
