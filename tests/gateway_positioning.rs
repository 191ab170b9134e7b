//! Positioning over real sockets on the simulated fleet: a mission with `start = reset`
//! flies every drone to the start `World::reset` draws for its seed and episode (the
//! reference's rule, computed here from the library, not from the code under test),
//! without two drones ever closer than the separation; a bad start is refused before
//! anything flies; an abort while positioning lands the fleet.

mod common;

use std::path::Path;
use std::sync::Arc;
use std::time::Duration;

use dacoop::arena::Arena;
use dacoop::gateway::config::GatewayConfig;
use dacoop::gateway::{run_mission, MissionHandle, MissionSummary, Phase};
use dacoop::policy::{self, Policy};
use dacoop::pursuit::World;
use dacoop::sim::fleet::SimFleet;

/// The drones start far from the reset region (pursuers in the north, the evader in the
/// south), so that every path crosses the arena, round obstacles and past the others.
fn config(dir: &Path, extra: &str) -> GatewayConfig {
    let text = format!(
        r#"
arena = "training"
policy = "apf"
max_duration_s = 0.5
seed = 5
pursuer_speed_mps = 1.0
evader_speed_mps = 1.0
recordings_dir = "{rec}"
[mission]
start = "reset"
episode = 2
[mocap]
uri = "vrpn://127.0.0.1:3883"
sim_rate_hz = 100.0
sim_noise_m = 0.001
[safety]
setup_timeout_s = 20.0
link_loss_s = 1.5
{extra}
[[drone]]
name = "p1"
role = "pursuer"
link = "udpout:127.0.0.1:1"
start = [0.6, 4.5]
[[drone]]
name = "p2"
role = "pursuer"
link = "udpout:127.0.0.1:1"
start = [1.8, 4.4]
[[drone]]
name = "p3"
role = "pursuer"
link = "udp://127.0.0.1:1"
start = [3.0, 4.6]
[[drone]]
name = "evader"
role = "evader"
link = "udpout:127.0.0.1:1"
start = [1.8, 0.5]
"#,
        rec = dir.join("rec").display()
    );
    GatewayConfig::parse(&text, Path::new("test.toml")).expect("test config")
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

fn plane(a: &dacoop::frames::Arena3, b: &dacoop::frames::Arena3) -> f64 {
    (a.x - b.x).hypot(a.y - b.y)
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_reset_start_is_reached_within_5_cm_without_a_separation_violation() {
    let tmp = tempfile::tempdir().unwrap();
    let cfg = config(tmp.path(), "");
    let arena = Arena::load(&cfg.arena).unwrap();
    // The reference's start of `dacoop validate --seed 5` episode 2.
    let w = World::reset(&arena, 3, &mut dacoop::validate::episode_rng(5, 2));
    let mut want: Vec<[f64; 2]> = w
        .positions
        .iter()
        .map(|p| [p.x / 1000.0, p.y / 1000.0])
        .collect();
    want.push([w.evader.x / 1000.0, w.evader.y / 1000.0]);
    let sep = cfg.safety.min_separation_m;
    let run = start(cfg).await;
    // The simulated vehicles' own positions, polled through the whole positioning phase.
    let mut closest = f64::INFINITY;
    let mut last = None;
    let mut seen = false;
    let deadline = std::time::Instant::now() + Duration::from_secs(150);
    loop {
        let phase = run.handle.state().phase;
        if phase == Phase::Positioning {
            seen = true;
            let snap = run.fleet.registry.snapshot();
            let airborne: Vec<_> = snap.iter().filter(|(_, s)| s.position.z > 0.05).collect();
            for (i, a) in airborne.iter().enumerate() {
                for b in &airborne[i + 1..] {
                    closest = closest.min(plane(&a.1.position, &b.1.position));
                }
            }
            last = Some(snap);
        } else if seen || phase.is_terminal() {
            break;
        }
        assert!(
            std::time::Instant::now() < deadline,
            "positioning did not end"
        );
        tokio::time::sleep(Duration::from_millis(5)).await;
    }
    let s = run.mission.await.unwrap();
    let phases: Vec<&str> = s.phases.iter().map(|(p, _)| p.as_str()).collect();
    assert!(
        phases.starts_with(&[
            "connecting",
            "ready",
            "taking_off",
            "positioning",
            "pursuing"
        ]),
        "{s:#?}"
    );
    assert_eq!(phases.last(), Some(&"landed"), "{s:#?}");
    assert!(
        closest >= sep,
        "two drones came {closest} m apart while positioning"
    );
    let last = last.expect("positioning was seen");
    for (k, name) in ["p1", "p2", "p3", "evader"].iter().enumerate() {
        let (_, st) = last.iter().find(|(n, _)| n == name).unwrap();
        let d = (st.position.x - want[k][0]).hypot(st.position.y - want[k][1]);
        assert!(
            d <= 0.05,
            "{name} ended positioning {d} m from its reset start {:?}",
            want[k]
        );
    }
    // The recording says the same: an event with the starts, ticks, and `positioned`.
    let lines = dacoop::record::read(s.recording.as_ref().unwrap()).unwrap();
    assert!(lines.iter().any(|l| l["event"] == "positioned"));
    assert!(lines.iter().filter(|l| l["kind"] == "positioning").count() > 10);
    let dur = lines.iter().find(|l| l["event"] == "positioned").unwrap()["detail"]["duration_s"]
        .as_f64()
        .unwrap();
    eprintln!("positioning took {dur:.1} s; closest approach {closest:.3} m");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn an_abort_while_positioning_lands_the_fleet() {
    let tmp = tempfile::tempdir().unwrap();
    let run = start(config(tmp.path(), "")).await;
    assert!(
        common::wait_until(Duration::from_secs(60), || run.handle.state().phase
            == Phase::Positioning)
        .await,
        "never positioning: {:?}",
        run.handle.state()
    );
    run.handle.abort();
    let s = run.mission.await.unwrap();
    assert_eq!(s.outcome, "aborted", "{s:#?}");
    let phases: Vec<&str> = s.phases.iter().map(|(p, _)| p.as_str()).collect();
    assert!(!phases.contains(&"pursuing"), "{phases:?}");
    assert_eq!(phases.last(), Some(&"landed"), "{phases:?}");
    assert!(run
        .fleet
        .registry
        .snapshot()
        .iter()
        .all(|(_, s)| s.position.z < 0.05));
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn an_emergency_stop_while_positioning_stops_every_motor() {
    let tmp = tempfile::tempdir().unwrap();
    let run = start(config(tmp.path(), "")).await;
    assert!(
        common::wait_until(Duration::from_secs(60), || run.handle.state().phase
            == Phase::Positioning)
        .await
    );
    run.handle.emergency_stop();
    assert!(
        common::wait_until(Duration::from_secs(2), || run
            .fleet
            .registry
            .snapshot()
            .iter()
            .all(|(_, s)| !s.armed))
        .await,
        "still armed: {:?}",
        run.fleet.registry.snapshot()
    );
    let s = run.mission.await.unwrap();
    assert!(s.emergency_stopped, "{s:#?}");
    assert_eq!(
        s.phases.last().map(|p| p.0.as_str()),
        Some("emergency_stopped")
    );
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_positioning_that_cannot_finish_in_time_fails_safe_and_lands() {
    let tmp = tempfile::tempdir().unwrap();
    let run = start(config(tmp.path(), "positioning_timeout_s = 0.5")).await;
    let s = run.mission.await.unwrap();
    assert_eq!(s.outcome, "failed", "{s:#?}");
    let e = s.error.clone().unwrap_or_default();
    assert!(
        e.contains("positioning") && e.contains("positioning_timeout_s"),
        "{e}"
    );
    assert_eq!(
        s.phases.last().map(|p| p.0.as_str()),
        Some("failed"),
        "{s:#?}"
    );
    assert!(run
        .fleet
        .registry
        .snapshot()
        .iter()
        .all(|(_, s)| s.position.z < 0.05));
}

#[test]
fn bad_starts_are_refused_before_anything_flies() {
    let o = common::dacoop(&[
        "run",
        "--sim",
        "--start",
        "p1=1.2,1.05;p2=0.5,0.5;p3=2.5,0.5;evader=1.8,4.5",
    ]);
    common::assert_one_line_error(&o, &["p1", "inside an obstacle", "(1.200, 1.050)"]);
    let o = common::dacoop(&[
        "run",
        "--sim",
        "--start",
        "p1=0.5,0.5;p2=0.6,0.5;p3=2.5,0.5;evader=1.8,4.5",
    ]);
    common::assert_one_line_error(&o, &["p1 and p2", "0.100 m apart", "minimum separation"]);
    let o = common::dacoop(&["run", "--sim", "--start", "p1=0.5,0.5;p9=0.6,0.5"]);
    common::assert_one_line_error(&o, &["p9"]);
}
