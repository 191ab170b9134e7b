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
