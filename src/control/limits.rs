//! The flight envelope an operator may ask for: one rule for the config file, manual
//! takeoffs and missions created over the API.
//!
//! Owns: `[limits]` (the data, which the gateway's config holds) and checking requested
//! altitudes, speeds and durations against it. Must not touch: what the drones do with
//! them (the gateway's control loop and safety filter), the rest of the config.

/// What a caller asks to fly; `None` is "not asked" (a takeoff names only an altitude).
#[derive(Debug, Clone, Copy, Default)]
pub struct Flight {
    pub altitude_m: Option<f64>,
    pub pursuer_speed_mps: Option<f64>,
    pub evader_speed_mps: Option<f64>,
    pub max_duration_s: Option<f64>,
}

/// A requested value outside `[limits]`: the field, its value and the limit it broke.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[error("{field}: {value}: {rule}")]
pub struct LimitError {
    /// The request's field (`altitude_m`, `pursuer_speed_mps`, …).
    pub field: &'static str,
    pub value: f64,
    /// The broken limit in words, naming its `[limits]` key and value.
    pub rule: String,
}

/// `[limits]`: the most an operator may ask for, from the config, a takeoff or a mission
/// (checked by [`check_flight`]). The config holds it; this module owns it and its rule.
#[derive(Debug, Clone, serde::Deserialize, serde::Serialize)]
#[serde(deny_unknown_fields)]
pub struct LimitsConfig {
    /// The geofence ceiling: no flight altitude above it (m).
    #[serde(default = "default_ceiling")]
    pub ceiling_m: f64,
    /// No flight altitude below it (m): ground effect, and mocap markers on the floor.
    #[serde(default = "default_min_altitude")]
    pub min_altitude_m: f64,
    #[serde(default = "default_max_pursuer_speed")]
    pub max_pursuer_speed_mps: f64,
    #[serde(default = "default_max_evader_speed")]
    pub max_evader_speed_mps: f64,
    /// The longest pursuit a mission may ask for (s).
    #[serde(default = "default_max_mission")]
    pub max_mission_s: f64,
}

impl Default for LimitsConfig {
    fn default() -> Self {
        LimitsConfig {
            ceiling_m: default_ceiling(),
            min_altitude_m: default_min_altitude(),
            max_pursuer_speed_mps: default_max_pursuer_speed(),
            max_evader_speed_mps: default_max_evader_speed(),
            max_mission_s: default_max_mission(),
        }
    }
}

fn default_ceiling() -> f64 {
    2.0
}
fn default_min_altitude() -> f64 {
    0.1
}
fn default_max_pursuer_speed() -> f64 {
    1.0
}
fn default_max_evader_speed() -> f64 {
    2.0
}
fn default_max_mission() -> f64 {
    600.0
}

/// Checks every field of `f` that is set: altitudes within
/// `[min_altitude_m, ceiling_m]`, speeds above 0 and at most their maxima, the duration
/// above 0 and at most `max_mission_s`. The first field out of range is the error.
pub fn check_flight(l: &LimitsConfig, f: &Flight) -> Result<(), LimitError> {
    let err = |field, value, rule: String| Err(LimitError { field, value, rule });
    if let Some(v) = f.altitude_m {
        if !(v.is_finite() && v >= l.min_altitude_m) {
            return err(
                "altitude_m",
                v,
                format!(
                    "must be at least limits.min_altitude_m = {} m",
                    l.min_altitude_m
                ),
            );
        }
        if v > l.ceiling_m {
            return err(
                "altitude_m",
                v,
                format!(
                    "above the geofence ceiling limits.ceiling_m = {} m",
                    l.ceiling_m
                ),
            );
        }
    }
    for (field, v, max, key) in [
        (
            "pursuer_speed_mps",
            f.pursuer_speed_mps,
            l.max_pursuer_speed_mps,
            "max_pursuer_speed_mps",
        ),
        (
            "evader_speed_mps",
            f.evader_speed_mps,
            l.max_evader_speed_mps,
            "max_evader_speed_mps",
        ),
    ] {
        if let Some(v) = v {
            if !(v.is_finite() && v > 0.0 && v <= max) {
                return err(
                    field,
                    v,
                    format!("must be above 0 and at most limits.{key} = {max} m/s"),
                );
            }
        }
    }
    if let Some(v) = f.max_duration_s {
        if !(v.is_finite() && v > 0.0 && v <= l.max_mission_s) {
            return err(
                "max_duration_s",
                v,
                format!(
                    "must be above 0 and at most limits.max_mission_s = {} s",
                    l.max_mission_s
                ),
            );
        }
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    fn limits() -> LimitsConfig {
        LimitsConfig {
            ceiling_m: 2.0,
            min_altitude_m: 0.1,
            max_pursuer_speed_mps: 1.0,
            max_evader_speed_mps: 2.0,
            max_mission_s: 600.0,
        }
    }

    #[test]
    fn each_field_is_checked_against_its_own_limit() {
        let l = limits();
        let one = |f: Flight| check_flight(&l, &f);
        assert_eq!(one(Flight::default()), Ok(()));
        let ok = Flight {
            altitude_m: Some(2.0),
            pursuer_speed_mps: Some(1.0),
            evader_speed_mps: Some(2.0),
            max_duration_s: Some(600.0),
        };
        assert_eq!(one(ok), Ok(()), "the limits themselves are allowed");
        for (f, field, key) in [
            (
                Flight {
                    altitude_m: Some(50.0),
                    ..ok
                },
                "altitude_m",
                "ceiling_m = 2",
            ),
            (
                Flight {
                    altitude_m: Some(0.05),
                    ..ok
                },
                "altitude_m",
                "min_altitude_m = 0.1",
            ),
            (
                Flight {
                    altitude_m: Some(f64::NAN),
                    ..ok
                },
                "altitude_m",
                "min_altitude_m",
            ),
            (
                Flight {
                    pursuer_speed_mps: Some(1000.0),
                    ..ok
                },
                "pursuer_speed_mps",
                "max_pursuer_speed_mps = 1",
            ),
            (
                Flight {
                    evader_speed_mps: Some(-1.0),
                    ..ok
                },
                "evader_speed_mps",
                "max_evader_speed_mps = 2",
            ),
            (
                Flight {
                    max_duration_s: Some(1e12),
                    ..ok
                },
                "max_duration_s",
                "max_mission_s = 600",
            ),
            (
                Flight {
                    max_duration_s: Some(f64::INFINITY),
                    ..ok
                },
                "max_duration_s",
                "max_mission_s",
            ),
        ] {
            let e = one(f).unwrap_err();
            assert_eq!(e.field, field);
            let text = e.to_string();
            assert!(
                text.starts_with(field) && text.contains(key),
                "{text} names {field} and {key}"
            );
        }
    }
}
