//! A simulated PX4-like MAVLink vehicle on loopback (or ArduPilot-like, by option).
//!
//! It listens on a UDP socket and talks to the last peer that sent it a valid frame, like
//! PX4 SITL's offboard port. It implements what the gateway and MAVSDK use: heartbeats,
//! COMMAND_ACK for every COMMAND_LONG and COMMAND_INT, arming on the ground, OFFBOARD only
//! after setpoints (PX4 rejects it otherwise), velocity setpoints in LOCAL_NED, the
//! offboard-loss failsafe (hold, then AUTO.LAND), NAV_LAND, NAV_TAKEOFF (a mode change ends
//! the climb, as in PX4), force disarm, the parameter protocol ([`params`]),
//! MAV_CMD_REQUEST_MESSAGE and MAV_CMD_SET_MESSAGE_INTERVAL, and telemetry
//! (LOCAL_POSITION_NED, EXTENDED_SYS_STATE, SYS_STATUS, HOME_POSITION, AUTOPILOT_VERSION on
//! request). Its true state goes into the [`Registry`] every physics tick. What it saw is
//! kept in [`SimObserved`] for tests. Where it still differs from PX4 and ArduPilot:
//! `docs/simulator.md`.

pub mod params;

use std::collections::HashMap;

use std::net::SocketAddr;
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use ::mavlink::dialects::common::*;
use ::mavlink::MavHeader;
use rand::SeedableRng;
use tokio::net::UdpSocket;
use tokio::task::JoinHandle;

use super::dynamics::{DynamicsParams, Vehicle};
use super::{BodyState, Faults, Registry, Way};
use crate::frames::{Arena3, Ned};
use crate::link::mavlink::codec::{self, TYPE_MASK_IGNORE_VELOCITY};
use crate::link::mavlink::control::{
    px4_custom_mode, COPTER_GUIDED, COPTER_LAND, COPTER_LOITER, FORCE_DISARM_MAGIC, PX4_MAIN_AUTO,
    PX4_MAIN_OFFBOARD, PX4_MAIN_POSCTL, PX4_SUB_AUTO_LAND, PX4_SUB_AUTO_LOITER,
    PX4_SUB_AUTO_TAKEOFF,
};
use params::Params;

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
    pub last_setpoint_at: Option<Instant>,
    pub setpoints: u64,
    pub last_setpoint: Option<SetpointSeen>,
    /// Distinct type_masks seen.
    pub type_masks: Vec<u16>,
    pub offboard_requested_at: Option<Instant>,
    pub offboard_accepted_at: Option<Instant>,
    pub offboard_rejected: u64,
    pub arm_requested_at: Option<Instant>,
    /// Every COMMAND_LONG and COMMAND_INT: command id, params 1..7, when.
    pub commands: Vec<(u32, [f32; 7], Instant)>,
    /// Message ids asked for with MAV_CMD_REQUEST_MESSAGE, in order.
    pub requested_messages: Vec<u32>,
    /// Parameter names read (by name) or set, in order.
    pub params_touched: Vec<String>,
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
    /// The vehicle's own failsafes, in the words of its STATUSTEXT.
    pub failsafes: Vec<String>,
    /// When its safety pilot took it (an RC mode switch), if they did.
    pub pilot_takeover_at: Option<Instant>,
    /// The mode its heartbeats say, and when the first heartbeat saying it went out.
    pub mode_told: Option<(String, Instant)>,
    pub battery_v: f64,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Mode {
    /// PX4 main/sub mode packed as custom_mode, or an ArduCopter mode number.
    Custom(u32),
}

struct State {
    ardupilot: bool,
    system_id: u8,
    params: Params,
    /// SET_MESSAGE_INTERVAL overrides: message id → interval (None: disabled).
    intervals: HashMap<u32, Option<Duration>>,
    /// Home (arena frame): where it started, then where it last armed.
    home: Arena3,
    boot: Instant,
    /// Messages to send after the COMMAND_ACK being prepared (REQUEST_MESSAGE answers).
    outbox: Vec<MavMessage>,
    vehicle: Vehicle,
    armed: bool,
    mode: Mode,
    setpoint: Option<(Arena3, Instant)>,
    takeoff_alt: Option<f64>,
    last_gcs_heartbeat: Option<Instant>,
    battery_v: f64,
    /// STATUSTEXTs to send (severity, text).
    texts: Vec<(MavSeverity, String)>,
    obs: SimObserved,
}

impl State {
    /// A failsafe of the vehicle's own: it says so (STATUSTEXT, as PX4 and ArduPilot do)
    /// and is recorded for the tests.
    fn failsafe(&mut self, text: &str, now: Instant) {
        self.obs.failsafe_at = Some(now);
        self.obs.failsafes.push(text.to_string());
        self.texts
            .push((MavSeverity::MAV_SEVERITY_CRITICAL, text.to_string()));
    }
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
        if m != self.custom_mode() {
            // A mode change ends a NAV_TAKEOFF climb (PX4's AUTO.TAKEOFF, ArduPilot's
            // GUIDED takeoff), as it does on the real autopilots.
            self.takeoff_alt = None;
        }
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
    /// COM_OF_LOSS_T.
    /// Time the simulation did not run does not count toward the vehicle's link timeouts
    /// (offboard loss, GCS loss, GUID_TIMEOUT): a real autopilot keeps its own time, and a
    /// gap that was the simulator's (starved of CPU beside the gateway) is no lost link.
    fn forgive(&mut self, starved: Duration) {
        if starved.is_zero() {
            return;
        }
        if let Some((_, t)) = &mut self.setpoint {
            *t += starved;
        }
        if let Some(t) = &mut self.last_gcs_heartbeat {
            *t += starved;
        }
    }
    fn offboard_loss(&self, tuning: &SimMavTuning) -> Duration {
        self.params.seconds("COM_OF_LOSS_T", tuning.offboard_loss)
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
        if self.faults.drop_packet(
            &mut *lock(&self.rng),
            Way::Out,
            mavlink::Message::message_id(&msg),
        ) {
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
        let params = if opts.ardupilot {
            Params::ardupilot(&tuning, opts.system_id)
        } else {
            Params::px4(&tuning, opts.system_id)
        };
        let home = Arena3::new(opts.start.x, opts.start.y, 0.0);
        let mut st = State {
            ardupilot: opts.ardupilot,
            system_id: opts.system_id,
            params,
            intervals: HashMap::new(),
            home,
            boot: Instant::now(),
            outbox: Vec::new(),
            vehicle: Vehicle::at(home),
            armed: false,
            mode: Mode::Custom(initial_mode),
            setpoint: None,
            takeoff_alt: None,
            last_gcs_heartbeat: None,
            battery_v: tuning.battery_v,
            texts: Vec::new(),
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

    /// Its safety pilot flips the RC mode switch: PX4 to POSCTL, ArduPilot to LOITER, and
    /// with centred sticks it holds where it is (off the ground; on it, nothing changes).
    pub fn pilot_takeover(&self) {
        let mut st = lock(&self.state);
        let m = if st.ardupilot {
            COPTER_LOITER
        } else {
            px4_custom_mode(PX4_MAIN_POSCTL, 0)
        };
        st.set_mode(m);
        st.obs.pilot_takeover_at = Some(Instant::now());
        tracing::warn!(mode = %st.mode_name(), "sim vehicle: the safety pilot takes it");
    }

    /// A failsafe of its own that lands it (a low battery's), with its STATUSTEXT.
    pub fn battery_failsafe(&self) {
        let mut st = lock(&self.state);
        let now = Instant::now();
        st.failsafe("Failsafe activated: low battery level, landing", now);
        if st.armed {
            st.start_landing(now);
        }
    }

    /// Sets its battery's voltage (it drains on from there while armed).
    pub fn set_battery_v(&self, v: f64) {
        lock(&self.state).battery_v = v;
    }

    /// Stops the vehicle's tasks (it vanishes: no more packets, no more physics).
    pub fn shutdown(&self) {
        for t in &self.tasks {
            t.abort();
        }
    }
}

/// The message id of a datagram's first MAVLink frame (v2 or v1), for the loss faults'
/// count per kind; 0 for anything else.
fn message_id(datagram: &[u8]) -> u32 {
    match datagram {
        [0xFD, _, _, _, _, _, _, a, b, c, ..] => u32::from_le_bytes([*a, *b, *c, 0]),
        [0xFE, _, _, _, _, id, ..] => u32::from(*id),
        _ => 0,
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
        let kind = message_id(buf.get(..n).unwrap_or(&[]));
        if tx.faults.is_dead() || tx.faults.drop_packet(&mut *lock(&tx.rng), Way::In, kind) {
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
            st.obs.last_setpoint_at = Some(now);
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
            replies.append(&mut st.outbox);
        }
        MavMessage::COMMAND_INT(c) => {
            if c.target_system != 0 && c.target_system != system_id {
                return;
            }
            // x and y carry scaled integers (degE7 or local); param7 is z.
            let p = [
                c.param1, c.param2, c.param3, c.param4, c.x as f32, c.y as f32, c.z,
            ];
            st.obs.commands.push((c.command as u32, p, now));
            let result = command(st, c.command, p, tuning, now);
            replies.push(ack(c.command, result));
            replies.append(&mut st.outbox);
        }
        m => {
            let name = match m {
                MavMessage::PARAM_SET(s) => s.param_id.to_str().ok(),
                MavMessage::PARAM_REQUEST_READ(r) if r.param_index < 0 => r.param_id.to_str().ok(),
                _ => None,
            };
            if let Some(out) = st.params.handle(m, system_id) {
                if let Some(n) = name {
                    st.obs.params_touched.push(n.to_string());
                }
                replies.extend(out);
            }
        }
    }
}

/// Message ids the vehicle streams and answers MAV_CMD_REQUEST_MESSAGE for.
const HEARTBEAT_ID: u32 = 0;
const SYS_STATUS_ID: u32 = 1;
const LOCAL_POSITION_NED_ID: u32 = 32;
const AUTOPILOT_VERSION_ID: u32 = 148;
const HOME_POSITION_ID: u32 = 242;
const EXTENDED_SYS_STATE_ID: u32 = 245;
const STREAMED: [u32; 5] = [
    HEARTBEAT_ID,
    SYS_STATUS_ID,
    LOCAL_POSITION_NED_ID,
    HOME_POSITION_ID,
    EXTENDED_SYS_STATE_ID,
];

/// The simulated global origin (PX4 SITL's default, Zürich) that home's latitude,
/// longitude and altitude are reckoned from.
pub const ORIGIN_LAT_DEG: f64 = 47.397742;
pub const ORIGIN_LON_DEG: f64 = 8.545594;
pub const ORIGIN_ALT_M: f64 = 488.0;

/// PX4 v1.15.0 and ArduCopter 4.5.0, release builds (major.minor.patch.type).
const PX4_VERSION: u32 = (1 << 24) | (15 << 16) | 255;
const ARDUPILOT_VERSION: u32 = (4 << 24) | (5 << 16) | 255;

impl State {
    /// The default interval of a streamed message (None: not streamed).
    fn default_interval(&self, id: u32, tuning: &SimMavTuning) -> Option<Duration> {
        match id {
            HEARTBEAT_ID | SYS_STATUS_ID => Some(Duration::from_secs(1)),
            LOCAL_POSITION_NED_ID => Some(Duration::from_secs_f64(
                1.0 / tuning.position_rate_hz.clamp(1.0, 100.0),
            )),
            EXTENDED_SYS_STATE_ID => Some(Duration::from_millis(250)),
            // PX4 streams home at 0.5 Hz.
            HOME_POSITION_ID => Some(Duration::from_secs(2)),
            _ => None,
        }
    }

    fn interval(&self, id: u32, tuning: &SimMavTuning) -> Option<Duration> {
        match self.intervals.get(&id) {
            Some(set) => *set,
            None => self.default_interval(id, tuning),
        }
    }

    fn base_mode(&self) -> MavModeFlag {
        let mut base = MavModeFlag::MAV_MODE_FLAG_CUSTOM_MODE_ENABLED;
        if self.armed {
            base |= MavModeFlag::MAV_MODE_FLAG_SAFETY_ARMED;
        }
        let auto = if self.ardupilot {
            self.custom_mode() == COPTER_GUIDED || self.custom_mode() == COPTER_LAND
        } else {
            self.is_px4(PX4_MAIN_AUTO, None) || self.is_px4(PX4_MAIN_OFFBOARD, None)
        };
        if auto {
            // PX4's flags for its AUTO and OFFBOARD modes.
            base |= MavModeFlag::MAV_MODE_FLAG_STABILIZE_ENABLED
                | MavModeFlag::MAV_MODE_FLAG_GUIDED_ENABLED
                | MavModeFlag::MAV_MODE_FLAG_AUTO_ENABLED;
        }
        base
    }

    /// Message `id` as the vehicle would send it now, if it has it.
    fn message(&self, id: u32) -> Option<MavMessage> {
        let ms = self.boot.elapsed().as_millis() as u32;
        Some(match id {
            HEARTBEAT_ID => MavMessage::HEARTBEAT(HEARTBEAT_DATA {
                custom_mode: self.custom_mode(),
                mavtype: MavType::MAV_TYPE_QUADROTOR,
                autopilot: if self.ardupilot {
                    MavAutopilot::MAV_AUTOPILOT_ARDUPILOTMEGA
                } else {
                    MavAutopilot::MAV_AUTOPILOT_PX4
                },
                base_mode: self.base_mode(),
                system_status: if self.armed {
                    MavState::MAV_STATE_ACTIVE
                } else {
                    MavState::MAV_STATE_STANDBY
                },
                mavlink_version: 3,
            }),
            SYS_STATUS_ID => MavMessage::SYS_STATUS(SYS_STATUS_DATA {
                voltage_battery: (self.battery_v * 1000.0).clamp(0.0, 65534.0) as u16,
                current_battery: -1,
                battery_remaining: -1,
                ..Default::default()
            }),
            LOCAL_POSITION_NED_ID => {
                let ned = self.vehicle.position.to_ned();
                let vel = self.vehicle.velocity.to_ned();
                MavMessage::LOCAL_POSITION_NED(LOCAL_POSITION_NED_DATA {
                    time_boot_ms: ms,
                    x: ned.n as f32,
                    y: ned.e as f32,
                    z: ned.d as f32,
                    vx: vel.n as f32,
                    vy: vel.e as f32,
                    vz: vel.d as f32,
                })
            }
            EXTENDED_SYS_STATE_ID => {
                let landed_state = if !self.armed || self.on_ground() && !self.landing() {
                    MavLandedState::MAV_LANDED_STATE_ON_GROUND
                } else if self.landing() {
                    MavLandedState::MAV_LANDED_STATE_LANDING
                } else {
                    MavLandedState::MAV_LANDED_STATE_IN_AIR
                };
                MavMessage::EXTENDED_SYS_STATE(EXTENDED_SYS_STATE_DATA {
                    vtol_state: MavVtolState::MAV_VTOL_STATE_MC,
                    landed_state,
                })
            }
            HOME_POSITION_ID => {
                let h = self.home.to_ned();
                // Flat earth around the origin: fine for an arena.
                let r = 6_371_000.0;
                let lat = ORIGIN_LAT_DEG + (h.n / r).to_degrees();
                let lon =
                    ORIGIN_LON_DEG + (h.e / (r * ORIGIN_LAT_DEG.to_radians().cos())).to_degrees();
                MavMessage::HOME_POSITION(HOME_POSITION_DATA {
                    latitude: (lat * 1e7).round() as i32,
                    longitude: (lon * 1e7).round() as i32,
                    altitude: ((ORIGIN_ALT_M - h.d) * 1000.0).round() as i32,
                    x: h.n as f32,
                    y: h.e as f32,
                    z: h.d as f32,
                    q: [1.0, 0.0, 0.0, 0.0],
                    ..Default::default()
                })
            }
            AUTOPILOT_VERSION_ID => {
                use MavProtocolCapability as C;
                let encoding = if self.ardupilot {
                    C::MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_C_CAST
                } else {
                    C::MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_BYTEWISE
                };
                MavMessage::AUTOPILOT_VERSION(AUTOPILOT_VERSION_DATA {
                    capabilities: C::MAV_PROTOCOL_CAPABILITY_MAVLINK2
                        | C::MAV_PROTOCOL_CAPABILITY_COMMAND_INT
                        | C::MAV_PROTOCOL_CAPABILITY_SET_POSITION_TARGET_LOCAL_NED
                        | encoding,
                    uid: 0x00da_c00b_0000_0000 | u64::from(self.system_id),
                    flight_sw_version: if self.ardupilot {
                        ARDUPILOT_VERSION
                    } else {
                        PX4_VERSION
                    },
                    ..Default::default()
                })
            }
            _ => return None,
        })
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
                    if !st.armed {
                        // PX4 and ArduPilot set home where they arm.
                        st.home = Arena3::new(st.vehicle.position.x, st.vehicle.position.y, 0.0);
                    }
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
                let fresh = st.setpoint.is_some_and(|(_, t)| {
                    now.saturating_duration_since(t) <= st.offboard_loss(tuning)
                });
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
            let given = f64::from(p[6]);
            let alt = if st.ardupilot {
                // ArduPilot: param7 is the altitude above home; without one,
                // PILOT_TKOFF_ALT (cm), else 2.5 m.
                let pilot = st.params.number("PILOT_TKOFF_ALT", 0.0) / 100.0;
                if given.is_finite() && given > 0.0 {
                    given
                } else if pilot > 0.0 {
                    pilot
                } else {
                    2.5
                }
            } else {
                // PX4: param7 is AMSL (MAVSDK sends NaN); without one, MIS_TAKEOFF_ALT
                // above home.
                let above_home = given - ORIGIN_ALT_M;
                if given.is_finite() && above_home > 0.1 {
                    above_home
                } else {
                    st.params.number("MIS_TAKEOFF_ALT", 2.5)
                }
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
        // MAVSDK still sends the superseded REQUEST_AUTOPILOT_CAPABILITIES; PX4 answers it.
        #[allow(deprecated)]
        MavCmd::MAV_CMD_REQUEST_MESSAGE | MavCmd::MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES => {
            let id = if matches!(cmd, MavCmd::MAV_CMD_REQUEST_MESSAGE) {
                p[0]
            } else {
                AUTOPILOT_VERSION_ID as f32
            };
            if !(id.is_finite() && (0.0..16_777_216.0).contains(&id)) {
                return MAV_RESULT_DENIED;
            }
            let id = id as u32;
            st.obs.requested_messages.push(id);
            match st.message(id) {
                Some(m) => {
                    // The ACK goes first, then the message (PX4's order).
                    st.outbox.push(m);
                    MAV_RESULT_ACCEPTED
                }
                None => MAV_RESULT_UNSUPPORTED,
            }
        }
        MavCmd::MAV_CMD_SET_MESSAGE_INTERVAL => {
            let id = p[0];
            let us = p[1];
            if !(id.is_finite() && us.is_finite() && (0.0..16_777_216.0).contains(&id)) {
                return MAV_RESULT_DENIED;
            }
            let id = id as u32;
            if !STREAMED.contains(&id) {
                return MAV_RESULT_UNSUPPORTED;
            }
            // -1 stops the stream, 0 restores the default, else the interval in µs (at
            // most 100 Hz, the telemetry tick).
            if us < -0.5 {
                st.intervals.insert(id, None);
            } else if us < 0.5 {
                st.intervals.remove(&id);
            } else {
                let d = Duration::from_secs_f64((f64::from(us) / 1e6).clamp(0.01, 3600.0));
                st.intervals.insert(id, Some(d));
            }
            MAV_RESULT_ACCEPTED
        }
        _ => MAV_RESULT_UNSUPPORTED,
    }
}

/// The velocity the vehicle flies this tick, with its mode transitions.
fn flight_target(st: &mut State, tuning: &SimMavTuning, now: Instant) -> Arena3 {
    let setpoint_age = st.setpoint.map(|(_, t)| now.saturating_duration_since(t));
    let offboard_loss = st.offboard_loss(tuning);
    let (gcs_loss, gcs_failsafe) = (
        st.params.seconds("FS_GCS_TIMEOUT", tuning.gcs_loss),
        st.params.number("FS_GCS_ENABLE", 1.0) != 0.0,
    );
    let guided_timeout = st.params.seconds("GUID_TIMEOUT", tuning.guided_timeout);
    let (land_speed, takeoff_speed) = if st.ardupilot {
        (
            st.params.number("LAND_SPEED", tuning.land_speed * 100.0) / 100.0,
            st.params
                .number("WPNAV_SPEED_UP", tuning.takeoff_speed * 100.0)
                / 100.0,
        )
    } else {
        (
            st.params.number("MPC_LAND_SPEED", tuning.land_speed),
            st.params.number("MPC_TKO_SPEED", tuning.takeoff_speed),
        )
    };
    // PX4 offboard loss: hold, then land.
    if st.is_px4(PX4_MAIN_OFFBOARD, None) && setpoint_age.is_none_or(|a| a > offboard_loss) {
        tracing::info!("sim vehicle: offboard lost, holding");
        st.failsafe("Failsafe activated: offboard signal lost, holding", now);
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
        && gcs_failsafe
        && st.armed
        && !st.on_ground()
        && !st.landing()
        && st
            .last_gcs_heartbeat
            .is_none_or(|t| now.saturating_duration_since(t) > gcs_loss)
    {
        st.failsafe("GCS Failsafe: landing", now);
        st.start_landing(now);
    }
    let z = st.vehicle.position.z;
    if st.landing() {
        return Arena3::new(0.0, 0.0, -land_speed);
    }
    if let Some(alt) = st.takeoff_alt {
        let err = alt - z;
        if err.abs() < 0.03 {
            st.takeoff_alt = None;
            if st.is_px4(PX4_MAIN_AUTO, Some(PX4_SUB_AUTO_TAKEOFF)) {
                st.set_mode(px4_custom_mode(PX4_MAIN_AUTO, PX4_SUB_AUTO_LOITER));
            }
        } else {
            return Arena3::new(0.0, 0.0, (2.0 * err).clamp(-takeoff_speed, takeoff_speed));
        }
    }
    let follow = if st.ardupilot {
        st.custom_mode() == COPTER_GUIDED && setpoint_age.is_some_and(|a| a <= guided_timeout)
    } else {
        st.is_px4(PX4_MAIN_OFFBOARD, None)
    };
    match (follow, st.setpoint) {
        (true, Some((v, _))) => v,
        _ => Arena3::default(),
    }
}

/// A physics tick later than this was the simulator's own stall (a loaded machine that runs
/// it beside the gateway), not the vehicle's.
const STARVED: Duration = Duration::from_millis(50);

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
        let gap = now.saturating_duration_since(last);
        let elapsed = gap.as_secs_f64().min(0.1);
        last = now;
        let mut st = lock(&state);
        st.forgive(gap.saturating_sub(STARVED));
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
        st.obs.battery_v = st.battery_v;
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
    // A 100 Hz tick; each streamed message goes out when its interval (default, or as set
    // by MAV_CMD_SET_MESSAGE_INTERVAL) has passed since it last went out.
    let mut tick = tokio::time::interval(Duration::from_millis(10));
    tick.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Skip);
    let mut last: HashMap<u32, Instant> = HashMap::new();
    loop {
        tick.tick().await;
        let now = Instant::now();
        let msgs: Vec<MavMessage> = {
            let mut st = lock(&state);
            let msgs: Vec<MavMessage> = STREAMED
                .iter()
                .filter(|id| {
                    let Some(every) = st.interval(**id, &tuning) else {
                        return false;
                    };
                    // 5 ms of slack so a 10 ms tick keeps a 20 Hz stream at 20 Hz.
                    let due = last.get(*id).is_none_or(|t| {
                        now.saturating_duration_since(*t) + Duration::from_millis(5) >= every
                    });
                    if due {
                        last.insert(**id, now);
                    }
                    due
                })
                .filter_map(|id| st.message(*id))
                .collect();
            let told = st.obs.mode_told.as_ref().map(|(m, _)| m.clone());
            if msgs.iter().any(|m| matches!(m, MavMessage::HEARTBEAT(_)))
                && told.as_ref() != Some(&st.obs.mode)
            {
                st.obs.mode_told = Some((st.obs.mode.clone(), now));
            }
            msgs
        };
        let texts: Vec<MavMessage> = lock(&state)
            .texts
            .drain(..)
            .map(|(severity, text)| {
                MavMessage::STATUSTEXT(STATUSTEXT_DATA {
                    severity,
                    text: text.as_str().into(),
                })
            })
            .collect();
        // A warning goes out three times: STATUSTEXT has no acknowledgement and the
        // link may lose one.
        for m in texts.iter().chain(&texts).chain(&texts) {
            tx.send(m.clone());
        }
        for m in msgs {
            tx.send(m);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_datagrams_kind_is_its_first_frames_message_id() {
        let h = MavHeader::default();
        let hb = codec::encode(h, &MavMessage::HEARTBEAT(Default::default()));
        let sp = codec::encode(
            h,
            &MavMessage::SET_POSITION_TARGET_LOCAL_NED(Default::default()),
        );
        let vision = codec::encode(h, &MavMessage::VISION_POSITION_ESTIMATE(Default::default()));
        assert_eq!(message_id(&hb), 0);
        assert_eq!(message_id(&sp), 84);
        assert_eq!(message_id(&vision), 102);
        assert_eq!(message_id(&[0xFE, 9, 0, 1, 1, 76, 0]), 76, "MAVLink 1");
        assert_eq!(message_id(b"junk"), 0);
    }

    fn state(ardupilot: bool) -> State {
        let t = SimMavTuning::default();
        State {
            ardupilot,
            system_id: 1,
            params: if ardupilot {
                Params::ardupilot(&t, 1)
            } else {
                Params::px4(&t, 1)
            },
            intervals: HashMap::new(),
            home: Arena3::default(),
            boot: Instant::now(),
            outbox: Vec::new(),
            vehicle: Vehicle::at(Arena3::new(0.0, 0.0, 0.0)),
            armed: false,
            mode: Mode::Custom(px4_custom_mode(PX4_MAIN_AUTO, PX4_SUB_AUTO_LOITER)),
            setpoint: None,
            takeoff_alt: None,
            last_gcs_heartbeat: None,
            battery_v: 16.0,
            texts: Vec::new(),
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
    fn the_simulators_own_stall_is_no_offboard_loss() {
        let t = SimMavTuning::default();
        let t0 = Instant::now();
        let mut st = state(false);
        st.armed = true;
        st.vehicle.position.z = 1.0;
        st.setpoint = Some((Arena3::new(0.5, 0.0, 0.0), t0));
        st.set_mode(px4_custom_mode(PX4_MAIN_OFFBOARD, 0));
        // Starved for 550 ms of the 600: the vehicle's own time saw 50 ms pass.
        st.forgive(Duration::from_millis(550));
        let woke = t0 + Duration::from_millis(600);
        assert_eq!(flight_target(&mut st, &t, woke).x, 0.5);
        assert_eq!(st.mode_name(), "OFFBOARD");
        // Its own time then runs on: 600 ms more with no setpoint is offboard loss.
        let lost = woke + Duration::from_millis(600);
        assert_eq!(flight_target(&mut st, &t, lost), Arena3::default());
        assert_eq!(st.mode_name(), "AUTO.LOITER");
    }

    /// The offboard root cause: MAVSDK takes off, then starts OFFBOARD while still
    /// climbing. PX4 ends AUTO.TAKEOFF on the mode change and follows the setpoints; the
    /// simulator used to keep climbing and, at the takeoff altitude, switched itself to
    /// AUTO.LOITER (MAVSDK's HOLD) over the accepted OFFBOARD.
    #[test]
    fn offboard_during_a_takeoff_climb_ends_the_climb_and_follows_setpoints() {
        let t = SimMavTuning::default();
        let t0 = Instant::now();
        let mut st = state(false);
        st.armed = true;
        let nan_alt = [0.0, 0.0, 0.0, f32::NAN, f32::NAN, f32::NAN, f32::NAN];
        assert_eq!(
            command(&mut st, MavCmd::MAV_CMD_NAV_TAKEOFF, nan_alt, &t, t0),
            MavResult::MAV_RESULT_ACCEPTED
        );
        assert_eq!(st.mode_name(), "AUTO.TAKEOFF");
        // Without an altitude PX4 climbs to MIS_TAKEOFF_ALT.
        assert_eq!(st.takeoff_alt, Some(2.5));
        st.vehicle.position.z = 0.5;
        st.setpoint = Some((Arena3::new(0.3, 0.0, 0.0), t0));
        let armed_offboard = [129.0, 6.0, 0.0, 0.0, 0.0, 0.0, 0.0];
        assert_eq!(
            command(&mut st, MavCmd::MAV_CMD_DO_SET_MODE, armed_offboard, &t, t0),
            MavResult::MAV_RESULT_ACCEPTED
        );
        assert_eq!(flight_target(&mut st, &t, t0), Arena3::new(0.3, 0.0, 0.0));
        st.vehicle.position.z = 2.5;
        let _ = flight_target(&mut st, &t, t0);
        assert_eq!(st.mode_name(), "OFFBOARD");
    }

    #[test]
    fn px4_takeoff_honours_mis_takeoff_alt_and_an_amsl_altitude() {
        let t = SimMavTuning::default();
        let now = Instant::now();
        let mut st = state(false);
        st.armed = true;
        let set = MavMessage::PARAM_SET(PARAM_SET_DATA {
            param_value: 1.2,
            target_system: 1,
            target_component: 1,
            param_id: "MIS_TAKEOFF_ALT".into(),
            param_type: MavParamType::MAV_PARAM_TYPE_REAL32,
        });
        let mut out = Vec::new();
        handle(&mut st, &set, 1, &t, now, &mut out);
        assert!(matches!(&out[..], [MavMessage::PARAM_VALUE(v)] if v.param_value == 1.2));
        let nan_alt = [0.0, 0.0, 0.0, f32::NAN, f32::NAN, f32::NAN, f32::NAN];
        command(&mut st, MavCmd::MAV_CMD_NAV_TAKEOFF, nan_alt, &t, now);
        assert_eq!(st.takeoff_alt.map(|a| (a * 1e6).round()), Some(1.2e6));
        let amsl = [0.0, 0.0, 0.0, 0.0, 0.0, 0.0, (ORIGIN_ALT_M + 3.0) as f32];
        command(&mut st, MavCmd::MAV_CMD_NAV_TAKEOFF, amsl, &t, now);
        assert!(st.takeoff_alt.is_some_and(|a| (a - 3.0).abs() < 1e-3));
    }

    #[test]
    fn request_message_acks_then_sends_and_command_int_is_answered() {
        let t = SimMavTuning::default();
        let now = Instant::now();
        let mut st = state(false);
        let mut out = Vec::new();
        let req = MavMessage::COMMAND_LONG(COMMAND_LONG_DATA {
            param1: AUTOPILOT_VERSION_ID as f32,
            command: MavCmd::MAV_CMD_REQUEST_MESSAGE,
            target_system: 1,
            target_component: 1,
            ..Default::default()
        });
        handle(&mut st, &req, 1, &t, now, &mut out);
        assert!(
            matches!(&out[..], [MavMessage::COMMAND_ACK(a), MavMessage::AUTOPILOT_VERSION(v)]
                if a.result == MavResult::MAV_RESULT_ACCEPTED && v.flight_sw_version >> 24 == 1),
            "{out:?}"
        );
        out.clear();
        let unknown = MavMessage::COMMAND_INT(COMMAND_INT_DATA {
            param1: 9999.0,
            command: MavCmd::MAV_CMD_REQUEST_MESSAGE,
            target_system: 1,
            target_component: 1,
            ..Default::default()
        });
        handle(&mut st, &unknown, 1, &t, now, &mut out);
        assert!(
            matches!(&out[..], [MavMessage::COMMAND_ACK(a)] if a.result == MavResult::MAV_RESULT_UNSUPPORTED),
            "{out:?}"
        );
        // SET_MESSAGE_INTERVAL: 10 Hz position, then off, then default.
        let every = |st: &mut State, us: f32| {
            command(
                st,
                MavCmd::MAV_CMD_SET_MESSAGE_INTERVAL,
                [LOCAL_POSITION_NED_ID as f32, us, 0.0, 0.0, 0.0, 0.0, 0.0],
                &t,
                now,
            )
        };
        assert_eq!(every(&mut st, 100_000.0), MavResult::MAV_RESULT_ACCEPTED);
        assert_eq!(
            st.interval(LOCAL_POSITION_NED_ID, &t),
            Some(Duration::from_millis(100))
        );
        every(&mut st, -1.0);
        assert_eq!(st.interval(LOCAL_POSITION_NED_ID, &t), None);
        every(&mut st, 0.0);
        assert_eq!(
            st.interval(LOCAL_POSITION_NED_ID, &t),
            st.default_interval(LOCAL_POSITION_NED_ID, &t)
        );
        assert_eq!(every(&mut st, f32::NAN), MavResult::MAV_RESULT_DENIED);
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
