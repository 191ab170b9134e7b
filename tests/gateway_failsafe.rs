//! The gateway fails safe when it fails itself: a recording that cannot be written, a
//! policy that errors, panics or stalls, a landing nobody confirms, an emergency stop that
//! races a start. Each mission flies the loopback simulated fleet over real sockets (two
//! PX4s and a Crazyflie pursuing, a PX4 evader), and each test checks on the simulated
//! vehicles themselves that every drone came down under command: on the ground, motors
//! off, none of the vehicles' own failsafes fired.

mod common;

use std::path::Path;
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::Arc;
use std::time::Duration;

use common::{apf, until};
use dacoop::arena::Arena;
use dacoop::gateway::config::GatewayConfig;
use dacoop::gateway::{fly_mission, Fleet, GatewayError, MissionHandle, Phase, Refusal};
use dacoop::policy::{Decisions, Policy, PolicyError, Runner};
use dacoop::sim::fleet::SimFleet;

fn config(dir: &Path, extra_safety: &str) -> GatewayConfig {
    let text = common::four_drone_config(dir, extra_safety);
    GatewayConfig::parse(&text, Path::new("test.toml")).expect("test config")
}

/// Missions run one at a time: each is a real-time flight of seven simulated components.
static ONE_AT_A_TIME: tokio::sync::Mutex<()> = tokio::sync::Mutex::const_new(());

/// The simulated fleet and the gateway's fleet connected to it.
struct Rig {
    sim: SimFleet,
    fleet: Arc<Fleet>,
    cfg: GatewayConfig,
    arena: Arc<Arena>,
}

async fn rig(cfg: GatewayConfig) -> Rig {
    let arena = Arc::new(Arena::load(&cfg.arena).unwrap());
    let (sim, cfg) = dacoop::loopback::start(&cfg, &arena, true)
        .await
        .expect("simulated fleet");
    let fleet = Fleet::connect(&cfg).await.expect("fleet");
    Rig {
        sim,
        fleet,
        cfg,
        arena,
    }
}

/// Every simulated vehicle is on the ground, motors off, and none of its own failsafes
/// (offboard loss, commander watchdog, e-stop watchdog) fired: the gateway landed it.
async fn all_landed_under_command(sim: &SimFleet) {
    until(
        Duration::from_secs(10),
        "every vehicle down and disarmed",
        || sim.report().iter().all(|v| v.z_m < 0.05 && !v.armed),
    )
    .await;
    for v in sim.report() {
        assert!(v.failsafes.is_empty(), "{v:?}");
        assert!(!v.emergency_stopped, "{v:?}");
    }
}

/// The highest any simulated vehicle flew while `run` ran.
async fn highest_while<T>(sim: &SimFleet, run: impl std::future::Future<Output = T>) -> (T, f64) {
    let mut top = 0.0f64;
    tokio::pin!(run);
    loop {
        tokio::select! {
            out = &mut run => return (out, top),
            _ = tokio::time::sleep(Duration::from_millis(20)) => {
                for v in sim.report() {
                    top = top.max(v.z_m);
                }
            }
        }
    }
}

#[derive(Clone, Copy)]
enum Fault {
    Error,
    Panic,
    Stall(Duration),
}

/// A policy that decides like `inner` for `after` ticks, then fails as told.
struct Faulty {
    inner: Arc<dyn Policy>,
    after: u64,
    fault: Fault,
    ticks: Arc<AtomicU64>,
}

struct FaultyRunner {
    inner: Box<dyn Runner>,
    after: u64,
    fault: Fault,
    ticks: Arc<AtomicU64>,
}

impl Policy for Faulty {
    fn describe(&self) -> String {
        "a policy that fails on purpose".into()
    }
    fn picks_headings(&self) -> bool {
        self.inner.picks_headings()
    }
    fn runner(&self, k: usize) -> Result<Box<dyn Runner>, PolicyError> {
        Ok(Box::new(FaultyRunner {
            inner: self.inner.runner(k)?,
            after: self.after,
            fault: self.fault,
            ticks: self.ticks.clone(),
        }))
    }
}

impl Runner for FaultyRunner {
    fn decide(&mut self, obs: &[f32], out: &mut Decisions) -> Result<(), PolicyError> {
        let n = self.ticks.fetch_add(1, Ordering::SeqCst);
        if n == self.after {
            match self.fault {
                Fault::Error => {
                    return Err(PolicyError::Run {
                        path: "faulty".into(),
                        message: "injected inference failure".into(),
                    })
                }
                Fault::Panic => panic!("injected panic in the policy"),
                // The control task blocks (a hung inference): nothing refreshes setpoints.
                Fault::Stall(d) => std::thread::sleep(d),
            }
        }
        self.inner.decide(obs, out)
    }
}

fn faulty(after: u64, fault: Fault) -> (Arc<dyn Policy>, Arc<AtomicU64>) {
    let ticks = Arc::new(AtomicU64::new(0));
    let p = Faulty {
        inner: apf(),
        after,
        fault,
        ticks: ticks.clone(),
    };
    (Arc::new(p), ticks)
}

fn phases(s: &dacoop::gateway::MissionSummary) -> Vec<&str> {
    s.phases.iter().map(|(p, _)| p.as_str()).collect()
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_recording_that_fails_mid_flight_lands_every_drone_and_the_mission_fails() {
    let _one = ONE_AT_A_TIME.lock().await;
    let tmp = tempfile::tempdir().unwrap();
    let r = rig(config(tmp.path(), "")).await;
    // The recording's file is a pipe whose reader takes the first seconds of the pursuit
    // and goes away: the next write fails (EPIPE), as a full disk would, mid-flight.
    let dir = tmp.path().join("rec");
    std::fs::create_dir_all(&dir).unwrap();
    let fifo = dir.join("m1.jsonl");
    assert!(std::process::Command::new("mkfifo")
        .arg(&fifo)
        .status()
        .unwrap()
        .success());
    let reader = std::thread::spawn(move || {
        use std::io::BufRead;
        let f = std::fs::File::open(&fifo).unwrap();
        std::io::BufReader::new(f)
            .lines()
            .map_while(Result::ok)
            .filter(|l| l.contains("\"kind\":\"tick\""))
            .take(10)
            .count()
    });
    let handle = MissionHandle::with_id("m1");
    let (s, top) = highest_while(
        &r.sim,
        fly_mission(&r.fleet, &r.cfg, r.arena.clone(), apf(), handle.clone()),
    )
    .await;
    let s = s.expect("the mission started");
    assert_eq!(
        reader.join().unwrap(),
        10,
        "the reader saw the pursuit begin"
    );
    assert_eq!(s.outcome, "failed", "{s:#?}");
    let err = s.error.clone().unwrap_or_default();
    assert!(
        err.contains("recording") && err.contains("Broken pipe"),
        "{err}"
    );
    assert_eq!(phases(&s).last(), Some(&"failed"), "{s:#?}");
    assert!(phases(&s).contains(&"pursuing"), "{s:#?}");
    assert!(
        top > 0.2,
        "the failure found the drones in the air (top {top} m)"
    );
    assert_eq!(handle.state().phase, Phase::Failed);
    all_landed_under_command(&r.sim).await;
    assert!(r.fleet.running().is_none());
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_policy_error_or_panic_mid_pursuit_lands_every_drone_and_the_mission_fails() {
    let _one = ONE_AT_A_TIME.lock().await;
    for (fault, needle) in [
        (Fault::Error, "injected inference failure"),
        (Fault::Panic, "injected panic"),
    ] {
        let tmp = tempfile::tempdir().unwrap();
        let r = rig(config(tmp.path(), "")).await;
        let (policy, ticks) = faulty(20, fault);
        let s = fly_mission(
            &r.fleet,
            &r.cfg,
            r.arena.clone(),
            policy,
            MissionHandle::new(),
        )
        .await
        .expect("the mission started");
        assert!(ticks.load(Ordering::SeqCst) > 20, "the fault was reached");
        assert_eq!(s.outcome, "failed", "{s:#?}");
        assert!(s.error.as_deref().unwrap_or("").contains(needle), "{s:#?}");
        let p = phases(&s);
        assert!(p.contains(&"pursuing"), "{p:?}");
        assert_eq!(p[p.len() - 2..], ["landing", "failed"], "{p:?}");
        all_landed_under_command(&r.sim).await;
        // The recording holds the failure as its last word.
        let rec = s.recording.clone().expect("recording");
        let lines = dacoop::record::read(&rec).unwrap();
        let last = lines.last().unwrap();
        assert_eq!(last["kind"], "summary");
        assert_eq!(last["summary"]["outcome"], "failed");
        // The fleet is free for the next mission.
        assert!(r.fleet.running().is_none());
        r.fleet.close();
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_stalled_control_loop_makes_the_drones_hover_instead_of_flying_on() {
    let _one = ONE_AT_A_TIME.lock().await;
    let tmp = tempfile::tempdir().unwrap();
    // A deadline beyond the stall: the mission is to go on after it.
    let r = rig(config(tmp.path(), "decision_deadline_periods = 100.0")).await;
    let stall = Duration::from_secs(3);
    let (policy, ticks) = faulty(20, Fault::Stall(stall));
    let fleet = r.fleet.clone();
    let (cfg, arena) = (r.cfg.clone(), r.arena.clone());
    let handle = MissionHandle::new();
    let h = handle.clone();
    let mission = tokio::spawn(async move { fly_mission(&fleet, &cfg, arena, policy, h).await });
    until(Duration::from_secs(30), "the stall", || {
        ticks.load(Ordering::SeqCst) > 20
    })
    .await;
    // The tick that stalls sent its setpoints a period ago; the watchdog replaces them
    // with a hover within three periods. Over the stall the pursuers, at 0.3 m/s, would
    // fly 0.9 m: they move a few centimetres.
    tokio::time::sleep(Duration::from_millis(500)).await;
    let before = r.sim.registry.snapshot();
    tokio::time::sleep(Duration::from_millis(1500)).await;
    let after = r.sim.registry.snapshot();
    for ((n, a), (_, b)) in before.iter().zip(&after) {
        let moved =
            ((a.position.x - b.position.x).powi(2) + (a.position.y - b.position.y).powi(2)).sqrt();
        assert!(
            moved < 0.1,
            "{n} flew on {moved:.2} m while the loop stalled"
        );
    }
    // The loop comes back and the mission goes on; aborted, it lands as usual.
    until(Duration::from_secs(10), "the loop back", || {
        ticks.load(Ordering::SeqCst) > 24
    })
    .await;
    handle.abort();
    let s = mission.await.unwrap().expect("the mission started");
    assert!(s.pursuit_steps > 20, "{s:#?}");
    assert_eq!(phases(&s).last(), Some(&"landed"), "{s:#?}");
    all_landed_under_command(&r.sim).await;
}

/// A decision that never comes (an inference of minutes): at the deadline the mission
/// fails with the reason and lands every drone, without waiting for the decision.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_policy_past_its_deadline_fails_the_mission_and_lands_every_drone() {
    let _one = ONE_AT_A_TIME.lock().await;
    let tmp = tempfile::tempdir().unwrap();
    let r = rig(config(tmp.path(), "")).await;
    let (policy, ticks) = faulty(20, Fault::Stall(Duration::from_secs(600)));
    let mission = fly_mission(
        &r.fleet,
        &r.cfg,
        r.arena.clone(),
        policy,
        MissionHandle::new(),
    );
    // Bounded far below the stall: the mission does not wait for the decision.
    let s = tokio::time::timeout(Duration::from_secs(60), mission)
        .await
        .expect("the mission ended without the stalled decision")
        .expect("the mission started");
    assert!(ticks.load(Ordering::SeqCst) > 20, "the stall was reached");
    assert_eq!(s.outcome, "failed", "{s:#?}");
    let error = s.error.as_deref().unwrap_or("");
    assert!(error.contains("deadline"), "{s:#?}");
    assert!(error.contains("decision_deadline_periods"), "{s:#?}");
    let p = phases(&s);
    assert_eq!(p[p.len() - 2..], ["landing", "failed"], "{p:?}");
    all_landed_under_command(&r.sim).await;
    assert!(r.fleet.running().is_none());
    r.fleet.close();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_landing_nobody_confirms_holds_the_fleet_until_an_operator_releases_it() {
    let _one = ONE_AT_A_TIME.lock().await;
    let tmp = tempfile::tempdir().unwrap();
    // Landing from 1.5 m takes seconds; the land timeout is half of one.
    let mut cfg = config(tmp.path(), "land_timeout_s = 0.5");
    cfg.altitude_m = 1.5;
    cfg.max_duration_s = 1.0;
    let r = rig(cfg).await;
    let s = fly_mission(
        &r.fleet,
        &r.cfg,
        r.arena.clone(),
        apf(),
        MissionHandle::new(),
    )
    .await
    .unwrap();
    assert_eq!(phases(&s).last(), Some(&"landing_timeout"), "{s:#?}");
    let hold = r.fleet.landing_hold().expect("a hold");
    assert!(hold.contains("not confirmed"), "{hold}");
    // Nothing takes off, no mission starts.
    assert!(matches!(
        r.fleet.takeoff(None, 0.5),
        Err(Refusal::LandingUnconfirmed(_))
    ));
    let again = fly_mission(
        &r.fleet,
        &r.cfg,
        r.arena.clone(),
        apf(),
        MissionHandle::new(),
    )
    .await;
    assert!(
        matches!(
            again,
            Err(GatewayError::Refused(Refusal::LandingUnconfirmed(_)))
        ),
        "{:?}",
        again.map(|s| s.outcome)
    );
    // They did land in the end, under command; released, the fleet flies again.
    all_landed_under_command(&r.sim).await;
    r.fleet.release_landing_hold().unwrap();
    assert_eq!(r.fleet.landing_hold(), None);
    assert!(r.fleet.takeoff(None, 0.5).is_ok());
    until(Duration::from_secs(10), "airborne again", || {
        r.sim.report().iter().all(|v| v.z_m > 0.3)
    })
    .await;
    r.fleet.land(None).unwrap();
    all_landed_under_command(&r.sim).await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn an_emergency_stop_either_refuses_a_start_or_stops_the_mission_it_races() {
    let _one = ONE_AT_A_TIME.lock().await;
    let tmp = tempfile::tempdir().unwrap();
    let r = rig(config(tmp.path(), "")).await;
    // Before the start: the start is refused and nothing takes off.
    r.fleet.emergency_stop();
    let refused = fly_mission(
        &r.fleet,
        &r.cfg,
        r.arena.clone(),
        apf(),
        MissionHandle::new(),
    )
    .await;
    assert!(
        matches!(
            refused,
            Err(GatewayError::Refused(Refusal::EmergencyStopLatched))
        ),
        "{:?}",
        refused.map(|s| s.outcome)
    );
    assert_eq!(
        r.fleet.takeoff(None, 0.5),
        Err(Refusal::EmergencyStopLatched)
    );
    r.fleet.release_emergency_stop().unwrap();
    // Between the claim and the flight: the mission ends emergency-stopped, unflown.
    let handle = MissionHandle::with_id("raced");
    let slot = r.fleet.begin_mission("raced", &handle).unwrap();
    r.fleet.emergency_stop();
    let (s, top) = highest_while(
        &r.sim,
        dacoop::gateway::supervise(slot, r.cfg.clone(), r.arena.clone(), apf()),
    )
    .await;
    assert!(s.emergency_stopped, "{s:#?}");
    assert_eq!(phases(&s).last(), Some(&"emergency_stopped"), "{s:#?}");
    assert!(!phases(&s).contains(&"taking_off"), "{s:#?}");
    assert!(top < 0.05, "something took off ({top} m)");
    assert!(r.sim.report().iter().all(|v| !v.armed));
    // While the stopped mission is still registered the latch holds; after, it releases.
    assert!(r.fleet.running().is_none());
    r.fleet.release_emergency_stop().unwrap();
}
