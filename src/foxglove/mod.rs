//! Recording lines as Foxglove channels: the translator behind the missions' MCAP files,
//! `dacoop export --mcap` (`record::export_mcap`) and the Foxglove live view.
//!
//! Owns: which channels a recording becomes and what goes on them. Must not touch: the
//! recording format (src/record), the mission logic.
//!
//! Channels (log time = the line's time, `base_ns` + `t_s`, never the time of writing):
//! - `/arena` `foxglove.SceneUpdate`: boundary and obstacles, at the header.
//! - `/scene` `foxglove.SceneUpdate`: drones, headings, attention arrows, APF-A and plain
//!   inter-robot forces, per tick, positioning and idle line.
//! - `/tf` `foxglove.FrameTransforms`: `arena` → each drone.
//! - `/drones/<name>/pose` `foxglove.PoseInFrame` (frame `arena`): one per new mocap
//!   sample, logged at its receive time (`t_s` − `pose_age_ms`).
//! - `/drones/<name>/setpoint` JSON: velocity setpoint and command.
//! - `/pursuers/<name>/metrics` JSON: distance to the evader, attention by teammate, λ, η,
//!   action, status.
//! - `/log` `foxglove.Log`: events (faults as warnings and errors), header and summary.
//! - `/dacoop/tick`, `/dacoop/positioning`, `/dacoop/mission` JSON: the lines verbatim.

pub mod scene;
mod schemas;

use std::sync::Arc;

use ::foxglove::messages::{
    log::Level, FrameTransform, FrameTransforms, Log, Pose, PoseInFrame, Quaternion, SceneUpdate,
    Vector3,
};
use ::foxglove::{Channel, ChannelBuilder, Context, PartialMetadata, RawChannel, Schema};
use serde_json::Value;

use crate::arena::Arena;
use crate::control::Role;

/// Two receive times closer than this are the same mocap sample (the line's time and the
/// pose's age are taken microseconds apart).
const SAME_SAMPLE_NS: u64 = 500_000;

/// Why a line was not (entirely) translated.
#[derive(Debug, thiserror::Error)]
pub enum LineError {
    #[error("a {kind} line without a number `t_s`")]
    NoTime { kind: String },
    #[error("a {kind} line at t_s = {t_s}: the time is negative or not finite")]
    BadTime { kind: String, t_s: f64 },
    #[error("a line without a string `kind`")]
    NoKind,
    #[error("a {kind} line at t_s = {t_s}: {what}")]
    Field {
        kind: String,
        t_s: f64,
        what: String,
    },
}

struct Drone {
    name: String,
    /// Index among the pursuers (their colour, their row in a tick's `pursuers`).
    pursuer: Option<usize>,
    pose: Channel<PoseInFrame>,
    setpoint: Arc<RawChannel>,
    metrics: Option<Arc<RawChannel>>,
    /// The last mocap sample's receive time logged (ns).
    last_rx_ns: Option<u64>,
}

/// Owns the channels of one context: feed it recording lines.
pub struct Publisher {
    arena: Arena,
    drones: Vec<Drone>,
    /// The pursuers' indices in `drones`, in pursuer order (a tick's `pursuers` rows).
    pursuers: Vec<usize>,
    arena_scene: Channel<SceneUpdate>,
    scene: Channel<SceneUpdate>,
    tf: Channel<FrameTransforms>,
    log: Channel<Log>,
    tick: Arc<RawChannel>,
    positioning: Arc<RawChannel>,
    mission: Arc<RawChannel>,
    /// The last line's `t_s`: the time of a line without one.
    last_t_s: f64,
}

fn json_channel(
    ctx: &Arc<Context>,
    topic: &str,
    schema_name: &str,
    schema: String,
) -> Arc<RawChannel> {
    ChannelBuilder::new(topic)
        .context(ctx)
        .message_encoding("json")
        .schema(Schema::new(schema_name, "jsonschema", schema.into_bytes()))
        .build_raw()
        // Only a missing message encoding fails, and it is set.
        .unwrap_or_else(|_| unreachable!("a JSON channel has its encoding"))
}

fn log_json(ch: &RawChannel, v: &impl serde::Serialize, t_ns: u64) {
    if let Ok(bytes) = serde_json::to_vec(v) {
        ch.log_with_meta(&bytes, PartialMetadata::with_log_time(t_ns));
    }
}

/// `[x, y, z]` (or `[x, y]`, z = 0) from a JSON array of numbers.
fn xyz(v: &Value) -> Option<[f64; 3]> {
    let a = v.as_array()?;
    let x = a.first()?.as_f64()?;
    let y = a.get(1)?.as_f64()?;
    let z = match a.get(2) {
        Some(z) => z.as_f64()?,
        None => 0.0,
    };
    [x, y, z].iter().all(|c| c.is_finite()).then_some([x, y, z])
}

fn xy(v: &Value) -> Option<[f64; 2]> {
    let [x, y, _] = xyz(v)?;
    Some([x, y])
}

/// `base_ns` + `t_s` seconds (saturating at 0 and `u64::MAX`).
fn at(base_ns: u64, t_s: f64) -> u64 {
    (base_ns as i128 + (t_s * 1e9).round() as i128).clamp(0, u64::MAX as i128) as u64
}

impl Publisher {
    /// Channels for this arena and these drones (name, role) on `ctx`.
    pub fn new(ctx: &Arc<Context>, arena: &Arena, drones: &[(String, Role)]) -> Publisher {
        let pursuer_names: Vec<&str> = drones
            .iter()
            .filter(|(_, r)| *r == Role::Pursuer)
            .map(|(n, _)| n.as_str())
            .collect();
        let mut k = 0;
        let drones: Vec<Drone> = drones
            .iter()
            .map(|(name, role)| {
                let pursuer = (*role == Role::Pursuer).then(|| {
                    k += 1;
                    k - 1
                });
                let mates: Vec<&str> = pursuer_names
                    .iter()
                    .copied()
                    .filter(|n| *n != name)
                    .collect();
                Drone {
                    name: name.clone(),
                    pursuer,
                    pose: ChannelBuilder::new(format!("/drones/{name}/pose"))
                        .context(ctx)
                        .build(),
                    setpoint: json_channel(
                        ctx,
                        &format!("/drones/{name}/setpoint"),
                        "dacoop.Setpoint",
                        schemas::SETPOINT.into(),
                    ),
                    metrics: pursuer.map(|_| {
                        json_channel(
                            ctx,
                            &format!("/pursuers/{name}/metrics"),
                            "dacoop.PursuerMetrics",
                            schemas::metrics(&mates),
                        )
                    }),
                    last_rx_ns: None,
                }
            })
            .collect();
        let pursuers = (0..drones.len())
            .filter(|&i| drones[i].pursuer.is_some())
            .collect();
        Publisher {
            arena: arena.clone(),
            drones,
            pursuers,
            arena_scene: ChannelBuilder::new("/arena").context(ctx).build(),
            scene: ChannelBuilder::new("/scene").context(ctx).build(),
            tf: ChannelBuilder::new("/tf").context(ctx).build(),
            log: ChannelBuilder::new("/log").context(ctx).build(),
            tick: json_channel(ctx, "/dacoop/tick", "dacoop.Tick", schemas::TICK.into()),
            positioning: json_channel(
                ctx,
                "/dacoop/positioning",
                "dacoop.Positioning",
                schemas::POSITIONING.into(),
            ),
            mission: json_channel(
                ctx,
                "/dacoop/mission",
                "dacoop.Mission",
                schemas::MISSION.into(),
            ),
            last_t_s: 0.0,
        }
    }

    /// The arena scene (boundary, obstacles) at `t_ns` (unix ns); the live view re-sends
    /// it now and then.
    pub fn arena(&self, t_ns: u64) {
        self.arena_scene
            .log_with_time(&scene::arena(&self.arena, t_ns), t_ns);
    }

    /// One recording line; `base_ns` = unix ns of the line's `t_s` = 0. A line that cannot
    /// be translated is skipped (see [`Publisher::try_line`] for why).
    pub fn line(&mut self, line: &Value, base_ns: u64) {
        if let Err(e) = self.try_line(line, base_ns) {
            tracing::debug!(error = %e, "line not shown in Foxglove");
        }
    }

    /// [`Publisher::line`] for a line already serialised as `text` (a recorder has just
    /// written it): the channels that carry lines verbatim log `text` instead of
    /// serialising the line again.
    pub fn line_with_text(&mut self, line: &Value, text: &[u8], base_ns: u64) {
        if let Err(e) = self.translate(line, Some(text), base_ns) {
            tracing::debug!(error = %e, "line not shown in Foxglove");
        }
    }

    /// [`Publisher::line`], saying what was wrong with a line. What could be translated
    /// before the fault has been logged; a drone entry without a name or position is
    /// skipped alone.
    pub fn try_line(&mut self, line: &Value, base_ns: u64) -> Result<(), LineError> {
        self.translate(line, None, base_ns)
    }

    fn translate(
        &mut self,
        line: &Value,
        text: Option<&[u8]>,
        base_ns: u64,
    ) -> Result<(), LineError> {
        let verbatim = |ch: &RawChannel, t_ns: u64| match text {
            Some(bytes) => ch.log_with_meta(bytes, PartialMetadata::with_log_time(t_ns)),
            None => log_json(ch, line, t_ns),
        };
        let kind = line["kind"].as_str().ok_or(LineError::NoKind)?;
        // The supervisor's appended failure lines have no time: the last line's.
        let t_s = match &line["t_s"] {
            Value::Null if matches!(kind, "event" | "summary") => self.last_t_s,
            v => v
                .as_f64()
                .ok_or_else(|| LineError::NoTime { kind: kind.into() })?,
        };
        if !(t_s.is_finite() && t_s >= 0.0) {
            return Err(LineError::BadTime {
                kind: kind.into(),
                t_s,
            });
        }
        self.last_t_s = t_s;
        let t_ns = at(base_ns, t_s);
        match kind {
            "header" => {
                self.arena(t_ns);
                verbatim(&self.mission, t_ns);
                self.log_text(
                    t_ns,
                    Level::Info,
                    format!(
                        "mission {}: arena {}, policy {}, {} drones at {} Hz",
                        line["id"].as_str().unwrap_or("?"),
                        line["arena"].as_str().unwrap_or("?"),
                        line["policy"].as_str().unwrap_or("?"),
                        line["drones"].as_array().map_or(0, Vec::len),
                        line["rate_hz"]
                    ),
                );
                Ok(())
            }
            "summary" => {
                verbatim(&self.mission, t_ns);
                let s = &line["summary"];
                let outcome = s["outcome"].as_str().unwrap_or("?");
                let level = if !s["error"].is_null() {
                    Level::Error
                } else if outcome == "aborted" || s["emergency_stopped"] == true {
                    Level::Warning
                } else {
                    Level::Info
                };
                let mut text = format!("summary: {outcome}");
                for k in ["reason", "error"] {
                    if let Some(r) = s[k].as_str() {
                        text.push_str(&format!(", {k}: {r}"));
                    }
                }
                if let Some(c) = s["capture_time_s"].as_f64() {
                    text.push_str(&format!(", captured after {c:.2} s"));
                }
                self.log_text(t_ns, level, text);
                Ok(())
            }
            "event" => {
                let event = line["event"].as_str().unwrap_or("?");
                let level = match event {
                    "failed" | "landing_timeout" | "emergency_stop" => Level::Error,
                    "aborted" => Level::Warning,
                    _ => Level::Info,
                };
                let detail = &line["detail"];
                let text = match detail {
                    Value::Null => event.to_string(),
                    Value::Object(m) if m.is_empty() => event.to_string(),
                    d => format!("{event}: {d}"),
                };
                self.log_text(t_ns, level, text);
                Ok(())
            }
            "tick" | "positioning" | "idle" => {
                match kind {
                    "tick" => verbatim(&self.tick, t_ns),
                    "positioning" => verbatim(&self.positioning, t_ns),
                    _ => {}
                }
                self.state(kind, line, t_s, base_ns, t_ns)
            }
            _ => Ok(()),
        }
    }

    fn log_text(&self, t_ns: u64, level: Level, message: String) {
        self.log.log_with_time(
            &Log {
                timestamp: Some(scene::timestamp(t_ns)),
                level: level as i32,
                message,
                name: "dacoop".into(),
                file: String::new(),
                line: 0,
            },
            t_ns,
        );
    }

    /// Poses, tf, setpoints, metrics and the scene of a tick, positioning or idle line.
    fn state(
        &mut self,
        kind: &str,
        line: &Value,
        t_s: f64,
        base_ns: u64,
        t_ns: u64,
    ) -> Result<(), LineError> {
        let entries = line["drones"].as_array().ok_or_else(|| LineError::Field {
            kind: kind.into(),
            t_s,
            what: "no `drones` list".into(),
        })?;
        // (drone index, position, the entry)
        let mut here: Vec<(usize, [f64; 3], &Value)> = Vec::with_capacity(entries.len());
        // Where each drone is, by drone index.
        let mut at_drone: Vec<Option<[f64; 3]>> = vec![None; self.drones.len()];
        for (e, d) in entries.iter().enumerate() {
            // Entries come in the drones' order: try that first.
            let Some(i) = d["name"].as_str().and_then(|n| match self.drones.get(e) {
                Some(x) if x.name == n => Some(e),
                _ => self.drones.iter().position(|x| x.name == n),
            }) else {
                continue;
            };
            let Some(p) = xyz(&d["position"]) else {
                continue;
            };
            here.push((i, p, d));
            at_drone[i].get_or_insert(p);
        }
        let pursuers = line["pursuers"].as_array();
        // Poses: one per new mocap sample, at its receive time.
        for &(i, p, d) in &here {
            let Some(age_ms) = d["pose_age_ms"]
                .as_f64()
                .filter(|a| a.is_finite() && *a >= 0.0)
            else {
                continue;
            };
            let rx_ns = at(base_ns, t_s - age_ms / 1000.0);
            let dr = &mut self.drones[i];
            if dr
                .last_rx_ns
                .is_some_and(|last| rx_ns <= last + SAME_SAMPLE_NS)
            {
                continue;
            }
            dr.last_rx_ns = Some(rx_ns);
            dr.pose.log_with_time(
                &PoseInFrame {
                    timestamp: Some(scene::timestamp(rx_ns)),
                    frame_id: scene::FRAME.into(),
                    pose: Some(Pose {
                        position: Some(Vector3 {
                            x: p[0],
                            y: p[1],
                            z: p[2],
                        }),
                        orientation: Some(Quaternion {
                            x: 0.0,
                            y: 0.0,
                            z: 0.0,
                            w: 1.0,
                        }),
                    }),
                },
                rx_ns,
            );
        }
        // Frames.
        if !here.is_empty() {
            let transforms = here
                .iter()
                .map(|&(i, p, _)| FrameTransform {
                    timestamp: Some(scene::timestamp(t_ns)),
                    parent_frame_id: scene::FRAME.into(),
                    child_frame_id: self.drones[i].name.clone(),
                    translation: Some(Vector3 {
                        x: p[0],
                        y: p[1],
                        z: p[2],
                    }),
                    rotation: Some(Quaternion {
                        x: 0.0,
                        y: 0.0,
                        z: 0.0,
                        w: 1.0,
                    }),
                })
                .collect();
            self.tf.log_with_time(&FrameTransforms { transforms }, t_ns);
        }
        // Setpoints.
        for &(i, _, d) in &here {
            if let Some([vx, vy]) = xy(&d["setpoint"]) {
                let v = Setpoint {
                    vx_mps: vx,
                    vy_mps: vy,
                    command: d["command"].as_str().unwrap_or("velocity"),
                };
                log_json(&self.drones[i].setpoint, &v, t_ns);
            }
        }
        // Pursuers' decisions: the k-th row of `pursuers` is the k-th pursuer; its k-th
        // attention score is on the k-th of its teammates in the drones' order.
        let evader = self.drones.iter().position(|d| d.pursuer.is_none());
        let evader_at = evader.and_then(|e| at_drone[e]);
        let mut decisions = Vec::new();
        let mut headings: Vec<Option<[f64; 2]>> = vec![None; self.drones.len()];
        for (k, row) in pursuers.into_iter().flatten().enumerate() {
            let Some(&i) = self.pursuers.get(k) else {
                break;
            };
            let name = self.drones[i].name.as_str();
            let mates = self
                .pursuers
                .iter()
                .filter(|&&j| j != i)
                .map(|&j| self.drones[j].name.as_str());
            let attention: Vec<(&str, f64)> = row["attention"]
                .as_array()
                .into_iter()
                .flatten()
                .zip(mates)
                .filter_map(|(s, m)| Some((m, s.as_f64()?)))
                .collect();
            if let Some(h) = xy(&row["heading"]) {
                headings[i].get_or_insert(h);
            }
            let distance = match (at_drone[i], evader_at) {
                (Some(a), Some(b)) => Some((a[0] - b[0]).hypot(a[1] - b[1])),
                _ => None,
            };
            if let Some(ch) = &self.drones[i].metrics {
                let v = Metrics {
                    step: &line["step"],
                    distance_m: distance,
                    attention: ByName(&attention),
                    lambda: &row["lambda"],
                    eta: &row["eta"],
                    action: &row["action"],
                    status: &row["status"],
                };
                log_json(ch, &v, t_ns);
            }
            decisions.push(scene::Decision {
                name,
                attention,
                f_inter: xy(&row["f_inter"]),
                f_inter_plain: xy(&row["f_inter_plain"]),
            });
        }
        let bodies: Vec<scene::Body> = here
            .iter()
            .map(|&(i, p, d)| {
                let dr = &self.drones[i];
                scene::Body {
                    name: &dr.name,
                    position: p,
                    evader: dr.pursuer.is_none(),
                    colour: scene::drone_colour(dr.pursuer),
                    heading: headings[i].or_else(|| xy(&d["setpoint"])),
                }
            })
            .collect();
        self.scene
            .log_with_time(&scene::scene(&bodies, &decisions, t_ns), t_ns);
        Ok(())
    }
}

/// A `/drones/<name>/setpoint` message (schema `dacoop.Setpoint`).
#[derive(serde::Serialize)]
struct Setpoint<'a> {
    vx_mps: f64,
    vy_mps: f64,
    command: &'a str,
}

/// A `/pursuers/<name>/metrics` message (schema `dacoop.PursuerMetrics`).
#[derive(serde::Serialize)]
struct Metrics<'a> {
    step: &'a Value,
    distance_m: Option<f64>,
    attention: ByName<'a>,
    lambda: &'a Value,
    eta: &'a Value,
    action: &'a Value,
    status: &'a Value,
}

/// Scores by teammate name, as a JSON object in the teammates' order.
struct ByName<'a>(&'a [(&'a str, f64)]);

impl serde::Serialize for ByName<'_> {
    fn serialize<S: serde::Serializer>(&self, s: S) -> Result<S::Ok, S::Error> {
        use serde::ser::SerializeMap;
        let mut m = s.serialize_map(Some(self.0.len()))?;
        for (name, score) in self.0 {
            m.serialize_entry(name, score)?;
        }
        m.end()
    }
}

/// Unix time now, in ns.
pub fn unix_ns_now() -> u64 {
    std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map_or(0, |d| d.as_nanos() as u64)
}

/// Unix time now, in ms (for a header's `started_unix_ms`).
pub fn unix_ms_now() -> u64 {
    unix_ns_now() / 1_000_000
}

#[cfg(test)]
mod tests {
    use super::*;
    use ::foxglove::messages::SceneUpdate;
    use ::foxglove::{Decode, FoxgloveError, Metadata, Sink, SinkId};
    use serde_json::json;
    use std::sync::Mutex;

    /// Keeps every message logged on its context: (topic, log time, bytes).
    struct Capture {
        id: SinkId,
        got: Mutex<Vec<(String, u64, Vec<u8>)>>,
    }

    impl Sink for Capture {
        fn id(&self) -> SinkId {
            self.id
        }
        fn log(&self, ch: &RawChannel, msg: &[u8], meta: &Metadata) -> Result<(), FoxgloveError> {
            self.got
                .lock()
                .unwrap()
                .push((ch.topic().to_string(), meta.log_time, msg.to_vec()));
            Ok(())
        }
    }

    fn setup() -> (Publisher, Arc<Capture>, Arc<Context>) {
        let ctx = Context::new();
        let cap = Arc::new(Capture {
            id: SinkId::next(),
            got: Mutex::new(Vec::new()),
        });
        ctx.add_sink(cap.clone());
        let drones: Vec<(String, Role)> = [
            ("p1", Role::Pursuer),
            ("p2", Role::Pursuer),
            ("p3", Role::Pursuer),
            ("ev", Role::Evader),
        ]
        .iter()
        .map(|(n, r)| (n.to_string(), *r))
        .collect();
        (Publisher::new(&ctx, &Arena::training(), &drones), cap, ctx)
    }

    fn on(cap: &Capture, topic: &str) -> Vec<(u64, Vec<u8>)> {
        cap.got
            .lock()
            .unwrap()
            .iter()
            .filter(|(t, _, _)| t == topic)
            .map(|(_, t, b)| (*t, b.clone()))
            .collect()
    }

    fn tick(t_s: f64, age_ms: f64, p: [[f64; 3]; 4], attention: [[f64; 2]; 3]) -> Value {
        let names = ["p1", "p2", "p3", "ev"];
        json!({"kind": "tick", "t_s": t_s, "step": 1,
            "drones": names.iter().zip(p).map(|(n, p)| json!({"name": n, "position": p,
                "pose_age_ms": age_ms, "setpoint": [0.1, 0.0], "command": "velocity"})).collect::<Vec<_>>(),
            "pursuers": attention.iter().map(|a| json!({"attention": a, "heading": [1.0, 0.0],
                "f_inter": [0.0, 2.0], "f_inter_plain": [0.0, -1.0], "lambda": 1.0, "eta": 2.0,
                "action": 3, "status": "active"})).collect::<Vec<_>>()})
    }

    const P: [[f64; 3]; 4] = [
        [1.0, 1.0, 0.5],
        [3.0, 1.0, 0.5],
        [2.0, 3.0, 0.5],
        [2.0, 2.0, 0.5],
    ];

    #[test]
    fn bad_or_missing_fields_are_errors_or_skipped_never_a_panic() {
        let (mut p, cap, _ctx) = setup();
        assert!(matches!(
            p.try_line(&json!({"t_s": 1.0}), 0),
            Err(LineError::NoKind)
        ));
        assert!(matches!(
            p.try_line(&json!({"kind": "tick"}), 0),
            Err(LineError::NoTime { .. })
        ));
        assert!(matches!(
            p.try_line(&json!({"kind": "tick", "t_s": "soon"}), 0),
            Err(LineError::NoTime { .. })
        ));
        assert!(matches!(
            p.try_line(&json!({"kind": "tick", "t_s": -1.0}), 0),
            Err(LineError::BadTime { .. })
        ));
        let e = p
            .try_line(&json!({"kind": "tick", "t_s": 1.0, "drones": 7}), 0)
            .unwrap_err();
        assert!(e.to_string().contains("drones"), "{e}");
        // Junk inside a line: each bad entry is skipped, the rest is shown.
        let junk = [
            json!({"kind": "tick", "t_s": 1.0, "drones": [7, null, {"name": 3},
                {"name": "p1", "position": ["a", 1, 2]}, {"name": "nobody", "position": [0, 0, 0]},
                {"name": "p2", "position": [1.0, 2.0], "pose_age_ms": "old", "setpoint": "fast"}],
                "pursuers": [null, {"attention": "much", "heading": {}}, 5, 6, 7]}),
            json!({"kind": "positioning", "t_s": 2.0, "drones": [{"name": "p1", "position": [f64::INFINITY, 0, 0]}]}),
            json!({"kind": "event", "t_s": 3.0}),
            json!({"kind": "summary", "t_s": 4.0, "summary": 5}),
            json!({"kind": "header", "t_s": 0.0, "drones": "many"}),
            json!({"kind": "idle", "t_s": 5.0, "drones": [{"name": "ev", "position": [1, 1, 1], "pose_age_ms": -3}]}),
            json!({"kind": "something new", "t_s": 6.0}),
            json!([1, 2]),
            json!(null),
        ];
        for l in &junk {
            let _ = p.try_line(l, 0);
        }
        // p2's entry had a position (z defaulting to 0) but no usable age: no pose.
        assert!(on(&cap, "/drones/p2/pose").is_empty());
        assert!(on(&cap, "/drones/p1/pose").is_empty());
        let scenes = on(&cap, "/scene");
        assert_eq!(scenes.len(), 3, "tick, positioning, idle");
        let s = SceneUpdate::decode(&scenes[0].1[..]).unwrap();
        let ids: Vec<&str> = s.entities.iter().map(|e| e.id.as_str()).collect();
        assert_eq!(ids, ["drone/p2"]);
    }

    #[test]
    fn attention_arrows_point_at_the_teammate_scored() {
        let (mut p, cap, _ctx) = setup();
        // p2 (at [3, 1]) looks at p1 (its first teammate) with 0.9, p3 with 0.1.
        p.try_line(&tick(1.0, 0.0, P, [[0.5, 0.5], [0.9, 0.1], [0.2, 0.8]]), 0)
            .unwrap();
        let (_, bytes) = &on(&cap, "/scene")[0];
        let s = SceneUpdate::decode(&bytes[..]).unwrap();
        let e = s.entities.iter().find(|e| e.id == "decision/p2").unwrap();
        // Two attention arrows, then APF-A and plain forces.
        assert_eq!(e.arrows.len(), 4);
        let dir = |a: &::foxglove::messages::ArrowPrimitive| {
            let q = a.pose.unwrap().orientation.unwrap();
            // +x rotated by q, in the plane.
            [
                1.0 - 2.0 * (q.y * q.y + q.z * q.z),
                2.0 * (q.x * q.y + q.w * q.z),
            ]
        };
        let to_p1 = dir(&e.arrows[0]);
        assert!(
            (to_p1[0] + 1.0).abs() < 1e-9 && to_p1[1].abs() < 1e-9,
            "{to_p1:?}"
        );
        let to_p3 = dir(&e.arrows[1]);
        let want = [-1.0 / 5f64.sqrt(), 2.0 / 5f64.sqrt()];
        assert!((to_p3[0] - want[0]).abs() < 1e-9 && (to_p3[1] - want[1]).abs() < 1e-9);
        // Heavier attention, thicker and more opaque.
        assert!(e.arrows[0].shaft_diameter > e.arrows[1].shaft_diameter);
        assert!(e.arrows[0].color.unwrap().a > e.arrows[1].color.unwrap().a);
        // The metrics name the teammates.
        let (_, m) = &on(&cap, "/pursuers/p2/metrics")[0];
        let m: Value = serde_json::from_slice(m).unwrap();
        assert_eq!(m["attention"], json!({"p1": 0.9, "p3": 0.1}));
        assert!((m["distance_m"].as_f64().unwrap() - 2f64.sqrt()).abs() < 1e-12);
        let (_, m) = &on(&cap, "/pursuers/p3/metrics")[0];
        let m: Value = serde_json::from_slice(m).unwrap();
        assert_eq!(m["attention"], json!({"p1": 0.2, "p2": 0.8}));
    }

    #[test]
    fn a_line_given_with_its_text_is_logged_verbatim_and_translated_alike() {
        let line = tick(1.0, 0.0, P, [[0.5, 0.5], [0.9, 0.1], [0.2, 0.8]]);
        let text = serde_json::to_vec(&line).unwrap();
        let (mut a, by_value, _c1) = setup();
        a.try_line(&line, 0).unwrap();
        let (mut b, by_text, _c2) = setup();
        // A marker the line itself does not hold: the text given is what is logged.
        let mut marked = text.clone();
        marked.push(b' ');
        b.line_with_text(&line, &marked, 0);
        assert_eq!(on(&by_text, "/dacoop/tick"), vec![(1_000_000_000, marked)]);
        assert_eq!(on(&by_value, "/dacoop/tick"), vec![(1_000_000_000, text)]);
        // Every other channel is the same either way.
        let others = |cap: &Capture| {
            let mut v: Vec<(String, u64, Vec<u8>)> = cap.got.lock().unwrap().clone();
            v.retain(|(t, _, _)| t != "/dacoop/tick");
            v
        };
        assert!(!others(&by_value).is_empty());
        assert_eq!(others(&by_value), others(&by_text));
    }

    #[test]
    fn a_pose_per_mocap_sample_at_its_receive_time() {
        let (mut p, cap, _ctx) = setup();
        let base = 1_000_000_000_000;
        let att = [[0.5, 0.5]; 3];
        // Received at 0.95 s; the next tick still has it (100 ms older); then a new one.
        p.try_line(&tick(1.0, 50.0, P, att), base).unwrap();
        p.try_line(&tick(1.1, 150.0, P, att), base).unwrap();
        p.try_line(&tick(1.2, 10.0, P, att), base).unwrap();
        let poses = on(&cap, "/drones/p1/pose");
        let times: Vec<u64> = poses.iter().map(|(t, _)| *t).collect();
        assert_eq!(times, [base + 950_000_000, base + 1_190_000_000]);
        let pose = PoseInFrame::decode(&poses[0].1[..]).unwrap();
        assert_eq!(pose.frame_id, "arena");
        let v = pose.pose.unwrap().position.unwrap();
        assert_eq!([v.x, v.y, v.z], P[0]);
        assert_eq!(pose.timestamp.unwrap().total_nanos(), base + 950_000_000);
        // The other channels at the lines' times.
        // A line without a time (the supervisor's failure lines) is at the last one's.
        p.try_line(
            &json!({"kind": "event", "event": "failed", "detail": {"error": "x"}}),
            base,
        )
        .unwrap();
        let log = on(&cap, "/log");
        assert_eq!(log.last().unwrap().0, base + 1_200_000_000);
        let msg = Log::decode(&log.last().unwrap().1[..]).unwrap();
        assert_eq!(msg.level, Level::Error as i32);
        assert!(msg.message.contains("failed"), "{}", msg.message);
        let tf: Vec<u64> = on(&cap, "/tf").iter().map(|(t, _)| *t).collect();
        assert_eq!(
            tf,
            [
                base + 1_000_000_000,
                base + 1_100_000_000,
                base + 1_200_000_000
            ]
        );
    }
}
