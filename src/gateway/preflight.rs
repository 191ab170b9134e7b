//! Pre-flight checks: before any takeoff (a manual one, a mission's, a campaign's), each
//! drone to fly must be tracked by mocap with a fresh pose inside the arena, heard over a
//! good link, charged, and ready by its own word. A failed check refuses the takeoff
//! (409 `preflight_failed`, naming each drone and check); `GET /api/v1/preflight` shows
//! the table.
//!
//! Owns: the checks and their limits. Pure: the fleet gathers what they read.

use std::time::Duration;

use serde::Serialize;

use crate::frames::Arena3;
use crate::link::Telemetry;

/// How a drone is flown, for its battery limit.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Kind {
    /// A Crazyflie over CRTP: one cell.
    Crazyflie,
    /// A PX4 or ArduPilot vehicle over MAVLink.
    Mavlink,
}

/// The limits the checks hold drones to.
#[derive(Debug, Clone, PartialEq)]
pub struct Limits {
    /// A pose older than this is not tracking.
    pub stale: Duration,
    /// The arena's boundary (x, y), which a pose must be inside.
    pub min: [f64; 2],
    pub max: [f64; 2],
    /// The least link quality (0 to 1) to take off with.
    pub min_link_quality: f64,
    /// The least battery voltage to take off with, per kind (0: not checked).
    pub min_battery_v_crazyflie: f64,
    pub min_battery_v_mavlink: f64,
}

/// What the checks read of one drone.
#[derive(Debug, Clone)]
pub struct Input {
    pub name: String,
    pub kind: Kind,
    /// Its mocap position and the pose's age, if it has one.
    pub pose: Option<(Arena3, Duration)>,
    pub telemetry: Telemetry,
    /// Its link's quality (0 to 1), as the dashboard shows it.
    pub link_quality: f64,
}

/// One check of one drone.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Check {
    /// `tracked`, `link`, `battery` or `ready`.
    pub check: &'static str,
    pub ok: bool,
    /// What was found, against what limit.
    pub detail: String,
    /// A failure that may pass by itself soon (no pose yet, a stale
    /// pose, a link not yet heard or briefly weak): a start waits for it (within the setup
    /// timeout); a definite one (a flat battery, a locked supervisor, a drone outside the
    /// arena) is refused at once.
    #[serde(skip)]
    pub transient: bool,
}

/// Every check of one drone.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct DroneChecks {
    pub name: String,
    pub ok: bool,
    pub checks: Vec<Check>,
}

/// The checks of one drone.
pub fn check(d: &Input, l: &Limits) -> DroneChecks {
    let mut checks = vec![tracked(d, l), link(d, l), battery(d, l), ready(d)];
    checks.retain(|c| !c.detail.is_empty());
    DroneChecks {
        name: d.name.clone(),
        ok: checks.iter().all(|c| c.ok),
        checks,
    }
}

fn tracked(d: &Input, l: &Limits) -> Check {
    let transient = !matches!(d.pose, Some((_, age)) if age <= l.stale);
    let (ok, detail) = match d.pose {
        None => (false, "no mocap pose".to_string()),
        Some((_, age)) if age > l.stale => (
            false,
            format!(
                "mocap pose {:.0} ms old (stale beyond {:.0} ms)",
                age.as_secs_f64() * 1e3,
                l.stale.as_secs_f64() * 1e3
            ),
        ),
        Some((p, _))
            if !(l.min[0]..=l.max[0]).contains(&p.x) || !(l.min[1]..=l.max[1]).contains(&p.y) =>
        {
            (
                false,
                format!(
                    "at ({:.2}, {:.2}), outside the arena ({:.1}..{:.1}, {:.1}..{:.1})",
                    p.x, p.y, l.min[0], l.max[0], l.min[1], l.max[1]
                ),
            )
        }
        Some((p, age)) => (
            true,
            format!(
                "at ({:.2}, {:.2}), pose {:.0} ms old",
                p.x,
                p.y,
                age.as_secs_f64() * 1e3
            ),
        ),
    };
    Check {
        check: "tracked",
        ok,
        detail,
        transient,
    }
}

fn link(d: &Input, l: &Limits) -> Check {
    let t = &d.telemetry;
    let (ok, detail) = if !t.connected {
        (false, "link down (not heard)".to_string())
    } else if d.link_quality < l.min_link_quality {
        (
            false,
            format!(
                "link quality {:.2} below min_link_quality {:.2}",
                d.link_quality, l.min_link_quality
            ),
        )
    } else {
        (true, format!("link quality {:.2}", d.link_quality))
    };
    Check {
        check: "link",
        ok,
        detail,
        transient: true,
    }
}

fn battery(d: &Input, l: &Limits) -> Check {
    let (min, key) = match d.kind {
        Kind::Crazyflie => (l.min_battery_v_crazyflie, "crazyflie"),
        Kind::Mavlink => (l.min_battery_v_mavlink, "mavlink"),
    };
    let (ok, detail) = match d.telemetry.battery_v {
        _ if min <= 0.0 => (
            true,
            d.telemetry.battery_v.map_or(String::new(), |v| {
                format!("{v:.2} V (not checked: min_battery_v.{key} = 0)")
            }),
        ),
        // A vehicle that reports no battery (or not yet: a Crazyflie's log block over a
        // lossy radio) is flown as before the check existed, and the table says so.
        None => (true, "not reported: not checked".to_string()),
        Some(v) if v < min => (
            false,
            format!("{v:.2} V below min_battery_v.{key} {min:.2} V"),
        ),
        Some(v) => (true, format!("{v:.2} V")),
    };
    Check {
        check: "battery",
        ok,
        detail,
        transient: false,
    }
}

fn ready(d: &Input) -> Check {
    // The Crazyflie's supervisor says whether it can fly; a PX4 or ArduPilot runs its
    // own pre-arm checks when it is armed (and refuses the arm if they fail).
    let (ok, detail) = match d.kind {
        Kind::Crazyflie => match d.telemetry.mode.as_str() {
            "locked" => (
                false,
                "supervisor locked (an emergency stop or its watchdog cut the motors): restart the Crazyflie".to_string(),
            ),
            "crashed" => (false, "supervisor crashed: check it, then restart it".to_string()),
            "tumbled" => (false, "supervisor tumbled: it is not level".to_string()),
            _ => (true, "supervisor can fly".to_string()),
        },
        Kind::Mavlink => (true, String::new()),
    };
    Check {
        check: "ready",
        ok,
        detail,
        transient: false,
    }
}

/// The failed checks, as a refusal says them: `p1: battery (3.00 V below …); p3: …`;
/// with `definite`, only those that will not pass by waiting.
pub fn failures(all: &[DroneChecks], definite: bool) -> Option<String> {
    let failed: Vec<String> = all
        .iter()
        .flat_map(|d| {
            d.checks
                .iter()
                .filter(|c| !(c.ok || definite && c.transient))
                .map(move |c| format!("{}: {} ({})", d.name, c.check, c.detail))
        })
        .collect();
    (!failed.is_empty()).then(|| failed.join("; "))
}

#[cfg(test)]
mod tests {
    use super::*;

    fn limits() -> Limits {
        Limits {
            stale: Duration::from_millis(100),
            min: [0.0, 0.0],
            max: [4.0, 4.0],
            min_link_quality: 0.5,
            min_battery_v_crazyflie: 3.5,
            min_battery_v_mavlink: 0.0,
        }
    }

    fn input(kind: Kind) -> Input {
        let mut t = Telemetry::new("udp://x");
        t.connected = true;
        t.battery_v = Some(match kind {
            Kind::Crazyflie => 4.1,
            Kind::Mavlink => 16.0,
        });
        Input {
            name: "p1".into(),
            kind,
            pose: Some((Arena3::new(1.0, 2.0, 0.0), Duration::from_millis(5))),
            telemetry: t,
            link_quality: 1.0,
        }
    }

    #[test]
    fn a_healthy_drone_passes_every_check() {
        for kind in [Kind::Crazyflie, Kind::Mavlink] {
            let c = check(&input(kind), &limits());
            assert!(c.ok, "{c:?}");
            assert_eq!(failures(&[c], false), None);
        }
    }

    #[test]
    fn each_fault_fails_its_own_check_and_says_what_it_found() {
        let l = limits();
        let cases: Vec<(&str, Input, &str)> = vec![
            (
                "tracked",
                Input {
                    pose: None,
                    ..input(Kind::Mavlink)
                },
                "no mocap pose",
            ),
            (
                "tracked",
                Input {
                    pose: Some((Arena3::new(1.0, 1.0, 0.0), Duration::from_millis(400))),
                    ..input(Kind::Mavlink)
                },
                "400 ms old",
            ),
            (
                "tracked",
                Input {
                    pose: Some((Arena3::new(4.5, 1.0, 0.0), Duration::ZERO)),
                    ..input(Kind::Mavlink)
                },
                "outside the arena",
            ),
            (
                "link",
                Input {
                    link_quality: 0.2,
                    ..input(Kind::Mavlink)
                },
                "below min_link_quality 0.50",
            ),
            (
                "battery",
                {
                    let mut d = input(Kind::Crazyflie);
                    d.telemetry.battery_v = Some(3.0);
                    d
                },
                "3.00 V below min_battery_v.crazyflie 3.50 V",
            ),
            (
                "ready",
                {
                    let mut d = input(Kind::Crazyflie);
                    d.telemetry.mode = "locked".into();
                    d
                },
                "restart the Crazyflie",
            ),
            (
                "link",
                {
                    let mut d = input(Kind::Mavlink);
                    d.telemetry.connected = false;
                    d
                },
                "link down",
            ),
        ];
        for (which, d, needle) in cases {
            let c = check(&d, &l);
            assert!(!c.ok, "{which}: {c:?}");
            let failed: Vec<_> = c.checks.iter().filter(|x| !x.ok).collect();
            assert_eq!(failed.len(), 1, "{which}: {failed:?}");
            assert_eq!(failed[0].check, which);
            assert!(
                failed[0].detail.contains(needle),
                "{which}: {}",
                failed[0].detail
            );
            let transient = failed[0].transient;
            let said = failures(std::slice::from_ref(&c), false).unwrap();
            assert!(said.starts_with(&format!("p1: {which} (")), "{said}");
            // Only a definite failure refuses at once.
            assert_eq!(
                failures(&[c], true).is_some(),
                !transient,
                "{which}: {needle}"
            );
        }
    }

    #[test]
    fn a_battery_not_reported_is_not_checked_and_says_so() {
        let mut d = input(Kind::Crazyflie);
        d.telemetry.battery_v = None;
        let c = check(&d, &limits());
        assert!(c.ok, "{c:?}");
        let b = c.checks.iter().find(|x| x.check == "battery").unwrap();
        assert!(b.ok && b.detail.contains("not reported"), "{b:?}");
    }

    #[test]
    fn a_battery_limit_of_zero_is_not_checked_even_without_a_report() {
        let mut d = input(Kind::Mavlink);
        d.telemetry.battery_v = None;
        let c = check(&d, &limits());
        assert!(c.ok, "{c:?}");
        assert!(c.checks.iter().all(|x| x.check != "battery"));
    }
}
