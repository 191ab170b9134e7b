//! What a Crazyflie says about itself, and the rule that turns it into [`Telemetry`]'s
//! `armed` / `airborne`. Pure: no sockets, no clocks (callers pass `now`).
//!
//! The firmware's supervisor publishes its state as the log variable `supervisor.info`, a
//! bitfield (crazyflie-firmware `supervisor.c`, crazyflie-lib `SupervisorInfo`): bit 0 can
//! be armed, 1 is armed, 2 auto-arm, 3 can fly, 4 is flying, 5 is tumbled, 6 is locked
//! (emergency stop: restart needed), 7 is crashed. The battery is `pm.vbat` (V).
//!
//! # The rule: landed is confirmed by the vehicle
//!
//! Never from the last command sent. In order:
//! 1. A fresh supervisor report (younger than [`REPORT_STALE`], and sent after the latest
//!    flight command, which it would otherwise predate) is believed: `airborne` is
//!    its "is flying" bit (or fresh mocap above 5 cm); `armed` is "motors may run": not
//!    locked, not crashed, and flying, or armed by an operator (the armed bit without
//!    auto-arm: with auto-arm the firmware sets "armed" whenever it is ready, on the
//!    ground too, so that bit alone says nothing about the motors).
//! 2. Else fresh mocap (younger than the link's pose staleness): `airborne` is "above
//!    5 cm"; `armed` is airborne, or a flight command (takeoff, velocity, hover) is the
//!    current one, whose motors would be running.
//! 3. Else nothing the vehicle said is fresh: the unsafe value. Once a flight was ever
//!    commanded, or the last report said the motors may run, both are `true`, so the
//!    fleet cannot count the drone as landed and its landing hold applies. Before any
//!    flight and with no report saying otherwise, a Crazyflie that never left the ground
//!    reads as on the ground and disarmed.

use std::time::{Duration, Instant};

use crate::link::{Takeover, TakeoverKind};

/// A supervisor report older than this is not believed (the link logs it every 100 ms).
pub const REPORT_STALE: Duration = Duration::from_millis(500);
/// Height above which mocap counts a Crazyflie as in the air (m); the fleet's own
/// "landed" threshold.
pub const AIRBORNE_Z_M: f64 = 0.05;

/// The supervisor's state bits (`supervisor.info`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct SupervisorBits(pub u16);

impl SupervisorBits {
    pub const CAN_BE_ARMED: u16 = 1 << 0;
    pub const IS_ARMED: u16 = 1 << 1;
    pub const AUTO_ARM: u16 = 1 << 2;
    pub const CAN_FLY: u16 = 1 << 3;
    pub const IS_FLYING: u16 = 1 << 4;
    pub const IS_TUMBLED: u16 = 1 << 5;
    pub const IS_LOCKED: u16 = 1 << 6;
    pub const IS_CRASHED: u16 = 1 << 7;

    fn has(self, bit: u16) -> bool {
        self.0 & bit != 0
    }
    pub fn is_armed(self) -> bool {
        self.has(Self::IS_ARMED)
    }
    pub fn auto_arm(self) -> bool {
        self.has(Self::AUTO_ARM)
    }
    pub fn is_flying(self) -> bool {
        self.has(Self::IS_FLYING)
    }
    pub fn is_tumbled(self) -> bool {
        self.has(Self::IS_TUMBLED)
    }
    pub fn is_locked(self) -> bool {
        self.has(Self::IS_LOCKED)
    }
    pub fn is_crashed(self) -> bool {
        self.has(Self::IS_CRASHED)
    }

    /// Whether the motors may run: see the module's rule.
    pub fn motors_live(self) -> bool {
        !self.is_locked()
            && !self.is_crashed()
            && (self.is_flying() || (self.is_armed() && !self.auto_arm()))
    }

    /// A short name for the telemetry's mode, where the state overrides the command's.
    pub fn mode(self) -> Option<&'static str> {
        if self.is_locked() {
            Some("locked")
        } else if self.is_crashed() {
            Some("crashed")
        } else if self.is_tumbled() {
            Some("tumbled")
        } else {
            None
        }
    }
}

/// One log sample from the Crazyflie.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Report {
    pub bits: SupervisorBits,
    /// Battery voltage (V), where the sample carried a finite one.
    pub vbat: Option<f64>,
    /// When it arrived.
    pub at: Instant,
}

/// What the link knows when asked for telemetry.
#[derive(Debug, Clone, Copy)]
pub struct Evidence {
    /// The latest report, however old.
    pub report: Option<Report>,
    /// The forwarded mocap height, only if fresh.
    pub mocap_z: Option<f64>,
    /// Whether the current command is a flight command (takeoff, velocity, hover).
    pub flying_command: bool,
    /// When a flight command was last given on this link (None: never).
    pub last_flight_command: Option<Instant>,
}

/// `(armed, airborne)` by the module's rule.
pub fn confirm(e: &Evidence, now: Instant) -> (bool, bool) {
    let mocap_up = e.mocap_z.map(|z| z > AIRBORNE_Z_M);
    match e.report {
        Some(r)
            if now.saturating_duration_since(r.at) < REPORT_STALE
                && e.last_flight_command.is_none_or(|c| r.at >= c) =>
        {
            let airborne = r.bits.is_flying() || mocap_up == Some(true);
            (r.bits.motors_live(), airborne)
        }
        _ => match mocap_up {
            Some(up) => (up || e.flying_command, up),
            None => {
                let unsafe_ = e.last_flight_command.is_some()
                    || e.report.is_some_and(|r| r.bits.motors_live());
                (unsafe_, unsafe_)
            }
        },
    }
}

/// The vehicle's word that it is no longer the gateway's: a report sent since the flight
/// began (`flight_since`, when the current run of flight commands started) that says its
/// supervisor locked (the watchdog or an emergency stop cut the motors; a restart is
/// needed), it crashed, or it tumbled. Before any flight, or on a report older than the
/// flight, nothing is judged.
pub fn takeover(r: &Report, flight_since: Option<Instant>) -> Option<Takeover> {
    let since = flight_since?;
    if r.at < since {
        return None;
    }
    let (kind, reason) = if r.bits.is_locked() {
        (TakeoverKind::MotorsCut, "motors cut")
    } else if r.bits.is_crashed() {
        (TakeoverKind::Crashed, "crashed")
    } else if r.bits.is_tumbled() {
        (TakeoverKind::Failsafe, "failsafe: tumbled")
    } else {
        return None;
    };
    Some(Takeover {
        kind,
        reason: reason.into(),
        words: format!(
            "supervisor {} (supervisor.info 0x{:04x})",
            r.bits.mode().unwrap_or("?"),
            r.bits.0
        ),
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use SupervisorBits as B;

    /// Evidence; `ever`: a flight was commanded 3 s ago.
    fn ev(report: Option<Report>, mocap_z: Option<f64>, flying: bool, ever: bool) -> Evidence {
        Evidence {
            report,
            mocap_z,
            flying_command: flying,
            last_flight_command: ever.then(|| Instant::now() - Duration::from_secs(3)),
        }
    }

    fn rep(bits: u16, at: Instant) -> Option<Report> {
        Some(Report {
            bits: SupervisorBits(bits),
            vbat: Some(4.0),
            at,
        })
    }

    #[test]
    fn the_bits_are_the_firmwares() {
        // supervisor.info from a real Crazyflie 2.1 hovering: can be armed, armed,
        // auto-arm, can fly, flying.
        let b = SupervisorBits(0x1F);
        assert!(b.is_armed() && b.auto_arm() && b.is_flying() && b.motors_live());
        // On the ground after landing, auto-armed and ready: motors do not run.
        assert!(!SupervisorBits(0x0F).motors_live());
        // Armed by an operator (no auto-arm), on the ground: motors may run.
        assert!(SupervisorBits(B::IS_ARMED | B::CAN_FLY).motors_live());
        // Locked after an emergency stop: never live, whatever else is set.
        assert!(!SupervisorBits(0x1F | B::IS_LOCKED).motors_live());
        assert_eq!(SupervisorBits(B::IS_LOCKED).mode(), Some("locked"));
        assert_eq!(SupervisorBits(B::IS_CRASHED).mode(), Some("crashed"));
        assert_eq!(SupervisorBits(0x1F).mode(), None);
    }

    #[test]
    fn a_fresh_report_is_believed() {
        let now = Instant::now();
        let fresh = now - Duration::from_millis(100);
        // Flying, whatever the command: armed and airborne.
        assert_eq!(
            confirm(&ev(rep(0x1A, fresh), None, false, true), now),
            (true, true)
        );
        // Down and disarmed by its own word: landed, even with a flight ever commanded.
        assert_eq!(
            confirm(&ev(rep(0x09, fresh), None, false, true), now),
            (false, false)
        );
        // Mocap above 5 cm keeps it airborne even if the flying bit dropped (falling).
        assert_eq!(
            confirm(&ev(rep(0x09, fresh), Some(0.3), false, true), now),
            (false, true)
        );
    }

    /// Regression (issue 22, reproduction 5): with mocap stale, a land command made the
    /// link report "disarmed, on the ground" while the drone was still at 0.157 m.
    #[test]
    fn no_fresh_word_from_the_vehicle_is_never_landed_after_a_flight() {
        let now = Instant::now();
        let old = now - Duration::from_secs(2);
        // Nothing at all, after a takeoff and a land command: unsafe.
        assert_eq!(confirm(&ev(None, None, false, true), now), (true, true));
        // A stale report that said "flying": still unsafe.
        assert_eq!(
            confirm(&ev(rep(0x1A, old), None, false, false), now),
            (true, true)
        );
        // A stale report that said "landed", but a flight was commanded since the link
        // opened: unsafe (the report may predate the flight).
        assert_eq!(
            confirm(&ev(rep(0x09, old), None, false, true), now),
            (true, true)
        );
        // Never flown, never said otherwise: on the ground.
        assert_eq!(confirm(&ev(None, None, false, false), now), (false, false));
        // A fresh "landed" sent before the takeoff command that followed it: unsafe.
        let e = Evidence {
            last_flight_command: Some(now - Duration::from_millis(50)),
            ..ev(
                rep(0x09, now - Duration::from_millis(100)),
                None,
                true,
                true,
            )
        };
        assert_eq!(confirm(&e, now), (true, true));
    }

    #[test]
    fn fresh_mocap_confirms_without_a_report() {
        let now = Instant::now();
        // 0.157 m after a land command: airborne and armed.
        assert_eq!(
            confirm(&ev(None, Some(0.157), false, true), now),
            (true, true)
        );
        // Below 5 cm with the land command current: down and disarmed.
        assert_eq!(
            confirm(&ev(None, Some(0.01), false, true), now),
            (false, false)
        );
        // Below 5 cm while a takeoff is current: the motors spin up, armed.
        assert_eq!(
            confirm(&ev(None, Some(0.01), true, true), now),
            (true, false)
        );
    }

    #[test]
    fn a_lock_a_crash_or_a_tumble_in_flight_is_the_vehicles_word() {
        let t0 = Instant::now();
        let flight = Some(t0);
        let at = t0 + Duration::from_millis(100);
        let judge = |bits: u16, at: Instant, since: Option<Instant>| {
            takeover(&rep(bits, at).unwrap(), since).map(|t| (t.kind, t.reason))
        };
        use TakeoverKind::*;
        assert_eq!(
            judge(B::IS_LOCKED, at, flight),
            Some((MotorsCut, "motors cut".into()))
        );
        assert_eq!(
            judge(B::IS_CRASHED, at, flight),
            Some((Crashed, "crashed".into()))
        );
        assert_eq!(
            judge(B::IS_TUMBLED | B::IS_FLYING, at, flight),
            Some((Failsafe, "failsafe: tumbled".into()))
        );
        // Flying normally; before any flight; a report from before the flight began.
        assert_eq!(judge(0x1B, at, flight), None);
        assert_eq!(judge(B::IS_LOCKED, at, None), None);
        assert_eq!(judge(B::IS_LOCKED, t0, Some(at)), None);
        let words = takeover(&rep(B::IS_LOCKED, at).unwrap(), flight)
            .unwrap()
            .words;
        assert!(
            words.contains("locked") && words.contains("0x0040"),
            "{words}"
        );
    }
}
