//! The gateway's CRTP link against the simulated Crazyflie over real UDP on 127.0.0.1:
//! takeoff, velocity flight, landing, emergency stop, the commander and emergency-stop
//! watchdogs, link loss, packet loss and hostile datagrams; and landings confirmed by
//! the Crazyflie's own supervisor state, not by the command sent.

use std::net::SocketAddr;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::time::{Duration, Instant};

use dacoop::frames::Arena3;
use dacoop::link::crtp::packet;
use dacoop::link::crtp::CrtpLink;
use dacoop::link::{Command, DroneLink, LinkOptions};
use dacoop::sim::crazyflie::{SimCf, SimCfOptions};
use dacoop::sim::{BodyState, Registry};
use rand::{Rng, SeedableRng};
use tokio::net::UdpSocket;

const NAME: &str = "cf1";

fn any_port() -> SocketAddr {
    SocketAddr::from(([127, 0, 0, 1], 0))
}

/// Polls `cond` every 10 ms until it holds or `timeout` passes.
async fn wait_for(timeout: Duration, mut cond: impl FnMut() -> bool) -> bool {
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

struct Rig {
    sim: SimCf,
    link: Arc<CrtpLink>,
    registry: Registry,
    mocap: tokio::task::JoinHandle<()>,
    /// Whether the gateway's mocap loop forwards poses.
    mocap_on: Arc<AtomicBool>,
}

impl Rig {
    async fn new(opts: LinkOptions, estop_watchdog: bool) -> Rig {
        Rig::with_mocap(opts, estop_watchdog, true).await
    }

    /// A rig whose gateway forwards mocap poses (`mocap`) or none at all (until
    /// `mocap_on` says otherwise).
    async fn with_mocap(opts: LinkOptions, estop_watchdog: bool, mocap: bool) -> Rig {
        let registry = Registry::new();
        let sim = SimCf::spawn(
            any_port(),
            SimCfOptions {
                name: NAME.into(),
                start: Arena3::new(0.5, 0.5, 0.0),
            },
            registry.clone(),
        )
        .await
        .expect("sim");
        let link = Arc::new(
            CrtpLink::connect(&sim.uri(), &opts)
                .await
                .expect("link")
                .with_estop_watchdog(estop_watchdog),
        );
        // The gateway's mocap loop: forward the true pose at 50 Hz.
        let (l, r) = (link.clone(), registry.clone());
        let mocap_on = Arc::new(AtomicBool::new(mocap));
        let on = mocap_on.clone();
        let mocap = tokio::spawn(async move {
            let mut tick = tokio::time::interval(Duration::from_millis(20));
            loop {
                tick.tick().await;
                if !on.load(Ordering::Relaxed) {
                    continue;
                }
                if let Some(b) = r.get(NAME) {
                    l.forward_pose(b.position, b.orientation, Instant::now());
                }
            }
        });
        Rig {
            sim,
            link,
            registry,
            mocap,
            mocap_on,
        }
    }

    fn body(&self) -> BodyState {
        self.registry.get(NAME).expect("registered")
    }

    async fn take_off(&self, altitude: f64) {
        self.link.command(Command::Takeoff { altitude });
        let ok = wait_for(Duration::from_secs(20), || {
            (self.body().position.z - altitude).abs() < 0.05
        })
        .await;
        assert!(ok, "never reached {altitude} m: {:?}", self.sim.status());
        assert!(self.body().armed);
    }
}

impl Drop for Rig {
    fn drop(&mut self) {
        self.mocap.abort();
        self.link.close();
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn takeoff_fly_and_land() {
    let rig = Rig::new(LinkOptions::default(), false).await;
    assert!(!rig.body().armed);
    rig.take_off(1.0).await;
    assert_eq!(rig.link.telemetry().mode, "hl-takeoff");
    assert!(rig.link.telemetry().connected, "{:?}", rig.link.telemetry());

    // East: +x.
    let start = rig.body().position;
    rig.link.command(Command::Velocity {
        velocity: Arena3::new(0.5, 0.0, 0.0),
        altitude: 1.0,
    });
    assert!(
        wait_for(Duration::from_secs(15), || rig.body().position.x
            > start.x + 0.6)
        .await,
        "{:?}",
        rig.sim.status()
    );
    let p = rig.body().position;
    assert!((p.y - start.y).abs() < 0.05, "{p:?}");
    assert!((p.z - 1.0).abs() < 0.15, "altitude held: {p:?}");
    assert_eq!(rig.sim.status().mode, "setpoint");
    assert_eq!(rig.link.telemetry().mode, "setpoint");

    // South: −y.
    let start = rig.body().position;
    rig.link.command(Command::Velocity {
        velocity: Arena3::new(0.0, -0.5, 0.0),
        altitude: 1.0,
    });
    assert!(
        wait_for(Duration::from_secs(15), || rig.body().position.y
            < start.y - 0.5)
        .await
    );

    rig.link.command(Command::Hover);
    assert!(wait_for(Duration::from_secs(5), || rig.body().velocity.norm() < 0.05).await);

    rig.link.command(Command::Land);
    assert!(
        wait_for(Duration::from_secs(20), || {
            let b = rig.body();
            b.position.z == 0.0 && !b.armed
        })
        .await,
        "did not land: {:?}",
        rig.sim.status()
    );
    assert_eq!(rig.sim.status().mode, "idle");
    // Confirmed by the Crazyflie's next supervisor report (one log period, 100 ms).
    assert!(
        wait_for(Duration::from_secs(1), || {
            let t = rig.link.telemetry();
            !t.armed && !t.airborne
        })
        .await,
        "{:?}",
        rig.link.telemetry()
    );
    let t = rig.link.telemetry();
    assert!(
        t.packets_in > 0 && t.packets_out > 50 && t.packets_dropped == 0,
        "{t:?}"
    );
    assert!(rig.sim.status().extpos_count > 10);
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn emergency_stop_cuts_the_motors_within_one_control_period() {
    let rig = Rig::new(LinkOptions::default(), false).await;
    rig.take_off(1.0).await;
    rig.link.command(Command::EmergencyStop);
    assert!(
        wait_for(Duration::from_secs(2), || rig
            .sim
            .status()
            .estop_at
            .is_some())
        .await
    );
    let s = rig.sim.status();
    let (arrived, off) = (s.estop_at.unwrap(), s.motors_off_at.expect("motors off"));
    assert!(off - arrived <= 0.1, "{arrived} -> {off}");
    assert!(!s.armed && s.emergency_stopped);
    // Disarmed once the Crazyflie itself says it is locked (its next log sample).
    assert!(
        wait_for(Duration::from_secs(1), || {
            let t = rig.link.telemetry();
            t.mode == "locked" && !t.armed
        })
        .await,
        "{:?}",
        rig.link.telemetry()
    );
    assert!(wait_for(Duration::from_secs(1), || !rig.body().armed).await);
    assert!(wait_for(Duration::from_secs(5), || rig.body().position.z == 0.0).await);
    // It stays stopped: a takeoff is refused.
    let before = rig.sim.status();
    rig.link.command(Command::Takeoff { altitude: 1.0 });
    // Wait until the takeoff has arrived (and been ignored) and 0.3 s of physics ran.
    assert!(
        wait_for(Duration::from_secs(3), || rig.sim.status().packets_ignored
            >= before.packets_ignored + 2)
        .await
    );
    let t = rig.sim.status().sim_time;
    assert!(
        wait_for(Duration::from_secs(3), || rig.sim.status().sim_time
            > t + 0.3)
        .await
    );
    assert_eq!(rig.body().position.z, 0.0);
    assert_eq!(rig.sim.status().mode, "emergency-stopped");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_commander_watchdog_levels_out_then_shuts_down() {
    let rig = Rig::new(LinkOptions::default(), false).await;
    rig.take_off(1.0).await;
    rig.link.command(Command::Velocity {
        velocity: Arena3::new(0.3, 0.0, 0.0),
        altitude: 1.0,
    });
    assert!(wait_for(Duration::from_secs(5), || rig.body().velocity.x > 0.25).await);
    rig.link.close();
    assert!(
        wait_for(Duration::from_secs(5), || rig.sim.status().mode
            == "level-out")
        .await,
        "{:?}",
        rig.sim.status()
    );
    let levelled = rig.sim.status();
    assert!(levelled.armed);
    // Levelled out: horizontal speed decays, height held.
    assert!(
        wait_for(Duration::from_secs(2), || {
            let s = rig.sim.status();
            s.velocity.x.abs() < 0.05 || !s.armed
        })
        .await
    );
    let s = rig.sim.status();
    assert!(
        (s.position.z - levelled.position.z).abs() < 0.1,
        "{s:?} vs {levelled:?}"
    );
    assert!(wait_for(Duration::from_secs(5), || !rig.sim.status().armed).await);
    let off = rig.sim.status().motors_off_at.expect("motors off");
    // Level-out begins 0.5 s after the last setpoint, shutdown at 2 s: 1.5 s later.
    let after = off - levelled.sim_time;
    assert!(
        (0.9..1.7).contains(&after),
        "motors off {after} s after level-out"
    );
    assert!(wait_for(Duration::from_secs(5), || rig.body().position.z == 0.0).await);
    assert!(!rig.sim.status().emergency_stopped);
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_estop_watchdog_trips_when_the_gateway_goes_quiet() {
    let rig = Rig::new(LinkOptions::default(), true).await;
    rig.take_off(0.8).await;
    assert!(
        !rig.sim.status().emergency_stopped,
        "refreshed while the link runs"
    );
    let t0 = rig.sim.status().sim_time;
    rig.link.close();
    assert!(
        wait_for(Duration::from_secs(5), || rig
            .sim
            .status()
            .emergency_stopped)
        .await
    );
    let at = rig.sim.status().estop_at.unwrap();
    assert!(at - t0 < 1.7, "tripped {}s after close", at - t0);
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_dead_drone_shows_as_disconnected_after_the_loss_timeout() {
    let opts = LinkOptions {
        loss_timeout: Duration::from_millis(800),
        ..LinkOptions::default()
    };
    let rig = Rig::new(opts, false).await;
    assert!(wait_for(Duration::from_secs(3), || rig.link.telemetry().connected).await);
    rig.sim.faults.set_dead(true);
    let died = Instant::now();
    assert!(wait_for(Duration::from_secs(5), || !rig.link.telemetry().connected).await);
    assert!(
        died.elapsed() >= Duration::from_millis(500),
        "{:?}",
        died.elapsed()
    );
    assert!(rig.link.telemetry().last_heard_s.unwrap() >= 0.7);
    // Revived, it is heard again.
    rig.sim.faults.set_dead(false);
    assert!(wait_for(Duration::from_secs(3), || rig.link.telemetry().connected).await);
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn twenty_percent_loss_and_latency_still_fly() {
    let rig = Rig::new(LinkOptions::default(), false).await;
    // One packet in five each way, evenly (random loss could now and then lose the
    // setpoints of a whole watchdog period, which the Crazyflie rightly answers by
    // levelling: a test of its own).
    rig.sim.faults.set_loss_every(5);
    rig.sim.faults.set_latency(Duration::from_millis(50));
    rig.take_off(1.0).await;
    let start = rig.body().position;
    rig.link.command(Command::Velocity {
        velocity: Arena3::new(0.0, 0.5, 0.0),
        altitude: 1.0,
    });
    assert!(
        wait_for(Duration::from_secs(15), || rig.body().position.y
            > start.y + 0.5)
        .await
    );
    assert!((rig.body().position.z - 1.0).abs() < 0.2);
    assert!(rig.link.telemetry().connected);
}

/// The layouts the sim parses, from cflib's struct formats: port, channel, type byte (none
/// on the typeless external-position channel) and the exact data length, type included.
const LAYOUTS: [(u8, u8, Option<u8>, usize); 14] = [
    (7, 0, Some(8), 17),  // velocity world <Bffff>
    (7, 0, Some(10), 17), // hover <Bffff>
    (7, 0, Some(0), 1),   // stop <B>
    (7, 1, Some(0), 5),   // notify setpoint stop <BI>
    (8, 0, Some(7), 15),  // takeoff 2 <BBff?f>
    (8, 0, Some(8), 15),  // land 2 <BBff?f>
    (8, 0, Some(3), 2),   // stop <BB>
    (8, 0, Some(12), 24), // go to 2 <BBBBfffff>
    (6, 0, None, 12),     // external position <fff>
    (6, 1, Some(3), 1),   // emergency stop <B>
    (6, 1, Some(4), 1),   // emergency-stop watchdog <B>
    (6, 1, Some(8), 29),  // external pose <Bfffffff>
    (9, 1, Some(3), 1),   // supervisor emergency stop <B>
    (9, 1, Some(4), 1),   // supervisor emergency-stop watchdog <B>
];

/// Datagrams a Crazyflie must drop. The random ones have a valid size (at most 31 bytes)
/// and the header and type byte of a layout the sim parses, with any other length, or a
/// packed-position payload that is not a whole number of 7-byte items: only the layout
/// parser can refuse them.
fn hostile(rng: &mut rand::rngs::StdRng) -> Vec<Vec<u8>> {
    let mut out = vec![vec![], vec![0u8; 200], vec![0x7C; 32]];
    let valid = packet::velocity_world(5.0, 5.0, 5.0, 0.0);
    for n in 1..valid.len() {
        out.push(valid[..n].to_vec()); // truncated setpoints
    }
    for _ in 0..300 {
        let (port, channel, kind, len) = if rng.random_bool(0.1) {
            (6, 2, None, 0) // packed external positions
        } else {
            LAYOUTS[rng.random_range(0..LAYOUTS.len())]
        };
        let n = loop {
            let n = rng.random_range(usize::from(kind.is_some())..=packet::MAX_DATA);
            let bad = if port == 6 && channel == 2 {
                n == 0 || n % 7 != 0
            } else {
                n != len
            };
            if bad {
                break n;
            }
        };
        let mut b = vec![packet::header(port, channel)];
        if rng.random_bool(0.3) {
            b[0] &= 0xF3; // crazyflie-link leaves the link bits 0; the decoder ignores them
        }
        b.extend((0..n).map(|_| rng.random::<u8>()));
        if let Some(k) = kind {
            b[1] = k;
        }
        out.push(b);
    }
    out
}

#[test]
fn hostile_datagrams_reach_the_layout_parser() {
    let mut rng = rand::rngs::StdRng::seed_from_u64(7);
    let junk = hostile(&mut rng);
    let mut by_layout = 0;
    for b in &junk {
        match packet::decode(b) {
            Err(packet::DecodeError::BadLength { .. } | packet::DecodeError::NoType { .. }) => {
                by_layout += 1
            }
            Err(packet::DecodeError::Empty | packet::DecodeError::TooLong { .. }) => {}
            Ok(p) => panic!("{b:02x?} decoded as {p:?}"),
        }
    }
    // All but the empty and the two over-long datagrams pass the size check.
    assert_eq!(by_layout, junk.len() - 3);
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn hostile_datagrams_are_counted_and_dropped_and_it_keeps_flying() {
    let rig = Rig::new(LinkOptions::default(), false).await;
    rig.take_off(1.0).await;
    rig.link.command(Command::Hover);
    let mut rng = rand::rngs::StdRng::seed_from_u64(7);
    let junk = hostile(&mut rng);
    let attacker = UdpSocket::bind(any_port()).await.unwrap();
    let before = rig.sim.status();
    let link_addr = SocketAddr::from(([127, 0, 0, 1], rig.link.local_addr().unwrap().port()));
    // Every one of them is malformed, and must be counted so (not ignored, not acted on).
    let base = before.packets_malformed;
    let mut sent = 0u64;
    // In batches, waiting for each to be counted: a burst would overflow the sockets'
    // receive buffers and the kernel, not our code, would drop the rest.
    for batch in junk.chunks(16) {
        for b in batch {
            attacker.send_to(b, rig.sim.addr).await.unwrap();
            attacker.send_to(b, link_addr).await.unwrap();
        }
        sent += batch.len() as u64;
        assert!(
            wait_for(Duration::from_secs(3), || rig
                .sim
                .status()
                .packets_malformed
                >= base + sent)
            .await,
            "sent {sent}: {:?}",
            rig.sim.status()
        );
        assert!(
            wait_for(Duration::from_secs(3), || rig
                .link
                .telemetry()
                .packets_dropped
                >= sent)
            .await,
            "sent {sent}: {:?}",
            rig.link.telemetry()
        );
    }
    // Still flying, under control, at altitude.
    // Let 0.3 s of physics run, so any setpoint slipped in would show.
    let t = rig.sim.status().sim_time;
    assert!(
        wait_for(Duration::from_secs(3), || rig.sim.status().sim_time
            > t + 0.3)
        .await
    );
    let s = rig.sim.status();
    assert!(s.armed && !s.emergency_stopped, "{s:?}");
    assert!(
        (rig.body().position.z - 1.0).abs() < 0.1,
        "{:?}",
        rig.body()
    );
    assert!(rig.body().velocity.norm() < 0.2);
    assert!(rig.link.telemetry().connected);
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_link_counts_malformed_packets_from_its_drone() {
    // A bare socket plays the drone.
    let drone = UdpSocket::bind(any_port()).await.unwrap();
    let uri = format!("udp://{}", drone.local_addr().unwrap());
    let link = CrtpLink::connect(&uri, &LinkOptions::default())
        .await
        .unwrap();
    let mut buf = [0u8; 64];
    let (n, from) = tokio::time::timeout(Duration::from_secs(2), drone.recv_from(&mut buf))
        .await
        .expect("the link probes")
        .unwrap();
    assert_eq!(&buf[..n], &[0xFF], "cflib's null probe first");
    assert!(!link.telemetry().connected);
    drone.send_to(&[0u8; 40], from).await.unwrap();
    drone.send_to(&[], from).await.unwrap();
    drone.send_to(&[0xFC], from).await.unwrap();
    assert!(wait_for(Duration::from_secs(2), || link.telemetry().packets_in == 1).await);
    let t = link.telemetry();
    assert!(t.connected && t.last_heard_s.is_some());
    assert!(t.packets_dropped >= 1, "{t:?}");
    link.close();
}

/// Regression (issue 22, reproduction 5): with its mocap stale, 0.2 s after a land command
/// the link reported "armed: false, airborne: false" while the Crazyflie was still at
/// 0.157 m: it inferred both from the last command sent. Now only the Crazyflie's own
/// supervisor state (or fresh mocap) says it is down.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn without_mocap_a_landing_is_confirmed_by_the_crazyflies_supervisor_not_the_command() {
    landing_confirmed_by_the_supervisor(false).await;
}

/// The same with mocap that goes stale: forwarded through the takeoff, silent from the
/// land command on (stale one second into the three-second descent).
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn with_mocap_gone_stale_a_landing_is_confirmed_by_the_crazyflies_supervisor() {
    landing_confirmed_by_the_supervisor(true).await;
}

/// Takes off (with mocap forwarded if `mocap_until_land`), lands with no mocap
/// forwarded, and checks the link never says landed while the Crazyflie is above 5 cm,
/// and does once it is down.
async fn landing_confirmed_by_the_supervisor(mocap_until_land: bool) {
    let rig = Rig::with_mocap(LinkOptions::default(), false, mocap_until_land).await;
    // The log session is up: the Crazyflie's own report (its battery) arrives.
    assert!(
        wait_for(Duration::from_secs(20), || rig
            .link
            .telemetry()
            .battery_v
            .is_some())
        .await,
        "no supervisor report: {:?}",
        rig.link.telemetry()
    );
    let t = rig.link.telemetry();
    assert!(
        !t.armed && !t.airborne,
        "on the ground before takeoff: {t:?}"
    );
    rig.take_off(1.0).await;
    assert!(
        wait_for(Duration::from_secs(2), || {
            let t = rig.link.telemetry();
            t.armed && t.airborne
        })
        .await,
        "{:?}",
        rig.link.telemetry()
    );
    rig.mocap_on.store(false, Ordering::Relaxed);
    rig.link.command(Command::Land);
    let landing = Instant::now();
    let mut at_200ms = None;
    let mut samples = 0;
    loop {
        let before = rig.body().position.z;
        let t = rig.link.telemetry();
        let after = rig.body().position.z;
        if after <= 0.05 {
            break;
        }
        assert!(
            t.armed && t.airborne,
            "the link says landed {:?} after the land command with the Crazyflie at {before:.3}..{after:.3} m: {t:?}",
            landing.elapsed()
        );
        if at_200ms.is_none() && landing.elapsed() >= Duration::from_millis(200) {
            at_200ms = Some(after);
        }
        samples += 1;
        assert!(
            landing.elapsed() < Duration::from_secs(20),
            "never landed: {:?}",
            rig.sim.status()
        );
        tokio::time::sleep(Duration::from_millis(10)).await;
    }
    assert!(
        at_200ms.is_some_and(|z| z > 0.05),
        "checked 0.2 s after the land command: {at_200ms:?}"
    );
    assert!(samples > 50, "only {samples} samples while descending");
    // Down: once its supervisor says neither armed nor flying, the link says so.
    assert!(
        wait_for(Duration::from_secs(3), || {
            let t = rig.link.telemetry();
            !t.armed && !t.airborne
        })
        .await,
        "{:?} {:?}",
        rig.link.telemetry(),
        rig.sim.status()
    );
    let s = rig.sim.status();
    assert!(!s.armed && s.position.z == 0.0, "{s:?}");
    assert_eq!(s.supervisor_info & 0x12, 0, "{s:?}");
}

/// With neither a supervisor report nor mocap (a drone that answers only the link echo,
/// as firmware without the log subsystem would), a landing is never confirmed: the link
/// keeps the unsafe "armed, airborne" after a flight was commanded.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn with_no_word_from_the_vehicle_a_land_command_is_not_a_landing() {
    let drone = UdpSocket::bind(any_port()).await.unwrap();
    let uri = format!("udp://{}", drone.local_addr().unwrap());
    let link = CrtpLink::connect(&uri, &LinkOptions::default())
        .await
        .unwrap();
    // The drone answers echoes only.
    let echo = tokio::spawn(async move {
        let mut buf = [0u8; 64];
        while let Ok((n, from)) = drone.recv_from(&mut buf).await {
            if buf[..n] == packet::link_echo()[..] {
                let _ = drone.send_to(&buf[..n], from).await;
            }
        }
    });
    assert!(wait_for(Duration::from_secs(3), || link.telemetry().connected).await);
    let t = link.telemetry();
    assert!(!t.armed && !t.airborne, "never flown: {t:?}");
    link.command(Command::Takeoff { altitude: 1.0 });
    link.command(Command::Land);
    let t0 = Instant::now();
    while t0.elapsed() < Duration::from_millis(600) {
        let t = link.telemetry();
        assert!(t.connected && t.armed && t.airborne, "{t:?}");
        tokio::time::sleep(Duration::from_millis(20)).await;
    }
    echo.abort();
    link.close();
}
