//! Our mocap servers against our mocap clients over real loopback sockets: VRPN (UDP
//! call-back and TCP direct), NatNet 3.1 and 4.1 unicast and multicast, blackouts, and
//! hostile packets at every socket.

mod common;

use std::collections::HashMap;
use std::net::SocketAddr;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::time::Duration;

use dacoop::mocap::natnet::{NatNetServer, NatNetServerOptions};
use dacoop::mocap::vrpn::VrpnServer;
use dacoop::mocap::{MocapClient, MocapError, RigidBody};
use rand::{Rng, SeedableRng};
use tokio::task::JoinHandle;

const WAIT: Duration = Duration::from_secs(10);

fn bodies() -> Vec<RigidBody> {
    vec![
        RigidBody {
            name: "cf1".into(),
            position: [1.25, -0.5, 0.75],
            orientation: [0.0, 0.0, 0.0, 1.0],
        },
        RigidBody {
            name: "cf2".into(),
            position: [-2.0, 3.5, 1.0],
            orientation: [0.0, 0.0, 0.70710677, 0.70710677],
        },
    ]
}

#[derive(Clone)]
enum Server {
    Vrpn(Arc<VrpnServer>),
    NatNet(Arc<NatNetServer>),
}

impl Server {
    async fn publish(&self, b: &[RigidBody]) {
        match self {
            Server::Vrpn(s) => s.publish(b).await,
            Server::NatNet(s) => s.publish(b).await,
        }
    }
}

/// Publishes `bodies()` at 100 Hz until aborted.
fn publisher(s: Server) -> JoinHandle<()> {
    feeder(s, Arc::new(AtomicBool::new(false)))
}

/// Publishes `bodies()` at 100 Hz until aborted, nothing while `dark` is set: a mocap
/// blackout as the simulated fleet makes one (it stops feeding the server).
fn feeder(s: Server, dark: Arc<AtomicBool>) -> JoinHandle<()> {
    tokio::spawn(async move {
        let b = bodies();
        let mut tick = tokio::time::interval(Duration::from_millis(10));
        loop {
            tick.tick().await;
            if !dark.load(Ordering::Relaxed) {
                s.publish(&b).await;
            }
        }
    })
}

/// Reads frames until every name in `want` was seen; returns the last body of each.
async fn collect(c: &mut MocapClient, want: &[&str]) -> HashMap<String, RigidBody> {
    let mut seen = HashMap::new();
    tokio::time::timeout(WAIT, async {
        while !want.iter().all(|w| seen.contains_key(*w)) {
            let f = c.next_frame().await.expect("frame");
            for b in f.bodies {
                seen.insert(b.name.clone(), b);
            }
        }
    })
    .await
    .unwrap_or_else(|_| panic!("timed out; saw {:?}", seen.keys().collect::<Vec<_>>()));
    seen
}

fn assert_matches(seen: &HashMap<String, RigidBody>, tol: f64) {
    for b in bodies() {
        let got = &seen[&b.name];
        for i in 0..3 {
            assert!(
                (got.position[i] - b.position[i]).abs() <= tol,
                "{got:?} vs {b:?}"
            );
        }
        for i in 0..4 {
            assert!(
                (got.orientation[i] - b.orientation[i]).abs() <= tol,
                "{got:?} vs {b:?}"
            );
        }
    }
}

async fn vrpn_server() -> Arc<VrpnServer> {
    Arc::new(
        VrpnServer::bind("127.0.0.1:0".parse().unwrap())
            .await
            .unwrap(),
    )
}

async fn natnet_server(version: (u8, u8), multicast: Option<SocketAddr>) -> Arc<NatNetServer> {
    Arc::new(
        NatNetServer::bind(
            "127.0.0.1:0".parse().unwrap(),
            NatNetServerOptions { version, multicast },
        )
        .await
        .unwrap(),
    )
}

#[tokio::test]
async fn vrpn_udp_callback_two_bodies() {
    let s = vrpn_server().await;
    let p = publisher(Server::Vrpn(s.clone()));
    let mut c = MocapClient::connect(&format!("vrpn://127.0.0.1:{}", s.addr.port()))
        .await
        .unwrap();
    let seen = collect(&mut c, &["cf1", "cf2"]).await;
    assert_matches(&seen, 0.0);
    let MocapClient::Vrpn(v) = &mut c else {
        unreachable!()
    };
    assert!(
        v.udp_addr().is_some(),
        "call-back mode streams reports by UDP"
    );
    // The server answers our ping.
    tokio::time::timeout(WAIT, async {
        while !v.ponged() {
            v.next_frame().await.unwrap();
        }
    })
    .await
    .expect("pong");
    assert_eq!(s.clients(), 1);
    assert!(c.stats().frames >= 1);
    assert_eq!(c.stats().dropped, 0);
    p.abort();
}

#[tokio::test]
async fn vrpn_tcp_direct_two_bodies_and_sender_filter() {
    let s = vrpn_server().await;
    let p = publisher(Server::Vrpn(s.clone()));
    let mut c = MocapClient::connect(&format!("vrpn+tcp://127.0.0.1:{}", s.addr.port()))
        .await
        .unwrap();
    let seen = collect(&mut c, &["cf1", "cf2"]).await;
    assert_matches(&seen, 0.0);

    let mut one = MocapClient::connect(&format!("vrpn+tcp://cf2@127.0.0.1:{}", s.addr.port()))
        .await
        .unwrap();
    for _ in 0..20 {
        let f = tokio::time::timeout(WAIT, one.next_frame())
            .await
            .unwrap()
            .unwrap();
        assert!(f.bodies.iter().all(|b| b.name == "cf2"), "{:?}", f.bodies);
        assert!(!f.bodies.is_empty());
    }
    p.abort();
}

#[tokio::test]
async fn natnet_unicast_3_1_and_4_1() {
    for version in [(3, 1), (4, 1)] {
        let s = natnet_server(version, None).await;
        let p = publisher(Server::NatNet(s.clone()));
        let mut c = MocapClient::connect(&format!("natnet://127.0.0.1:{}", s.addr.port()))
            .await
            .unwrap();
        let MocapClient::NatNet(n) = &c else {
            unreachable!()
        };
        assert_eq!((n.version().major, n.version().minor), version);
        let seen = collect(&mut c, &["cf1", "cf2"]).await;
        // NatNet carries f32.
        assert_matches(&seen, 1e-6);
        assert_eq!(c.stats().dropped, 0);
        p.abort();
    }
}

fn free_udp_port() -> u16 {
    std::net::UdpSocket::bind("0.0.0.0:0")
        .unwrap()
        .local_addr()
        .unwrap()
        .port()
}

#[tokio::test]
async fn natnet_multicast() {
    let port = free_udp_port();
    let group: SocketAddr = format!("239.255.42.99:{port}").parse().unwrap();
    let s = natnet_server((4, 1), Some(group)).await;
    let p = publisher(Server::NatNet(s.clone()));
    let uri = format!(
        "natnet://127.0.0.1:{}?multicast=239.255.42.99&data_port={port}",
        s.addr.port()
    );
    let mut c = match MocapClient::connect(&uri).await {
        Ok(c) => c,
        Err(MocapError::Io { source, .. })
            if matches!(
                source.kind(),
                std::io::ErrorKind::AddrNotAvailable
                    | std::io::ErrorKind::PermissionDenied
                    | std::io::ErrorKind::Unsupported
                    | std::io::ErrorKind::NotFound
            ) || source.raw_os_error() == Some(19) =>
        {
            common::skipped(
                &common::test_name(),
                &format!("this machine refuses multicast: {source}"),
            );
            p.abort();
            return;
        }
        Err(e) => panic!("{e}"),
    };
    let MocapClient::NatNet(n) = &c else {
        unreachable!()
    };
    assert!(n.data_addr().is_some());
    let seen = collect(&mut c, &["cf1", "cf2"]).await;
    assert_matches(&seen, 1e-6);
    p.abort();
}

/// Frames flow, stop while the server is dead, and resume.
async fn blackout(s: Server, mut c: MocapClient) {
    let dark = Arc::new(AtomicBool::new(false));
    let p = feeder(s.clone(), dark.clone());
    collect(&mut c, &["cf1", "cf2"]).await;
    dark.store(true, Ordering::Relaxed);
    // Drain what was in flight, then require silence for half a second.
    tokio::time::timeout(WAIT, async {
        while tokio::time::timeout(Duration::from_millis(500), c.next_frame())
            .await
            .is_ok()
        {}
    })
    .await
    .expect("frames stop during a blackout");
    let before = c.stats().frames;
    dark.store(false, Ordering::Relaxed);
    collect(&mut c, &["cf1", "cf2"]).await;
    assert!(c.stats().frames > before);
    p.abort();
}

#[tokio::test]
async fn blackout_stops_and_resumes_frames() {
    let v = vrpn_server().await;
    let c = MocapClient::connect(&format!("vrpn://127.0.0.1:{}", v.addr.port()))
        .await
        .unwrap();
    blackout(Server::Vrpn(v), c).await;
    let n = natnet_server((3, 1), None).await;
    let c = MocapClient::connect(&format!("natnet://127.0.0.1:{}", n.addr.port()))
        .await
        .unwrap();
    blackout(Server::NatNet(n), c).await;
}

/// Random, truncated and oversized datagrams built from a valid one.
fn hostile_datagrams(valid: &[u8], seed: u64) -> Vec<Vec<u8>> {
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
    let mut v = Vec::new();
    for _ in 0..20 {
        let n = rng.random_range(1..300);
        v.push((0..n).map(|_| rng.random::<u8>()).collect());
    }
    for cut in [1, 3, valid.len() / 2, valid.len().saturating_sub(1)] {
        if cut > 0 && cut < valid.len() {
            v.push(valid[..cut].to_vec());
        }
    }
    let mut big = valid.to_vec();
    big.resize(65_000, 0xAB);
    v.push(big);
    v
}

async fn wait_until(what: &str, mut f: impl FnMut() -> bool) {
    let deadline = tokio::time::Instant::now() + WAIT;
    while !f() {
        assert!(
            tokio::time::Instant::now() < deadline,
            "timed out waiting for {what}"
        );
        tokio::time::sleep(Duration::from_millis(5)).await;
    }
}

#[tokio::test]
async fn vrpn_hostile_packets_are_counted_and_frames_flow() {
    let s = vrpn_server().await;
    let p = publisher(Server::Vrpn(s.clone()));
    let mut c = MocapClient::connect(&format!("vrpn://127.0.0.1:{}", s.addr.port()))
        .await
        .unwrap();
    collect(&mut c, &["cf1", "cf2"]).await;
    let junk = std::net::UdpSocket::bind("127.0.0.1:0").unwrap();
    // At the server's UDP port: nothing here is a call-back request.
    let mut valid_report = Vec::new();
    dacoop::mocap::vrpn::codec::encode_message(&mut valid_report, 0, 0, 0, 0, &[0u8; 64]);
    let mut oversized = valid_report.clone();
    oversized[..4].copy_from_slice(&70_000u32.to_be_bytes());
    let mut to_server = hostile_datagrams(b"127.0.0.1 1\0", 1);
    to_server.retain(|d| dacoop::mocap::vrpn::codec::decode_callback(d).is_err());
    for d in &to_server {
        junk.send_to(d, s.addr).unwrap();
    }
    wait_until("server drops", || {
        s.stats().dropped >= to_server.len() as u64
    })
    .await;
    // A TCP peer that sends garbage instead of a cookie.
    {
        use tokio::io::AsyncWriteExt;
        let mut t = tokio::net::TcpStream::connect(s.addr).await.unwrap();
        t.write_all(&[0x55; 64]).await.unwrap();
        let d0 = to_server.len() as u64;
        wait_until("cookie drop", || s.stats().dropped > d0).await;
    }
    // At the client's UDP socket.
    let MocapClient::Vrpn(v) = &mut c else {
        unreachable!()
    };
    let udp = v.udp_addr().unwrap();
    let to_client: Vec<Vec<u8>> = hostile_datagrams(&valid_report, 2)
        .into_iter()
        .chain([oversized])
        .filter(|d| dacoop::mocap::vrpn::codec::decode_message(d).is_err())
        .collect();
    let before = c.stats().dropped;
    for d in &to_client {
        junk.send_to(d, ("127.0.0.1", udp.port())).unwrap();
    }
    tokio::time::timeout(WAIT, async {
        while c.stats().dropped < before + to_client.len() as u64 {
            c.next_frame().await.unwrap();
        }
    })
    .await
    .expect("client counts every hostile datagram");
    let seen = collect(&mut c, &["cf1", "cf2"]).await;
    assert_matches(&seen, 0.0);
    assert_eq!(
        s.clients(),
        1,
        "the hostile TCP peer was closed, the client kept"
    );
    p.abort();
}

#[tokio::test]
async fn natnet_hostile_packets_are_counted_and_frames_flow() {
    let s = natnet_server((4, 1), None).await;
    let p = publisher(Server::NatNet(s.clone()));
    let mut c = MocapClient::connect(&format!("natnet://127.0.0.1:{}", s.addr.port()))
        .await
        .unwrap();
    collect(&mut c, &["cf1", "cf2"]).await;
    let mut valid = Vec::new();
    let info = dacoop::mocap::natnet::codec::FrameInfo {
        frame_number: 1,
        timestamp: 0.0,
        params: 0,
    };
    dacoop::mocap::natnet::codec::encode_frame(
        dacoop::mocap::natnet::codec::Version::V4_1,
        &info,
        &[],
        0,
        &mut valid,
    );
    let hostile: Vec<Vec<u8>> = hostile_datagrams(&valid, 3)
        .into_iter()
        .filter(|d| dacoop::mocap::natnet::codec::split_packet(d).is_err())
        .collect();
    assert!(hostile.len() > 20);
    let junk = std::net::UdpSocket::bind("127.0.0.1:0").unwrap();
    for d in &hostile {
        junk.send_to(d, s.addr).unwrap();
    }
    wait_until("server drops", || s.stats().dropped >= hostile.len() as u64).await;
    let MocapClient::NatNet(n) = &c else {
        unreachable!()
    };
    let port = n.local_addr().unwrap().port();
    // A well-formed but spoofed server info announcing another version must not switch
    // the client's parser.
    let mut spoof = Vec::new();
    dacoop::mocap::natnet::codec::ServerInfo {
        app_name: "Evil".into(),
        app_version: [1, 0, 0, 0],
        natnet_version: [3, 1, 0, 0],
        clock_frequency: 0,
        data_port: 0,
        multicast: false,
        group: [0; 4],
    }
    .encode(&mut spoof);
    let before = c.stats();
    for d in hostile.iter().chain([&spoof]) {
        junk.send_to(d, ("127.0.0.1", port)).unwrap();
    }
    // Malformed datagrams are dropped; the well-formed spoof is rejected (a stranger's).
    tokio::time::timeout(WAIT, async {
        while c.stats().dropped < before.dropped + hostile.len() as u64
            || c.stats().rejected < before.rejected + 1
        {
            c.next_frame().await.unwrap();
        }
    })
    .await
    .expect("client counts every hostile datagram");
    let seen = collect(&mut c, &["cf1", "cf2"]).await;
    assert_matches(&seen, 1e-6);
    p.abort();
}

/// Reads frames until `done` holds, asserting on the way that every body seen is one of
/// `bodies()` at exactly its published pose (within `tol`): nothing forged gets through.
async fn only_real_poses_until(
    c: &mut MocapClient,
    tol: f64,
    mut done: impl FnMut(&MocapClient) -> bool,
) {
    let real: HashMap<String, RigidBody> =
        bodies().into_iter().map(|b| (b.name.clone(), b)).collect();
    tokio::time::timeout(WAIT, async {
        while !done(c) {
            let f = c.next_frame().await.expect("frame");
            for b in &f.bodies {
                let want = real
                    .get(&b.name)
                    .unwrap_or_else(|| panic!("a body the server never sent: {b:?}"));
                for i in 0..3 {
                    assert!(
                        (b.position[i] - want.position[i]).abs() <= tol,
                        "forged pose {b:?}"
                    );
                }
                for i in 0..4 {
                    assert!(
                        (b.orientation[i] - want.orientation[i]).abs() <= tol,
                        "forged pose {b:?}"
                    );
                }
            }
        }
    })
    .await
    .unwrap_or_else(|_| panic!("timed out; stats {:?}", c.stats()));
}

/// Regression (issue 11.5): a datagram from another local port describing sender 0 as
/// another body and reporting it at a forged position used to re-map every body.
#[tokio::test]
async fn vrpn_spoofed_descriptions_and_reports_from_another_port_are_rejected() {
    use dacoop::mocap::vrpn::codec;
    let s = vrpn_server().await;
    let p = publisher(Server::Vrpn(s.clone()));
    let mut c = MocapClient::connect(&format!("vrpn://127.0.0.1:{}", s.addr.port()))
        .await
        .unwrap();
    collect(&mut c, &["cf1", "cf2"]).await;
    let MocapClient::Vrpn(v) = &c else {
        unreachable!()
    };
    let udp = v.udp_addr().unwrap();
    assert_eq!(
        v.server_udp_port(),
        Some(s.addr.port()),
        "the client learnt the port the emulator sends from"
    );
    // The spoofer describes its own type 0 as Pos_Quat and sender 0 as "cf2" (the server
    // numbers cf1 first), then reports sender 0 at a forged position.
    let mut forged = Vec::new();
    codec::encode_description(
        &mut forged,
        0,
        0,
        codec::TYPE_TYPE_DESCRIPTION,
        0,
        codec::POS_QUAT,
    )
    .unwrap();
    codec::encode_description(&mut forged, 0, 0, codec::TYPE_SENDER_DESCRIPTION, 0, "cf2").unwrap();
    codec::encode_description(
        &mut forged,
        0,
        0,
        codec::TYPE_SENDER_DESCRIPTION,
        1,
        "ghost",
    )
    .unwrap();
    let pq = codec::PosQuat {
        sensor: 0,
        pos: [9.0, 9.0, 9.0],
        quat: [0.0, 0.0, 0.0, 1.0],
    };
    let mut report = Vec::new();
    codec::encode_message(&mut report, 0, 0, 0, 0, &pq.encode());
    codec::encode_message(&mut report, 0, 0, 1, 0, &pq.encode());
    let spoofer = std::net::UdpSocket::bind("127.0.0.1:0").unwrap();
    let before = c.stats();
    const ROUNDS: u64 = 20;
    for _ in 0..ROUNDS {
        spoofer.send_to(&forged, udp).unwrap();
        spoofer.send_to(&report, udp).unwrap();
        let mut both = forged.clone();
        both.extend_from_slice(&report);
        spoofer.send_to(&both, udp).unwrap();
    }
    // Each round: 3 descriptions, 2 reports, and both again in one datagram.
    let want = before.rejected + ROUNDS * 10;
    only_real_poses_until(&mut c, 0.0, |c| c.stats().rejected >= want).await;
    // And the real bodies still arrive, under their own names.
    let seen = collect(&mut c, &["cf1", "cf2"]).await;
    assert_matches(&seen, 0.0);
    assert!(!seen.contains_key("ghost"));
    assert_eq!(
        c.stats().dropped,
        before.dropped,
        "forgeries are rejected, not malformed"
    );
    p.abort();
}

/// Regression (issue 11.5): frames of data from another local port (a body at a wrong
/// position, one at NaN) and forged model definitions are rejected, unicast.
#[tokio::test]
async fn natnet_spoofed_frames_and_model_definitions_are_rejected() {
    use dacoop::mocap::natnet::codec;
    let s = natnet_server((4, 1), None).await;
    let p = publisher(Server::NatNet(s.clone()));
    let mut c = MocapClient::connect(&format!("natnet://127.0.0.1:{}", s.addr.port()))
        .await
        .unwrap();
    collect(&mut c, &["cf1", "cf2"]).await;
    let MocapClient::NatNet(n) = &c else {
        unreachable!()
    };
    let port = n.local_addr().unwrap().port();
    // Ids 1 and 2 cover whatever ids the server gave cf1 and cf2 (it numbers from 1).
    let fake = |id, pos| codec::FrameBody {
        id,
        pos,
        rot: [0.0, 0.0, 0.0, 1.0],
        mean_error: 0.0,
        params: 1,
    };
    let info = codec::FrameInfo {
        frame_number: 1_000_000,
        timestamp: 0.0,
        params: 0,
    };
    let mut frame = Vec::new();
    assert!(codec::encode_frame(
        codec::Version::V4_1,
        &info,
        &[fake(1, [9.0, 9.0, 9.0]), fake(2, [f32::NAN, 0.0, 0.0])],
        0,
        &mut frame,
    ));
    let mut defs = Vec::new();
    assert!(codec::encode_model_defs(
        codec::Version::V4_1,
        &[codec::RigidBodyDesc {
            name: "ghost".into(),
            id: 1,
            parent: -1,
            offset: [0.0; 3],
        }],
        &mut defs,
    ));
    let spoofer = std::net::UdpSocket::bind("127.0.0.1:0").unwrap();
    let before = c.stats();
    const ROUNDS: u64 = 20;
    for _ in 0..ROUNDS {
        spoofer.send_to(&defs, ("127.0.0.1", port)).unwrap();
        spoofer.send_to(&frame, ("127.0.0.1", port)).unwrap();
    }
    only_real_poses_until(&mut c, 1e-6, |c| {
        c.stats().rejected >= before.rejected + 2 * ROUNDS
    })
    .await;
    let seen = collect(&mut c, &["cf1", "cf2"]).await;
    assert_matches(&seen, 1e-6);
    assert_eq!(
        c.stats().dropped,
        before.dropped,
        "forgeries are rejected, not malformed"
    );
    p.abort();
}

/// Bodies no client may pass on, whatever the server says: NaN, infinite, a kilometre
/// away, and a zero quaternion. Published next to the real ones.
fn insane_bodies() -> Vec<RigidBody> {
    let q = [0.0, 0.0, 0.0, 1.0];
    let body = |name: &str, position, orientation| RigidBody {
        name: name.into(),
        position,
        orientation,
    };
    vec![
        body("nan", [f64::NAN, 0.0, 0.5], q),
        body("inf", [0.0, f64::INFINITY, 0.5], q),
        body("far", [0.0, 0.0, 5000.0], q),
        body("zeroq", [0.0, 0.0, 0.5], [0.0; 4]),
        body("nanq", [0.0, 0.0, 0.5], [0.0, f64::NAN, 0.0, 1.0]),
    ]
}

async fn insane_poses_never_reach_a_frame(s: Server, mut c: MocapClient, tol: f64) {
    let p = tokio::spawn(async move {
        let mut b = bodies();
        b.extend(insane_bodies());
        let mut tick = tokio::time::interval(Duration::from_millis(10));
        loop {
            tick.tick().await;
            s.publish(&b).await;
        }
    });
    let n = insane_bodies().len() as u64;
    // Enough frames that each refused body was sent (and refused) many times over.
    let d0 = c.stats().dropped;
    only_real_poses_until(&mut c, tol, |c| c.stats().dropped >= d0 + 20 * n).await;
    let seen = collect(&mut c, &["cf1", "cf2"]).await;
    assert_matches(&seen, tol);
    assert_eq!(
        c.stats().rejected,
        0,
        "the server's own packets are not rejected"
    );
    p.abort();
}

#[tokio::test]
async fn vrpn_nan_inf_huge_and_non_unit_poses_never_reach_a_frame() {
    for uri in ["vrpn", "vrpn+tcp"] {
        let s = vrpn_server().await;
        let c = MocapClient::connect(&format!("{uri}://127.0.0.1:{}", s.addr.port()))
            .await
            .unwrap();
        insane_poses_never_reach_a_frame(Server::Vrpn(s), c, 0.0).await;
    }
}

#[tokio::test]
async fn natnet_nan_inf_huge_and_non_unit_poses_never_reach_a_frame() {
    let s = natnet_server((3, 1), None).await;
    let c = MocapClient::connect(&format!("natnet://127.0.0.1:{}", s.addr.port()))
        .await
        .unwrap();
    insane_poses_never_reach_a_frame(Server::NatNet(s), c, 1e-6).await;
}
