//! The gateway against the loopback simulated fleet over real sockets: whole missions with
//! VRPN and with NatNet, and the faults (packet loss, mocap blackout, a dead link,
//! emergency stop). Three pursuers (two MAVLink, one CRTP) and an evader drone (MAVLink).
//!
//! The live pursuit is chaotic (vehicle lag, mocap noise, scheduling): from most starts the
//! authors' policy captures in 80–90% of live runs (docs/operating.md, "Live pursuits and
//! vehicle lag"). These missions start from the end-game of a pursuit, the evader in the
//! south-west corner with the pursuers round it, where the former lag study (now `examples/lag_study.rs`, a start search) captured in
//! 494 of 500 runs over vehicle time constants 0.05–0.15 s with timing jitter.

mod common;

use std::path::Path;
use std::sync::Arc;
use std::time::{Duration, Instant};

use dacoop::arena::Arena;
use dacoop::gateway::config::GatewayConfig;
use dacoop::gateway::{run_mission, MissionHandle, MissionSummary, Phase};
use dacoop::policy::{self, Policy};
use dacoop::sim::fleet::SimFleet;

/// The evader starts in the south-west corner with the pursuers on an arc round it
/// (`LAG_NEAR=arc LAG_FROM=69 lag_study 1`): capture within ~7 s.
fn config(dir: &Path, mocap: &str, policy: &str, extra: &str) -> GatewayConfig {
    let text = format!(
        r#"
arena = "training"
policy = "{policy}"
max_duration_s = 30.0
seed = 3
recordings_dir = "{rec}"
{extra}
[mocap]
uri = "{mocap}"
sim_rate_hz = 100.0
sim_noise_m = 0.001
[safety]
setup_timeout_s = 20.0
link_loss_s = 1.5
[[drone]]
name = "p1"
role = "pursuer"
link = "udpout:127.0.0.1:1"
start = [0.86, 0.34]
[[drone]]
name = "p2"
role = "pursuer"
link = "udpout:127.0.0.1:1"
start = [0.75, 0.70]
[[drone]]
name = "p3"
role = "pursuer"
link = "udp://127.0.0.1:1"
start = [0.43, 0.88]
[[drone]]
name = "evader"
role = "evader"
link = "udpout:127.0.0.1:1"
start = [0.35, 0.37]
"#,
        rec = dir.join("rec").display()
    );
    GatewayConfig::parse(&text, Path::new("test.toml")).expect("test config")
}

/// The simulated VRPN server (its port is replaced by the fleet's).
const VRPN: &str = "vrpn://127.0.0.1:3883";

fn authors(fx: &Path) -> String {
    fx.join("policies/dacoop_a_authors.onnx")
        .to_string_lossy()
        .into_owned()
}

/// Missions run one at a time: each is a real-time flight of seven simulated components,
/// and six at once on two cores would test the scheduler rather than the gateway.
static ONE_AT_A_TIME: tokio::sync::Mutex<()> = tokio::sync::Mutex::const_new(());

async fn serial() -> tokio::sync::MutexGuard<'static, ()> {
    ONE_AT_A_TIME.lock().await
}

struct Run {
    fleet: SimFleet,
    handle: MissionHandle,
    mission: tokio::task::JoinHandle<MissionSummary>,
}

async fn start(cfg: GatewayConfig) -> Run {
    let arena = Arc::new(Arena::load(&cfg.arena).unwrap());
    let (fleet, cfg) = dacoop::loopback::start(&cfg, &arena, true)
        .await
        .expect("simulated fleet");
    let policy: Arc<dyn Policy> =
        policy::from_spec(&cfg.policy, cfg.apf_lambda, cfg.apf_eta, false).unwrap();
    let handle = MissionHandle::new();
    let h = handle.clone();
    let mission =
        tokio::spawn(async move { run_mission(&cfg, arena, policy, h).await.expect("mission") });
    Run {
        fleet,
        handle,
        mission,
    }
}

async fn wait_phase(handle: &MissionHandle, phase: Phase, within: Duration) {
    let mut rx = handle.subscribe();
    tokio::time::timeout(within, async {
        loop {
            if rx.borrow_and_update().phase == phase {
                return;
            }
            if rx.changed().await.is_err() {
                return;
            }
        }
    })
    .await
    .unwrap_or_else(|_| {
        panic!(
            "mission never reached {phase:?}; it is {:?}",
            handle.state().phase
        )
    });
}

/// Every simulated drone is on the ground with its motors off, within `within`.
async fn all_down(fleet: &SimFleet, within: Duration) {
    let t = Instant::now();
    loop {
        let snap = fleet.registry.snapshot();
        if snap.iter().all(|(_, s)| s.position.z < 0.05) {
            return;
        }
        assert!(t.elapsed() < within, "not all landed: {snap:?}");
        tokio::time::sleep(Duration::from_millis(20)).await;
    }
}

/// The mission ended in one of its outcomes and then landed (no emergency stop needed).
fn assert_landed_safely(s: &MissionSummary) {
    assert!(!s.emergency_stopped, "{s:#?}");
    let last = s.phases.last().map(|(p, _)| p.as_str());
    assert_eq!(last, Some("landed"), "{s:#?}");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_vrpn_mission_captures_through_the_whole_state_machine_and_lands() {
    let fx = need_fixtures!();
    let _one = serial().await;
    let tmp = tempfile::tempdir().unwrap();
    let run = start(config(tmp.path(), VRPN, &authors(&fx), "")).await;
    let s = run.mission.await.unwrap();
    assert_eq!(s.outcome, "captured", "{s:#?}");
    assert!(
        s.capture_time_s.is_some_and(|t| t > 0.5 && t < 30.0),
        "{s:#?}"
    );
    // Every pursuer captured; the evader drone was caught.
    for d in &s.drones {
        let want = if d.name == "evader" {
            "caught"
        } else {
            "captured"
        };
        assert_eq!(d.final_status, want, "{d:#?}");
    }
    assert!(s.mocap.frames > 100);
    assert_eq!(s.mocap.dropped, 0);
    let phases: Vec<&str> = s.phases.iter().map(|(p, _)| p.as_str()).collect();
    assert_eq!(
        phases,
        [
            "connecting",
            "ready",
            "taking_off",
            "pursuing",
            "captured",
            "landing",
            "landed"
        ]
    );
    assert!(s.pursuit_steps > 20, "{s:#?}");
    // Every pursuer closed in on the evader at some point, over a busy link.
    for d in s
        .drones
        .iter()
        .filter(|d| d.min_evader_distance_m.is_some())
    {
        assert!(d.min_evader_distance_m.unwrap() < 0.3, "{d:#?}");
        assert!(d.link.as_ref().unwrap().packets_out > 50);
    }
    all_down(&run.fleet, Duration::from_secs(5)).await;
    // The recording holds the pursuit and exports to CSV.
    let rec = s.recording.clone().unwrap();
    let lines = dacoop::record::read(&rec).unwrap();
    let ticks = lines.iter().filter(|l| l["kind"] == "tick").count();
    assert!(
        ticks as u32 >= s.pursuit_steps && ticks > 20,
        "{ticks} ticks for {} steps",
        s.pursuit_steps
    );
    let out = tmp.path().join("csv");
    let files = dacoop::record::export_csv(&rec, &out).unwrap();
    let poses = std::fs::read_to_string(&files[0]).unwrap();
    assert_eq!(
        poses.lines().count(),
        1 + 4 * ticks,
        "a header and one row per drone per tick"
    );
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_natnet_mission_captures_and_lands() {
    let fx = need_fixtures!();
    let _one = serial().await;
    let tmp = tempfile::tempdir().unwrap();
    let run = start(config(tmp.path(), "natnet://127.0.0.1", &authors(&fx), "")).await;
    let s = run.mission.await.unwrap();
    assert_eq!(s.outcome, "captured", "{s:#?}");
    assert_landed_safely(&s);
    assert!(s.pursuit_steps > 20 && s.mocap.frames > 100, "{s:#?}");
    all_down(&run.fleet, Duration::from_secs(5)).await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn twenty_percent_packet_loss_still_captures_or_aborts_safely() {
    let fx = need_fixtures!();
    let _one = serial().await;
    let tmp = tempfile::tempdir().unwrap();
    let run = start(config(tmp.path(), VRPN, &authors(&fx), "")).await;
    for d in &run.fleet.drones {
        // One packet in five each way, evenly: random loss would now and then lose a
        // vehicle's whole offboard timeout of setpoints, and the vehicle then rightly
        // takes itself out of the mission (tested on its own).
        d.faults.set_loss_every(5);
    }
    let s = run.mission.await.unwrap();
    // Loss makes the vehicles lag their setpoints a little more, and a live end-game can
    // end in the stand-off docs/operating.md describes (a teammate the safety filter will not
    // let the last pursuer pass): a timeout is a safe end when the pursuit reached the evader.
    let reached = s.drones.iter().any(|d| d.final_status == "captured");
    assert!(
        match s.outcome.as_str() {
            "captured" | "aborted" => true,
            "timeout" => reached,
            _ => false,
        },
        "{s:#?}"
    );
    assert_landed_safely(&s);
    // Every link lost packets and kept going: none was taken for lost.
    for d in &run.fleet.drones {
        assert!(
            d.faults.dropped() > 10,
            "{}: {} dropped",
            d.name,
            d.faults.dropped()
        );
    }
    assert!(
        s.drones
            .iter()
            .filter_map(|d| d.link.as_ref())
            .all(|l| l.packets_in > 10 && l.connected),
        "{s:#?}"
    );
    all_down(&run.fleet, Duration::from_secs(10)).await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_mocap_blackout_makes_the_drones_hover_then_land() {
    let fx = need_fixtures!();
    let _one = serial().await;
    let tmp = tempfile::tempdir().unwrap();
    let run = start(config(tmp.path(), VRPN, &authors(&fx), "")).await;
    wait_phase(&run.handle, Phase::Pursuing, Duration::from_secs(30)).await;
    tokio::time::sleep(Duration::from_millis(500)).await;
    let before: Vec<_> = run.fleet.registry.snapshot();
    run.fleet.mocap_faults.set_dead(true);
    let s = run.mission.await.unwrap();
    assert_eq!(s.outcome, "aborted", "{s:#?}");
    assert!(
        s.reason.as_deref().unwrap_or("").contains("stale"),
        "{s:#?}"
    );
    // They hovered: none moved more than a short braking distance from where the
    // blackout found it while airborne.
    let lines = dacoop::record::read(s.recording.as_ref().unwrap()).unwrap();
    let last_tick = lines.iter().rev().find(|l| l["kind"] == "tick").unwrap();
    for d in last_tick["drones"].as_array().unwrap() {
        assert_eq!(d["command"], "hover", "{d}");
    }
    all_down(&run.fleet, Duration::from_secs(15)).await;
    let after = run.fleet.registry.snapshot();
    for ((n, a), (_, b)) in before.iter().zip(&after) {
        let moved =
            ((a.position.x - b.position.x).powi(2) + (a.position.y - b.position.y).powi(2)).sqrt();
        assert!(moved < 0.6, "{n} drifted {moved} m during the blackout");
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_dead_link_aborts_and_the_rest_land() {
    let fx = need_fixtures!();
    let _one = serial().await;
    let tmp = tempfile::tempdir().unwrap();
    let run = start(config(tmp.path(), VRPN, &authors(&fx), "")).await;
    wait_phase(&run.handle, Phase::Pursuing, Duration::from_secs(30)).await;
    run.fleet.drone("p2").unwrap().faults.set_dead(true);
    let s = run.mission.await.unwrap();
    assert_eq!(s.outcome, "aborted", "{s:#?}");
    assert!(s.reason.as_deref().unwrap_or("").contains("p2"), "{s:#?}");
    all_down(&run.fleet, Duration::from_secs(15)).await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn emergency_stop_stops_every_drone_within_one_control_period() {
    let fx = need_fixtures!();
    let _one = serial().await;
    let tmp = tempfile::tempdir().unwrap();
    let run = start(config(tmp.path(), VRPN, &authors(&fx), "")).await;
    wait_phase(&run.handle, Phase::Pursuing, Duration::from_secs(30)).await;
    assert!(run.fleet.registry.snapshot().iter().all(|(_, s)| s.armed));
    let t = Instant::now();
    run.handle.emergency_stop();
    let stopped_after = loop {
        if run.fleet.registry.snapshot().iter().all(|(_, s)| !s.armed) {
            break t.elapsed();
        }
        assert!(
            t.elapsed() < Duration::from_secs(2),
            "still armed: {:?}",
            run.fleet.registry.snapshot()
        );
        tokio::time::sleep(Duration::from_millis(1)).await;
    };
    assert!(
        stopped_after <= Duration::from_millis(100),
        "motors off after {stopped_after:?}"
    );
    let s = run.mission.await.unwrap();
    assert!(s.emergency_stopped);
    assert_eq!(s.outcome, "aborted");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_tracked_evader_is_pursued_from_mocap_alone() {
    let fx = need_fixtures!();
    let _one = serial().await;
    let tmp = tempfile::tempdir().unwrap();
    // The evader carries markers but no radio: a person or a ground robot, walked here
    // by the simulated fleet's escape policy.
    let mut cfg = config(tmp.path(), VRPN, &authors(&fx), "");
    let ev = cfg.drones.iter_mut().find(|d| d.name == "evader").unwrap();
    ev.role = dacoop::gateway::config::Role::EvaderTracked;
    ev.link = None;
    let run = start(cfg).await;
    let s = run.mission.await.unwrap();
    assert!(
        matches!(s.outcome.as_str(), "captured" | "timeout"),
        "{s:#?}"
    );
    assert_landed_safely(&s);
    let evader = s.drones.iter().find(|d| d.name == "evader").unwrap();
    assert!(evader.link.is_none(), "no link to a tracked evader");
    assert!(evader.pose_updates > 20, "{evader:#?}");
    // It moved on its own, and the gateway commanded only the pursuers.
    let lines = dacoop::record::read(s.recording.as_ref().unwrap()).unwrap();
    let ticks: Vec<_> = lines.iter().filter(|l| l["kind"] == "tick").collect();
    let at = |t: &serde_json::Value| t["drones"][3]["position"].clone();
    let (a, b) = (at(ticks[0]), at(ticks[ticks.len() - 1]));
    let moved = ((a[0].as_f64().unwrap() - b[0].as_f64().unwrap()).powi(2)
        + (a[1].as_f64().unwrap() - b[1].as_f64().unwrap()).powi(2))
    .sqrt();
    assert!(moved > 0.1, "the tracked evader moved {moved} m");
    for p in s.drones.iter().filter(|d| d.name != "evader") {
        assert!(p.link.as_ref().unwrap().packets_out > 20, "{p:#?}");
    }
    all_down(&run.fleet, Duration::from_secs(10)).await;
}
