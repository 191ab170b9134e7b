//! JSON schemas (encoding `jsonschema`) of the JSON channels, so that Foxglove's panels
//! (Plot, Raw Messages) know the fields.

/// `/drones/<name>/setpoint`.
pub const SETPOINT: &str = r#"{
  "title": "dacoop.Setpoint",
  "description": "A drone's velocity setpoint in the arena's plane and the command sent",
  "type": "object",
  "properties": {
    "vx_mps": {"type": "number", "description": "velocity setpoint along x (m/s)"},
    "vy_mps": {"type": "number", "description": "velocity setpoint along y (m/s)"},
    "command": {"type": "string", "enum": ["velocity", "hover"]}
  },
  "required": ["vx_mps", "vy_mps", "command"]
}"#;

/// `/pursuers/<name>/metrics`: `attention` has one property per teammate (filled in by
/// [`metrics`]).
pub fn metrics(teammates: &[&str]) -> String {
    let props: Vec<String> = teammates
        .iter()
        .map(|t| {
            format!(
                "{}: {{\"type\": \"number\", \"description\": \"attention score on {}\"}}",
                serde_json::Value::from(*t),
                t.replace('"', "'")
            )
        })
        .collect();
    format!(
        r#"{{
  "title": "dacoop.PursuerMetrics",
  "description": "One pursuer at one control step, for Plot panels",
  "type": "object",
  "properties": {{
    "step": {{"type": "integer"}},
    "distance_m": {{"type": ["number", "null"], "description": "distance to the evader in the arena's plane (m)"}},
    "attention": {{"type": "object", "description": "attention score by teammate name", "properties": {{{}}}}},
    "lambda": {{"type": ["number", "null"], "description": "APF-A lambda chosen by the policy"}},
    "eta": {{"type": ["number", "null"], "description": "APF-A eta chosen by the policy"}},
    "action": {{"type": ["integer", "null"], "description": "the policy's discrete action"}},
    "status": {{"type": ["string", "null"], "description": "active, captured, collided, ..."}}
  }}
}}"#,
        props.join(", ")
    )
}

/// `/dacoop/tick`: a tick line of the JSONL recording, verbatim.
pub const TICK: &str = r#"{
  "title": "dacoop.Tick",
  "description": "One control step of a mission, the recording's tick line verbatim (positions in m, forces as computed)",
  "type": "object",
  "properties": {
    "kind": {"const": "tick"},
    "t_s": {"type": "number", "description": "seconds since the mission's start"},
    "step": {"type": "integer"},
    "drones": {"type": "array", "items": {"type": "object", "properties": {
      "name": {"type": "string"},
      "position": {"type": "array", "items": {"type": "number"}, "minItems": 3, "maxItems": 3},
      "pose_age_ms": {"type": ["number", "null"]},
      "setpoint": {"type": "array", "items": {"type": "number"}},
      "command": {"type": "string"}
    }}},
    "pursuers": {"type": "array", "items": {"type": "object", "properties": {
      "action": {"type": ["integer", "null"]},
      "lambda": {"type": "number"},
      "eta": {"type": "number"},
      "attention": {"type": "array", "items": {"type": "number"}},
      "observation": {"type": "array", "items": {"type": "number"}},
      "status": {"type": "string"},
      "heading": {"type": "array", "items": {"type": "number"}},
      "f_attract": {"type": "array", "items": {"type": "number"}},
      "f_repulse": {"type": "array", "items": {"type": "number"}},
      "f_inter": {"type": "array", "items": {"type": "number"}},
      "f_inter_plain": {"type": "array", "items": {"type": "number"}},
      "wall_following": {"type": "boolean"}
    }}},
    "decided_on": {"type": "object"}
  }
}"#;

/// `/dacoop/positioning`: a positioning line, verbatim.
pub const POSITIONING: &str = r#"{
  "title": "dacoop.Positioning",
  "description": "One step of the flight to the mission's starts, the recording's positioning line verbatim",
  "type": "object",
  "properties": {
    "kind": {"const": "positioning"},
    "t_s": {"type": "number"},
    "stage": {"type": "integer"},
    "stages": {"type": "integer"},
    "drones": {"type": "array", "items": {"type": "object", "properties": {
      "name": {"type": "string"},
      "position": {"type": "array", "items": {"type": "number"}},
      "pose_age_ms": {"type": ["number", "null"]},
      "start": {"type": ["array", "null"], "items": {"type": "number"}},
      "setpoint": {"type": "array", "items": {"type": "number"}},
      "command": {"type": "string"}
    }}}
  }
}"#;

/// `/dacoop/mission`: the header and summary lines, verbatim.
pub const MISSION: &str = r#"{
  "title": "dacoop.Mission",
  "description": "The recording's header (configuration) and summary (outcome) lines, verbatim",
  "type": "object",
  "properties": {
    "kind": {"enum": ["header", "summary"]},
    "t_s": {"type": "number"},
    "id": {"type": "string"},
    "arena": {"type": "string"},
    "policy": {"type": "string"},
    "rate_hz": {"type": "number"},
    "started_unix_ms": {"type": "integer"},
    "drones": {"type": "array"},
    "summary": {"type": "object"}
  }
}"#;
