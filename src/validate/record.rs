//! Episode trajectories as JSON lines: a header, one line per step, and the outcome.
//! Lengths in metres (the project's units at its edges).

use std::io::Write;
use std::path::Path;

use serde_json::json;

use super::EpisodeResult;
use crate::geom::Vec2;
use crate::pursuit::{ApfParams, World};

/// Collects one episode's lines in memory; written when the episode ends.
pub struct Recorder {
    lines: Vec<String>,
}

fn m(v: &Vec2) -> [f64; 2] {
    [v.x / 1000.0, v.y / 1000.0]
}

impl Recorder {
    /// Starts a recording with the episode's initial state.
    pub fn new(index: usize, world: &World) -> Recorder {
        let header = json!({
            "episode": index,
            "units": "m",
            "t": 0,
            "pursuers": world.positions.iter().map(m).collect::<Vec<_>>(),
            "headings": world.headings.iter().map(|h| [h.x, h.y]).collect::<Vec<_>>(),
            "evader": m(&world.evader),
        });
        Recorder {
            lines: vec![header.to_string()],
        }
    }

    /// Records the state after a step and the decisions that led to it.
    pub fn step(
        &mut self,
        world: &World,
        actions: &[Option<u8>],
        params: &[ApfParams],
        attention: &[f64],
        k: usize,
    ) {
        let line = json!({
            "t": world.t,
            "pursuers": world.positions.iter().map(m).collect::<Vec<_>>(),
            "headings": world.headings.iter().map(|h| [h.x, h.y]).collect::<Vec<_>>(),
            "evader": m(&world.evader),
            "status": world.status,
            "actions": actions,
            "lambda": params.iter().map(|p| p.lambda).collect::<Vec<_>>(),
            "eta": params.iter().map(|p| p.eta).collect::<Vec<_>>(),
            "attention": attention.chunks(k.max(1)).collect::<Vec<_>>(),
        });
        self.lines.push(line.to_string());
    }

    /// Appends the outcome line.
    pub fn finish(&mut self, res: EpisodeResult, dt: f64) {
        let line = json!({
            "outcome": res.outcome,
            "steps": res.steps,
            "capture_time_s": (res.outcome == crate::pursuit::Outcome::Captured).then_some(res.steps as f64 * dt),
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
