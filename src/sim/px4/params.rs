//! The simulated vehicle's parameters and the MAVLink parameter protocol
//! (PARAM_REQUEST_LIST, PARAM_REQUEST_READ, PARAM_SET → PARAM_VALUE), under PX4's names or
//! ArduPilot's. Only parameters the gateway, MAVSDK or the simulation itself use are here,
//! and every one the simulation reads changes its behaviour (see `docs/simulator.md`).

use std::time::Duration;

use ::mavlink::dialects::common::*;

use super::SimMavTuning;

/// A parameter's value, in its MAVLink type.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Value {
    Int(i32),
    Float(f32),
}

impl Value {
    pub fn as_f64(self) -> f64 {
        match self {
            Value::Int(i) => f64::from(i),
            Value::Float(f) => f64::from(f),
        }
    }
}

/// The parameter table of one vehicle.
#[derive(Debug, Clone)]
pub struct Params {
    /// ArduPilot encodes integers as a C cast to float; PX4 copies their bytes.
    ardupilot: bool,
    list: Vec<(&'static str, Value)>,
}

impl Params {
    /// PX4's names; values from the tuning where the simulation follows them.
    pub fn px4(t: &SimMavTuning, system_id: u8) -> Params {
        use Value::*;
        Params {
            ardupilot: false,
            list: vec![
                // Takeoff altitude above home of NAV_TAKEOFF without an altitude (m).
                ("MIS_TAKEOFF_ALT", Float(2.5)),
                // Offboard setpoints older than this trigger the offboard-loss failsafe (s).
                ("COM_OF_LOSS_T", Float(t.offboard_loss.as_secs_f32())),
                // Offboard-loss action; the simulator always holds, then lands (5 = Hold).
                ("COM_OBL_RC_ACT", Int(5)),
                ("MPC_TKO_SPEED", Float(t.takeoff_speed as f32)),
                ("MPC_LAND_SPEED", Float(t.land_speed as f32)),
                ("MAV_SYS_ID", Int(i32::from(system_id))),
            ],
        }
    }

    /// ArduCopter's names (ArduPilot units: cm, cm/s, s).
    pub fn ardupilot(t: &SimMavTuning, system_id: u8) -> Params {
        use Value::*;
        Params {
            ardupilot: true,
            list: vec![
                // Takeoff altitude of a NAV_TAKEOFF without one (cm).
                ("PILOT_TKOFF_ALT", Float(0.0)),
                // GUIDED stops following a velocity command this old (s).
                ("GUID_TIMEOUT", Float(t.guided_timeout.as_secs_f32())),
                ("FS_GCS_ENABLE", Int(1)),
                ("FS_GCS_TIMEOUT", Float(t.gcs_loss.as_secs_f32())),
                ("LAND_SPEED", Float((t.land_speed * 100.0) as f32)),
                ("WPNAV_SPEED_UP", Float((t.takeoff_speed * 100.0) as f32)),
                ("SYSID_THISMAV", Int(i32::from(system_id))),
            ],
        }
    }

    pub fn get(&self, name: &str) -> Option<Value> {
        self.list.iter().find(|(n, _)| *n == name).map(|(_, v)| *v)
    }

    /// A finite, non-negative number, or `default` when the parameter is missing or bad.
    pub fn number(&self, name: &str, default: f64) -> f64 {
        match self.get(name).map(Value::as_f64) {
            Some(v) if v.is_finite() && v >= 0.0 => v,
            _ => default,
        }
    }

    /// A duration in seconds, or `default`.
    pub fn seconds(&self, name: &str, default: Duration) -> Duration {
        Duration::try_from_secs_f64(self.number(name, default.as_secs_f64())).unwrap_or(default)
    }

    pub fn len(&self) -> usize {
        self.list.len()
    }

    pub fn is_empty(&self) -> bool {
        self.list.is_empty()
    }

    fn value_msg(&self, index: usize) -> Option<MavMessage> {
        let (name, value) = self.list.get(index)?;
        let (param_value, param_type) = match *value {
            Value::Float(f) => (f, MavParamType::MAV_PARAM_TYPE_REAL32),
            Value::Int(i) if self.ardupilot => (i as f32, MavParamType::MAV_PARAM_TYPE_INT32),
            Value::Int(i) => (f32::from_bits(i as u32), MavParamType::MAV_PARAM_TYPE_INT32),
        };
        Some(MavMessage::PARAM_VALUE(PARAM_VALUE_DATA {
            param_value,
            param_count: self.list.len() as u16,
            param_index: index as u16,
            param_id: (*name).into(),
            param_type,
        }))
    }

    fn index_of(&self, id: &::mavlink::types::CharArray<16>) -> Option<usize> {
        let name = id.to_str().ok()?;
        self.list.iter().position(|(n, _)| *n == name)
    }

    /// Answers a parameter message addressed to `system_id` (or to all): the PARAM_VALUEs
    /// to send. Unknown names get no answer, as from PX4 and ArduPilot (the sender times
    /// out). None when `msg` is not a parameter message for this vehicle.
    pub fn handle(&mut self, msg: &MavMessage, system_id: u8) -> Option<Vec<MavMessage>> {
        let for_us = |ts: u8| ts == 0 || ts == system_id;
        match msg {
            MavMessage::PARAM_REQUEST_LIST(r) if for_us(r.target_system) => Some(
                (0..self.list.len())
                    .filter_map(|i| self.value_msg(i))
                    .collect(),
            ),
            MavMessage::PARAM_REQUEST_READ(r) if for_us(r.target_system) => {
                let index = if r.param_index >= 0 {
                    Some(r.param_index as usize).filter(|i| *i < self.list.len())
                } else {
                    self.index_of(&r.param_id)
                };
                Some(index.and_then(|i| self.value_msg(i)).into_iter().collect())
            }
            MavMessage::PARAM_SET(s) if for_us(s.target_system) => {
                let Some(i) = self.index_of(&s.param_id) else {
                    return Some(Vec::new());
                };
                let ardupilot = self.ardupilot;
                if let Some((_, v)) = self.list.get_mut(i) {
                    let raw = s.param_value;
                    match v {
                        Value::Float(f) if raw.is_finite() => *f = raw,
                        Value::Int(n) if ardupilot => {
                            if raw.is_finite() && raw.abs() < 2.0e9 {
                                *n = raw.round() as i32;
                            }
                        }
                        Value::Int(n) => *n = raw.to_bits() as i32,
                        // A NaN or infinite float is refused: the reply carries the old value.
                        Value::Float(_) => {}
                    }
                }
                Some(self.value_msg(i).into_iter().collect())
            }
            _ => None,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn values(out: &[MavMessage]) -> Vec<PARAM_VALUE_DATA> {
        out.iter()
            .filter_map(|m| match m {
                MavMessage::PARAM_VALUE(v) => Some(v.clone()),
                _ => None,
            })
            .collect()
    }

    #[test]
    fn list_sends_every_parameter_with_its_index_and_the_count() {
        let mut p = Params::px4(&SimMavTuning::default(), 1);
        let req = MavMessage::PARAM_REQUEST_LIST(PARAM_REQUEST_LIST_DATA {
            target_system: 1,
            target_component: 1,
        });
        let v = values(&p.handle(&req, 1).expect("answered"));
        assert_eq!(v.len(), p.len());
        for (i, pv) in v.iter().enumerate() {
            assert_eq!(usize::from(pv.param_index), i);
            assert_eq!(usize::from(pv.param_count), p.len());
        }
        let names: Vec<&str> = v
            .iter()
            .filter_map(|pv| pv.param_id.to_str().ok())
            .collect();
        assert!(names.contains(&"MIS_TAKEOFF_ALT") && names.contains(&"COM_OBL_RC_ACT"));
        // Another system's request is not ours.
        let other = MavMessage::PARAM_REQUEST_LIST(PARAM_REQUEST_LIST_DATA {
            target_system: 2,
            target_component: 1,
        });
        assert!(p.handle(&other, 1).is_none());
    }

    #[test]
    fn set_then_read_round_trips_floats_and_px4_bytewise_ints() {
        let mut p = Params::px4(&SimMavTuning::default(), 1);
        let set = |name: &str, value: f32, t| {
            MavMessage::PARAM_SET(PARAM_SET_DATA {
                param_value: value,
                target_system: 1,
                target_component: 1,
                param_id: name.into(),
                param_type: t,
            })
        };
        let out = values(
            &p.handle(
                &set("MIS_TAKEOFF_ALT", 1.5, MavParamType::MAV_PARAM_TYPE_REAL32),
                1,
            )
            .expect("answered"),
        );
        assert_eq!(out.len(), 1);
        assert_eq!(out[0].param_value, 1.5);
        assert_eq!(p.number("MIS_TAKEOFF_ALT", 0.0), 1.5);
        let four = f32::from_bits(4);
        let out = values(
            &p.handle(
                &set("COM_OBL_RC_ACT", four, MavParamType::MAV_PARAM_TYPE_INT32),
                1,
            )
            .expect("answered"),
        );
        assert_eq!(out[0].param_value.to_bits(), 4);
        assert_eq!(out[0].param_type, MavParamType::MAV_PARAM_TYPE_INT32);
        assert_eq!(p.get("COM_OBL_RC_ACT"), Some(Value::Int(4)));
        // NaN is refused; the answer carries the value kept.
        let out = values(
            &p.handle(
                &set(
                    "MIS_TAKEOFF_ALT",
                    f32::NAN,
                    MavParamType::MAV_PARAM_TYPE_REAL32,
                ),
                1,
            )
            .expect("answered"),
        );
        assert_eq!(out[0].param_value, 1.5);
        // Unknown names get no answer; read by index works.
        assert!(p
            .handle(&set("NO_SUCH", 1.0, MavParamType::MAV_PARAM_TYPE_REAL32), 1)
            .expect("a parameter message")
            .is_empty());
        let read = MavMessage::PARAM_REQUEST_READ(PARAM_REQUEST_READ_DATA {
            param_index: 0,
            target_system: 1,
            target_component: 1,
            param_id: "".into(),
        });
        let out = values(&p.handle(&read, 1).expect("answered"));
        assert_eq!(out[0].param_id.to_str().ok(), Some("MIS_TAKEOFF_ALT"));
    }

    #[test]
    fn ardupilot_names_and_cast_ints() {
        let mut p = Params::ardupilot(&SimMavTuning::default(), 3);
        assert!(p.get("GUID_TIMEOUT").is_some() && p.get("MIS_TAKEOFF_ALT").is_none());
        let read = MavMessage::PARAM_REQUEST_READ(PARAM_REQUEST_READ_DATA {
            param_index: -1,
            target_system: 3,
            target_component: 1,
            param_id: "SYSID_THISMAV".into(),
        });
        let out = values(&p.handle(&read, 3).expect("answered"));
        assert_eq!(out[0].param_value, 3.0);
    }
}
