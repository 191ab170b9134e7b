//! The serial transport against a pymavlink vehicle on a pseudo-terminal (no hardware):
//! heartbeats both ways, line noise counted and dropped, a command delivered. Skipped with a
//! message when pymavlink is missing, unless `CI` is set.

mod common;

use std::time::Duration;

use common::{require_python, wait_until, PythonPeer};
use dacoop::link::mavlink::MavlinkLink;
use dacoop::link::{Command, DroneLink, LinkOptions};

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn serial_link_over_a_pty_hears_heartbeats_drops_noise_and_sends_commands() {
    if !require_python("pymavlink", "pymavlink") {
        return;
    }
    let vehicle = PythonPeer::spawn("mavlink_pty_vehicle.py", &["30"]);
    let snapshot = || vehicle.lines();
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
