//! MavlinkLink against the simulated MAVLink vehicle over real loopback UDP, PX4 and
//! ArduPilot flavours: takeoff, the offboard handshake order, velocity in the arena frame,
//! land, kill, offboard loss, a dead vehicle, packet loss and hostile datagrams.

use std::net::SocketAddr;
use std::time::{Duration, Instant};

use dacoop::frames::Arena3;
use dacoop::link::mavlink::MavlinkLink;
use dacoop::link::{Command, DroneLink, LinkOptions};
use dacoop::sim::px4::{SimMav, SimMavOptions, SimMavTuning};
use dacoop::sim::{BodyState, Registry};

const NAME: &str = "mav1";
const ALT: f64 = 1.0;

fn any_port() -> SocketAddr {
    "127.0.0.1:0".parse().expect("address")
}

fn options(ardupilot: bool, start: Arena3) -> SimMavOptions {
    SimMavOptions {
        name: NAME.into(),
        system_id: 1,
        start,
        ardupilot,
    }
}

/// Polls `cond` every 10 ms until it holds or `timeout` passes; returns whether it held.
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

fn body(reg: &Registry) -> BodyState {
    reg.get(NAME).expect("vehicle in the registry")
}

struct Rig {
    reg: Registry,
    sim: SimMav,
    link: MavlinkLink,
}

/// `loss_every`: drop every n-th packet each way (0: none); see `Faults::set_loss_every`.
async fn rig(ardupilot: bool, start: Arena3, loss_every: u32, opts: LinkOptions) -> Rig {
    let reg = Registry::new();
    let sim = SimMav::spawn(any_port(), options(ardupilot, start), reg.clone())
        .await
        .expect("sim");
    sim.faults.set_loss_every(loss_every);
    let link = MavlinkLink::connect(&format!("udpout:{}", sim.addr), &opts)
        .await
        .expect("link");
    assert!(
        wait_until(Duration::from_secs(5), || link.telemetry().connected).await,
        "never heard the vehicle"
    );
    Rig { reg, sim, link }
}

async fn take_off(r: &Rig) {
    r.link.command(Command::Takeoff { altitude: ALT });
    let reg = r.reg.clone();
    assert!(
        wait_until(Duration::from_secs(20), || body(&reg).position.z
            > ALT - 0.1)
        .await,
        "did not reach altitude: {:?} {:?}",
        body(&r.reg),
        r.link.telemetry()
    );
}

async fn fly_and_check_direction(r: &Rig, v: Arena3) {
    let p0 = body(&r.reg).position;
    r.link.command(Command::Velocity {
        velocity: v,
        altitude: ALT,
    });
    let reg = r.reg.clone();
    let moved = wait_until(Duration::from_secs(15), || {
        let p = body(&reg).position;
        (p.x - p0.x) * v.x + (p.y - p0.y) * v.y > 0.4 * v.norm()
    })
    .await;
    let p = body(&r.reg).position;
    assert!(moved, "did not move along {v:?}: from {p0:?} to {p:?}");
    // Sideways drift stays small: the north/east axes were not swapped or mirrored.
    let along = ((p.x - p0.x) * v.x + (p.y - p0.y) * v.y) / v.norm();
    let side = ((p.x - p0.x) * v.y - (p.y - p0.y) * v.x).abs() / v.norm();
    assert!(
        side < 0.2 * along.max(0.4),
        "drifted sideways {side} vs {along}"
    );
    assert!((p.z - ALT).abs() < 0.3, "altitude not held: {p:?}");
}

async fn land(r: &Rig) {
    r.link.command(Command::Land);
    let reg = r.reg.clone();
    assert!(
        wait_until(Duration::from_secs(20), || {
            let b = body(&reg);
            !b.armed && b.position.z <= 0.01
        })
        .await,
        "did not land and disarm: {:?}",
        body(&r.reg)
    );
    assert!(
        wait_until(Duration::from_secs(3), || !r.link.telemetry().armed).await,
        "telemetry still armed"
    );
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn px4_streams_before_offboard_takes_off_flies_the_arena_frame_and_lands() {
    let r = rig(false, Arena3::new(1.0, 2.0, 0.0), 0, LinkOptions::default()).await;
    assert_eq!(r.link.telemetry().mode, "AUTO.LOITER");
    take_off(&r).await;
    let obs = r.sim.observed();
    let first = obs.first_setpoint_at.expect("setpoints streamed");
    let asked = obs.offboard_requested_at.expect("OFFBOARD requested");
    assert!(
        asked >= first + Duration::from_millis(900),
        "OFFBOARD asked {:?} after the first setpoint",
        asked - first
    );
    assert_eq!(
        obs.offboard_rejected, 0,
        "asked before setpoints were fresh"
    );
    let armed_at = obs.arm_requested_at.expect("arm requested");
    assert!(armed_at >= asked);
    assert_eq!(obs.type_masks, vec![0x09C7]);
    let t = r.link.telemetry();
    assert!(t.armed && t.mode == "OFFBOARD", "{t:?}");
    assert!(
        wait_until(Duration::from_secs(3), || r.link.telemetry().airborne).await,
        "never airborne"
    );
    assert!(t.battery_v.is_some_and(|v| v > 10.0), "{t:?}");

    // East is arena +x; the vehicle must see it as NED +y.
    fly_and_check_direction(&r, Arena3::new(0.5, 0.0, 0.0)).await;
    let sp = r.sim.observed().last_setpoint.expect("setpoint");
    assert!(
        (sp.ned[1] - 0.5).abs() < 1e-6 && sp.ned[0].abs() < 1e-6,
        "{sp:?}"
    );
    // North is arena +y, NED +x.
    fly_and_check_direction(&r, Arena3::new(0.0, 0.5, 0.0)).await;
    let sp = r.sim.observed().last_setpoint.expect("setpoint");
    assert!(
        (sp.ned[0] - 0.5).abs() < 1e-6 && sp.ned[1].abs() < 1e-6,
        "{sp:?}"
    );

    // Poses are forwarded as VISION_POSITION_ESTIMATE.
    let before = r.sim.observed().vision_estimates;
    for _ in 0..5 {
        r.link
            .forward_pose(body(&r.reg).position, [0.0, 0.0, 0.0, 1.0], Instant::now());
    }
    assert!(
        wait_until(Duration::from_secs(2), || r.sim.observed().vision_estimates
            >= before + 5)
        .await
    );

    land(&r).await;
    assert!(r.link.telemetry().packets_out > 50);
    r.link.close();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn ardupilot_guided_takeoff_velocity_and_land() {
    let r = rig(true, Arena3::new(-1.0, 0.5, 0.0), 0, LinkOptions::default()).await;
    assert_eq!(r.link.telemetry().mode, "STABILIZE");
    take_off(&r).await;
    let obs = r.sim.observed();
    let takeoff = obs
        .commands
        .iter()
        .find(|(c, _, _)| *c == 22)
        .expect("NAV_TAKEOFF sent");
    assert!((takeoff.1[6] - ALT as f32).abs() < 1e-6);
    assert_eq!(r.link.telemetry().mode, "GUIDED");
    fly_and_check_direction(&r, Arena3::new(-0.4, 0.3, 0.0)).await;
    assert_eq!(r.sim.observed().type_masks, vec![0x0DC7]);
    land(&r).await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn udpin_link_talks_to_a_vehicle_pointed_at_it() {
    let link = MavlinkLink::connect("udpin:127.0.0.1:0", &LinkOptions::default())
        .await
        .expect("link");
    let addr = link.local_addr().expect("bound");
    let reg = Registry::new();
    let tuning = SimMavTuning {
        peer: Some(addr),
        ..Default::default()
    };
    let _sim = SimMav::spawn_with(
        any_port(),
        options(false, Arena3::default()),
        tuning,
        reg.clone(),
    )
    .await
    .expect("sim");
    assert!(wait_until(Duration::from_secs(5), || link.telemetry().connected).await);
    link.command(Command::Takeoff { altitude: ALT });
    assert!(
        wait_until(Duration::from_secs(20), || body(&reg).position.z
            > ALT - 0.1)
        .await,
        "udpin takeoff failed: {:?}",
        link.telemetry()
    );
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn emergency_stop_kills_the_motors_within_one_control_period() {
    let r = rig(false, Arena3::default(), 0, LinkOptions::default()).await;
    take_off(&r).await;
    let t0 = Instant::now();
    r.link.command(Command::EmergencyStop);
    assert!(
        wait_until(Duration::from_secs(2), || r
            .sim
            .observed()
            .kill_at
            .is_some())
        .await,
        "kill never arrived"
    );
    let kill_at = r.sim.observed().kill_at.expect("kill");
    let period = Duration::from_secs_f64(1.0 / LinkOptions::default().rate_hz);
    assert!(
        kill_at.saturating_duration_since(t0) < period,
        "kill took {:?}",
        kill_at - t0
    );
    // The motors stop on receipt; the registry shows it from the next physics tick.
    let reg = r.reg.clone();
    assert!(
        wait_until(period, || !body(&reg).armed).await,
        "motors still on a control period after the kill arrived"
    );
    assert!(wait_until(Duration::from_secs(3), || body(&reg).position.z == 0.0).await);
    assert!(wait_until(Duration::from_secs(3), || !r.link.telemetry().armed).await);
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn offboard_loss_holds_then_lands() {
    let r = rig(false, Arena3::default(), 0, LinkOptions::default()).await;
    take_off(&r).await;
    r.link.close();
    assert!(
        wait_until(Duration::from_secs(3), || r
            .sim
            .observed()
            .failsafe_at
            .is_some())
        .await,
        "no failsafe after the link closed"
    );
    let reg = r.reg.clone();
    assert!(
        wait_until(Duration::from_secs(15), || {
            let b = body(&reg);
            !b.armed && b.position.z == 0.0
        })
        .await,
        "did not land after offboard loss: {:?}",
        body(&r.reg)
    );
    let obs = r.sim.observed();
    let failsafe = obs.failsafe_at.expect("failsafe");
    let (land_at, z) = obs.land_started.expect("landing started");
    assert!(
        land_at >= failsafe + Duration::from_millis(900),
        "landed without holding first"
    );
    assert!(
        (z - ALT).abs() < 0.2,
        "did not hold altitude before landing: {z}"
    );
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_dead_vehicle_is_reported_lost_after_the_loss_timeout_and_lands_itself() {
    let opts = LinkOptions {
        loss_timeout: Duration::from_millis(1500),
        ..Default::default()
    };
    let r = rig(false, Arena3::default(), 0, opts).await;
    take_off(&r).await;
    let t0 = Instant::now();
    r.sim.faults.set_dead(true);
    assert!(r.link.telemetry().connected);
    assert!(
        wait_until(Duration::from_secs(5), || !r.link.telemetry().connected).await,
        "still connected to a dead vehicle"
    );
    assert!(t0.elapsed() >= Duration::from_millis(400), "lost too early");
    assert!(r.link.telemetry().last_heard_s.is_some_and(|s| s >= 1.5));
    let reg = r.reg.clone();
    assert!(
        wait_until(Duration::from_secs(15), || {
            let b = body(&reg);
            !b.armed && b.position.z == 0.0
        })
        .await,
        "dead vehicle did not land itself"
    );
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn twenty_percent_packet_loss_still_flies() {
    // One packet in five lost each way, evenly: commands, acknowledgements and setpoints
    // all lose some. (Random loss at 20 % would now and then lose the five setpoints in a
    // row that PX4's COM_OF_LOSS_T of 0.5 s allows, and the vehicle would rightly
    // failsafe: that case has its own test above.)
    let r = rig(false, Arena3::default(), 5, LinkOptions::default()).await;
    take_off(&r).await;
    fly_and_check_direction(&r, Arena3::new(0.3, -0.4, 0.0)).await;
    land(&r).await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn hostile_datagrams_at_both_ends_are_counted_and_dropped_while_flying() {
    let r = rig(false, Arena3::default(), 0, LinkOptions::default()).await;
    take_off(&r).await;
    let attacker = tokio::net::UdpSocket::bind(any_port()).await.expect("bind");
    let link_addr = r.link.local_addr().expect("link address");
    let link_dropped0 = r.link.telemetry().packets_dropped;
    let sim_dropped0 = r.sim.observed().packets_dropped;
    let mut hostile: Vec<Vec<u8>> = vec![
        b"GET / HTTP/1.1\r\n\r\n".to_vec(),
        vec![0xFD],
        vec![0xFD, 0x09, 0, 0, 0, 1, 1, 0, 0, 0, 1, 2, 3],
        vec![0xFE; 600],
        vec![0x55; 10_000],
        // A well-formed heartbeat header with a wrong CRC.
        vec![
            0xFD, 0x09, 0, 0, 0, 1, 1, 0, 0, 0, 0, 0, 0, 0, 2, 12, 0x81, 3, 3, 0xDE, 0xAD,
        ],
    ];
    hostile.push(Vec::new());
    for d in &hostile {
        attacker.send_to(d, link_addr).await.expect("send");
        attacker.send_to(d, r.sim.addr).await.expect("send");
    }
    let n = hostile.len() as u64;
    assert!(
        wait_until(Duration::from_secs(3), || {
            r.link.telemetry().packets_dropped >= link_dropped0 + n
                && r.sim.observed().packets_dropped >= sim_dropped0 + n
        })
        .await,
        "link dropped {} sim dropped {}",
        r.link.telemetry().packets_dropped - link_dropped0,
        r.sim.observed().packets_dropped - sim_dropped0
    );
    // Still flying and still obeying.
    assert!(r.link.telemetry().connected);
    fly_and_check_direction(&r, Arena3::new(0.0, -0.5, 0.0)).await;
}

/// A vehicle heartbeat from system `sysid`, encoded as a vehicle would.
fn vehicle_heartbeat(sysid: u8) -> Vec<u8> {
    use dacoop::link::mavlink::codec::{self, common::*};
    let header = mavlink::MavHeader {
        system_id: sysid.into(),
        component_id: 1,
        sequence: 0,
    };
    codec::encode(
        header,
        &MavMessage::HEARTBEAT(HEARTBEAT_DATA {
            custom_mode: 0,
            mavtype: MavType::MAV_TYPE_QUADROTOR,
            autopilot: MavAutopilot::MAV_AUTOPILOT_PX4,
            base_mode: MavModeFlag::empty(),
            system_status: MavState::MAV_STATE_ACTIVE,
            mavlink_version: 3,
        }),
    )
}

/// A loopback UDP socket twice: a std handle to look at its queue without the reactor
/// (a non-blocking `recv_from` is the kernel's own answer), and a tokio one to send from.
fn udp_pair() -> (std::net::UdpSocket, std::sync::Arc<tokio::net::UdpSocket>) {
    let s = std::net::UdpSocket::bind(any_port()).expect("bind");
    s.set_nonblocking(true).expect("non-blocking");
    let t = tokio::net::UdpSocket::from_std(s.try_clone().expect("clone")).expect("tokio socket");
    (s, std::sync::Arc::new(t))
}

/// Sends vehicle heartbeats from `sock` to `to` every 50 ms until aborted.
fn spoof_heartbeats(
    sock: std::sync::Arc<tokio::net::UdpSocket>,
    to: SocketAddr,
    sysid: u8,
    sent: std::sync::Arc<std::sync::atomic::AtomicU64>,
) -> tokio::task::JoinHandle<()> {
    tokio::spawn(async move {
        let hb = vehicle_heartbeat(sysid);
        let mut tick = tokio::time::interval(Duration::from_millis(50));
        loop {
            tick.tick().await;
            if sock.send_to(&hb, to).await.is_ok() {
                sent.fetch_add(1, std::sync::atomic::Ordering::Relaxed);
            }
        }
    })
}

/// Regression (issue 11.5): `udpout:` believed heartbeats from any port, so a spoofer kept
/// a dead vehicle "connected".
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn udpout_spoofed_heartbeats_are_rejected_and_a_dead_vehicle_goes_lost() {
    let opts = LinkOptions {
        loss_timeout: Duration::from_millis(1500),
        ..Default::default()
    };
    let r = rig(false, Arena3::default(), 0, opts).await;
    let link_addr = r.link.local_addr().expect("link address");
    let spoofer = std::sync::Arc::new(tokio::net::UdpSocket::bind(any_port()).await.expect("bind"));
    let sent = std::sync::Arc::new(std::sync::atomic::AtomicU64::new(0));
    let rejected0 = r.link.telemetry().packets_rejected;
    r.sim.faults.set_dead(true);
    let spoof = spoof_heartbeats(spoofer.clone(), link_addr, 1, sent.clone());
    assert!(
        wait_until(Duration::from_secs(10), || !r.link.telemetry().connected).await,
        "spoofed heartbeats kept a dead vehicle connected: {:?}",
        r.link.telemetry()
    );
    let t = r.link.telemetry();
    let n = sent.load(std::sync::atomic::Ordering::Relaxed);
    assert!(n >= 10, "the spoofer sent {n}");
    assert!(
        wait_until(Duration::from_secs(3), || r
            .link
            .telemetry()
            .packets_rejected
            >= rejected0 + n)
        .await,
        "rejected {} of {n}",
        r.link.telemetry().packets_rejected - rejected0
    );
    assert!(t.last_heard_s.is_some_and(|s| s >= 1.5), "{t:?}");
    spoof.abort();
    // The real vehicle comes back and is heard again.
    r.sim.faults.set_dead(false);
    assert!(wait_until(Duration::from_secs(5), || r.link.telemetry().connected).await);
}

/// Regression (issue 11.5): `udpin:` re-pointed its peer to whoever sent the last valid
/// frame, so a spoofer took the link over and kept it alive after the vehicle went quiet.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn udpin_locks_onto_its_first_vehicle_and_spoofers_cannot_keep_it_alive() {
    use std::sync::atomic::{AtomicU64, Ordering};
    use std::sync::Arc;
    let opts = LinkOptions {
        loss_timeout: Duration::from_millis(1500),
        ..Default::default()
    };
    let link = MavlinkLink::connect("udpin:127.0.0.1:0", &opts)
        .await
        .expect("link");
    let link_addr = link.local_addr().expect("bound");
    let (vehicle_std, vehicle) = udp_pair();
    let (other_std, other_port) = udp_pair();
    let (real_sent, spoof_sent) = (Arc::new(AtomicU64::new(0)), Arc::new(AtomicU64::new(0)));
    let real = spoof_heartbeats(vehicle.clone(), link_addr, 1, real_sent.clone());
    assert!(
        wait_until(Duration::from_secs(5), || link.telemetry().connected).await,
        "never heard the vehicle"
    );
    // The link answers the vehicle it locked onto.
    let mut buf = [0u8; 512];
    tokio::time::timeout(Duration::from_secs(5), vehicle.recv_from(&mut buf))
        .await
        .expect("the link sends to its vehicle")
        .expect("recv");
    // The vehicle goes quiet; heartbeats keep coming from another port (same system id)
    // and from the vehicle's own address with another system id.
    real.abort();
    let rejected0 = link.telemetry().packets_rejected;
    let spoofs = [
        spoof_heartbeats(other_port.clone(), link_addr, 1, spoof_sent.clone()),
        spoof_heartbeats(vehicle.clone(), link_addr, 7, spoof_sent.clone()),
    ];
    assert!(
        wait_until(Duration::from_secs(10), || !link.telemetry().connected).await,
        "spoofed heartbeats kept a lost link connected: {:?}",
        link.telemetry()
    );
    let n = spoof_sent.load(Ordering::Relaxed);
    assert!(n >= 20, "the spoofers sent {n}");
    assert!(
        wait_until(Duration::from_secs(3), || link.telemetry().packets_rejected
            >= rejected0 + n)
        .await,
        "rejected {} of {n}",
        link.telemetry().packets_rejected - rejected0
    );
    // Never re-pointed: the link's 1 Hz heartbeats still go to the vehicle (at least one
    // went out during the 1.5 s it took to declare the link lost), none to the spoofer.
    let mut got_one = false;
    while let Ok((_, from)) = vehicle_std.recv_from(&mut buf) {
        assert_eq!(from, link_addr);
        got_one = true;
    }
    if !got_one {
        tokio::time::timeout(Duration::from_secs(5), vehicle.recv_from(&mut buf))
            .await
            .expect("the link still sends to its vehicle")
            .expect("recv");
    }
    assert!(
        other_std.recv_from(&mut buf).is_err(),
        "the link re-pointed its peer to the spoofer"
    );
    for s in spoofs {
        s.abort();
    }
}

/// `udpin:…?peer=` names the vehicle: a stranger heard first is rejected, not locked onto.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn udpin_with_a_named_peer_rejects_a_stranger_heard_first() {
    use std::sync::atomic::AtomicU64;
    use std::sync::Arc;
    let (_, vehicle) = udp_pair();
    let (stranger_std, stranger) = udp_pair();
    let uri = format!(
        "udpin:127.0.0.1:0?peer={}&sysid=1",
        vehicle.local_addr().expect("addr")
    );
    let link = MavlinkLink::connect(&uri, &LinkOptions::default())
        .await
        .expect("link");
    let link_addr = link.local_addr().expect("bound");
    let sent = Arc::new(AtomicU64::new(0));
    let s = spoof_heartbeats(stranger.clone(), link_addr, 1, sent.clone());
    assert!(
        wait_until(Duration::from_secs(5), || link.telemetry().packets_rejected
            >= 5)
        .await,
        "{:?}",
        link.telemetry()
    );
    assert!(
        !link.telemetry().connected,
        "a stranger's heartbeats connected the link"
    );
    let v = spoof_heartbeats(vehicle.clone(), link_addr, 1, Arc::new(AtomicU64::new(0)));
    assert!(wait_until(Duration::from_secs(5), || link.telemetry().connected).await);
    // The named peer gets our heartbeats from the start; the stranger never does.
    let mut buf = [0u8; 512];
    tokio::time::timeout(Duration::from_secs(5), vehicle.recv_from(&mut buf))
        .await
        .expect("the link sends to the named peer")
        .expect("recv");
    assert!(stranger_std.recv_from(&mut buf).is_err());
    s.abort();
    v.abort();
}

/// What a stranger says to look like the vehicle at rest: a disarmed, standby heartbeat of
/// system `sysid` and an "on ground" extended state.
fn disarmed_on_ground(sysid: u8) -> Vec<Vec<u8>> {
    use dacoop::link::mavlink::codec::{self, common::*};
    let header = mavlink::MavHeader {
        system_id: sysid.into(),
        component_id: 1,
        sequence: 0,
    };
    vec![
        codec::encode(
            header,
            &MavMessage::HEARTBEAT(HEARTBEAT_DATA {
                custom_mode: 0,
                mavtype: MavType::MAV_TYPE_QUADROTOR,
                autopilot: MavAutopilot::MAV_AUTOPILOT_PX4,
                base_mode: MavModeFlag::MAV_MODE_FLAG_CUSTOM_MODE_ENABLED,
                system_status: MavState::MAV_STATE_STANDBY,
                mavlink_version: 3,
            }),
        ),
        codec::encode(
            header,
            &MavMessage::EXTENDED_SYS_STATE(EXTENDED_SYS_STATE_DATA {
                vtol_state: MavVtolState::MAV_VTOL_STATE_UNDEFINED,
                landed_state: MavLandedState::MAV_LANDED_STATE_ON_GROUND,
            }),
        ),
    ]
}

/// Regression (issue 22, reproduction 3): `udpin:HOST:PORT?sysid=N` never learnt its
/// vehicle's address, so it sent nothing (packets_out stayed 0 and a takeoff did
/// nothing), and it believed a stranger's "disarmed, on ground" from another port.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn udpin_with_sysid_sends_to_its_vehicle_and_rejects_a_strangers_disarmed_heartbeat() {
    let link = MavlinkLink::connect("udpin:127.0.0.1:0?sysid=1", &LinkOptions::default())
        .await
        .expect("link");
    let link_addr = link.local_addr().expect("bound");
    let reg = Registry::new();
    let tuning = SimMavTuning {
        peer: Some(link_addr),
        ..Default::default()
    };
    let sim = SimMav::spawn_with(
        any_port(),
        options(false, Arena3::default()),
        tuning,
        reg.clone(),
    )
    .await
    .expect("sim");
    assert!(
        wait_until(Duration::from_secs(5), || link.telemetry().connected).await,
        "never heard the vehicle: {:?}",
        link.telemetry()
    );
    link.command(Command::Takeoff { altitude: ALT });
    assert!(
        wait_until(Duration::from_secs(20), || body(&reg).position.z
            > ALT - 0.1)
        .await,
        "udpin?sysid= takeoff failed: {:?} {:?}",
        body(&reg),
        link.telemetry()
    );
    assert!(
        wait_until(Duration::from_secs(3), || {
            let t = link.telemetry();
            t.armed && t.airborne
        })
        .await,
        "{:?}",
        link.telemetry()
    );
    let t = link.telemetry();
    assert!(t.packets_out > 0, "{t:?}");
    assert!(
        !sim.observed().commands.is_empty(),
        "the vehicle got no command"
    );
    // A stranger on another port claims to be system 1, disarmed and on the ground.
    let stranger = tokio::net::UdpSocket::bind(any_port()).await.expect("bind");
    let rejected0 = t.packets_rejected;
    let lies = disarmed_on_ground(1);
    let mut sent = 0u64;
    for _ in 0..10 {
        for m in &lies {
            stranger.send_to(m, link_addr).await.expect("send");
            sent += 1;
        }
        tokio::time::sleep(Duration::from_millis(20)).await;
    }
    assert!(
        wait_until(Duration::from_secs(3), || link.telemetry().packets_rejected
            >= rejected0 + sent)
        .await,
        "rejected {} of {sent}",
        link.telemetry().packets_rejected - rejected0
    );
    let t = link.telemetry();
    assert!(
        t.armed && t.airborne,
        "a stranger's heartbeat was believed: {t:?}"
    );
    assert!(body(&reg).armed && body(&reg).position.z > ALT - 0.2);
}
