//! Interop with a real MAVLink peer: a minimal vehicle written with pymavlink
//! (`tests/support/mavlink_vehicle.py`) taken through arm, OFFBOARD, setpoints and land by
//! our MavlinkLink. Skipped with a message when pymavlink is missing, unless `CI` is set.

mod common;

use std::time::Duration;

use common::{require_python, wait_until, PythonPeer};
use dacoop::frames::Arena3;
use dacoop::link::mavlink::MavlinkLink;
use dacoop::link::{Command, DroneLink, LinkOptions};
use serde_json::Value;

fn ev<'a>(events: &'a [Value], name: &str) -> impl Iterator<Item = &'a Value> + 'a {
    let name = name.to_string();
    events.iter().filter(move |e| e["event"] == name.as_str())
}

fn f(v: &Value, k: &str) -> f64 {
    v[k].as_f64().unwrap_or(f64::NAN)
}

/// Starts the pymavlink vehicle (`tests/support/mavlink_vehicle.py` with `args`) and
/// connects a link to the port it says it listens on.
async fn vehicle_and_link(args: &[&str]) -> (PythonPeer, MavlinkLink) {
    let vehicle = PythonPeer::spawn("mavlink_vehicle.py", args);
    assert!(
        wait_until(Duration::from_secs(20), || ev(
            &vehicle.lines(),
            "listening"
        )
        .next()
        .is_some())
        .await,
        "the Python vehicle did not start"
    );
    let port = ev(&vehicle.lines(), "listening")
        .next()
        .and_then(|e| e["port"].as_u64())
        .expect("port");
    let link = MavlinkLink::connect(&format!("udpout:127.0.0.1:{port}"), &LinkOptions::default())
        .await
        .expect("link");
    (vehicle, link)
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn pymavlink_vehicle_is_armed_flown_offboard_and_landed() {
    if !require_python("pymavlink.mavutil", "pymavlink") {
        return;
    }
    let (vehicle, link) = vehicle_and_link(&["60"]).await;
    let snapshot = || vehicle.lines();
    let has = |name: &str| ev(&snapshot(), name).next().is_some();
    assert!(
        wait_until(Duration::from_secs(5), || link.telemetry().connected).await,
        "never heard the pymavlink vehicle"
    );
    assert_eq!(link.telemetry().mode, "AUTO.LOITER");

    link.command(Command::Takeoff { altitude: 1.0 });
    assert!(
        wait_until(Duration::from_secs(15), || {
            let t = link.telemetry();
            t.armed && t.mode == "OFFBOARD" && t.airborne
        })
        .await,
        "not armed, OFFBOARD and airborne: {:?}",
        link.telemetry()
    );
    assert_eq!(link.telemetry().battery_v, Some(15.8));

    // Arena: 0.3 m/s east, 0.2 m/s south → NED vx (north) −0.2, vy (east) +0.3.
    link.command(Command::Velocity {
        velocity: Arena3::new(0.3, -0.2, 0.0),
        altitude: 1.0,
    });
    let moving = |e: &Value| (f(e, "vx") + 0.2).abs() < 1e-6 && (f(e, "vy") - 0.3).abs() < 1e-6;
    assert!(
        wait_until(Duration::from_secs(5), || ev(&snapshot(), "setpoint")
            .any(moving))
        .await,
        "no NED velocity setpoint for the arena command"
    );
    link.command(Command::Land);
    assert!(
        wait_until(Duration::from_secs(20), || has("done")).await,
        "the vehicle did not land"
    );
    assert!(
        wait_until(Duration::from_secs(3), || !link.telemetry().armed).await,
        "still armed after landing"
    );
    link.close();

    let events = snapshot();
    assert!(has("gcs_heartbeat"), "no GCS heartbeat seen");
    let setpoints: Vec<&Value> = ev(&events, "setpoint").collect();
    assert!(setpoints.len() > 20, "only {} setpoints", setpoints.len());
    for s in &setpoints {
        assert_eq!(s["type_mask"].as_u64(), Some(0x09C7), "{s}");
        assert_eq!(s["frame"].as_u64(), Some(1), "not MAV_FRAME_LOCAL_NED: {s}");
        assert!(f(s, "vz").abs() <= 0.5 + 1e-6, "vz not clamped: {s}");
        assert_eq!(s["target"], serde_json::json!([1, 1]));
    }
    let commands: Vec<&Value> = ev(&events, "command").collect();
    let first = |id: u64| {
        commands
            .iter()
            .find(|c| c["command"].as_u64() == Some(id))
            .copied()
            .unwrap_or_else(|| panic!("command {id} never sent: {commands:?}"))
    };
    let set_mode = first(176);
    let arm = first(400);
    let land = first(21);
    assert_eq!(set_mode["params"][0].as_f64(), Some(1.0));
    assert_eq!(set_mode["params"][1].as_f64(), Some(6.0));
    assert_eq!(arm["params"][0].as_f64(), Some(1.0));
    let t = |e: &Value| f(e, "t");
    assert!(
        t(set_mode) - t(setpoints[0]) >= 0.9,
        "OFFBOARD requested {:.2} s after the first setpoint",
        t(set_mode) - t(setpoints[0])
    );
    assert!(t(arm) >= t(set_mode));
    let flying = setpoints
        .iter()
        .find(|e| moving(e))
        .expect("velocity setpoint");
    assert!(
        t(land) > t(flying),
        "landed before flying the velocity command"
    );
    // No setpoint before OFFBOARD was accepted was ever anything but a zero-velocity hold.
    let offboard = ev(&events, "offboard").next().expect("offboard accepted");
    for s in setpoints.iter().filter(|s| t(s) < t(offboard)) {
        assert_eq!((f(s, "vx"), f(s, "vy")), (0.0, 0.0), "{s}");
    }
    assert!(
        ev(&events, "bad_data").next().is_none(),
        "pymavlink saw bad data"
    );
}

/// A PX4 whose safety pilot switches it to POSCTL in flight (pymavlink plays it): from the
/// heartbeat that says so, the link sends it nothing (no setpoint, no mode change, no
/// arm, not even the Land the gateway is then told to send) within two control periods,
/// and names the takeover; only an explicit takeoff would give it back.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_pymavlink_vehicle_taken_by_its_pilot_gets_nothing_more() {
    if !require_python("pymavlink.mavutil", "pymavlink") {
        return;
    }
    let (vehicle, link) = vehicle_and_link(&["60", "2.0"]).await;
    let snapshot = || vehicle.lines();
    let has = |name: &str| ev(&snapshot(), name).next().is_some();
    link.command(Command::Takeoff { altitude: 1.0 });
    assert!(
        wait_until(Duration::from_secs(15), || {
            let t = link.telemetry();
            t.armed && t.mode == "OFFBOARD" && t.airborne
        })
        .await,
        "not armed, OFFBOARD and airborne: {:?}",
        link.telemetry()
    );
    // The gateway keeps commanding it, as a mission would until it hears otherwise.
    let commanding = async {
        loop {
            link.command(Command::Velocity {
                velocity: Arena3::new(0.2, 0.0, 0.0),
                altitude: 1.0,
            });
            if link.telemetry().takeover.is_some() {
                return;
            }
            tokio::time::sleep(Duration::from_millis(100)).await;
        }
    };
    assert!(
        tokio::time::timeout(Duration::from_secs(10), commanding)
            .await
            .is_ok(),
        "the takeover was never noticed: {:?}; the vehicle: {:?}",
        link.telemetry(),
        snapshot()
            .iter()
            .filter(|e| e["event"] != "setpoint" && e["event"] != "vision")
            .collect::<Vec<_>>()
    );
    let takeover = link.telemetry().takeover.expect("takeover");
    assert_eq!(takeover.kind, dacoop::link::TakeoverKind::PilotTakeover);
    assert_eq!(takeover.reason, "pilot_takeover");
    assert!(takeover.words.contains("POSCTL"), "{takeover:?}");
    // Land is the pilot's to do now.
    link.command(Command::Land);
    link.command(Command::Hover);
    assert!(
        wait_until(Duration::from_secs(10), || has("done")).await,
        "the vehicle did not finish"
    );
    link.close();
    let events = snapshot();
    let t = |e: &Value| f(e, "t");
    let taken = t(ev(&events, "pilot_takeover")
        .next()
        .expect("pilot_takeover"));
    let after: Vec<&Value> = events
        .iter()
        .filter(|e| {
            t(e) > taken + 0.2 && matches!(e["event"].as_str(), Some("setpoint" | "command"))
        })
        .collect();
    assert!(
        after.is_empty(),
        "the gateway still commanded the pilot's vehicle: {after:?}"
    );
    assert!(
        ev(&events, "setpoint").any(|e| t(e) < taken),
        "no setpoints before the takeover"
    );
}
