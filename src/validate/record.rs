//! Episode trajectories as JSON lines: a header, one line per step, and the outcome.
//! Lengths in metres (the project's units at its edges).

use std::io::Write;
use std::path::Path;

use serde_json::json;

use super::EpisodeResult;
use crate::geom::Vec2;
use crate::pursuit::{ApfParams, CaptureRule, Collision, World};

use super::action_space_name;

/// Collects one episode's lines in memory; written when the episode ends.
pub struct Recorder {
    lines: Vec<String>,
    /// The policy picks headings: its (λ, η) and attention mean nothing and are left out.
    headings: bool,
}

fn m(v: &Vec2) -> [f64; 2] {
    [v.x / 1000.0, v.y / 1000.0]
}

impl Recorder {
    /// Starts a recording with the episode's initial state, under `rule`, of a policy that
    /// picks APF-A parameters or (`headings`) headings.
    pub fn new(index: usize, world: &World, rule: &CaptureRule, headings: bool) -> Recorder {
        let header = json!({
            "episode": index,
            "units": "m",
            "rule": rule.to_string(),
            "action_space": action_space_name(headings),
            "t": 0,
            "pursuers": world.positions.iter().map(m).collect::<Vec<_>>(),
            "headings": world.headings.iter().map(|h| [h.x, h.y]).collect::<Vec<_>>(),
            "evader": m(&world.evader),
        });
        Recorder {
            lines: vec![header.to_string()],
            headings,
        }
    }

    /// Records the state after a step, the decisions that led to it and what collided
    /// in it (a `collisions` list, on the steps that have any).
    pub fn step(
        &mut self,
        world: &World,
        actions: &[Option<u8>],
        params: &[ApfParams],
        attention: &[f64],
        k: usize,
        collisions: &[Collision],
    ) {
        let mut line = json!({
            "t": world.t,
            "pursuers": world.positions.iter().map(m).collect::<Vec<_>>(),
            "headings": world.headings.iter().map(|h| [h.x, h.y]).collect::<Vec<_>>(),
            "evader": m(&world.evader),
            "status": world.status,
            "actions": actions,
        });
        if !self.headings {
            line["lambda"] = json!(params.iter().map(|p| p.lambda).collect::<Vec<_>>());
            line["eta"] = json!(params.iter().map(|p| p.eta).collect::<Vec<_>>());
            line["attention"] = json!(attention.chunks(k.max(1)).collect::<Vec<_>>());
        }
        if !collisions.is_empty() {
            line["collisions"] = json!(collisions);
        }
        self.lines.push(line.to_string());
    }

    /// Appends the outcome line.
    pub fn finish(&mut self, res: EpisodeResult, dt: f64) {
        // The collision that ended the episode: its kind and the pursuers in it (the
        // pair, for two pursuers).
        let collision = res.collision.map(|c| {
            let pursuers: Vec<usize> = std::iter::once(c.pursuer).chain(c.with).collect();
            json!({ "kind": c.kind, "pursuers": pursuers })
        });
        let line = json!({
            "outcome": res.outcome,
            "steps": res.steps,
            "capture_time_s": (res.outcome == crate::pursuit::Outcome::Captured).then_some(res.steps as f64 * dt),
            "first_capture_step": res.first_capture,
            "collision": collision,
        });
        self.lines.push(line.to_string());
    }

    /// Writes the lines to `path`.
    pub fn write(&self, path: &Path) -> std::io::Result<()> {
        let mut f = std::io::BufWriter::new(std::fs::File::create(path)?);
        for l in &self.lines {
            writeln!(f, "{l}")?;
        }
        f.flush()
    }
}
