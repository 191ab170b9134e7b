//! A simulated PX4-like MAVLink vehicle on loopback (or ArduPilot-like, by option).
//!
//! It listens on a UDP socket and talks to the last peer that sent it a valid frame, like
//! PX4 SITL's offboard port. It implements what the gateway uses: heartbeats, COMMAND_ACK
//! for every COMMAND_LONG, arming on the ground, OFFBOARD only after setpoints (PX4
//! rejects it otherwise), velocity setpoints in LOCAL_NED, the offboard-loss failsafe
//! (hold, then AUTO.LAND), NAV_LAND, NAV_TAKEOFF, force disarm, and telemetry
//! (LOCAL_POSITION_NED, EXTENDED_SYS_STATE, SYS_STATUS). Its true state goes into the
//! [`Registry`] every physics tick. What it saw is kept in [`SimObserved`] for tests.

use std::net::SocketAddr;
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use ::mavlink::dialects::common::*;
use ::mavlink::MavHeader;
use rand::SeedableRng;
use tokio::net::UdpSocket;
use tokio::task::JoinHandle;

use super::dynamics::{DynamicsParams, Vehicle};
use super::{BodyState, Faults, Registry};
use crate::frames::{Arena3, Ned};
use crate::link::mavlink::codec::{self, TYPE_MASK_IGNORE_VELOCITY};
use crate::link::mavlink::control::{
    px4_custom_mode, COPTER_GUIDED, COPTER_LAND, FORCE_DISARM_MAGIC, PX4_MAIN_AUTO,
    PX4_MAIN_OFFBOARD, PX4_SUB_AUTO_LAND, PX4_SUB_AUTO_LOITER, PX4_SUB_AUTO_TAKEOFF,
};

/// Options of a simulated MAVLink vehicle.
#[derive(Debug, Clone)]
pub struct SimMavOptions {
    /// Mocap body name it registers under.
    pub name: String,
    /// MAVLink system id.
    pub system_id: u8,
    /// Where it starts (on the ground).
    pub start: Arena3,
    /// Behave like ArduPilot (GUIDED) instead of PX4 (OFFBOARD).
    pub ardupilot: bool,
}

/// Timing and dynamics of a simulated vehicle; defaults follow PX4's.
#[derive(Debug, Clone)]
pub struct SimMavTuning {
    /// Send to this peer from the start (a vehicle pointed at a `udpin:` ground station).
    pub peer: Option<SocketAddr>,
    pub dynamics: DynamicsParams,
    /// COM_OF_LOSS_T: offboard setpoints older than this trigger the failsafe.
    pub offboard_loss: Duration,
    /// After the failsafe holds this long, it lands.
    pub failsafe_land_after: Duration,
    /// ArduPilot GCS failsafe: no ground-station heartbeat for this long in the air → LAND.
    pub gcs_loss: Duration,
    /// ArduPilot stops following a velocity command this old.
    pub guided_timeout: Duration,
    /// Descent rate when landing (m/s).
    pub land_speed: f64,
    /// Climb rate of NAV_TAKEOFF (m/s).
    pub takeoff_speed: f64,
    /// Battery voltage at start and drain while armed (V/s).
    pub battery_v: f64,
    pub battery_drain_v_per_s: f64,
    /// LOCAL_POSITION_NED rate (Hz).
    pub position_rate_hz: f64,
}

impl Default for SimMavTuning {
    fn default() -> Self {
        SimMavTuning {
            peer: None,
            dynamics: DynamicsParams::default(),
            offboard_loss: Duration::from_millis(500),
            failsafe_land_after: Duration::from_secs(1),
            gcs_loss: Duration::from_secs(5),
            guided_timeout: Duration::from_secs(3),
            land_speed: 0.5,
            takeoff_speed: 1.0,
            battery_v: 16.8,
            battery_drain_v_per_s: 0.002,
            position_rate_hz: 20.0,
        }
    }
}

/// The last velocity setpoint the vehicle received.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SetpointSeen {
    pub type_mask: u16,
    pub frame: MavFrame,
    /// vx, vy, vz as sent (NED, m/s).
    pub ned: [f32; 3],
}

/// What the vehicle saw and did, for tests to assert on.
#[derive(Debug, Clone, Default)]
pub struct SimObserved {
    pub first_setpoint_at: Option<Instant>,
    pub setpoints: u64,
    pub last_setpoint: Option<SetpointSeen>,
    /// Distinct type_masks seen.
    pub type_masks: Vec<u16>,
    pub offboard_requested_at: Option<Instant>,
    pub offboard_accepted_at: Option<Instant>,
    pub offboard_rejected: u64,
    pub arm_requested_at: Option<Instant>,
    /// Every COMMAND_LONG: command id, params 1..7, when.
    pub commands: Vec<(u32, [f32; 7], Instant)>,
    pub kill_at: Option<Instant>,
    pub failsafe_at: Option<Instant>,
    /// When the vehicle started landing (any cause), and its altitude then.
    pub land_started: Option<(Instant, f64)>,
    pub vision_estimates: u64,
    pub gcs_heartbeats: u64,
    pub packets_in: u64,
    pub packets_dropped: u64,
    pub packets_out: u64,
    pub armed: bool,
    pub mode: String,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Mode {
    /// PX4 main/sub mode packed as custom_mode, or an ArduCopter mode number.
    Custom(u32),
}

struct State {
    ardupilot: bool,
    vehicle: Vehicle,
    armed: bool,
    mode: Mode,
    setpoint: Option<(Arena3, Instant)>,
    takeoff_alt: Option<f64>,
    last_gcs_heartbeat: Option<Instant>,
    battery_v: f64,
    obs: SimObserved,
}

impl State {
    fn custom_mode(&self) -> u32 {
        let Mode::Custom(m) = self.mode;
        m
    }
    fn is_px4(&self, main: u32, sub: Option<u32>) -> bool {
        let m = self.custom_mode();
        !self.ardupilot && (m >> 16) & 0xFF == main && sub.is_none_or(|s| (m >> 24) & 0xFF == s)
    }
    fn landing(&self) -> bool {
        if self.ardupilot {
            self.custom_mode() == COPTER_LAND
        } else {
            self.is_px4(PX4_MAIN_AUTO, Some(PX4_SUB_AUTO_LAND))
        }
    }
    fn set_mode(&mut self, m: u32) {
        self.mode = Mode::Custom(m);
        self.obs.mode = self.mode_name();
    }
    fn start_landing(&mut self, now: Instant) {
        let m = if self.ardupilot {
            COPTER_LAND
        } else {
            px4_custom_mode(PX4_MAIN_AUTO, PX4_SUB_AUTO_LAND)
        };
        self.set_mode(m);
        self.takeoff_alt = None;
        if self.obs.land_started.is_none() {
            self.obs.land_started = Some((now, self.vehicle.position.z));
        }
    }
    fn mode_name(&self) -> String {
        let ap = if self.ardupilot {
            crate::link::mavlink::control::Autopilot::ArduPilot
        } else {
            crate::link::mavlink::control::Autopilot::Px4
        };
        crate::link::mavlink::control::mode_name(ap, self.custom_mode())
    }
    fn on_ground(&self) -> bool {
        self.vehicle.position.z < 0.05
    }
}

/// Sends from the vehicle, through its faults.
struct Tx {
    sock: Arc<UdpSocket>,
    peer: Mutex<Option<SocketAddr>>,
    faults: Arc<Faults>,
    rng: Mutex<rand::rngs::StdRng>,
    header: Mutex<MavHeader>,
    state: Arc<Mutex<State>>,
}

impl Tx {
    fn send(self: &Arc<Self>, msg: MavMessage) {
        if self.faults.is_dead() {
            return;
        }
        if self.faults.drop_packet(&mut *lock(&self.rng)) {
            return;
        }
        let Some(to) = *lock(&self.peer) else {
            return;
        };
        let bytes = {
            let mut h = lock(&self.header);
            let b = codec::encode(*h, &msg);
            h.sequence = h.sequence.wrapping_add(1);
            b
        };
        lock(&self.state).obs.packets_out += 1;
        let latency = self.faults.latency();
        let sock = self.sock.clone();
        if latency.is_zero() {
            // A full socket buffer drops the packet, as UDP would.
            let _ = sock.try_send_to(&bytes, to);
        } else {
            tokio::spawn(async move {
                tokio::time::sleep(latency).await;
                let _ = sock.send_to(&bytes, to).await;
            });
        }
    }
}

fn lock<T>(m: &Mutex<T>) -> std::sync::MutexGuard<'_, T> {
    m.lock().unwrap_or_else(|p| p.into_inner())
}

/// A running simulated vehicle.
pub struct SimMav {
    /// The UDP address it listens on (give the gateway `udpout:` this address).
    pub addr: SocketAddr,
    pub faults: Arc<Faults>,
    state: Arc<Mutex<State>>,
    tasks: Vec<JoinHandle<()>>,
}

impl SimMav {
    /// Binds `bind` (port 0 for any) and starts the vehicle's tasks.
    pub async fn spawn(
        bind: SocketAddr,
        opts: SimMavOptions,
        registry: Registry,
    ) -> std::io::Result<SimMav> {
        SimMav::spawn_with(bind, opts, SimMavTuning::default(), registry).await
    }

    /// [`SimMav::spawn`] with explicit timing, dynamics and an initial peer.
    pub async fn spawn_with(
        bind: SocketAddr,
        opts: SimMavOptions,
        tuning: SimMavTuning,
        registry: Registry,
    ) -> std::io::Result<SimMav> {
        let sock = Arc::new(UdpSocket::bind(bind).await?);
        let addr = sock.local_addr()?;
        let faults = Faults::new();
        let initial_mode = if opts.ardupilot {
            0 // STABILIZE
        } else {
            px4_custom_mode(PX4_MAIN_AUTO, PX4_SUB_AUTO_LOITER)
        };
        let mut st = State {
            ardupilot: opts.ardupilot,
            vehicle: Vehicle::at(Arena3::new(opts.start.x, opts.start.y, 0.0)),
            armed: false,
            mode: Mode::Custom(initial_mode),
            setpoint: None,
            takeoff_alt: None,
            last_gcs_heartbeat: None,
            battery_v: tuning.battery_v,
            obs: SimObserved::default(),
        };
        st.set_mode(initial_mode);
        let state = Arc::new(Mutex::new(st));
        let tx = Arc::new(Tx {
            sock: sock.clone(),
            peer: Mutex::new(tuning.peer),
            faults: faults.clone(),
            rng: Mutex::new(rand::rngs::StdRng::seed_from_u64(u64::from(opts.system_id))),
            header: Mutex::new(MavHeader {
                system_id: opts.system_id.into(),
                component_id: 1,
                sequence: 0,
            }),
            state: state.clone(),
        });
        let tuning = Arc::new(tuning);
        let tasks = vec![
            tokio::spawn(receive(
                sock,
                tx.clone(),
                state.clone(),
                opts.system_id,
                tuning.clone(),
            )),
            tokio::spawn(physics(
                state.clone(),
                registry,
                opts.name.clone(),
                tuning.clone(),
            )),
            tokio::spawn(telemetry(tx, state.clone(), tuning)),
        ];
        tracing::info!(name = %opts.name, %addr, ardupilot = opts.ardupilot, "simulated MAVLink vehicle up");
        Ok(SimMav {
            addr,
            faults,
            state,
            tasks,
        })
    }

    /// A copy of what the vehicle has seen and done so far.
    pub fn observed(&self) -> SimObserved {
        lock(&self.state).obs.clone()
    }

    /// The vehicle's true position (arena frame).
    pub fn position(&self) -> Arena3 {
        lock(&self.state).vehicle.position
    }

    /// Stops the vehicle's tasks (it vanishes: no more packets, no more physics).
    pub fn shutdown(&self) {
        for t in &self.tasks {
            t.abort();
        }
    }
}

async fn receive(
    sock: Arc<UdpSocket>,
    tx: Arc<Tx>,
    state: Arc<Mutex<State>>,
    system_id: u8,
    tuning: Arc<SimMavTuning>,
) {
    let mut buf = vec![0u8; 65536];
    loop {
        let (n, from) = match sock.recv_from(&mut buf).await {
            Ok(x) => x,
            Err(e) => {
                tracing::debug!(error = %e, "sim receive error");
                tokio::time::sleep(Duration::from_millis(10)).await;
                continue;
            }
        };
        if tx.faults.is_dead() || tx.faults.drop_packet(&mut *lock(&tx.rng)) {
            continue;
        }
        let d = codec::decode_datagram(buf.get(..n).unwrap_or(&[]));
        let mut replies = Vec::new();
        {
            let mut st = lock(&state);
            st.obs.packets_dropped += d.errors.len() as u64;
            st.obs.packets_in += d.frames.len() as u64;
            for f in &d.frames {
                handle(
                    &mut st,
                    &f.msg,
                    system_id,
                    &tuning,
                    Instant::now(),
                    &mut replies,
                );
            }
        }
        if !d.frames.is_empty() {
            *lock(&tx.peer) = Some(from);
        }
        for r in replies {
            tx.send(r);
        }
    }
}

fn ack(command: MavCmd, result: MavResult) -> MavMessage {
    MavMessage::COMMAND_ACK(COMMAND_ACK_DATA { command, result })
}

/// One message from the ground.
fn handle(
    st: &mut State,
    msg: &MavMessage,
    system_id: u8,
    tuning: &SimMavTuning,
    now: Instant,
    replies: &mut Vec<MavMessage>,
) {
    match msg {
        MavMessage::HEARTBEAT(hb) if hb.mavtype == MavType::MAV_TYPE_GCS => {
            st.last_gcs_heartbeat = Some(now);
            st.obs.gcs_heartbeats += 1;
        }
        MavMessage::SET_POSITION_TARGET_LOCAL_NED(sp) => {
            if sp.target_system != 0 && sp.target_system != system_id {
                return;
            }
            let mask = sp.type_mask.bits();
            st.obs.setpoints += 1;
            st.obs.first_setpoint_at.get_or_insert(now);
            if !st.obs.type_masks.contains(&mask) {
                st.obs.type_masks.push(mask);
            }
            st.obs.last_setpoint = Some(SetpointSeen {
                type_mask: mask,
                frame: sp.coordinate_frame,
                ned: [sp.vx, sp.vy, sp.vz],
            });
            let usable = sp.coordinate_frame == MavFrame::MAV_FRAME_LOCAL_NED
                && mask & TYPE_MASK_IGNORE_VELOCITY == 0
                && sp.vx.is_finite()
                && sp.vy.is_finite()
                && sp.vz.is_finite();
            let v = if usable {
                Ned {
                    n: f64::from(sp.vx),
                    e: f64::from(sp.vy),
                    d: f64::from(sp.vz),
                }
                .to_arena()
            } else {
                Arena3::default()
            };
            st.setpoint = Some((v, now));
            if st.ardupilot && st.custom_mode() == COPTER_GUIDED {
                // A velocity command ends a NAV_TAKEOFF climb.
                st.takeoff_alt = None;
            }
        }
        MavMessage::VISION_POSITION_ESTIMATE(_) => st.obs.vision_estimates += 1,
        MavMessage::COMMAND_LONG(c) => {
            if c.target_system != 0 && c.target_system != system_id {
                return;
            }
            let p = [
                c.param1, c.param2, c.param3, c.param4, c.param5, c.param6, c.param7,
            ];
            st.obs.commands.push((c.command as u32, p, now));
            let result = command(st, c.command, p, tuning, now);
            replies.push(ack(c.command, result));
        }
        _ => {}
    }
}

fn command(
    st: &mut State,
    cmd: MavCmd,
    p: [f32; 7],
    tuning: &SimMavTuning,
    now: Instant,
) -> MavResult {
    use MavResult::*;
    match cmd {
        MavCmd::MAV_CMD_COMPONENT_ARM_DISARM => {
            if p[0] == 1.0 {
                st.obs.arm_requested_at.get_or_insert(now);
                if st.armed || st.on_ground() {
                    st.armed = true;
                    MAV_RESULT_ACCEPTED
                } else {
                    MAV_RESULT_DENIED
                }
            } else if p[1] == FORCE_DISARM_MAGIC {
                st.armed = false;
                st.takeoff_alt = None;
                st.obs.kill_at.get_or_insert(now);
                MAV_RESULT_ACCEPTED
            } else if st.on_ground() {
                st.armed = false;
                MAV_RESULT_ACCEPTED
            } else {
                MAV_RESULT_DENIED
            }
        }
        MavCmd::MAV_CMD_DO_SET_MODE => {
            let custom = p[0] as u32 & 1 != 0;
            if !custom {
                return MAV_RESULT_UNSUPPORTED;
            }
            if st.ardupilot {
                let m = p[1] as u32;
                if m == COPTER_LAND {
                    st.start_landing(now);
                } else {
                    st.set_mode(m);
                }
                return MAV_RESULT_ACCEPTED;
            }
            let main = p[1] as u32;
            let sub = p[2] as u32;
            if main == PX4_MAIN_OFFBOARD {
                st.obs.offboard_requested_at.get_or_insert(now);
                let fresh = st
                    .setpoint
                    .is_some_and(|(_, t)| now.saturating_duration_since(t) <= tuning.offboard_loss);
                if !fresh {
                    st.obs.offboard_rejected += 1;
                    return MAV_RESULT_TEMPORARILY_REJECTED;
                }
                st.obs.offboard_accepted_at.get_or_insert(now);
                st.set_mode(px4_custom_mode(PX4_MAIN_OFFBOARD, 0));
            } else if main == PX4_MAIN_AUTO && sub == PX4_SUB_AUTO_LAND {
                st.start_landing(now);
            } else {
                st.set_mode(px4_custom_mode(main, sub));
            }
            MAV_RESULT_ACCEPTED
        }
        MavCmd::MAV_CMD_NAV_LAND => {
            if st.armed {
                st.start_landing(now);
            }
            MAV_RESULT_ACCEPTED
        }
        MavCmd::MAV_CMD_NAV_TAKEOFF => {
            let alt = if p[6].is_finite() && p[6] > 0.0 {
                f64::from(p[6])
            } else {
                2.5
            };
            if !st.armed {
                return MAV_RESULT_DENIED;
            }
            if st.ardupilot {
                if st.custom_mode() != COPTER_GUIDED {
                    return MAV_RESULT_FAILED;
                }
            } else {
                st.set_mode(px4_custom_mode(PX4_MAIN_AUTO, PX4_SUB_AUTO_TAKEOFF));
            }
            st.takeoff_alt = Some(alt);
            MAV_RESULT_ACCEPTED
        }
        _ => MAV_RESULT_UNSUPPORTED,
    }
}

/// The velocity the vehicle flies this tick, with its mode transitions.
fn flight_target(st: &mut State, tuning: &SimMavTuning, now: Instant) -> Arena3 {
    let setpoint_age = st.setpoint.map(|(_, t)| now.saturating_duration_since(t));
    // PX4 offboard loss: hold, then land.
    if st.is_px4(PX4_MAIN_OFFBOARD, None) && setpoint_age.is_none_or(|a| a > tuning.offboard_loss) {
        tracing::info!("sim vehicle: offboard lost, holding");
        st.obs.failsafe_at = Some(now);
        st.set_mode(px4_custom_mode(PX4_MAIN_AUTO, PX4_SUB_AUTO_LOITER));
    }
    if let Some(t) = st.obs.failsafe_at {
        if st.is_px4(PX4_MAIN_AUTO, Some(PX4_SUB_AUTO_LOITER))
            && now.saturating_duration_since(t) >= tuning.failsafe_land_after
            && st.armed
        {
            st.start_landing(now);
        }
    }
    // ArduPilot GCS failsafe.
    if st.ardupilot
        && st.armed
        && !st.on_ground()
        && !st.landing()
        && st
            .last_gcs_heartbeat
            .is_none_or(|t| now.saturating_duration_since(t) > tuning.gcs_loss)
    {
        st.obs.failsafe_at = Some(now);
        st.start_landing(now);
    }
    let z = st.vehicle.position.z;
    if st.landing() {
        return Arena3::new(0.0, 0.0, -tuning.land_speed);
    }
    if let Some(alt) = st.takeoff_alt {
        let err = alt - z;
        if err.abs() < 0.03 {
            st.takeoff_alt = None;
            if !st.ardupilot {
                st.set_mode(px4_custom_mode(PX4_MAIN_AUTO, PX4_SUB_AUTO_LOITER));
            }
        } else {
            return Arena3::new(
                0.0,
                0.0,
                (2.0 * err).clamp(-tuning.takeoff_speed, tuning.takeoff_speed),
            );
        }
    }
    let follow = if st.ardupilot {
        st.custom_mode() == COPTER_GUIDED
            && setpoint_age.is_some_and(|a| a <= tuning.guided_timeout)
    } else {
        st.is_px4(PX4_MAIN_OFFBOARD, None)
    };
    match (follow, st.setpoint) {
        (true, Some((v, _))) => v,
        _ => Arena3::default(),
    }
}

async fn physics(
    state: Arc<Mutex<State>>,
    registry: Registry,
    name: String,
    tuning: Arc<SimMavTuning>,
) {
    let dt = 0.01;
    let mut tick = tokio::time::interval(Duration::from_secs_f64(dt));
    tick.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Skip);
    let mut last = Instant::now();
    loop {
        tick.tick().await;
        let now = Instant::now();
        // Integrate the real elapsed time (in 10 ms steps) so a late tick does not slow
        // the simulated world down.
        let elapsed = now.saturating_duration_since(last).as_secs_f64().min(0.1);
        last = now;
        let mut st = lock(&state);
        let steps = ((elapsed / dt).round() as usize).max(1);
        for _ in 0..steps {
            if st.armed {
                let target = flight_target(&mut st, &tuning, now);
                let p = tuning.dynamics;
                st.vehicle.step(target, dt, &p);
                st.battery_v -= tuning.battery_drain_v_per_s * dt;
                if st.landing() && st.on_ground() && st.vehicle.position.z <= 0.0 {
                    tracing::info!("sim vehicle: landed, disarming");
                    st.armed = false;
                }
            } else {
                // Offboard loss is judged on the ground too.
                let _ = flight_target(&mut st, &tuning, now);
                st.vehicle.fall(dt);
            }
        }
        st.obs.armed = st.armed;
        registry.set(
            &name,
            BodyState {
                position: st.vehicle.position,
                velocity: st.vehicle.velocity,
                orientation: [0.0, 0.0, 0.0, 1.0],
                armed: st.armed,
            },
        );
    }
}

async fn telemetry(tx: Arc<Tx>, state: Arc<Mutex<State>>, tuning: Arc<SimMavTuning>) {
    let rate = tuning.position_rate_hz.clamp(1.0, 100.0);
    let mut tick = tokio::time::interval(Duration::from_secs_f64(1.0 / rate));
    let per_second = rate.round() as u64;
    let epoch = Instant::now();
    let mut n: u64 = 0;
    loop {
        tick.tick().await;
        let (msgs, _) = {
            let st = lock(&state);
            let ms = epoch.elapsed().as_millis() as u32;
            let ned = st.vehicle.position.to_ned();
            let vel = st.vehicle.velocity.to_ned();
            let mut msgs = vec![MavMessage::LOCAL_POSITION_NED(LOCAL_POSITION_NED_DATA {
                time_boot_ms: ms,
                x: ned.n as f32,
                y: ned.e as f32,
                z: ned.d as f32,
                vx: vel.n as f32,
                vy: vel.e as f32,
                vz: vel.d as f32,
            })];
            if n % per_second == 0 {
                let mut base = MavModeFlag::MAV_MODE_FLAG_CUSTOM_MODE_ENABLED;
                if st.armed {
                    base |= MavModeFlag::MAV_MODE_FLAG_SAFETY_ARMED;
                }
                msgs.push(MavMessage::HEARTBEAT(HEARTBEAT_DATA {
                    custom_mode: st.custom_mode(),
                    mavtype: MavType::MAV_TYPE_QUADROTOR,
                    autopilot: if st.ardupilot {
                        MavAutopilot::MAV_AUTOPILOT_ARDUPILOTMEGA
                    } else {
                        MavAutopilot::MAV_AUTOPILOT_PX4
                    },
                    base_mode: base,
                    system_status: if st.armed {
                        MavState::MAV_STATE_ACTIVE
                    } else {
                        MavState::MAV_STATE_STANDBY
                    },
                    mavlink_version: 3,
                }));
                msgs.push(MavMessage::SYS_STATUS(SYS_STATUS_DATA {
                    voltage_battery: (st.battery_v * 1000.0).clamp(0.0, 65534.0) as u16,
                    current_battery: -1,
                    battery_remaining: -1,
                    ..Default::default()
                }));
            }
            if n % (per_second / 4).max(1) == 0 {
                let landed_state = if !st.armed || st.on_ground() && !st.landing() {
                    MavLandedState::MAV_LANDED_STATE_ON_GROUND
                } else if st.landing() {
                    MavLandedState::MAV_LANDED_STATE_LANDING
                } else {
                    MavLandedState::MAV_LANDED_STATE_IN_AIR
                };
                msgs.push(MavMessage::EXTENDED_SYS_STATE(EXTENDED_SYS_STATE_DATA {
                    vtol_state: MavVtolState::MAV_VTOL_STATE_MC,
                    landed_state,
                }));
            }
            (msgs, ())
        };
        n += 1;
        for m in msgs {
            tx.send(m);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn state(ardupilot: bool) -> State {
        State {
            ardupilot,
            vehicle: Vehicle::at(Arena3::new(0.0, 0.0, 0.0)),
            armed: false,
            mode: Mode::Custom(px4_custom_mode(PX4_MAIN_AUTO, PX4_SUB_AUTO_LOITER)),
            setpoint: None,
            takeoff_alt: None,
            last_gcs_heartbeat: None,
            battery_v: 16.0,
            obs: SimObserved::default(),
        }
    }

    const SET_OFFBOARD: [f32; 7] = [1.0, 6.0, 0.0, 0.0, 0.0, 0.0, 0.0];

    #[test]
    fn px4_rejects_offboard_without_recent_setpoints() {
        let t = SimMavTuning::default();
        let now = Instant::now();
        let mut st = state(false);
        assert_eq!(
            command(&mut st, MavCmd::MAV_CMD_DO_SET_MODE, SET_OFFBOARD, &t, now),
            MavResult::MAV_RESULT_TEMPORARILY_REJECTED
        );
        st.setpoint = Some((Arena3::default(), now));
        assert_eq!(
            command(&mut st, MavCmd::MAV_CMD_DO_SET_MODE, SET_OFFBOARD, &t, now),
            MavResult::MAV_RESULT_ACCEPTED
        );
        assert_eq!(st.mode_name(), "OFFBOARD");
    }

    #[test]
    fn px4_offboard_loss_holds_then_lands() {
        let t = SimMavTuning::default();
        let t0 = Instant::now();
        let mut st = state(false);
        st.armed = true;
        st.vehicle.position.z = 1.0;
        st.setpoint = Some((Arena3::new(0.5, 0.0, 0.0), t0));
        st.set_mode(px4_custom_mode(PX4_MAIN_OFFBOARD, 0));
        assert_eq!(flight_target(&mut st, &t, t0).x, 0.5);
        let lost = t0 + Duration::from_millis(600);
        assert_eq!(flight_target(&mut st, &t, lost), Arena3::default());
        assert_eq!(st.mode_name(), "AUTO.LOITER");
        let later = lost + Duration::from_millis(1000);
        assert!(flight_target(&mut st, &t, later).z < 0.0);
        assert_eq!(st.mode_name(), "AUTO.LAND");
    }

    #[test]
    fn force_disarm_kills_in_the_air_plain_disarm_does_not() {
        let t = SimMavTuning::default();
        let now = Instant::now();
        let mut st = state(false);
        st.armed = true;
        st.vehicle.position.z = 2.0;
        let disarm = [0.0; 7];
        assert_eq!(
            command(
                &mut st,
                MavCmd::MAV_CMD_COMPONENT_ARM_DISARM,
                disarm,
                &t,
                now
            ),
            MavResult::MAV_RESULT_DENIED
        );
        assert!(st.armed);
        let kill = [0.0, FORCE_DISARM_MAGIC, 0.0, 0.0, 0.0, 0.0, 0.0];
        assert_eq!(
            command(&mut st, MavCmd::MAV_CMD_COMPONENT_ARM_DISARM, kill, &t, now),
            MavResult::MAV_RESULT_ACCEPTED
        );
        assert!(!st.armed && st.obs.kill_at.is_some());
    }
}
