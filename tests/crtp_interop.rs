//! The gateway's CRTP against the real peer, PyPI `cflib`: packets captured from our
//! `CrtpLink` are decoded by cflib's `CRTPPacket` and layouts and re-encoded by cflib's own
//! senders (they must be byte-identical); and cflib's own UDP driver and `Commander`
//! drive our simulated Crazyflie.
//!
//! Needs `pip install cflib`. Without it the tests print a message and pass, unless the
//! `CI` environment variable is set, where they fail.

mod common;

use common::python;

use std::net::SocketAddr;
use std::path::PathBuf;
use std::process::{Command as Proc, Stdio};
use std::time::{Duration, Instant};

use dacoop::frames::Arena3;
use dacoop::link::crtp::packet::PackedPosition;
use dacoop::link::crtp::CrtpLink;
use dacoop::link::{Command, DroneLink, LinkOptions};
use dacoop::sim::crazyflie::{SimCf, SimCfOptions};
use dacoop::sim::Registry;
use serde_json::Value;
use tokio::net::UdpSocket;

fn script() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("tests/support/crtp_cflib.py")
}

/// Whether cflib is importable; without it, skip (or fail under CI).
fn have_cflib() -> bool {
    common::require_python("cflib.crtp", "cflib")
}

fn cflib_decode(packets: &[Vec<u8>]) -> Vec<Value> {
    let hex: Vec<String> = packets
        .iter()
        .map(|p| p.iter().map(|b| format!("{b:02x}")).collect())
        .collect();
    let mut child = Proc::new(python())
        .arg(script())
        .arg("decode")
        .stdin(Stdio::piped())
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap_or_else(|e| panic!("start {}: {e}", python().display()));
    {
        use std::io::Write;
        let mut stdin = child.stdin.take().unwrap();
        stdin
            .write_all(serde_json::to_string(&hex).unwrap().as_bytes())
            .unwrap();
    }
    let out = child.wait_with_output().unwrap();
    assert!(
        out.status.success(),
        "cflib decode failed: {}",
        String::from_utf8_lossy(&out.stderr)
    );
    serde_json::from_slice(&out.stdout).expect("JSON from the script")
}

/// Receives datagrams into `log` until one satisfies `pred`.
async fn capture_until(
    sock: &UdpSocket,
    log: &mut Vec<Vec<u8>>,
    pred: impl Fn(&[u8]) -> bool,
) -> SocketAddr {
    let mut buf = [0u8; 64];
    let end = Instant::now() + Duration::from_secs(5);
    loop {
        let left = end.saturating_duration_since(Instant::now());
        let (n, from) = tokio::time::timeout(left, sock.recv_from(&mut buf))
            .await
            .expect("expected packet never came")
            .unwrap();
        log.push(buf[..n].to_vec());
        if pred(&buf[..n]) {
            return from;
        }
    }
}

fn starts(prefix: &'static [u8]) -> impl Fn(&[u8]) -> bool {
    move |b| b.starts_with(prefix)
}

fn f(v: &Value, k: &str) -> f64 {
    v[k].as_f64().unwrap_or_else(|| panic!("{k} in {v}"))
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn cflib_decodes_what_the_link_sends() {
    if !have_cflib() {
        return;
    }
    let drone = UdpSocket::bind(SocketAddr::from(([127, 0, 0, 1], 0)))
        .await
        .unwrap();
    let uri = format!("udp://{}", drone.local_addr().unwrap());
    let link = CrtpLink::connect(&uri, &LinkOptions::default())
        .await
        .unwrap()
        .with_estop_watchdog(true);
    let mut log = Vec::new();
    capture_until(&drone, &mut log, |b| b == [0xFF]).await;

    link.forward_pose(
        Arena3::new(1.0, -0.25, 0.5),
        [0.0, 0.0, 0.0, 1.0],
        Instant::now(),
    );
    capture_until(&drone, &mut log, starts(&[0x6C])).await;
    link.command(Command::Takeoff { altitude: 1.0 });
    capture_until(&drone, &mut log, starts(&[0x8C, 7])).await;
    link.command(Command::Velocity {
        velocity: Arena3::new(0.4, -0.2, 0.0),
        altitude: 1.0,
    });
    capture_until(&drone, &mut log, starts(&[0x7C, 8])).await;
    link.send_packed_positions(&[
        PackedPosition {
            id: 1,
            position: [1.0, -0.5, 0.25],
        },
        PackedPosition {
            id: 2,
            position: [2.0, 0.0, 1.5],
        },
    ]);
    capture_until(&drone, &mut log, starts(&[0x6E])).await;
    link.command(Command::Land);
    capture_until(&drone, &mut log, starts(&[0x8C, 8])).await;
    capture_until(&drone, &mut log, starts(&[0x6D, 4])).await;
    link.command(Command::EmergencyStop);
    capture_until(&drone, &mut log, starts(&[0x6D, 3])).await;
    link.close();

    let decoded = cflib_decode(&log);
    assert_eq!(decoded.len(), log.len());
    for (d, raw) in decoded.iter().zip(&log) {
        assert!(
            d["identical"].as_bool() == Some(true),
            "cflib encodes {raw:02x?} differently: {d}"
        );
        assert_eq!(
            d["header"], d["raw_header"],
            "link bits as cflib sets them: {d}"
        );
        assert!(d["size_valid"].as_bool() == Some(true), "{d}");
    }
    let first = |kind: &str| {
        decoded
            .iter()
            .find(|d| d["kind"] == kind)
            .unwrap_or_else(|| panic!("no {kind} in {decoded:?}"))
            .clone()
    };
    let p = first("extpos");
    assert_eq!(
        (p["port"].as_u64(), p["channel"].as_u64()),
        (Some(6), Some(0))
    );
    assert_eq!((f(&p, "x"), f(&p, "y"), f(&p, "z")), (1.0, -0.25, 0.5));

    let t = first("takeoff");
    assert_eq!((t["port"].as_u64(), t["type"].as_u64()), (Some(8), Some(7)));
    assert_eq!(f(&t, "height"), 1.0);
    assert_eq!(t["use_current_yaw"].as_bool(), Some(true));
    assert!((f(&t, "duration") - 0.5 / 0.3).abs() < 1e-3, "{t}");

    let v = first("velocity_world");
    assert_eq!(
        (
            v["port"].as_u64(),
            v["channel"].as_u64(),
            v["type"].as_u64()
        ),
        (Some(7), Some(0), Some(8))
    );
    assert!((f(&v, "vx") - 0.4).abs() < 1e-6 && (f(&v, "vy") + 0.2).abs() < 1e-6);
    // Altitude hold: 1.0 m wanted at 0.5 m → the clamped P-term, +0.5 m/s.
    assert!((f(&v, "vz") - 0.5).abs() < 1e-6, "{v}");
    assert_eq!(f(&v, "yaw_rate"), 0.0);

    let k = first("packed_extpos");
    assert_eq!(k["channel"].as_u64(), Some(2));
    assert_eq!(
        k["items"],
        serde_json::json!([[1, 1000, -500, 250], [2, 2000, 0, 1500]])
    );

    let n = first("notify_setpoint_stop");
    assert_eq!(
        (n["port"].as_u64(), n["channel"].as_u64()),
        (Some(7), Some(1))
    );
    let l = first("land");
    assert_eq!((l["type"].as_u64(), f(&l, "height")), (Some(8), 0.0));
    assert!(f(&l, "duration") >= 1.0);
    let wd = first("emergency_stop_watchdog");
    assert_eq!(
        (
            wd["port"].as_u64(),
            wd["channel"].as_u64(),
            wd["type"].as_u64()
        ),
        (Some(6), Some(1), Some(4))
    );
    let es = first("emergency_stop");
    assert_eq!(
        (
            es["port"].as_u64(),
            es["channel"].as_u64(),
            es["type"].as_u64()
        ),
        (Some(6), Some(1), Some(3))
    );
    let e = first("echo");
    assert_eq!(
        (e["port"].as_u64(), e["channel"].as_u64()),
        (Some(15), Some(0))
    );
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn cflibs_udp_driver_flies_the_sim() {
    if !have_cflib() {
        return;
    }
    let registry = Registry::new();
    let sim = SimCf::spawn(
        SocketAddr::from(([127, 0, 0, 1], 0)),
        SimCfOptions {
            name: "cf9".into(),
            start: Arena3::new(0.0, 0.0, 0.0),
        },
        registry.clone(),
    )
    .await
    .unwrap();
    let port = sim.addr.port();
    let out = tokio::task::spawn_blocking(move || {
        Proc::new(python())
            .arg(script())
            .args(["drive", &port.to_string(), "2.5"])
            .output()
            .unwrap_or_else(|e| panic!("start {}: {e}", python().display()))
    })
    .await
    .unwrap();
    assert!(
        out.status.success(),
        "cflib drive failed: {}",
        String::from_utf8_lossy(&out.stderr)
    );
    let r: Value = serde_json::from_slice(&out.stdout).expect("JSON");
    assert_eq!(r["echo_port"].as_u64(), Some(15), "{r}");
    assert_eq!(
        r["echo_data"],
        "dacoop"
            .bytes()
            .map(|b| format!("{b:02x}"))
            .collect::<String>()
    );
    let s = sim.status();
    assert!(s.setpoints > 20, "{s:?}");
    assert!(s.extpos_count > 20, "{s:?}");
    assert_eq!(s.packets_malformed, 0);
    let b = registry.get("cf9").unwrap();
    assert!(b.position.x > 0.3, "hover vx 0.3 m/s moved it east: {b:?}");
    assert!((b.position.z - 0.5).abs() < 0.1, "held 0.5 m: {b:?}");
    // notify-setpoint-stop handed it to the high-level commander, holding position.
    assert_eq!(s.mode, "hl-hold", "{s:?}");
}

/// cflib's full `Crazyflie` object connects to the simulated Crazyflie (protocol version,
/// memories, log and parameter TOCs, every parameter's value), reads `supervisor.info`
/// and `pm.vbat` from a log block, sees the supervisor's bits follow the simulated state
/// (on the ground, flying after a takeoff, locked after an emergency stop), and writes a
/// parameter.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn cflibs_crazyflie_object_connects_and_logs_the_supervisor_state() {
    if !have_cflib() {
        return;
    }
    let registry = Registry::new();
    let sim = SimCf::spawn(
        SocketAddr::from(([127, 0, 0, 1], 0)),
        SimCfOptions {
            name: "cf8".into(),
            start: Arena3::new(0.0, 0.0, 0.0),
        },
        registry.clone(),
    )
    .await
    .unwrap();
    let port = sim.addr.port();
    let run = tokio::task::spawn_blocking(move || {
        Proc::new(python())
            .arg(script())
            .args(["connect", &port.to_string()])
            .output()
            .unwrap_or_else(|e| panic!("start {}: {e}", python().display()))
    });
    let out = tokio::time::timeout(Duration::from_secs(60), run)
        .await
        .expect("cflib connect within 60 s")
        .unwrap();
    assert!(
        out.status.success(),
        "cflib connect failed: {}\n{}",
        String::from_utf8_lossy(&out.stderr),
        String::from_utf8_lossy(&out.stdout)
    );
    let r: Value = serde_json::from_slice(&out.stdout).expect("JSON");
    assert_eq!(r["protocol_version"].as_u64(), Some(12), "{r}");
    let names = |k: &str| -> Vec<String> {
        r[k].as_array()
            .map(|a| {
                a.iter()
                    .filter_map(|v| v.as_str().map(String::from))
                    .collect()
            })
            .unwrap_or_default()
    };
    let log = names("log_toc");
    assert!(
        log.contains(&"supervisor.info".to_string()) && log.contains(&"pm.vbat".to_string()),
        "{r}"
    );
    assert_eq!(names("param_toc").len(), 3, "{r}");
    assert_eq!(r["params"]["commander.enHighLevel"], "1", "{r}");
    let info = |k: &str| r[k]["supervisor.info"].as_u64().unwrap_or(u64::MAX);
    // On the ground: can be armed and can fly; not armed, not flying, not locked.
    assert_eq!(info("ground"), 0x09, "{r}");
    let vbat = r["ground"]["pm.vbat"].as_f64().unwrap_or(0.0);
    assert!((3.0..=4.2).contains(&vbat), "{r}");
    // After cflib's high-level takeoff: armed and flying.
    assert_eq!(info("flying") & 0x12, 0x12, "{r}");
    // After its emergency stop: locked, neither armed nor flying.
    assert_eq!(info("stopped") & 0x52, 0x40, "{r}");
    assert!(sim.status().emergency_stopped);
    assert_eq!(r["written"], "2", "{r}");
    assert_eq!(sim.status().packets_malformed, 0);
}
