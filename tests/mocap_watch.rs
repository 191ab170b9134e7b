//! `mocap watch` against our own VRPN and NatNet servers: the report names every body with
//! a plausible rate.

use std::sync::Arc;
use std::time::Duration;

use dacoop::mocap::natnet::{NatNetServer, NatNetServerOptions};
use dacoop::mocap::vrpn::VrpnServer;
use dacoop::mocap::RigidBody;

fn bodies() -> Vec<RigidBody> {
    ["cf1", "cf2"]
        .iter()
        .enumerate()
        .map(|(i, n)| RigidBody {
            name: n.to_string(),
            position: [i as f64, 0.5, 1.0],
            orientation: [0.0, 0.0, 0.0, 1.0],
        })
        .collect()
}

/// Rates by body name from the report lines.
fn rates(out: &str) -> Vec<(String, f64)> {
    out.lines()
        .filter_map(|l| {
            let mut it = l.split_whitespace();
            let name = it.next()?.to_string();
            let rate = it.next()?.parse().ok()?;
            (it.next()? == "Hz").then_some((name, rate))
        })
        .collect()
}

fn check(out: &str) {
    let r = rates(out);
    for name in ["cf1", "cf2"] {
        let (_, hz) = r
            .iter()
            .find(|(n, _)| n == name)
            .unwrap_or_else(|| panic!("no line for {name} in:\n{out}"));
        // Published at 100 Hz; the first window includes the connection set-up.
        assert!((40.0..=130.0).contains(hz), "{name} at {hz} Hz in:\n{out}");
    }
    assert!(out.contains("pos ["), "{out}");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn watch_vrpn_reports_bodies_and_rates() {
    let s = Arc::new(
        VrpnServer::bind("127.0.0.1:0".parse().unwrap())
            .await
            .unwrap(),
    );
    let s2 = s.clone();
    let p = tokio::spawn(async move {
        let b = bodies();
        let mut tick = tokio::time::interval(Duration::from_millis(10));
        loop {
            tick.tick().await;
            s2.publish(&b).await;
        }
    });
    let mut out = Vec::new();
    let uri = format!("vrpn+tcp://127.0.0.1:{}", s.addr.port());
    dacoop::mocap::watch::watch(&uri, Some(1.5), &mut out)
        .await
        .unwrap();
    p.abort();
    check(&String::from_utf8(out).unwrap());
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn watch_natnet_reports_bodies_and_rates() {
    let s = Arc::new(
        NatNetServer::bind(
            "127.0.0.1:0".parse().unwrap(),
            NatNetServerOptions {
                version: (4, 1),
                multicast: None,
            },
        )
        .await
        .unwrap(),
    );
    let s2 = s.clone();
    let p = tokio::spawn(async move {
        let b = bodies();
        let mut tick = tokio::time::interval(Duration::from_millis(10));
        loop {
            tick.tick().await;
            s2.publish(&b).await;
        }
    });
    let mut out = Vec::new();
    let uri = format!("natnet://127.0.0.1:{}", s.addr.port());
    dacoop::mocap::watch::watch(&uri, Some(1.5), &mut out)
        .await
        .unwrap();
    p.abort();
    check(&String::from_utf8(out).unwrap());
}
