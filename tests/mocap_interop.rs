//! Real third-party mocap clients read our simulated servers: PyPI `motioncapture`
//! (libmotioncapture's bindings: its `vrpn` and `optitrack` backends) and PyPI `natnet`.
//! The peer runs as `tests/support/mocap_peer.py` and prints the bodies it saw as JSON.
//!
//! How the peers connect (checked with strace): motioncapture's `vrpn` backend takes
//! `hostname = "host:port"` and makes a VRPN UDP call-back connection (UDP `"<ip> <port>\0"`
//! to the server, TCP back, then a UDP description), listing one body per described
//! sender; its `optitrack` backend takes `hostname` and `port_command`, sends connect and
//! model-definition requests from an ephemeral socket and then binds the data port the
//! server info advertises (unicast), so no fixed port is needed; PyPI `natnet` takes a
//! `command_port` and reads unicast frames on the socket that sends keep-alives.
//!
//! A missing Python package skips the test with a message, unless `CI` is set: then it
//! fails.

mod common;

use common::python;

use std::io::Read;
use std::process::{Command, Stdio};
use std::sync::Arc;
use std::time::{Duration, Instant};

use dacoop::mocap::natnet::{NatNetServer, NatNetServerOptions};
use dacoop::mocap::vrpn::VrpnServer;
use dacoop::mocap::RigidBody;
use tokio::task::JoinHandle;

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

/// Whether `module` imports; a missing one is a skip locally and a failure under CI.
fn require(module: &str) -> bool {
    common::require_python(module, module)
}

/// Runs the peer script (killed after 30 s) and parses its JSON.
fn run_peer(args: &[String]) -> serde_json::Value {
    let script = concat!(env!("CARGO_MANIFEST_DIR"), "/tests/support/mocap_peer.py");
    let mut child = Command::new(python())
        .arg(script)
        .args(args)
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap_or_else(|e| panic!("start {}: {e}", python().display()));
    let deadline = Instant::now() + Duration::from_secs(30);
    let status = loop {
        if let Some(s) = child.try_wait().expect("wait") {
            break s;
        }
        if Instant::now() > deadline {
            let _ = child.kill();
            let _ = child.wait();
            panic!("peer {args:?} did not finish");
        }
        std::thread::sleep(Duration::from_millis(50));
    };
    let mut out = String::new();
    let mut err = String::new();
    child.stdout.take().map(|mut s| s.read_to_string(&mut out));
    child.stderr.take().map(|mut s| s.read_to_string(&mut err));
    assert!(
        status.success(),
        "peer {args:?} failed: {status}\n{err}\n{out}"
    );
    let line = out
        .lines()
        .rev()
        .find(|l| l.starts_with('{'))
        .unwrap_or_else(|| {
            panic!("peer {args:?} printed no JSON\nstdout: {out}\nstderr: {err}");
        });
    serde_json::from_str(line).expect("peer JSON")
}

async fn peer(args: Vec<String>) -> serde_json::Value {
    tokio::task::spawn_blocking(move || run_peer(&args))
        .await
        .expect("peer thread")
}

fn assert_bodies(v: &serde_json::Value, tol: f64) {
    for b in bodies() {
        let got = &v["bodies"][&b.name];
        assert!(got.is_object(), "peer did not see {}: {v}", b.name);
        for i in 0..3 {
            let x = got["position"][i].as_f64().expect("number");
            assert!(
                (x - b.position[i]).abs() <= tol,
                "{}: {got} vs {b:?}",
                b.name
            );
        }
        for i in 0..4 {
            let q = got["rotation"][i].as_f64().expect("number");
            assert!(
                (q - b.orientation[i]).abs() <= tol,
                "{}: {got} vs {b:?}",
                b.name
            );
        }
    }
}

fn publish_vrpn(s: Arc<VrpnServer>) -> JoinHandle<()> {
    tokio::spawn(async move {
        let b = bodies();
        let mut tick = tokio::time::interval(Duration::from_millis(10));
        loop {
            tick.tick().await;
            s.publish(&b).await;
        }
    })
}

fn publish_natnet(s: Arc<NatNetServer>) -> JoinHandle<()> {
    tokio::spawn(async move {
        let b = bodies();
        let mut tick = tokio::time::interval(Duration::from_millis(10));
        loop {
            tick.tick().await;
            s.publish(&b).await;
        }
    })
}

fn args(mode: &str, port: u16) -> Vec<String> {
    vec![
        mode.into(),
        "127.0.0.1".into(),
        port.to_string(),
        "cf1".into(),
        "cf2".into(),
    ]
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn motioncapture_vrpn_reads_our_vrpn_server() {
    if !require("motioncapture") {
        return;
    }
    let s = Arc::new(
        VrpnServer::bind("127.0.0.1:0".parse().unwrap())
            .await
            .unwrap(),
    );
    let p = publish_vrpn(s.clone());
    let v = peer(args("motioncapture-vrpn", s.addr.port())).await;
    p.abort();
    // libmotioncapture hands positions over as f32.
    assert_bodies(&v, 1e-5);
}

async fn motioncapture_optitrack(version: (u8, u8)) {
    let s = Arc::new(
        NatNetServer::bind(
            "127.0.0.1:0".parse().unwrap(),
            NatNetServerOptions {
                version,
                multicast: None,
            },
        )
        .await
        .unwrap(),
    );
    let p = publish_natnet(s.clone());
    let v = peer(args("motioncapture-optitrack", s.addr.port())).await;
    p.abort();
    assert_bodies(&v, 1e-5);
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn motioncapture_optitrack_reads_our_natnet_server() {
    if !require("motioncapture") {
        return;
    }
    motioncapture_optitrack((3, 1)).await;
    motioncapture_optitrack((4, 1)).await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn natnet_py_reads_our_natnet_server() {
    if !require("natnet") {
        return;
    }
    for version in [(3, 1), (4, 1)] {
        let s = Arc::new(
            NatNetServer::bind(
                "127.0.0.1:0".parse().unwrap(),
                NatNetServerOptions {
                    version,
                    multicast: None,
                },
            )
            .await
            .unwrap(),
        );
        let p = publish_natnet(s.clone());
        let v = peer(args("natnet", s.addr.port())).await;
        p.abort();
        assert_bodies(&v, 1e-5);
    }
}
