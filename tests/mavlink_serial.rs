//! The serial transport against a pymavlink vehicle on a pseudo-terminal (no hardware):
//! heartbeats both ways, line noise counted and dropped, a command delivered. Skipped with a
//! message when pymavlink is missing, unless `CI` is set.

use std::io::{BufRead, BufReader};
use std::process::{Child, Command as Process, Stdio};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use dacoop::link::mavlink::MavlinkLink;
use dacoop::link::{Command, DroneLink, LinkOptions};
use serde_json::Value;

struct Vehicle(Child);
impl Drop for Vehicle {
    fn drop(&mut self) {
        let _ = self.0.kill();
        let _ = self.0.wait();
    }
}

async fn wait_until(timeout: Duration, mut cond: impl FnMut() -> bool) -> bool {
    let end = Instant::now() + timeout;
    loop {
        if cond() {
            return true;
        }
        if Instant::now() > end {
            return false;
        }
        tokio::time::sleep(Duration::from_millis(10)).await;
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn serial_link_over_a_pty_hears_heartbeats_drops_noise_and_sends_commands() {
    let ok = Process::new("python3")
        .args(["-c", "import pymavlink"])
        .stdout(Stdio::null())
        .stderr(Stdio::null())
        .status()
        .is_ok_and(|s| s.success());
    if !ok {
        if std::env::var_os("CI").is_some() {
            panic!("pymavlink is required in CI: pip install pymavlink");
        }
        eprintln!("SKIPPED mavlink_serial: pymavlink not installed (pip install pymavlink)");
        return;
    }
    let script = concat!(
        env!("CARGO_MANIFEST_DIR"),
        "/tests/support/mavlink_pty_vehicle.py"
    );
    let mut child = Process::new("python3")
        .args([script, "30"])
        .stdout(Stdio::piped())
        .stderr(Stdio::inherit())
        .spawn()
        .expect("start python3");
    let stdout = child.stdout.take().expect("stdout");
    let _vehicle = Vehicle(child);
    let events: Arc<Mutex<Vec<Value>>> = Arc::default();
    let sink = events.clone();
    std::thread::spawn(move || {
        for line in BufReader::new(stdout).lines().map_while(Result::ok) {
            if let Ok(v) = serde_json::from_str::<Value>(&line) {
                sink.lock().unwrap_or_else(|p| p.into_inner()).push(v);
            }
        }
    });
    let snapshot = || events.lock().unwrap_or_else(|p| p.into_inner()).clone();
    assert!(
        wait_until(Duration::from_secs(20), || !snapshot().is_empty()).await,
        "pty vehicle did not start"
    );
    let path = snapshot()[0]["path"]
        .as_str()
        .expect("pty path")
        .to_string();
    let link = MavlinkLink::connect(&format!("serial:{path}:57600"), &LinkOptions::default())
        .await
        .expect("open the pty");
    assert!(
        wait_until(Duration::from_secs(5), || {
            let t = link.telemetry();
            t.connected && t.packets_dropped > 0 && t.packets_in >= 3
        })
        .await,
        "{:?}",
        link.telemetry()
    );
    assert_eq!(link.telemetry().mode, "POSCTL");
    link.command(Command::EmergencyStop);
    let saw = |kind: &str| {
        snapshot()
            .iter()
            .any(|e| e["type"] == kind && (kind != "COMMAND_LONG" || e["command"] == 400))
    };
    assert!(
        wait_until(Duration::from_secs(5), || saw("HEARTBEAT")
            && saw("COMMAND_LONG"))
        .await,
        "the vehicle did not hear our heartbeat and kill command"
    );
    let kill = snapshot()
        .into_iter()
        .find(|e| e["command"] == 400)
        .expect("kill");
    assert_eq!(kill["params"], serde_json::json!([0.0, 21196.0]));
    link.close();
}
