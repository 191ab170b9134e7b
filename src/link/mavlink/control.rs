//! What the link knows about the vehicle and what it sends it: a pure state machine fed
//! decoded messages and clock ticks, returning the messages to send. No sockets, no tasks.

use std::collections::HashMap;
use std::time::{Duration, Instant};

use ::mavlink::dialects::common::*;

use super::codec::{TYPE_MASK_VELOCITY_ONLY, TYPE_MASK_VELOCITY_YAW};
use crate::frames::Arena3;
use crate::link::Command;

/// PX4 custom main modes (`px4_custom_mode.h`).
pub const PX4_MAIN_AUTO: u32 = 4;
pub const PX4_MAIN_OFFBOARD: u32 = 6;
/// PX4 AUTO sub modes.
pub const PX4_SUB_AUTO_TAKEOFF: u32 = 2;
pub const PX4_SUB_AUTO_LOITER: u32 = 3;
pub const PX4_SUB_AUTO_LAND: u32 = 6;
/// ArduCopter flight modes.
pub const COPTER_GUIDED: u32 = 4;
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
        }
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
        }
        match cmd {
            Command::Takeoff { altitude } | Command::Velocity { altitude, .. } => {
                self.hold_alt = Some(altitude)
            }
            Command::Land | Command::EmergencyStop => self.hold_alt = None,
            Command::Hover => {}
        }
        self.cmd = Some(cmd);
    }

    /// The messages to send now.
    pub fn tick(&mut self, v: &VehicleState, now: Instant) -> Vec<MavMessage> {
        let mut out = Vec::new();
        let Some(cmd) = self.cmd else {
            return out;
        };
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
