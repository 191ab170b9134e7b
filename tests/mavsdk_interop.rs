//! Interop with PX4's own SDK: MAVSDK (PyPI `mavsdk-grpc` and its bundled `mavsdk_server`,
//! driven by `tests/support/mavsdk_flight.py`) flies the simulated vehicles over loopback
//! UDP the way it flies PX4 SITL and ArduPilot SITL. Skipped with a message when
//! mavsdk-grpc is missing, unless `CI` is set.

mod common;

use std::net::SocketAddr;
use std::time::Duration;

use common::{require_python, wait_until, PythonPeer};
use dacoop::frames::Arena3;
use dacoop::sim::px4::{SimMav, SimMavOptions};
use dacoop::sim::Registry;
use serde_json::Value;

const TAKEOFF_ALT: f64 = 1.7;
const SPEED: f64 = 0.4;

fn step<'a>(events: &'a [Value], name: &str) -> Option<&'a Value> {
    events
        .iter()
        .find(|e| e["event"] == "step" && e["step"] == name)
}

fn f(v: &Value, k: &str) -> f64 {
    v[k].as_f64().unwrap_or(f64::NAN)
}

fn seen(events: &[Value], event: &str) -> Vec<String> {
    events
        .iter()
        .filter(|e| e["event"] == event)
        .filter_map(|e| e["value"].as_str().map(str::to_string))
        .collect()
}

/// Runs the flight script against a fresh simulated vehicle; returns the vehicle and
/// the script's events once it printed `done` (or panics with what it printed).
async fn fly(ardupilot: bool, start: Arena3) -> (SimMav, Vec<Value>) {
    let reg = Registry::new();
    let any: SocketAddr = "127.0.0.1:0".parse().expect("address");
    let sim = SimMav::spawn(
        any,
        SimMavOptions {
            name: "mav1".into(),
            system_id: 1,
            start,
            ardupilot,
        },
        reg,
    )
    .await
    .expect("sim");
    let flavour = if ardupilot { "ardupilot" } else { "px4" };
    let peer = PythonPeer::spawn(
        "mavsdk_flight.py",
        &[
            &sim.addr.port().to_string(),
            flavour,
            &TAKEOFF_ALT.to_string(),
            &SPEED.to_string(),
        ],
    );
    let finished = |ev: &[Value]| {
        ev.iter()
            .any(|e| e["event"] == "done" || e["event"] == "error")
    };
    let ended = wait_until(Duration::from_secs(150), || finished(&peer.lines())).await;
    let events = peer.lines();
    let dump = || {
        events
            .iter()
            .map(Value::to_string)
            .collect::<Vec<_>>()
            .join("\n")
    };
    assert!(ended, "the MAVSDK flight did not finish:\n{}", dump());
    assert!(
        events.iter().any(|e| e["event"] == "done"),
        "the MAVSDK flight failed (vehicle saw commands {:?}):\n{}",
        sim.observed()
            .commands
            .iter()
            .map(|c| c.0)
            .collect::<Vec<_>>(),
        dump()
    );
    (sim, events)
}

/// The vehicle's true NED position (north = arena y, east = arena x, down = −z).
fn truth_ned(sim: &SimMav) -> [f64; 3] {
    let p = sim.position();
    [p.y, p.x, -p.z]
}

fn assert_telemetry_matches_truth(sim: &SimMav, last: &Value) {
    let [n, e, d] = truth_ned(sim);
    for (k, want) in [("n", n), ("e", e), ("d", d)] {
        assert!(
            (f(last, k) - want).abs() < 0.05,
            "MAVSDK's {k} {} is not the vehicle's {want}: {last}",
            f(last, k)
        );
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn mavsdk_flies_the_simulated_px4_through_takeoff_offboard_and_land() {
    if !require_python("mavsdk_grpc", "mavsdk-grpc") {
        return;
    }
    let start = Arena3::new(1.0, 2.0, 0.0);
    let (sim, ev) = fly(false, start).await;
    let get = |name: &str| step(&ev, name).unwrap_or_else(|| panic!("no step {name}: {ev:?}"));

    // Telemetry before flight: where it stands (arena (1, 2) is NED north 2, east 1),
    // HOLD, on the ground, the battery.
    let t = get("telemetry");
    assert_eq!((f(t, "n"), f(t, "e"), f(t, "d")), (2.0, 1.0, 0.0), "{t}");
    assert_eq!(t["mode"], "HOLD");
    assert_eq!(t["landed"], "ON_GROUND");
    assert!((f(t, "battery_v") - 16.8).abs() < 0.05, "{t}");
    // AUTOPILOT_VERSION and HOME_POSITION on request, streams at a set interval.
    assert_eq!(get("version")["flight_sw"][0], 1, "not PX4 1.x");
    let home = get("home");
    assert!(
        (f(home, "lat") - 47.397742).abs() < 1e-3 && (f(home, "lon") - 8.545594).abs() < 1e-3,
        "{home}"
    );
    let obs = sim.observed();
    assert!(
        obs.requested_messages.contains(&148),
        "{:?}",
        obs.requested_messages
    );
    let commands: Vec<u32> = obs.commands.iter().map(|c| c.0).collect();
    assert!(
        commands.contains(&511),
        "no SET_MESSAGE_INTERVAL: {commands:?}"
    );
    get("rates");

    // Parameters: typed reads, a set that sticks, the whole list.
    let p = get("params");
    assert!((f(p, "com_of_loss_t") - 0.5).abs() < 1e-6, "{p}");
    assert!((f(p, "com_of_loss_t_after_set") - 1.0).abs() < 1e-6, "{p}");
    assert!(p["com_obl_rc_act"].is_i64(), "{p}");
    let names = &get("all_params")["names"];
    for n in ["MIS_TAKEOFF_ALT", "COM_OF_LOSS_T", "COM_OBL_RC_ACT"] {
        assert!(
            names.as_array().is_some_and(|a| a.iter().any(|x| x == n)),
            "{n} not listed: {names}"
        );
    }
    let s = get("set_takeoff_altitude");
    assert!((f(s, "takeoff_altitude") - TAKEOFF_ALT).abs() < 1e-4, "{s}");
    assert!((f(s, "mis_takeoff_alt") - TAKEOFF_ALT).abs() < 1e-4, "{s}");

    // Takeoff went to MIS_TAKEOFF_ALT (not the 2.5 m default) and held there.
    let to = get("takeoff");
    assert!((-f(to, "d") - TAKEOFF_ALT).abs() < 0.1, "{to}");

    // OFFBOARD: the mode MAVSDK sees, and the commanded speed within 10 %.
    assert_eq!(get("offboard_start")["mode"], "OFFBOARD");
    let v = get("offboard_velocity");
    assert_eq!(v["mode"], "OFFBOARD");
    assert!(v["samples"].as_u64().is_some_and(|n| n >= 5), "{v}");
    let vn = f(v, "mean_vn");
    assert!(
        (vn - SPEED).abs() <= 0.1 * SPEED,
        "flew {vn} m/s north for {SPEED} commanded: {v}"
    );
    assert!(f(v, "mean_ve").abs() < 0.1 * SPEED, "{v}");
    assert!(f(v, "mean_vd").abs() < 0.1 * SPEED, "{v}");
    assert!(f(v, "moved_n") >= 1.3, "{v}");
    eprintln!(
        "MAVSDK: took off to {:.3} m (MIS_TAKEOFF_ALT {TAKEOFF_ALT}); offboard {vn:.4} m/s \
         north for {SPEED} commanded ({} samples)",
        -f(to, "d"),
        v["samples"]
    );
    // Stopping offboard holds (PX4 HOLD) at the altitude.
    let stop = get("offboard_stop");
    assert_eq!(stop["mode"], "HOLD");
    assert!((-f(stop, "d") - TAKEOFF_ALT).abs() < 0.15, "{stop}");

    // Land, disarmed, and MAVSDK's position is the vehicle's true one.
    get("land");
    let end = get("disarmed");
    assert!(f(end, "d").abs() < 0.05, "{end}");
    assert!(f(end, "n") - 2.0 >= 1.3, "{end}");
    assert_telemetry_matches_truth(&sim, end);
    assert!(!sim.observed().armed);
    let modes = seen(&ev, "mode");
    for m in ["OFFBOARD", "LAND"] {
        assert!(modes.iter().any(|x| x == m), "never saw {m}: {modes:?}");
    }
    let landed = seen(&ev, "landed");
    for s in ["ON_GROUND", "IN_AIR", "LANDING"] {
        assert!(landed.iter().any(|x| x == s), "never saw {s}: {landed:?}");
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn mavsdk_flies_the_simulated_ardupilot_through_arm_takeoff_and_land() {
    if !require_python("mavsdk_grpc", "mavsdk-grpc") {
        return;
    }
    let (sim, ev) = fly(true, Arena3::new(-1.0, 0.5, 0.0)).await;
    let get = |name: &str| step(&ev, name).unwrap_or_else(|| panic!("no step {name}: {ev:?}"));
    let t = get("telemetry");
    assert_eq!((f(t, "n"), f(t, "e")), (0.5, -1.0), "{t}");
    get("arm");
    let to = get("takeoff");
    assert!(
        (-f(to, "d") - f(to, "target")).abs() < 0.1 && f(to, "target") > 0.5,
        "{to}"
    );
    // MAVSDK put it in GUIDED for the takeoff, then landed it in LAND.
    let modes = seen(&ev, "mode");
    assert!(modes.iter().any(|m| m == "LAND"), "{modes:?}");
    let end = get("disarmed");
    assert!(f(end, "d").abs() < 0.05, "{end}");
    assert_telemetry_matches_truth(&sim, end);
    let commands: Vec<u32> = sim.observed().commands.iter().map(|c| c.0).collect();
    assert!(commands.contains(&22), "no NAV_TAKEOFF: {commands:?}");
}
