//! Motion-capture ingest: a VRPN tracker client and a NatNet client behind one type, and
//! the servers the simulated fleet runs.
//!
//! Owns: the VRPN and NatNet wire formats (both directions), connection handling, which
//! packets a client believes (only its configured server's, see [`MocapStats::rejected`]),
//! the sanity check every pose passes ([`check_pose`]), and per-source counters of packets
//! received, dropped and rejected. Must not touch: frames other than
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
    /// Malformed, truncated or oversized packets, and poses that fail [`check_pose`]
    /// (non-finite, out of range, not a unit quaternion), counted and dropped.
    pub dropped: u64,
    /// Well-formed packets from a source other than the configured server (another host,
    /// or another port once the server's is known), and VRPN descriptions sent by UDP:
    /// counted and ignored. A rising count means someone else is talking to the client.
    pub rejected: u64,
    pub frames: u64,
}

/// Largest coordinate (m) a pose may have: no arena is a kilometre across, so anything
/// beyond is a corrupt or forged value, not a position.
pub const MAX_COORDINATE_M: f64 = 1000.0;
/// How far a quaternion's norm may be from 1 (f32 on the wire rounds at ~1e-7).
pub const QUAT_NORM_TOLERANCE: f64 = 1e-2;

/// Why a pose was not believed.
#[derive(Debug, Clone, Copy, PartialEq, thiserror::Error)]
pub enum PoseError {
    #[error("position component {axis} is not finite")]
    NonFinitePosition { axis: usize },
    #[error("position component {axis} is {value} m, beyond ±{MAX_COORDINATE_M} m")]
    OutOfRange { axis: usize, value: f64 },
    #[error("quaternion component {index} is not finite")]
    NonFiniteQuaternion { index: usize },
    #[error("quaternion norm {norm} is not 1")]
    NotUnit { norm: f64 },
}

/// Checks a pose before anything uses it: finite, within [`MAX_COORDINATE_M`] on every
/// axis, and a unit quaternion (within [`QUAT_NORM_TOLERANCE`]). A NaN would make every
/// comparison downstream false (a geofence or separation test silently skipped), so no
/// such pose may reach a frame.
pub fn check_pose(position: [f64; 3], orientation: [f64; 4]) -> Result<(), PoseError> {
    for (axis, &value) in position.iter().enumerate() {
        if !value.is_finite() {
            return Err(PoseError::NonFinitePosition { axis });
        }
        if value.abs() > MAX_COORDINATE_M {
            return Err(PoseError::OutOfRange { axis, value });
        }
    }
    for (index, q) in orientation.iter().enumerate() {
        if !q.is_finite() {
            return Err(PoseError::NonFiniteQuaternion { index });
        }
    }
    let norm = orientation.iter().map(|q| q * q).sum::<f64>().sqrt();
    if (norm - 1.0).abs() > QUAT_NORM_TOLERANCE {
        return Err(PoseError::NotUnit { norm });
    }
    Ok(())
}

/// Why a pure codec could not decode a buffer. Shared by the VRPN and NatNet codecs.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum WireError {
    /// More bytes are needed: a normal outcome on a stream, a truncated datagram otherwise.
    #[error("incomplete: {needed} more bytes needed")]
    Incomplete { needed: usize },
    /// The bytes can never form a valid message.
    #[error("invalid {what}")]
    Invalid { what: &'static str },
    /// A length field exceeds the hard cap.
    #[error("{what} of {len} bytes exceeds the cap of {cap}")]
    TooLong {
        what: &'static str,
        len: usize,
        cap: usize,
    },
}

/// Counters shared between a server's tasks and its owner.
#[derive(Debug, Default)]
pub(crate) struct SharedStats {
    pub packets: std::sync::atomic::AtomicU64,
    pub dropped: std::sync::atomic::AtomicU64,
    pub frames: std::sync::atomic::AtomicU64,
}

impl SharedStats {
    pub fn packet(&self) {
        self.packets
            .fetch_add(1, std::sync::atomic::Ordering::Relaxed);
    }
    pub fn drop_one(&self) {
        self.dropped
            .fetch_add(1, std::sync::atomic::Ordering::Relaxed);
    }
    pub fn frame(&self) {
        self.frames
            .fetch_add(1, std::sync::atomic::Ordering::Relaxed);
    }
    pub fn snapshot(&self) -> MocapStats {
        use std::sync::atomic::Ordering::Relaxed;
        MocapStats {
            packets: self.packets.load(Relaxed),
            dropped: self.dropped.load(Relaxed),
            // Servers answer anyone who asks (that is the protocol): nothing to reject.
            rejected: 0,
            frames: self.frames.load(Relaxed),
        }
    }
}

/// Splits `scheme://[name@]host[:port][?query]` into its parts (no validation of the host).
pub(crate) struct UriParts<'a> {
    pub name: Option<&'a str>,
    pub host: &'a str,
    pub port: Option<u16>,
    pub query: Vec<(&'a str, &'a str)>,
}

pub(crate) fn split_uri<'a>(uri: &'a str, scheme: &str) -> Result<UriParts<'a>, MocapError> {
    let bad = |why: &str| MocapError::BadUri {
        uri: uri.to_string(),
        why: why.to_string(),
    };
    let rest = uri
        .strip_prefix(scheme)
        .and_then(|r| r.strip_prefix("://"))
        .ok_or_else(|| bad("wrong scheme"))?;
    let (authority, query) = match rest.split_once('?') {
        Some((a, q)) => (a, q),
        None => (rest, ""),
    };
    let authority = authority.trim_end_matches('/');
    let (name, hostport) = match authority.split_once('@') {
        Some((n, h)) => (Some(n), h),
        None => (None, authority),
    };
    let (host, port) = match hostport.rsplit_once(':') {
        Some((h, p)) => (
            h,
            Some(p.parse::<u16>().map_err(|_| bad("port is not a number"))?),
        ),
        None => (hostport, None),
    };
    if host.is_empty() {
        return Err(bad("missing host"));
    }
    if matches!(name, Some(n) if n.is_empty() || n.len() > 100) {
        return Err(bad("sender name must be 1..=100 bytes"));
    }
    let mut pairs = Vec::new();
    for kv in query.split('&').filter(|s| !s.is_empty()) {
        let (k, v) = kv
            .split_once('=')
            .ok_or_else(|| bad("query item without '='"))?;
        pairs.push((k, v));
    }
    Ok(UriParts {
        name,
        host,
        port,
        query: pairs,
    })
}

/// Resolves `host:port` to one IPv4 socket address.
pub(crate) async fn resolve(
    uri: &str,
    host: &str,
    port: u16,
) -> Result<std::net::SocketAddr, MocapError> {
    let addrs = tokio::net::lookup_host((host, port))
        .await
        .map_err(|source| MocapError::Io {
            uri: uri.to_string(),
            source,
        })?;
    let mut first = None;
    for a in addrs {
        if a.is_ipv4() {
            return Ok(a);
        }
        first.get_or_insert(a);
    }
    first.ok_or_else(|| MocapError::BadUri {
        uri: uri.to_string(),
        why: format!("host '{host}' does not resolve"),
    })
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

/// Which UDP source a client believes: the configured server's IP always, and the port
/// the server's first well-formed datagram came from. Neither VRPN (a server sends lossy
/// reports from a socket it opens per connection on an ephemeral port) nor NatNet (Motive
/// sends frames from its data socket, which the client is not told) fixes the source
/// port, so it is learnt once and kept: later datagrams from any other port are another
/// process, however well-formed, and are rejected. The lock is never moved; a server that
/// restarts on a new port is a new connection.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(crate) struct SourceLock {
    ip: std::net::IpAddr,
    port: Option<u16>,
}

impl SourceLock {
    /// Accepts datagrams from `ip`; the port is learnt by [`SourceLock::learn`].
    pub fn new(ip: std::net::IpAddr) -> SourceLock {
        SourceLock { ip, port: None }
    }
    /// Whether a datagram from `from` may be believed.
    pub fn allows(&self, from: std::net::SocketAddr) -> bool {
        same_ip(from.ip(), self.ip) && self.port.is_none_or(|p| p == from.port())
    }
    /// Fixes the port at the first well-formed datagram's (only if `from` is allowed).
    pub fn learn(&mut self, from: std::net::SocketAddr) {
        if self.port.is_none() && self.allows(from) {
            self.port = Some(from.port());
        }
    }
    /// The port learnt so far.
    pub fn port(&self) -> Option<u16> {
        self.port
    }
}

/// IP equality that treats an IPv4-mapped IPv6 address as the IPv4 one (a dual-stack
/// socket reports IPv4 senders that way).
pub(crate) fn same_ip(a: std::net::IpAddr, b: std::net::IpAddr) -> bool {
    a.to_canonical() == b.to_canonical()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn check_pose_refuses_nan_inf_huge_and_non_unit_quaternions() {
        let q = [0.0, 0.0, 0.0, 1.0];
        assert_eq!(check_pose([1.0, -2.0, 0.5], q), Ok(()));
        assert_eq!(
            check_pose([999.9, -999.9, 0.0], [0.0, 0.0, 0.70710677, 0.70710677]),
            Ok(())
        );
        for (p, o) in [
            ([f64::NAN, 0.0, 0.0], q),
            ([0.0, f64::INFINITY, 0.0], q),
            ([0.0, 0.0, f64::NEG_INFINITY], q),
            ([1000.5, 0.0, 0.0], q),
            ([0.0, -1e9, 0.0], q),
            ([0.0, 0.0, 0.0], [f64::NAN, 0.0, 0.0, 1.0]),
            ([0.0, 0.0, 0.0], [0.0, 0.0, 0.0, f64::INFINITY]),
            ([0.0, 0.0, 0.0], [0.0, 0.0, 0.0, 0.0]),
            ([0.0, 0.0, 0.0], [0.0, 0.0, 0.0, 2.0]),
            ([0.0, 0.0, 0.0], [0.5, 0.5, 0.5, 0.6]),
        ] {
            assert!(check_pose(p, o).is_err(), "{p:?} {o:?} passed");
        }
    }

    #[test]
    fn a_source_lock_learns_the_first_port_and_refuses_others() {
        let ip: std::net::IpAddr = "10.0.0.5".parse().unwrap();
        let mut l = SourceLock::new(ip);
        let other_host: std::net::SocketAddr = "10.0.0.6:4000".parse().unwrap();
        assert!(!l.allows(other_host));
        l.learn(other_host);
        assert_eq!(l.port(), None, "a stranger cannot set the port");
        let first: std::net::SocketAddr = "10.0.0.5:4000".parse().unwrap();
        assert!(l.allows(first));
        l.learn(first);
        assert!(l.allows(first));
        assert!(!l.allows("10.0.0.5:4001".parse().unwrap()));
        l.learn("10.0.0.5:4001".parse().unwrap());
        assert_eq!(l.port(), Some(4000), "the lock never moves");
        let mapped: std::net::SocketAddr = "[::ffff:10.0.0.5]:4000".parse().unwrap();
        assert!(l.allows(mapped));
    }
}
