//! The vehicle's word wins over the gateway's commands. Each mission flies the loopback
//! simulated fleet over real sockets (two PX4s and a Crazyflie pursuing, a PX4 evader);
//! mid-pursuit a vehicle acts on its own (its safety pilot's RC mode switch, a failsafe
//! of its own) or the gateway freezes, and the tests check on the simulated vehicles
//! themselves what the gateway did next: nothing more to the vehicle that left its hands,
//! the rest landed under command, and no takeoff of it behind anyone's back.

mod common;

use std::path::Path;
use std::sync::Arc;
use std::time::{Duration, Instant};

use common::{apf, until};
use dacoop::arena::Arena;
use dacoop::gateway::config::GatewayConfig;
use dacoop::gateway::{fly_mission, Fleet, GatewayError, MissionHandle, Phase, Refusal};
use dacoop::link::TakeoverKind;
use dacoop::sim::fleet::{SimFleet, VehicleFault};

/// Missions run one at a time: each is a real-time flight of seven simulated components.
static ONE_AT_A_TIME: tokio::sync::Mutex<()> = tokio::sync::Mutex::const_new(());

/// MAVLink command ids the gateway must not send a vehicle that left its hands.
const SET_MODE: u32 = 176;
const ARM_DISARM: u32 = 400;
const NAV_LAND: u32 = 21;
const NAV_TAKEOFF: u32 = 22;

fn config(dir: &Path, safety: &str) -> GatewayConfig {
    let text = common::four_drone_config(dir, safety);
    GatewayConfig::parse(&text, Path::new("test.toml")).expect("test config")
}

struct Rig {
    sim: Arc<SimFleet>,
    fleet: Arc<Fleet>,
    cfg: GatewayConfig,
    arena: Arc<Arena>,
    /// Keeps the simulated fleet's own runtime (and thread) alive.
    _sim_rt: Option<SimRuntime>,
}

/// The simulated fleet on a runtime and thread of its own, so that the gateway's runtime
/// can be frozen while the vehicles fly on (as a stopped gateway process would be).
struct SimRuntime {
    stop: Option<tokio::sync::oneshot::Sender<()>>,
    thread: Option<std::thread::JoinHandle<()>>,
}

impl Drop for SimRuntime {
    fn drop(&mut self) {
        if let Some(s) = self.stop.take() {
            let _ = s.send(());
        }
        if let Some(t) = self.thread.take() {
            let _ = t.join();
        }
    }
}

async fn rig(cfg: GatewayConfig, own_runtime: bool) -> Rig {
    let arena = Arc::new(Arena::load(&cfg.arena).unwrap());
    let (sim, cfg, sim_rt) = if own_runtime {
        let (tx, rx) = std::sync::mpsc::channel();
        let (stop, stopped) = tokio::sync::oneshot::channel::<()>();
        let (c, a) = (cfg.clone(), arena.clone());
        let thread = std::thread::spawn(move || {
            let rt = tokio::runtime::Builder::new_multi_thread()
                .worker_threads(1)
                .enable_all()
                .build()
                .expect("sim runtime");
            rt.block_on(async move {
                let (sim, cfg) = dacoop::loopback::start(&c, &a, true)
                    .await
                    .expect("simulated fleet");
                let sim = Arc::new(sim);
                tx.send((sim.clone(), cfg)).expect("hand over the sim");
                let _ = stopped.await;
                drop(sim);
            });
        });
        let (sim, cfg) = rx.recv().expect("the simulated fleet started");
        let rt = SimRuntime {
            stop: Some(stop),
            thread: Some(thread),
        };
        (sim, cfg, Some(rt))
    } else {
        let (sim, cfg) = dacoop::loopback::start(&cfg, &arena, true)
            .await
            .expect("simulated fleet");
        (Arc::new(sim), cfg, None)
    };
    let fleet = Fleet::connect(&cfg).await.expect("fleet");
    Rig {
        sim,
        fleet,
        cfg,
        arena,
        _sim_rt: sim_rt,
    }
}

/// Starts a mission and waits until it has pursued for a few ticks.
async fn pursuing(
    r: &Rig,
) -> (
    tokio::task::JoinHandle<dacoop::gateway::MissionSummary>,
    MissionHandle,
) {
    let handle = MissionHandle::new();
    let (fleet, cfg, arena, h) = (
        r.fleet.clone(),
        r.cfg.clone(),
        r.arena.clone(),
        handle.clone(),
    );
    let mission = tokio::spawn(async move {
        fly_mission(&fleet, &cfg, arena, apf(), h)
            .await
            .expect("the mission started")
    });
    until(Duration::from_secs(40), "the pursuit", || {
        handle.state().phase == Phase::Pursuing
    })
    .await;
    // A second of pursuit: every drone is flying under the gateway's setpoints.
    let t = Instant::now();
    until(Duration::from_secs(5), "a second of pursuit", || {
        t.elapsed() > Duration::from_secs(1)
    })
    .await;
    (mission, handle)
}

/// The named vehicles are on the ground, motors off, with none of their own failsafes.
async fn landed_under_command(sim: &SimFleet, names: &[&str]) {
    until(Duration::from_secs(20), "down and disarmed", || {
        sim.report()
            .iter()
            .filter(|v| names.contains(&v.name.as_str()))
            .all(|v| v.z_m < 0.05 && !v.armed)
    })
    .await;
    for v in sim
        .report()
        .iter()
        .filter(|v| names.contains(&v.name.as_str()))
    {
        assert!(v.failsafes.is_empty(), "{v:?}");
        assert!(!v.emergency_stopped, "{v:?}");
    }
}

/// Commands the vehicle received after `since`, by id.
fn commands_after(sim: &SimFleet, name: &str, since: Instant) -> Vec<u32> {
    sim.mav(name)
        .expect("a MAVLink vehicle")
        .observed()
        .commands
        .iter()
        .filter(|(_, _, at)| *at > since)
        .map(|(id, _, _)| *id)
        .collect()
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_safety_pilots_takeover_ends_the_mission_and_the_pilot_gets_nothing_more() {
    let _one = ONE_AT_A_TIME.lock().await;
    let tmp = tempfile::tempdir().unwrap();
    let r = rig(config(tmp.path(), ""), false).await;
    let (mission, handle) = pursuing(&r).await;
    assert!(r.sim.vehicle_fault("p1", VehicleFault::PilotTakeover));
    let took = r
        .sim
        .mav("p1")
        .unwrap()
        .observed()
        .pilot_takeover_at
        .unwrap();
    let z_taken = r.sim.mav("p1").unwrap().position().z;
    let s = mission.await.unwrap();
    assert_eq!(s.outcome, "vehicle_lost", "{s:#?}");
    let reason = s.reason.clone().unwrap_or_default();
    assert!(
        reason.contains("p1") && reason.contains("pilot_takeover") && reason.contains("POSCTL"),
        "{reason}"
    );
    let p1 = s.drones.iter().find(|d| d.name == "p1").unwrap();
    let t = p1
        .link
        .as_ref()
        .and_then(|l| l.takeover.clone())
        .expect("takeover");
    assert_eq!(t.kind, TakeoverKind::PilotTakeover);
    assert_eq!(handle.state().phase, Phase::Landed, "{s:#?}");
    // Everyone else landed under command; p1 is the pilot's, still in the air, POSCTL.
    landed_under_command(&r.sim, &["p2", "p3", "evader"]).await;
    let o = r.sim.mav("p1").unwrap().observed();
    assert_eq!(o.mode, "POSCTL");
    let z = r.sim.mav("p1").unwrap().position().z;
    assert!(
        o.armed && z > 0.2 && (z - z_taken).abs() < 0.15,
        "held at {z_taken:.2} m, now {z:.2} m: {o:?}"
    );
    // Not even a land, a mode change or an arm after the switch; and its setpoints
    // stopped within two control periods of its first heartbeat in POSCTL.
    let cmds = commands_after(&r.sim, "p1", took);
    assert!(
        !cmds
            .iter()
            .any(|c| [SET_MODE, ARM_DISARM, NAV_LAND, NAV_TAKEOFF].contains(c)),
        "{cmds:?}"
    );
    let (mode, told) = o.mode_told.clone().unwrap();
    assert_eq!(mode, "POSCTL");
    let last = o.last_setpoint_at.unwrap();
    let period = r.cfg.period();
    assert!(
        last <= told + period * 2 + Duration::from_millis(50),
        "setpoints went on {:?} after the vehicle said POSCTL",
        last.saturating_duration_since(told)
    );
    // The recording says so.
    let lines = dacoop::record::read(s.recording.as_ref().unwrap()).unwrap();
    let ev = lines
        .iter()
        .find(|l| l["event"] == "vehicle_lost")
        .expect("a vehicle_lost event");
    assert_eq!(ev["detail"]["drone"], "p1");
    assert_eq!(ev["detail"]["kind"], "pilot_takeover");

    // The fleet holds it: no takeoff of all, no mission start, while p1 is lost.
    let lost = r.fleet.lost("p1").expect("p1 lost to the mission");
    assert_eq!(lost.kind, TakeoverKind::PilotTakeover);
    assert!(matches!(r.fleet.takeoff(None, 1.0), Err(Refusal::VehicleLost(m)) if m.contains("p1")));
    let again = fly_mission(
        &r.fleet,
        &r.cfg,
        r.arena.clone(),
        apf(),
        MissionHandle::new(),
    )
    .await;
    assert!(
        matches!(&again, Err(GatewayError::Refused(Refusal::VehicleLost(_)))),
        "{again:?}"
    );
    // Nothing of that went to p1 either.
    assert!(commands_after(&r.sim, "p1", took).is_empty());
    // An operator's takeoff of p1 alone gives it back to the gateway: OFFBOARD again.
    let asked = Instant::now();
    assert_eq!(
        r.fleet.takeoff(Some("p1"), 1.0).unwrap(),
        vec!["p1".to_string()]
    );
    assert!(r.fleet.lost("p1").is_none());
    until(
        Duration::from_secs(10),
        "p1 in OFFBOARD under the gateway",
        || r.sim.mav("p1").unwrap().observed().mode == "OFFBOARD",
    )
    .await;
    assert!(commands_after(&r.sim, "p1", asked).contains(&SET_MODE));
    r.fleet.land(Some("p1")).unwrap();
    landed_under_command(&r.sim, &["p1"]).await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_failsafe_of_the_vehicles_own_ends_the_mission_with_its_words() {
    let _one = ONE_AT_A_TIME.lock().await;
    let tmp = tempfile::tempdir().unwrap();
    let r = rig(config(tmp.path(), ""), false).await;
    let (mission, _) = pursuing(&r).await;
    assert!(r.sim.vehicle_fault("p2", VehicleFault::Failsafe));
    let s = mission.await.unwrap();
    assert_eq!(s.outcome, "vehicle_lost", "{s:#?}");
    let reason = s.reason.clone().unwrap_or_default();
    assert!(reason.contains("p2: failsafe: low battery"), "{reason}");
    assert!(reason.contains("AUTO.LAND"), "{reason}");
    landed_under_command(&r.sim, &["p1", "p3", "evader"]).await;
    // p2 landed itself, by its own failsafe, and was never told to do anything else.
    until(Duration::from_secs(20), "p2 down by itself", || {
        let o = r.sim.mav("p2").unwrap().observed();
        !o.armed && r.sim.mav("p2").unwrap().position().z < 0.05
    })
    .await;
    let failsafe_at = r.sim.mav("p2").unwrap().observed().failsafe_at.unwrap();
    let cmds = commands_after(&r.sim, "p2", failsafe_at);
    assert!(
        !cmds
            .iter()
            .any(|c| [SET_MODE, ARM_DISARM, NAV_TAKEOFF].contains(c)),
        "{cmds:?}"
    );
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn with_on_vehicle_lost_continue_the_pursuit_flies_on_without_it() {
    let _one = ONE_AT_A_TIME.lock().await;
    let tmp = tempfile::tempdir().unwrap();
    let r = rig(config(tmp.path(), "on_vehicle_lost = \"continue\""), false).await;
    let (mission, handle) = pursuing(&r).await;
    assert!(r.sim.vehicle_fault("p1", VehicleFault::PilotTakeover));
    until(Duration::from_secs(5), "p1 lost to the mission", || {
        r.fleet.lost("p1").is_some()
    })
    .await;
    // The others fly on: their setpoints keep coming, p1's have stopped.
    let count = |n: &str| r.sim.mav(n).unwrap().observed().setpoints;
    let (p1, p2) = (count("p1"), count("p2"));
    until(Duration::from_secs(5), "p2's setpoints go on", || {
        count("p2") > p2 + 10
    })
    .await;
    assert!(count("p1") <= p1 + 1, "p1 still commanded");
    assert!(!handle.state().phase.is_terminal() || handle.state().phase == Phase::Hovering);
    handle.abort();
    let s = mission.await.unwrap();
    assert_eq!(s.outcome, "aborted", "{s:#?}");
    let p1s = s.drones.iter().find(|d| d.name == "p1").unwrap();
    assert!(
        p1s.final_status.starts_with("lost: pilot_takeover"),
        "{p1s:?}"
    );
    landed_under_command(&r.sim, &["p2", "p3", "evader"]).await;
    assert_eq!(r.sim.mav("p1").unwrap().observed().mode, "POSCTL");
}

/// A gateway frozen for 1.5 s mid-pursuit (here: its whole runtime blocked, the fleet
/// flying on in a runtime of its own): the PX4s' offboard-loss failsafe fires. When the
/// gateway comes back it sends nothing from before the freeze, ends the mission
/// `gateway_stalled`, and puts no vehicle back into OFFBOARD or back in the air.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_gateway_frozen_mid_pursuit_ends_the_mission_and_retakes_no_vehicle() {
    let _one = ONE_AT_A_TIME.lock().await;
    let tmp = tempfile::tempdir().unwrap();
    let r = rig(config(tmp.path(), ""), true).await;
    let (mission, _) = pursuing(&r).await;
    // Freeze both of the gateway's workers at once.
    let frozen = Instant::now();
    let gate = Arc::new(std::sync::Barrier::new(2));
    let freezes: Vec<_> = (0..2)
        .map(|_| {
            let g = gate.clone();
            tokio::spawn(async move {
                g.wait();
                std::thread::sleep(Duration::from_millis(1500));
            })
        })
        .collect();
    for f in freezes {
        f.await.unwrap();
    }
    let s = mission.await.unwrap();
    assert_eq!(s.outcome, "gateway_stalled", "{s:#?}");
    let reason = s.reason.clone().unwrap_or_default();
    assert!(
        reason.contains("stalled for 1.") && reason.contains("stall_periods"),
        "{reason}"
    );
    // Every PX4 failsafed meanwhile (offboard loss): none was put back into OFFBOARD,
    // re-armed or taken off again after the freeze.
    for n in ["p1", "p2", "evader"] {
        let o = r.sim.mav(n).unwrap().observed();
        assert!(o.failsafe_at.is_some_and(|t| t > frozen), "{n}: {o:?}");
        let cmds = commands_after(&r.sim, n, frozen);
        assert!(
            !cmds
                .iter()
                .any(|c| [SET_MODE, ARM_DISARM, NAV_TAKEOFF].contains(c)),
            "{n}: {cmds:?}"
        );
        let d = s.drones.iter().find(|d| d.name == n).unwrap();
        let t = d.link.as_ref().and_then(|l| l.takeover.clone());
        assert!(
            t.as_ref().is_some_and(|t| t.reason.starts_with("failsafe")),
            "{n}: {t:?}"
        );
    }
    // All come down (the PX4s by their own failsafe, the Crazyflie under command).
    until(Duration::from_secs(20), "every vehicle down", || {
        r.sim.report().iter().all(|v| v.z_m < 0.05 && !v.armed)
    })
    .await;
    landed_under_command(&r.sim, &["p3"]).await;
}

/// The Crazyflie's supervisor is its word: locked in flight (the watchdog or a stop cut
/// its motors; a Crazyflie has no RC for a pilot to take it), it is lost to the mission
/// and the gateway sends it nothing more, not even the landing the rest get.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_crazyflie_whose_supervisor_locked_is_lost_and_sent_nothing_more() {
    let _one = ONE_AT_A_TIME.lock().await;
    let tmp = tempfile::tempdir().unwrap();
    let r = rig(config(tmp.path(), ""), false).await;
    let (mission, _) = pursuing(&r).await;
    let p3 = || {
        r.sim
            .report()
            .into_iter()
            .find(|v| v.name == "p3")
            .expect("p3")
    };
    assert!(r.sim.vehicle_fault("p3", VehicleFault::PilotTakeover));
    let s = mission.await.unwrap();
    assert_eq!(s.outcome, "vehicle_lost", "{s:#?}");
    let reason = s.reason.clone().unwrap_or_default();
    assert!(
        reason.contains("p3: motors cut") && reason.contains("locked"),
        "{reason}"
    );
    landed_under_command(&r.sim, &["p1", "p2", "evader"]).await;
    assert_eq!(
        r.fleet.lost("p3").map(|t| t.kind),
        Some(TakeoverKind::MotorsCut)
    );
    // Over the next second, not one setpoint: neither the mission's nor the watchdog's.
    let before = p3().setpoints_rx;
    let t = Instant::now();
    until(Duration::from_secs(3), "a second", || {
        t.elapsed() > Duration::from_secs(1)
    })
    .await;
    assert_eq!(p3().setpoints_rx, before, "{:?}", p3());
    assert!(matches!(r.fleet.takeoff(None, 1.0), Err(Refusal::VehicleLost(m)) if m.contains("p3")));
}

/// Issue 33, build item 7: a Crazyflie whose battery runs low in flight (below `[safety]
/// land_battery_v`, 3.1 V by default) is landed by the gateway and lost to the mission
/// (reason `battery`); the rest land under command, and it cannot be taken off again on
/// that battery (the pre-flight check holds it).
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_crazyflie_running_low_in_flight_is_landed_and_lost_to_the_mission() {
    let _one = ONE_AT_A_TIME.lock().await;
    let tmp = tempfile::tempdir().unwrap();
    let r = rig(config(tmp.path(), ""), false).await;
    let (mission, _) = pursuing(&r).await;
    assert!(r.sim.vehicle_fault("p3", VehicleFault::BatteryV(3.0)));
    let s = mission.await.unwrap();
    assert_eq!(s.outcome, "vehicle_lost", "{s:#?}");
    let reason = s.reason.clone().unwrap_or_default();
    assert!(
        reason.contains("p3: battery") && reason.contains("land_battery_v 3.10 V"),
        "{reason}"
    );
    assert_eq!(
        r.fleet.lost("p3").map(|t| t.kind),
        Some(TakeoverKind::Battery)
    );
    // Landed, every one of them, p3 by the gateway's own Land: no motor cut, no failsafe.
    landed_under_command(&r.sim, &["p1", "p2", "p3", "evader"]).await;
    let refused = r.fleet.takeoff(Some("p3"), 1.0);
    assert!(
        matches!(&refused, Err(Refusal::PreflightFailed(m)) if m.contains("p3: battery")),
        "{refused:?}"
    );
}
