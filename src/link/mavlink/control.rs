//! What the link knows about the vehicle and what it sends it: a pure state machine fed
//! decoded messages and clock ticks, returning the messages to send. No sockets, no tasks.

use std::collections::HashMap;
use std::time::{Duration, Instant};

use ::mavlink::dialects::common::*;

use super::codec::{TYPE_MASK_VELOCITY_ONLY, TYPE_MASK_VELOCITY_YAW};
use crate::frames::Arena3;
use crate::link::{Command, Takeover, TakeoverKind, STALL};

/// PX4 custom main modes (`px4_custom_mode.h`).
pub const PX4_MAIN_POSCTL: u32 = 3;
pub const PX4_MAIN_AUTO: u32 = 4;
pub const PX4_MAIN_OFFBOARD: u32 = 6;
/// PX4 AUTO sub modes.
pub const PX4_SUB_AUTO_TAKEOFF: u32 = 2;
pub const PX4_SUB_AUTO_LOITER: u32 = 3;
pub const PX4_SUB_AUTO_LAND: u32 = 6;
/// ArduCopter flight modes.
pub const COPTER_GUIDED: u32 = 4;
pub const COPTER_LOITER: u32 = 5;
pub const COPTER_LAND: u32 = 9;
/// COMPONENT_ARM_DISARM param2 that forces a disarm in the air (motor kill).
pub const FORCE_DISARM_MAGIC: f32 = 21196.0;

/// Packs a PX4 main/sub mode into HEARTBEAT.custom_mode.
pub const fn px4_custom_mode(main: u32, sub: u32) -> u32 {
    (main << 16) | (sub << 24)
}

/// Which flight stack is at the other end.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Autopilot {
    Px4,
    ArduPilot,
    Other,
}

/// A flight mode as the flight stack's own ground stations name it.
pub fn mode_name(autopilot: Autopilot, custom_mode: u32) -> String {
    match autopilot {
        Autopilot::Px4 => {
            let main = (custom_mode >> 16) & 0xFF;
            let sub = (custom_mode >> 24) & 0xFF;
            let s = match (main, sub) {
                (1, _) => "MANUAL",
                (2, _) => "ALTCTL",
                (3, _) => "POSCTL",
                (4, 1) => "AUTO.READY",
                (4, 2) => "AUTO.TAKEOFF",
                (4, 3) => "AUTO.LOITER",
                (4, 4) => "AUTO.MISSION",
                (4, 5) => "AUTO.RTL",
                (4, 6) => "AUTO.LAND",
                (4, 8) => "AUTO.FOLLOW_TARGET",
                (4, 9) => "AUTO.PRECLAND",
                (4, _) => "AUTO",
                (5, _) => "ACRO",
                (6, _) => "OFFBOARD",
                (7, _) => "STABILIZED",
                (8, _) => "RATTITUDE",
                _ => return format!("PX4({main}.{sub})"),
            };
            s.to_string()
        }
        Autopilot::ArduPilot => {
            let s = match custom_mode {
                0 => "STABILIZE",
                1 => "ACRO",
                2 => "ALT_HOLD",
                3 => "AUTO",
                4 => "GUIDED",
                5 => "LOITER",
                6 => "RTL",
                7 => "CIRCLE",
                9 => "LAND",
                11 => "DRIFT",
                13 => "SPORT",
                16 => "POSHOLD",
                17 => "BRAKE",
                20 => "GUIDED_NOGPS",
                21 => "SMART_RTL",
                m => return format!("MODE({m})"),
            };
            s.to_string()
        }
        Autopilot::Other => format!("CUSTOM({custom_mode})"),
    }
}

/// Vehicle state as heard over the link.
#[derive(Debug, Clone)]
pub struct VehicleState {
    /// The vehicle's system and component id, from its first heartbeat.
    pub target: Option<(u8, u8)>,
    pub autopilot: Autopilot,
    pub armed: bool,
    pub custom_mode: u32,
    pub last_heartbeat: Option<Instant>,
    /// When the vehicle last sent any valid message (liveness: heartbeats come at 1 Hz,
    /// position at 10-30 Hz, so a lost link shows in a fraction of a second).
    pub last_message: Option<Instant>,
    pub landed_state: MavLandedState,
    /// Altitude above the local origin from LOCAL_POSITION_NED (m, up).
    pub local_z: Option<(f64, Instant)>,
    /// Latest forwarded mocap altitude and yaw (NED yaw, rad).
    pub mocap_z: Option<(f64, Instant)>,
    pub mocap_yaw: Option<f32>,
    pub battery_v: Option<f64>,
    /// Latest COMMAND_ACK per command id: accepted, and when.
    pub acks: HashMap<u32, (MavResult, Instant)>,
    /// The vehicle's last STATUSTEXT of severity WARNING or worse, and when.
    pub warning: Option<(String, Instant)>,
}

impl Default for VehicleState {
    fn default() -> Self {
        VehicleState {
            target: None,
            autopilot: Autopilot::Other,
            armed: false,
            custom_mode: 0,
            last_heartbeat: None,
            last_message: None,
            landed_state: MavLandedState::MAV_LANDED_STATE_UNDEFINED,
            local_z: None,
            mocap_z: None,
            mocap_yaw: None,
            battery_v: None,
            acks: HashMap::new(),
            warning: None,
        }
    }
}

/// Mocap altitude older than this falls back to the vehicle's own estimate.
const MOCAP_STALE: Duration = Duration::from_millis(500);

impl VehicleState {
    /// Applies one message from `sys`/`comp`. Messages from other systems once the vehicle
    /// is known, and other ground stations' heartbeats, are ignored.
    pub fn apply(&mut self, sys: u8, comp: u8, msg: &MavMessage, now: Instant) {
        if let MavMessage::HEARTBEAT(hb) = msg {
            if hb.mavtype == MavType::MAV_TYPE_GCS {
                return;
            }
            if self.target.is_none() {
                self.target = Some((sys, comp));
                tracing::info!(system = sys, component = comp, autopilot = ?hb.autopilot, "vehicle heard");
            }
        }
        if self.target.map(|(s, _)| s) != Some(sys) {
            return;
        }
        self.last_message = Some(now);
        match msg {
            MavMessage::HEARTBEAT(hb) => {
                self.autopilot = match hb.autopilot {
                    MavAutopilot::MAV_AUTOPILOT_PX4 => Autopilot::Px4,
                    MavAutopilot::MAV_AUTOPILOT_ARDUPILOTMEGA => Autopilot::ArduPilot,
                    _ => Autopilot::Other,
                };
                self.armed = hb
                    .base_mode
                    .contains(MavModeFlag::MAV_MODE_FLAG_SAFETY_ARMED);
                self.custom_mode = hb.custom_mode;
                self.last_heartbeat = Some(now);
            }
            MavMessage::COMMAND_ACK(ack) => {
                self.acks.insert(ack.command as u32, (ack.result, now));
            }
            MavMessage::LOCAL_POSITION_NED(p) => {
                self.local_z = Some((-f64::from(p.z), now));
            }
            MavMessage::EXTENDED_SYS_STATE(s) => self.landed_state = s.landed_state,
            MavMessage::SYS_STATUS(s) => {
                self.battery_v =
                    (s.voltage_battery != u16::MAX).then(|| f64::from(s.voltage_battery) / 1000.0);
            }
            MavMessage::STATUSTEXT(t)
                if (t.severity as u32) <= MavSeverity::MAV_SEVERITY_WARNING as u32 =>
            {
                let text = t.text.to_str().unwrap_or("").trim_end_matches('\0').trim();
                tracing::warn!(text, severity = ?t.severity, "vehicle says");
                self.warning = Some((text.to_string(), now));
            }
            _ => {}
        }
    }

    /// The flight mode's name.
    pub fn mode(&self) -> String {
        if self.last_heartbeat.is_none() {
            return String::new();
        }
        mode_name(self.autopilot, self.custom_mode)
    }

    /// Altitude (m, up): fresh mocap first, else the vehicle's local position.
    pub fn altitude(&self, now: Instant) -> Option<f64> {
        match self.mocap_z {
            Some((z, at)) if now.saturating_duration_since(at) < MOCAP_STALE => Some(z),
            _ => self.local_z.map(|(z, _)| z),
        }
    }

    /// Whether the vehicle reports being in the air.
    pub fn airborne(&self, now: Instant) -> bool {
        use ::mavlink::dialects::common::MavLandedState::*;
        match self.landed_state {
            MAV_LANDED_STATE_IN_AIR | MAV_LANDED_STATE_TAKEOFF | MAV_LANDED_STATE_LANDING => true,
            MAV_LANDED_STATE_ON_GROUND => false,
            MAV_LANDED_STATE_UNDEFINED => self.altitude(now).is_some_and(|z| z > 0.2),
        }
    }

    fn accepted_since(&self, cmd: MavCmd, since: Instant) -> bool {
        matches!(self.acks.get(&(cmd as u32)), Some((MavResult::MAV_RESULT_ACCEPTED, at)) if *at >= since)
    }

    fn heartbeat_since(&self, since: Instant) -> bool {
        self.last_heartbeat.is_some_and(|t| t >= since)
    }

    fn in_px4_mode(&self, main: u32, sub: Option<u32>) -> bool {
        let m = (self.custom_mode >> 16) & 0xFF;
        let s = (self.custom_mode >> 24) & 0xFF;
        m == main && sub.is_none_or(|x| x == s)
    }
}

/// After a stall, how long after it a heartbeat must come to be the vehicle's fresh word.
pub const RESYNC: Duration = Duration::from_millis(1100);

/// Whether `cmd` keeps the vehicle flying under the gateway (takeoff, velocity, hover).
fn is_flight(cmd: Command) -> bool {
    matches!(
        cmd,
        Command::Takeoff { .. } | Command::Velocity { .. } | Command::Hover
    )
}

/// Why a vehicle flown in OFFBOARD or GUIDED is now in `custom_mode`: a manual mode is its
/// safety pilot's (an RC mode switch, as QGroundControl reads it); an automatic one is a
/// failsafe of its own. The vehicle's last warning names the failsafe, where it said one.
pub fn classify_mode(
    autopilot: Autopilot,
    custom_mode: u32,
    warning: Option<&str>,
) -> (TakeoverKind, String) {
    let pilot = match autopilot {
        // MANUAL, ALTCTL, POSCTL, ACRO, STABILIZED, RATTITUDE.
        Autopilot::Px4 => matches!((custom_mode >> 16) & 0xFF, 1 | 2 | 3 | 5 | 7 | 8),
        // STABILIZE, ACRO, ALT_HOLD, LOITER, DRIFT, SPORT, POSHOLD.
        Autopilot::ArduPilot => matches!(custom_mode, 0 | 1 | 2 | 5 | 11 | 13 | 16),
        Autopilot::Other => false,
    };
    if pilot {
        return (TakeoverKind::PilotTakeover, "pilot_takeover".into());
    }
    let cause = warning.map(failsafe_cause).unwrap_or_else(|| {
        format!(
            "{} by the vehicle",
            mode_name(autopilot, custom_mode).to_lowercase()
        )
    });
    (TakeoverKind::Failsafe, format!("failsafe: {cause}"))
}

/// A failsafe's cause from the vehicle's warning, in a few words.
fn failsafe_cause(text: &str) -> String {
    let t = text.to_lowercase();
    let known = [
        ("offboard", "offboard loss"),
        ("battery", "low battery"),
        ("geofence", "geofence"),
        ("gcs", "ground station link loss"),
        ("data link", "ground station link loss"),
        ("rc ", "rc loss"),
        ("position", "position loss"),
    ];
    known
        .iter()
        .find(|(k, _)| t.contains(k))
        .map_or_else(|| text.to_string(), |(_, c)| c.to_string())
}

/// Vertical speed limit of the altitude hold (m/s).
pub const VZ_LIMIT: f64 = 0.5;
/// Altitude hold gain (1/s).
pub const ALT_KP: f64 = 1.0;
/// How long setpoints stream before OFFBOARD is requested.
pub const PRESTREAM: Duration = Duration::from_millis(1000);
/// Retry period of unacknowledged commands.
pub const RETRY: Duration = Duration::from_millis(500);

/// The vertical velocity (m/s, up) that holds `target` from `z`.
pub fn altitude_hold(target: f64, z: Option<f64>) -> f64 {
    match z {
        Some(z) if z.is_finite() && target.is_finite() => {
            (ALT_KP * (target - z)).clamp(-VZ_LIMIT, VZ_LIMIT)
        }
        _ => 0.0,
    }
}

/// A non-finite component (a NaN from upstream) becomes 0: never stream NaN.
fn finite(v: f64) -> f64 {
    if v.is_finite() {
        v
    } else {
        0.0
    }
}

/// Turns commands into the messages the vehicle needs, tick by tick.
#[derive(Debug)]
pub struct Controller {
    cmd: Option<Command>,
    since: Instant,
    /// Altitude to hold when hovering.
    hold_alt: Option<f64>,
    /// Since when setpoints have been streamed without a gap.
    streaming_since: Option<Instant>,
    last_sent: HashMap<u32, Instant>,
    epoch: Instant,
    /// Since when the vehicle has flown in the mode the link put it in (armed, OFFBOARD
    /// or GUIDED) under a flight command; whether it was seen in the air since.
    engaged: Option<Instant>,
    airborne_seen: bool,
    /// Before it is engaged (a takeoff on its way: setpoints streaming, OFFBOARD and
    /// arming asked): the mode it was in when the command came, and whether it has been
    /// in the link's mode since. A pilot's mode it was not in then, or after it was in
    /// the link's, is its safety pilot's switch.
    start_mode: Option<u32>,
    saw_mode: bool,
    /// The vehicle is no longer the gateway's: nothing but an emergency stop goes out
    /// until the next takeoff (an operator's).
    takeover: Option<Takeover>,
    last_tick: Option<Instant>,
    /// After a gap in the ticks: nothing goes out until a heartbeat at or after this.
    resync: Option<Instant>,
}

impl Controller {
    pub fn new(now: Instant) -> Controller {
        Controller {
            cmd: None,
            since: now,
            hold_alt: None,
            streaming_since: None,
            last_sent: HashMap::new(),
            epoch: now,
            engaged: None,
            airborne_seen: false,
            start_mode: None,
            saw_mode: false,
            takeover: None,
            last_tick: None,
            resync: None,
        }
    }

    /// Whether (and how) the vehicle took itself out of the gateway's hands.
    pub fn takeover(&self) -> Option<&Takeover> {
        self.takeover.as_ref()
    }

    /// Whether the link waits for the vehicle to speak afresh after a stall.
    pub fn resyncing(&self) -> bool {
        self.resync.is_some()
    }

    /// The command being carried out.
    pub fn command(&self) -> Option<Command> {
        self.cmd
    }

    /// Replaces the command. Repeating the same command keeps its progress.
    pub fn set_command(&mut self, cmd: Command, now: Instant) {
        let same_kind = self
            .cmd
            .is_some_and(|c| std::mem::discriminant(&c) == std::mem::discriminant(&cmd));
        if !same_kind {
            self.since = now;
            self.last_sent.clear();
            self.start_mode = None;
            self.saw_mode = false;
        }
        match cmd {
            Command::Takeoff { altitude } | Command::Velocity { altitude, .. } => {
                self.hold_alt = Some(altitude)
            }
            Command::Land | Command::EmergencyStop => self.hold_alt = None,
            Command::Hover => {}
        }
        // The flight's engagement lasts through the gateway's own Land (a pilot can still
        // take it then), and ends with the emergency stop or a new takeoff.
        if cmd == Command::EmergencyStop || (!same_kind && matches!(cmd, Command::Takeoff { .. })) {
            self.engaged = None;
            self.airborne_seen = false;
        }
        if matches!(cmd, Command::Takeoff { .. }) {
            self.release(now);
        }
        self.cmd = Some(cmd);
    }

    /// An operator's takeoff of this drone: after a takeover it is the gateway's again.
    pub fn release(&mut self, now: Instant) {
        if self.takeover.take().is_some() {
            tracing::warn!("takeoff after the vehicle's takeover: the gateway flies it again");
            self.engaged = None;
            self.airborne_seen = false;
            self.since = now;
            self.last_sent.clear();
            self.start_mode = None;
            self.saw_mode = false;
        }
    }

    /// Judges what the vehicle says against what it was told: once it flies in the mode
    /// the link put it in, leaving that mode, disarming, or landing is the vehicle's (or
    /// its pilot's) doing.
    fn watch(&mut self, v: &VehicleState, now: Instant) -> Option<Takeover> {
        let cmd = self.cmd?;
        let landing = cmd == Command::Land;
        if !is_flight(cmd) && !landing {
            return None;
        }
        let hb = v.last_heartbeat?;
        let in_mode = match v.autopilot {
            Autopilot::Px4 => v.in_px4_mode(PX4_MAIN_OFFBOARD, None),
            Autopilot::ArduPilot => v.custom_mode == COPTER_GUIDED,
            Autopilot::Other => return None,
        };
        let Some(engaged) = self.engaged else {
            // The mode it was in when the command came: the first tick after it still
            // reads the heartbeat from before (the vehicle speaks about once a second).
            let start = *self.start_mode.get_or_insert(v.custom_mode);
            if !landing && hb >= self.since {
                self.saw_mode |= in_mode;
                let (kind, reason) = classify_mode(v.autopilot, v.custom_mode, None);
                if kind == TakeoverKind::PilotTakeover && (v.custom_mode != start || self.saw_mode)
                {
                    // Its pilot switched it during the takeoff: no OFFBOARD, no arming
                    // against the RC.
                    return Some(Takeover {
                        kind,
                        reason,
                        words: format!("mode {} during the takeoff", v.mode()),
                    });
                }
                if v.armed && in_mode {
                    self.engaged = Some(now);
                }
            }
            return None;
        };
        if v.airborne(now) {
            self.airborne_seen = true;
        }
        if hb < engaged {
            return None;
        }
        let mode = v.mode();
        let warning = v
            .warning
            .as_ref()
            .filter(|(_, at)| now.saturating_duration_since(*at) < Duration::from_secs(10))
            .map(|(t, _)| t.clone());
        let words = match &warning {
            Some(w) => format!("mode {mode}; \"{w}\""),
            None => format!("mode {mode}"),
        };
        let (kind, reason) = if landing {
            // Under the gateway's own Land the landing mode, the disarm and the ground are
            // its doing; a pilot's mode, or out of its mode a failsafe the vehicle
            // announced since it flew (as after a stall of the gateway), are not.
            let failsafe = warning.as_deref().filter(|w| {
                w.to_lowercase().contains("failsafe")
                    && v.warning.as_ref().is_some_and(|(_, at)| *at >= engaged)
            });
            let (kind, reason) = classify_mode(v.autopilot, v.custom_mode, failsafe);
            let ours = kind == TakeoverKind::Failsafe && failsafe.is_none();
            if in_mode || ours {
                return None;
            }
            (kind, reason)
        } else if !in_mode {
            classify_mode(v.autopilot, v.custom_mode, warning.as_deref())
        } else if !v.armed {
            (TakeoverKind::Disarmed, "disarmed".to_string())
        } else if self.airborne_seen && v.landed_state == MavLandedState::MAV_LANDED_STATE_ON_GROUND
        {
            (TakeoverKind::Landed, "landed".to_string())
        } else {
            return None;
        };
        let reason = if !v.armed && kind == TakeoverKind::Failsafe {
            format!("{reason} (disarmed)")
        } else {
            reason
        };
        Some(Takeover {
            kind,
            reason,
            words,
        })
    }

    /// The messages to send now.
    pub fn tick(&mut self, v: &VehicleState, now: Instant) -> Vec<MavMessage> {
        let mut out = Vec::new();
        // A gap in the ticks: the gateway (or this task) stalled, and the vehicle may have
        // acted on its own meanwhile. Nothing goes out from the state held before the gap
        // until a heartbeat that surely came after it (one heartbeat period later: the
        // socket's backlog is read first) says where the vehicle is.
        if self
            .last_tick
            .is_some_and(|t| now.saturating_duration_since(t) > STALL)
        {
            tracing::warn!(
                gap_s = now
                    .saturating_duration_since(self.last_tick.unwrap_or(now))
                    .as_secs_f64(),
                "the link's ticks stalled: waiting for the vehicle's word before sending"
            );
            self.resync = Some(now + RESYNC);
        }
        self.last_tick = Some(now);
        let Some(cmd) = self.cmd else {
            return out;
        };
        let kill = cmd == Command::EmergencyStop;
        if let Some(t) = self.resync {
            if v.heartbeat_since(t) {
                self.resync = None;
            } else if !kill {
                self.streaming_since = None;
                return out;
            }
        }
        if self.takeover.is_none() {
            if let Some(t) = self.watch(v, now) {
                tracing::warn!(reason = %t.reason, words = %t.words, "the vehicle left the gateway's hands: sending it nothing more");
                self.takeover = Some(t);
            }
        }
        if self.takeover.is_some() && !kill {
            self.streaming_since = None;
            return out;
        }
        let (ts, tc) = v.target.unwrap_or((1, 1));
        let mut stream = None;
        match cmd {
            Command::EmergencyStop => {
                self.streaming_since = None;
                if v.armed || !v.heartbeat_since(self.since) {
                    // Every tick, not rate limited: a kill must get through a lossy link.
                    out.push(command_long(
                        ts,
                        tc,
                        MavCmd::MAV_CMD_COMPONENT_ARM_DISARM,
                        [0.0, FORCE_DISARM_MAGIC, 0.0, 0.0, 0.0, 0.0, 0.0],
                    ));
                }
                return out;
            }
            _ if v.target.is_none() => return out,
            Command::Land => {
                let landing = v.accepted_since(MavCmd::MAV_CMD_NAV_LAND, self.since)
                    || (v.autopilot == Autopilot::Px4
                        && v.heartbeat_since(self.since)
                        && v.in_px4_mode(PX4_MAIN_AUTO, Some(PX4_SUB_AUTO_LAND)))
                    || (v.autopilot == Autopilot::ArduPilot
                        && v.heartbeat_since(self.since)
                        && v.custom_mode == COPTER_LAND);
                // Disarmed out of OFFBOARD, by a heartbeat newer than the command: nothing
                // to feed. (A land during a takeoff can find the vehicle in OFFBOARD not yet
                // armed, or armed by a command still on its way.)
                let down = !v.armed
                    && v.heartbeat_since(self.since)
                    && !v.in_px4_mode(PX4_MAIN_OFFBOARD, None);
                if !landing && v.armed {
                    self.retry(&mut out, now, ts, tc, MavCmd::MAV_CMD_NAV_LAND, [0.0; 7]);
                }
                if !landing
                    && !down
                    && v.autopilot == Autopilot::Px4
                    && self.streaming_since.is_some()
                {
                    // Keep OFFBOARD fed until the vehicle takes over the landing (or is
                    // disarmed out of it), so that its offboard-loss failsafe never has to.
                    stream = Some((Arena3::default(), 0.0));
                }
            }
            Command::Takeoff { altitude } => match v.autopilot {
                Autopilot::ArduPilot => {
                    if v.custom_mode != COPTER_GUIDED {
                        self.retry(
                            &mut out,
                            now,
                            ts,
                            tc,
                            MavCmd::MAV_CMD_DO_SET_MODE,
                            [1.0, COPTER_GUIDED as f32, 0.0, 0.0, 0.0, 0.0, 0.0],
                        );
                    } else if !v.armed {
                        self.arm(&mut out, now, ts, tc);
                    } else if !v.accepted_since(MavCmd::MAV_CMD_NAV_TAKEOFF, self.since) {
                        self.retry(
                            &mut out,
                            now,
                            ts,
                            tc,
                            MavCmd::MAV_CMD_NAV_TAKEOFF,
                            [0.0, 0.0, 0.0, f32::NAN, 0.0, 0.0, altitude as f32],
                        );
                    }
                }
                _ => {
                    let offboard = v.in_px4_mode(PX4_MAIN_OFFBOARD, None);
                    let climbing = offboard && v.armed;
                    let vz = if climbing {
                        altitude_hold(altitude, v.altitude(now))
                    } else {
                        0.0
                    };
                    stream = Some((Arena3::default(), vz));
                    let streamed = self
                        .streaming_since
                        .is_some_and(|t| now.saturating_duration_since(t) >= PRESTREAM);
                    if streamed && !offboard {
                        self.retry(
                            &mut out,
                            now,
                            ts,
                            tc,
                            MavCmd::MAV_CMD_DO_SET_MODE,
                            [1.0, PX4_MAIN_OFFBOARD as f32, 0.0, 0.0, 0.0, 0.0, 0.0],
                        );
                    } else if streamed && !v.armed {
                        self.arm(&mut out, now, ts, tc);
                    }
                }
            },
            Command::Velocity { velocity, altitude } => {
                let vz = altitude_hold(altitude, v.altitude(now));
                stream = Some((velocity, vz));
            }
            Command::Hover => {
                let alt = self.hold_alt.or(v.altitude(now));
                if self.hold_alt.is_none() {
                    self.hold_alt = alt;
                }
                let vz = alt.map_or(0.0, |a| altitude_hold(a, v.altitude(now)));
                stream = Some((Arena3::default(), vz));
            }
        }
        match stream {
            Some((vel, vz_up)) => {
                self.streaming_since.get_or_insert(now);
                let ned = Arena3::new(finite(vel.x), finite(vel.y), finite(vz_up)).to_ned();
                let ms = now.saturating_duration_since(self.epoch).as_millis() as u32;
                out.push(velocity_setpoint(
                    ts,
                    tc,
                    v.autopilot,
                    ms,
                    [ned.n as f32, ned.e as f32, ned.d as f32],
                    v.mocap_yaw.unwrap_or(0.0),
                ));
            }
            None => self.streaming_since = None,
        }
        out
    }

    fn arm(&mut self, out: &mut Vec<MavMessage>, now: Instant, ts: u8, tc: u8) {
        self.retry(
            out,
            now,
            ts,
            tc,
            MavCmd::MAV_CMD_COMPONENT_ARM_DISARM,
            [1.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0],
        );
    }

    fn retry(
        &mut self,
        out: &mut Vec<MavMessage>,
        now: Instant,
        ts: u8,
        tc: u8,
        cmd: MavCmd,
        params: [f32; 7],
    ) {
        let key = cmd as u32;
        let due = self
            .last_sent
            .get(&key)
            .is_none_or(|t| now.saturating_duration_since(*t) >= RETRY);
        if due {
            self.last_sent.insert(key, now);
            out.push(command_long(ts, tc, cmd, params));
        }
    }
}

/// A COMMAND_LONG.
pub fn command_long(ts: u8, tc: u8, command: MavCmd, p: [f32; 7]) -> MavMessage {
    MavMessage::COMMAND_LONG(COMMAND_LONG_DATA {
        param1: p[0],
        param2: p[1],
        param3: p[2],
        param4: p[3],
        param5: p[4],
        param6: p[5],
        param7: p[6],
        command,
        target_system: ts,
        target_component: tc,
        confirmation: 0,
    })
}

/// A velocity setpoint in MAV_FRAME_LOCAL_NED (m/s north, east, down), in the flavour the
/// flight stack wants: PX4 velocity + yaw, ArduPilot velocity only.
pub fn velocity_setpoint(
    ts: u8,
    tc: u8,
    autopilot: Autopilot,
    time_boot_ms: u32,
    ned: [f32; 3],
    yaw: f32,
) -> MavMessage {
    let mask = match autopilot {
        Autopilot::ArduPilot => TYPE_MASK_VELOCITY_ONLY,
        _ => TYPE_MASK_VELOCITY_YAW,
    };
    MavMessage::SET_POSITION_TARGET_LOCAL_NED(SET_POSITION_TARGET_LOCAL_NED_DATA {
        time_boot_ms,
        vx: ned[0],
        vy: ned[1],
        vz: ned[2],
        yaw,
        type_mask: PositionTargetTypemask::from_bits_retain(mask),
        target_system: ts,
        target_component: tc,
        coordinate_frame: MavFrame::MAV_FRAME_LOCAL_NED,
        ..Default::default()
    })
}

/// Roll, pitch, yaw (rad) in NED/FRD of an arena-frame (ENU/FLU) quaternion x, y, z, w.
pub fn ned_euler(q: [f64; 4]) -> [f32; 3] {
    let [x, y, z, w] = q;
    let n = (x * x + y * y + z * z + w * w).sqrt();
    let (x, y, z, w) = if n > 1e-9 && n.is_finite() {
        (x / n, y / n, z / n, w / n)
    } else {
        (0.0, 0.0, 0.0, 1.0)
    };
    let roll = (2.0 * (w * x + y * z)).atan2(1.0 - 2.0 * (x * x + y * y));
    let pitch = (2.0 * (w * y - z * x)).clamp(-1.0, 1.0).asin();
    let yaw_enu = (2.0 * (w * z + x * y)).atan2(1.0 - 2.0 * (y * y + z * z));
    let mut yaw = std::f64::consts::FRAC_PI_2 - yaw_enu;
    if yaw > std::f64::consts::PI {
        yaw -= 2.0 * std::f64::consts::PI;
    }
    [roll as f32, -pitch as f32, yaw as f32]
}

#[cfg(test)]
mod tests {
    use super::*;

    fn px4_vehicle(now: Instant, custom_mode: u32, armed: bool) -> VehicleState {
        let mut v = VehicleState::default();
        let mut base = MavModeFlag::MAV_MODE_FLAG_CUSTOM_MODE_ENABLED;
        if armed {
            base |= MavModeFlag::MAV_MODE_FLAG_SAFETY_ARMED;
        }
        v.apply(
            1,
            1,
            &MavMessage::HEARTBEAT(HEARTBEAT_DATA {
                custom_mode,
                mavtype: MavType::MAV_TYPE_QUADROTOR,
                autopilot: MavAutopilot::MAV_AUTOPILOT_PX4,
                base_mode: base,
                system_status: MavState::MAV_STATE_ACTIVE,
                mavlink_version: 3,
            }),
            now,
        );
        v
    }

    #[test]
    fn px4_modes_decode_by_main_and_sub_mode() {
        let m = |main, sub| mode_name(Autopilot::Px4, px4_custom_mode(main, sub));
        assert_eq!(m(6, 0), "OFFBOARD");
        assert_eq!(m(4, 6), "AUTO.LAND");
        assert_eq!(m(3, 0), "POSCTL");
        assert_eq!(mode_name(Autopilot::ArduPilot, 4), "GUIDED");
        assert_eq!(mode_name(Autopilot::ArduPilot, 9), "LAND");
    }

    #[test]
    fn px4_takeoff_streams_a_second_before_asking_for_offboard() {
        let t0 = Instant::now();
        let mut c = Controller::new(t0);
        let v = px4_vehicle(t0, px4_custom_mode(4, 3), false);
        c.set_command(Command::Takeoff { altitude: 1.0 }, t0);
        let mut first_mode_request = None;
        for i in 0..20 {
            let now = t0 + Duration::from_millis(100 * i);
            let out = c.tick(&v, now);
            assert!(matches!(
                out.last(),
                Some(MavMessage::SET_POSITION_TARGET_LOCAL_NED(_))
            ));
            if out.iter().any(|m| matches!(m, MavMessage::COMMAND_LONG(c) if c.command == MavCmd::MAV_CMD_DO_SET_MODE)) {
                first_mode_request.get_or_insert(now);
            }
        }
        let at = first_mode_request.expect("OFFBOARD requested");
        assert!(at - t0 >= PRESTREAM);
    }

    #[test]
    fn velocity_goes_out_in_ned_with_a_clamped_altitude_term() {
        let t0 = Instant::now();
        let mut c = Controller::new(t0);
        let mut v = px4_vehicle(t0, px4_custom_mode(6, 0), true);
        v.local_z = Some((0.0, t0));
        c.set_command(
            Command::Velocity {
                velocity: Arena3::new(0.3, -0.2, 0.0),
                altitude: 2.0,
            },
            t0,
        );
        let out = c.tick(&v, t0);
        let Some(MavMessage::SET_POSITION_TARGET_LOCAL_NED(sp)) = out.last() else {
            panic!("no setpoint: {out:?}");
        };
        assert_eq!(sp.type_mask.bits(), TYPE_MASK_VELOCITY_YAW);
        assert_eq!(sp.coordinate_frame, MavFrame::MAV_FRAME_LOCAL_NED);
        assert_eq!((sp.vx, sp.vy, sp.vz), (-0.2, 0.3, -0.5));
    }

    #[test]
    fn emergency_stop_repeats_until_a_heartbeat_shows_disarmed() {
        let t0 = Instant::now();
        let mut c = Controller::new(t0);
        let v = px4_vehicle(t0, px4_custom_mode(6, 0), true);
        c.set_command(Command::EmergencyStop, t0);
        for _ in 0..3 {
            let out = c.tick(&v, t0);
            assert!(
                matches!(&out[..], [MavMessage::COMMAND_LONG(k)] if k.param1 == 0.0 && k.param2 == FORCE_DISARM_MAGIC)
            );
        }
        let later = t0 + Duration::from_millis(50);
        let v = px4_vehicle(later, px4_custom_mode(6, 0), false);
        assert!(c.tick(&v, later).is_empty());
    }

    /// Found by the command matrix (land during a takeoff with mocap dark): the vehicle was
    /// in OFFBOARD and not yet armed, the land stopped the setpoints, and its offboard-loss
    /// failsafe fired. A land keeps OFFBOARD fed until the vehicle is out of it.
    #[test]
    fn px4_land_during_a_takeoff_keeps_offboard_fed_until_the_vehicle_leaves_it() {
        let t0 = Instant::now();
        let mut c = Controller::new(t0);
        let v = px4_vehicle(t0, px4_custom_mode(6, 0), false);
        c.set_command(Command::Takeoff { altitude: 1.0 }, t0);
        assert!(!c.tick(&v, t0).is_empty());
        let t1 = t0 + Duration::from_millis(100);
        c.set_command(Command::Land, t1);
        let setpoint = |out: &[MavMessage]| {
            out.iter()
                .any(|m| matches!(m, MavMessage::SET_POSITION_TARGET_LOCAL_NED(_)))
        };
        for k in 0..10 {
            // Disarmed in OFFBOARD, by heartbeats newer than the land: still fed.
            let now = t1 + Duration::from_millis(100 * k);
            let v = px4_vehicle(now, px4_custom_mode(6, 0), false);
            assert!(setpoint(&c.tick(&v, now)), "tick {k}");
        }
        // Out of OFFBOARD and disarmed: nothing more.
        let later = t1 + Duration::from_secs(2);
        let v = px4_vehicle(later, px4_custom_mode(4, 3), false);
        assert!(!setpoint(&c.tick(&v, later)));
    }

    #[test]
    fn px4_land_stops_streaming_once_accepted() {
        let t0 = Instant::now();
        let mut c = Controller::new(t0);
        let mut v = px4_vehicle(t0, px4_custom_mode(6, 0), true);
        c.set_command(Command::Hover, t0);
        assert_eq!(c.tick(&v, t0).len(), 1);
        let t1 = t0 + Duration::from_millis(100);
        c.set_command(Command::Land, t1);
        let out = c.tick(&v, t1);
        assert!(out.iter().any(
            |m| matches!(m, MavMessage::COMMAND_LONG(k) if k.command == MavCmd::MAV_CMD_NAV_LAND)
        ));
        assert!(out
            .iter()
            .any(|m| matches!(m, MavMessage::SET_POSITION_TARGET_LOCAL_NED(_))));
        let t2 = t1 + Duration::from_millis(50);
        v.apply(
            1,
            1,
            &MavMessage::COMMAND_ACK(COMMAND_ACK_DATA {
                command: MavCmd::MAV_CMD_NAV_LAND,
                result: MavResult::MAV_RESULT_ACCEPTED,
            }),
            t2,
        );
        assert!(c.tick(&v, t2 + Duration::from_millis(100)).is_empty());
    }

    #[test]
    fn other_ground_stations_and_other_systems_do_not_change_the_vehicle_state() {
        let t0 = Instant::now();
        let mut v = px4_vehicle(t0, px4_custom_mode(6, 0), true);
        let gcs = MavMessage::HEARTBEAT(HEARTBEAT_DATA {
            mavtype: MavType::MAV_TYPE_GCS,
            ..Default::default()
        });
        v.apply(255, 190, &gcs, t0);
        let other = MavMessage::HEARTBEAT(HEARTBEAT_DATA {
            mavtype: MavType::MAV_TYPE_QUADROTOR,
            autopilot: MavAutopilot::MAV_AUTOPILOT_ARDUPILOTMEGA,
            ..Default::default()
        });
        v.apply(7, 1, &other, t0);
        assert!(v.armed);
        assert_eq!(v.mode(), "OFFBOARD");
        assert_eq!(v.target, Some((1, 1)));
    }

    #[test]
    fn nan_inputs_never_reach_the_wire() {
        let t0 = Instant::now();
        let mut c = Controller::new(t0);
        let mut v = px4_vehicle(t0, px4_custom_mode(6, 0), true);
        v.local_z = Some((f64::NAN, t0));
        c.set_command(
            Command::Velocity {
                velocity: Arena3::new(f64::NAN, 0.2, 0.0),
                altitude: 1.0,
            },
            t0,
        );
        let Some(MavMessage::SET_POSITION_TARGET_LOCAL_NED(sp)) = c.tick(&v, t0).pop() else {
            panic!("no setpoint");
        };
        assert!(
            sp.vx.is_finite() && sp.vy.is_finite() && sp.vz.is_finite(),
            "{sp:?}"
        );
        assert_eq!((sp.vx, sp.vy, sp.vz), (0.2, 0.0, 0.0));
    }

    fn said(v: &mut VehicleState, text: &str, now: Instant) {
        v.apply(
            1,
            1,
            &MavMessage::STATUSTEXT(STATUSTEXT_DATA {
                severity: MavSeverity::MAV_SEVERITY_WARNING,
                text: text.into(),
            }),
            now,
        );
    }

    fn setpoints(out: &[MavMessage]) -> usize {
        out.iter()
            .filter(|m| matches!(m, MavMessage::SET_POSITION_TARGET_LOCAL_NED(_)))
            .count()
    }

    /// A controller flying a velocity, engaged by an armed OFFBOARD heartbeat; the time
    /// after its last tick.
    fn engaged_px4(t0: Instant) -> (Controller, Instant) {
        let mut c = Controller::new(t0);
        c.set_command(
            Command::Velocity {
                velocity: Arena3::new(0.3, 0.0, 0.0),
                altitude: 1.0,
            },
            t0,
        );
        for k in 0..3 {
            let now = t0 + Duration::from_millis(100 * k);
            let v = px4_vehicle(now, px4_custom_mode(PX4_MAIN_OFFBOARD, 0), true);
            assert_eq!(setpoints(&c.tick(&v, now)), 1, "tick {k}");
        }
        assert!(c.takeover().is_none());
        (c, t0 + Duration::from_millis(300))
    }

    #[test]
    fn a_pilots_switch_during_the_takeoff_is_the_pilots_too() {
        let t0 = Instant::now();
        let mut c = Controller::new(t0);
        c.set_command(Command::Takeoff { altitude: 1.0 }, t0);
        // On the ground in AUTO.LOITER (its last heartbeat from before the command): the
        // takeoff begins (setpoints stream first).
        let t1 = t0 + Duration::from_millis(100);
        let loiter = px4_vehicle(
            t0 - Duration::from_millis(500),
            px4_custom_mode(4, 3),
            false,
        );
        assert!(setpoints(&c.tick(&loiter, t1)) > 0);
        assert!(c.takeover().is_none());
        // The pilot flips the RC switch to POSCTL before OFFBOARD and arming: nothing more,
        // neither a mode request nor an arm.
        let t2 = t0 + Duration::from_millis(200);
        let posctl = px4_vehicle(t2, px4_custom_mode(3, 0), false);
        assert!(c.tick(&posctl, t2).is_empty());
        let t = c.takeover().expect("the pilot's");
        assert_eq!(t.kind, TakeoverKind::PilotTakeover);
        assert!(
            t.words.contains("POSCTL") && t.words.contains("takeoff"),
            "{t:?}"
        );
        // A vehicle that waited in POSCTL is the gateway's to take off, as always.
        let mut c = Controller::new(t0);
        c.set_command(Command::Takeoff { altitude: 1.0 }, t0);
        assert!(setpoints(&c.tick(&px4_vehicle(t1, px4_custom_mode(3, 0), false), t1)) > 0);
        // In OFFBOARD, not yet armed (so not yet engaged).
        let offboard = px4_vehicle(t2, px4_custom_mode(PX4_MAIN_OFFBOARD, 0), false);
        assert!(setpoints(&c.tick(&offboard, t2)) > 0);
        assert!(c.takeover().is_none());
        // Once it was in OFFBOARD, back to POSCTL is the pilot's even before it was armed.
        let t3 = t0 + Duration::from_millis(300);
        assert!(c
            .tick(&px4_vehicle(t3, px4_custom_mode(3, 0), false), t3)
            .is_empty());
        assert_eq!(
            c.takeover().map(|t| t.kind),
            Some(TakeoverKind::PilotTakeover)
        );
    }

    #[test]
    fn a_safety_pilots_mode_switch_gets_nothing_more_not_even_land() {
        let t0 = Instant::now();
        let (mut c, t1) = engaged_px4(t0);
        // The pilot flips the RC mode switch to POSCTL.
        let v = px4_vehicle(t1, px4_custom_mode(3, 0), true);
        assert!(c.tick(&v, t1).is_empty());
        let t = c.takeover().expect("taken over").clone();
        assert_eq!(t.kind, TakeoverKind::PilotTakeover);
        assert_eq!(t.reason, "pilot_takeover");
        assert!(t.words.contains("POSCTL"), "{t:?}");
        for (k, cmd) in [Command::Hover, Command::Land].into_iter().enumerate() {
            let now = t1 + Duration::from_millis(100 * (k as u64 + 1));
            c.set_command(cmd, now);
            assert!(c.tick(&v, now).is_empty(), "{cmd:?}");
        }
        // The emergency stop still goes out.
        let now = t1 + Duration::from_millis(400);
        c.set_command(Command::EmergencyStop, now);
        assert!(matches!(&c.tick(&v, now)[..], [MavMessage::COMMAND_LONG(k)]
            if k.command == MavCmd::MAV_CMD_COMPONENT_ARM_DISARM));
    }

    #[test]
    fn under_the_gateways_land_only_a_pilot_or_a_failsafe_of_its_own_takes_it() {
        let t0 = Instant::now();
        let (mut c, t1) = engaged_px4(t0);
        c.set_command(Command::Land, t1);
        // Its own landing mode, then disarmed on the ground: the gateway's doing.
        let landing = px4_vehicle(t1, px4_custom_mode(PX4_MAIN_AUTO, PX4_SUB_AUTO_LAND), true);
        c.tick(&landing, t1);
        let down = px4_vehicle(t1, px4_custom_mode(PX4_MAIN_AUTO, PX4_SUB_AUTO_LAND), false);
        c.tick(&down, t1 + Duration::from_millis(100));
        assert!(c.takeover().is_none());
        // The pilot switches to POSCTL during the landing: nothing more, not the Land.
        let t2 = t1 + Duration::from_millis(200);
        let pilot = px4_vehicle(t2, px4_custom_mode(3, 0), true);
        assert!(c.tick(&pilot, t2).is_empty());
        assert_eq!(
            c.takeover().map(|t| t.kind),
            Some(TakeoverKind::PilotTakeover)
        );
        // A failsafe announced since it flew (the gateway froze, then sent Land): named.
        let (mut c, t1) = engaged_px4(t0);
        c.set_command(Command::Land, t1);
        let mut held = px4_vehicle(
            t1,
            px4_custom_mode(PX4_MAIN_AUTO, PX4_SUB_AUTO_LOITER),
            true,
        );
        said(
            &mut held,
            "Failsafe activated: offboard signal lost, holding",
            t1,
        );
        assert!(c.tick(&held, t1).is_empty());
        assert_eq!(
            c.takeover().expect("taken over").reason,
            "failsafe: offboard loss"
        );
    }

    #[test]
    fn a_failsafe_is_named_from_the_vehicles_own_warning() {
        let t0 = Instant::now();
        let (mut c, t1) = engaged_px4(t0);
        let mut v = px4_vehicle(t1, px4_custom_mode(PX4_MAIN_AUTO, PX4_SUB_AUTO_LAND), true);
        said(&mut v, "Failsafe activated: low battery, landing", t1);
        assert_eq!(setpoints(&c.tick(&v, t1)), 0);
        let t = c.takeover().expect("taken over");
        assert_eq!(t.kind, TakeoverKind::Failsafe);
        assert_eq!(t.reason, "failsafe: low battery");
        assert!(
            t.words.contains("AUTO.LAND") && t.words.contains("low battery, landing"),
            "{t:?}"
        );
        // Without a warning, the mode names it.
        let (mut c, t1) = engaged_px4(t0);
        let v = px4_vehicle(
            t1,
            px4_custom_mode(PX4_MAIN_AUTO, PX4_SUB_AUTO_LOITER),
            true,
        );
        c.tick(&v, t1);
        assert_eq!(
            c.takeover().expect("taken over").reason,
            "failsafe: auto.loiter by the vehicle"
        );
    }

    #[test]
    fn disarming_in_offboard_takes_it_out_and_only_a_takeoff_gives_it_back() {
        let t0 = Instant::now();
        let (mut c, t1) = engaged_px4(t0);
        let v = px4_vehicle(t1, px4_custom_mode(PX4_MAIN_OFFBOARD, 0), false);
        assert!(c.tick(&v, t1).is_empty());
        assert_eq!(c.takeover().map(|t| t.kind), Some(TakeoverKind::Disarmed));
        // Still nothing on the next ticks (no re-arm, no OFFBOARD request).
        for k in 1..5 {
            let now = t1 + Duration::from_millis(100 * k);
            assert!(c.tick(&v, now).is_empty());
        }
        // An operator's takeoff: the gateway flies it again.
        let t2 = t1 + Duration::from_millis(600);
        c.set_command(Command::Takeoff { altitude: 1.0 }, t2);
        assert!(c.takeover().is_none());
        assert_eq!(setpoints(&c.tick(&v, t2)), 1);
    }

    #[test]
    fn before_it_flies_in_offboard_nothing_is_the_vehicles_doing() {
        // A takeoff from AUTO.LOITER, disarmed: the mode and the disarm are expected.
        let t0 = Instant::now();
        let mut c = Controller::new(t0);
        c.set_command(Command::Takeoff { altitude: 1.0 }, t0);
        for k in 0..15 {
            let now = t0 + Duration::from_millis(100 * k);
            let v = px4_vehicle(
                now,
                px4_custom_mode(PX4_MAIN_AUTO, PX4_SUB_AUTO_LOITER),
                false,
            );
            assert_eq!(setpoints(&c.tick(&v, now)), 1);
        }
        assert!(c.takeover().is_none());
    }

    #[test]
    fn after_a_stall_nothing_goes_out_until_the_vehicle_speaks_afresh() {
        let t0 = Instant::now();
        let (mut c, t1) = engaged_px4(t0);
        // The process was stopped for 1.5 s; the vehicle's last words are from before.
        let resumed = t1 + Duration::from_millis(1500);
        let old = px4_vehicle(t1, px4_custom_mode(PX4_MAIN_OFFBOARD, 0), true);
        assert!(c.tick(&old, resumed).is_empty());
        assert!(c.resyncing());
        // A heartbeat soon after the resume may be the socket's backlog: still nothing.
        let soon = resumed + Duration::from_millis(200);
        let backlog = px4_vehicle(soon, px4_custom_mode(PX4_MAIN_OFFBOARD, 0), true);
        assert!(c.tick(&backlog, soon).is_empty());
        // The fresh word: it failsafed meanwhile. Judged, and nothing is sent.
        let fresh_at = resumed + RESYNC + Duration::from_millis(50);
        let mut fresh = px4_vehicle(
            fresh_at,
            px4_custom_mode(PX4_MAIN_AUTO, PX4_SUB_AUTO_LAND),
            false,
        );
        said(&mut fresh, "Failsafe: offboard lost", fresh_at);
        assert!(c.tick(&fresh, fresh_at).is_empty());
        assert!(!c.resyncing());
        let t = c.takeover().expect("taken over");
        assert_eq!(t.reason, "failsafe: offboard loss (disarmed)");
    }

    #[test]
    fn after_a_stall_a_vehicle_that_held_on_is_flown_on() {
        let t0 = Instant::now();
        let (mut c, t1) = engaged_px4(t0);
        let resumed = t1 + Duration::from_millis(1200);
        let old = px4_vehicle(t1, px4_custom_mode(PX4_MAIN_OFFBOARD, 0), true);
        assert!(c.tick(&old, resumed).is_empty());
        // The link ticks on meanwhile; its vehicle's words are still the old ones.
        let mut now = resumed;
        while now + Duration::from_millis(100) < resumed + RESYNC {
            now += Duration::from_millis(100);
            assert!(c.tick(&old, now).is_empty());
        }
        let fresh_at = resumed + RESYNC;
        let fresh = px4_vehicle(fresh_at, px4_custom_mode(PX4_MAIN_OFFBOARD, 0), true);
        assert_eq!(setpoints(&c.tick(&fresh, fresh_at)), 1);
        assert!(c.takeover().is_none());
    }

    #[test]
    fn modes_are_read_as_a_pilots_or_the_vehicles() {
        use TakeoverKind::*;
        let px4 = |main, sub| classify_mode(Autopilot::Px4, px4_custom_mode(main, sub), None).0;
        assert_eq!(px4(3, 0), PilotTakeover); // POSCTL
        assert_eq!(px4(2, 0), PilotTakeover); // ALTCTL
        assert_eq!(px4(1, 0), PilotTakeover); // MANUAL
        assert_eq!(px4(PX4_MAIN_AUTO, PX4_SUB_AUTO_LAND), Failsafe);
        let ardu = |m| classify_mode(Autopilot::ArduPilot, m, None).0;
        assert_eq!(ardu(5), PilotTakeover); // LOITER
        assert_eq!(ardu(0), PilotTakeover); // STABILIZE
        assert_eq!(ardu(6), Failsafe); // RTL
        assert_eq!(ardu(9), Failsafe); // LAND
        assert_eq!(
            classify_mode(Autopilot::ArduPilot, 9, Some("GCS Failsafe")).1,
            "failsafe: ground station link loss"
        );
    }

    #[test]
    fn level_quaternion_facing_north_is_yaw_zero_in_ned() {
        // Arena yaw +90° (x east → y north) is heading north.
        let h = std::f64::consts::FRAC_PI_4;
        let e = ned_euler([0.0, 0.0, h.sin(), h.cos()]);
        assert!(
            e[2].abs() < 1e-6 && e[0].abs() < 1e-6 && e[1].abs() < 1e-6,
            "{e:?}"
        );
        let e = ned_euler([0.0, 0.0, 0.0, 1.0]);
        assert!((e[2] - std::f32::consts::FRAC_PI_2).abs() < 1e-6);
    }
}
