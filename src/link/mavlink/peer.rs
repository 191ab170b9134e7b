//! Which frames a link believes: only its vehicle's. A pure filter over (source address,
//! frame), no sockets.
//!
//! - `udpout:` talks to a fixed address, and a vehicle answers from the port it listens on
//!   (PX4's `mavlink start -u <local port> -o <remote port>` binds one socket and sends
//!   from it; so do ArduPilot SITL, mavlink-router and our simulated vehicles). Frames
//!   from any other address are rejected.
//! - `udpin:` does not know the vehicle in advance and locks onto the address of the first
//!   vehicle heartbeat it hears — of system N when the URI says `sysid=N` — (or the
//!   `peer=` the URI names). It sends nothing until then. The lock never moves: a spoofer
//!   cannot re-point the link, and its heartbeats cannot keep a lost link alive.
//! - In every mode the vehicle's system id is learnt from that first heartbeat (or fixed
//!   by `sysid=`), and frames from other system ids are rejected too. Traffic a vehicle
//!   forwards from other systems is therefore counted as rejected; it was never used.
//!
//! Rejected frames are counted and change nothing: no vehicle state, no liveness, no peer.

use std::net::SocketAddr;

use ::mavlink::dialects::common::{MavMessage, MavType};

use super::codec::Frame;

/// Why a frame was not believed.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Rejection {
    /// From an address other than the vehicle's.
    Address { from: SocketAddr },
    /// From the right address but another system id.
    SystemId { sysid: u8 },
}

/// The link's idea of who its vehicle is.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct PeerFilter {
    /// The vehicle's address: fixed, or learnt at the first vehicle heartbeat. `None`
    /// while a `udpin:` link has heard no vehicle yet; always `None` on serial.
    addr: Option<SocketAddr>,
    /// Whether `addr` is to be learnt (a `udpin:` link without `peer=`).
    learn_addr: bool,
    /// The vehicle's system id: fixed, or learnt at its first heartbeat.
    sysid: Option<u8>,
}

impl PeerFilter {
    /// A link that talks to this address only (`udpout:`, or `udpin:` with `peer=`).
    pub fn fixed(addr: SocketAddr, sysid: Option<u8>) -> PeerFilter {
        PeerFilter {
            addr: Some(addr),
            learn_addr: false,
            sysid,
        }
    }

    /// A `udpin:` link that locks onto the first vehicle it hears.
    pub fn learn(sysid: Option<u8>) -> PeerFilter {
        PeerFilter {
            addr: None,
            learn_addr: true,
            sysid,
        }
    }

    /// A link without addresses (serial): only the system id is checked.
    pub fn serial(sysid: Option<u8>) -> PeerFilter {
        PeerFilter {
            addr: None,
            learn_addr: false,
            sysid,
        }
    }

    /// The vehicle's address, once known: where the link sends.
    pub fn peer(&self) -> Option<SocketAddr> {
        self.addr
    }

    /// The vehicle's system id, once known.
    pub fn sysid(&self) -> Option<u8> {
        self.sysid
    }

    /// Decides whether to believe `frame` from `from` (None on serial), learning the
    /// vehicle's address and system id from its first heartbeat.
    ///
    /// A `udpin:` link that is still learning its address locks onto the first vehicle
    /// heartbeat that passes the system-id check: with `sysid=N`, the first heartbeat of
    /// system N; without, the first vehicle heartbeat at all. Until then it has no address
    /// to send to (so it sends nothing) and frames pass, but the vehicle state ignores them
    /// for want of a target. Once locked, frames from any other address are rejected.
    pub fn admit(&mut self, from: Option<SocketAddr>, frame: &Frame) -> Result<(), Rejection> {
        let sysid = u8::try_from(frame.header.system_id).unwrap_or(0);
        if let (Some(want), Some(from)) = (self.addr, from) {
            if !same_addr(want, from) {
                return Err(Rejection::Address { from });
            }
        }
        if let Some(want) = self.sysid {
            if want != sysid {
                return Err(Rejection::SystemId { sysid });
            }
        }
        let learning_addr = self.learn_addr && self.addr.is_none() && from.is_some();
        if !(learning_addr || self.sysid.is_none()) {
            return Ok(());
        }
        // Something is still to learn. Only a vehicle's heartbeat names the vehicle (a
        // ground station's on the same port does not).
        if is_vehicle_heartbeat(&frame.msg) {
            self.sysid = Some(sysid);
            if learning_addr {
                self.addr = from;
            }
            tracing::info!(
                ?from,
                system = sysid,
                "MAVLink link locked onto its vehicle"
            );
        }
        Ok(())
    }
}

fn is_vehicle_heartbeat(msg: &MavMessage) -> bool {
    matches!(msg, MavMessage::HEARTBEAT(hb) if hb.mavtype != MavType::MAV_TYPE_GCS)
}

/// Address equality that treats an IPv4-mapped IPv6 address as the IPv4 one.
fn same_addr(a: SocketAddr, b: SocketAddr) -> bool {
    a.port() == b.port() && a.ip().to_canonical() == b.ip().to_canonical()
}

#[cfg(test)]
mod tests {
    use super::*;
    use ::mavlink::dialects::common::*;
    use ::mavlink::MavHeader;

    fn frame(sysid: u8, mavtype: MavType) -> Frame {
        Frame {
            header: MavHeader {
                system_id: sysid.into(),
                component_id: 1,
                sequence: 0,
            },
            msg: MavMessage::HEARTBEAT(HEARTBEAT_DATA {
                custom_mode: 0,
                mavtype,
                autopilot: MavAutopilot::MAV_AUTOPILOT_PX4,
                base_mode: MavModeFlag::empty(),
                system_status: MavState::MAV_STATE_ACTIVE,
                mavlink_version: 3,
            }),
        }
    }

    fn hb(sysid: u8) -> Frame {
        frame(sysid, MavType::MAV_TYPE_QUADROTOR)
    }

    fn a(s: &str) -> Option<SocketAddr> {
        Some(s.parse().unwrap())
    }

    #[test]
    fn udpin_locks_onto_the_first_vehicle_and_never_moves() {
        let mut f = PeerFilter::learn(None);
        // A ground station's heartbeat does not lock anything.
        assert_eq!(
            f.admit(a("127.0.0.1:9000"), &frame(255, MavType::MAV_TYPE_GCS)),
            Ok(())
        );
        assert_eq!((f.peer(), f.sysid()), (None, None));
        assert_eq!(f.admit(a("127.0.0.1:14580"), &hb(1)), Ok(()));
        assert_eq!(f.peer(), a("127.0.0.1:14580"));
        assert_eq!(f.sysid(), Some(1));
        assert_eq!(
            f.admit(a("127.0.0.1:14581"), &hb(1)),
            Err(Rejection::Address {
                from: "127.0.0.1:14581".parse().unwrap()
            })
        );
        assert_eq!(
            f.admit(a("127.0.0.1:14580"), &hb(7)),
            Err(Rejection::SystemId { sysid: 7 })
        );
        assert_eq!(f.peer(), a("127.0.0.1:14580"), "the peer was re-pointed");
        assert_eq!(f.admit(a("[::ffff:127.0.0.1]:14580"), &hb(1)), Ok(()));
    }

    /// Regression (issue 22.3): with `sysid=` the address was never learnt (the link
    /// never sent) and frames from any address with that system id were believed.
    #[test]
    fn udpin_with_a_sysid_learns_the_address_from_that_systems_heartbeat() {
        let mut f = PeerFilter::learn(Some(1));
        assert_eq!((f.peer(), f.sysid()), (None, Some(1)));
        // Another system's heartbeat is rejected and teaches nothing.
        assert_eq!(
            f.admit(a("127.0.0.1:14590"), &hb(2)),
            Err(Rejection::SystemId { sysid: 2 })
        );
        // A ground station with the right id is no vehicle: nothing learnt.
        assert_eq!(
            f.admit(a("127.0.0.1:9000"), &frame(1, MavType::MAV_TYPE_GCS)),
            Ok(())
        );
        assert_eq!(f.peer(), None);
        // The first heartbeat of system 1 names the vehicle's address.
        assert_eq!(f.admit(a("127.0.0.1:14580"), &hb(1)), Ok(()));
        assert_eq!(f.peer(), a("127.0.0.1:14580"));
        // Now the same system id from another port is a stranger.
        assert_eq!(
            f.admit(a("127.0.0.1:14581"), &hb(1)),
            Err(Rejection::Address {
                from: "127.0.0.1:14581".parse().unwrap()
            })
        );
        assert_eq!(
            f.admit(a("127.0.0.1:14580"), &hb(9)),
            Err(Rejection::SystemId { sysid: 9 })
        );
        assert_eq!(f.peer(), a("127.0.0.1:14580"), "the peer was re-pointed");
        assert_eq!(f.sysid(), Some(1));
        assert_eq!(f.admit(a("127.0.0.1:14580"), &hb(1)), Ok(()));
    }

    #[test]
    fn udpout_and_a_named_peer_accept_that_address_only() {
        let mut f = PeerFilter::fixed("10.0.0.2:14580".parse().unwrap(), None);
        assert!(f.admit(a("10.0.0.3:14580"), &hb(1)).is_err());
        assert_eq!(f.sysid(), None, "a stranger taught the system id");
        assert_eq!(f.admit(a("10.0.0.2:14580"), &hb(2)), Ok(()));
        assert!(f.admit(a("10.0.0.2:14580"), &hb(1)).is_err());
        let mut g = PeerFilter::fixed("10.0.0.2:14580".parse().unwrap(), Some(5));
        assert!(g.admit(a("10.0.0.2:14580"), &hb(1)).is_err());
        assert_eq!(g.admit(a("10.0.0.2:14580"), &hb(5)), Ok(()));
    }

    #[test]
    fn serial_checks_the_system_id_only() {
        let mut f = PeerFilter::serial(None);
        assert_eq!(f.admit(None, &hb(3)), Ok(()));
        assert_eq!(f.peer(), None);
        assert!(f.admit(None, &hb(4)).is_err());
        assert_eq!(f.admit(None, &hb(3)), Ok(()));
    }
}
