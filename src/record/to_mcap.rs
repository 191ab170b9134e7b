//! An existing JSONL recording to MCAP (`dacoop export --mcap`): a mission or campaign
//! trial as it was recorded, or a `validate --record` episode turned into mission lines.

use std::fs::File;
use std::io::BufWriter;
use std::path::{Path, PathBuf};

use serde_json::{json, Value};

use super::RecordError;
use crate::arena::Arena;
use crate::control::Role;
use crate::foxglove::Publisher;

/// Why a recording was not converted.
#[derive(Debug, thiserror::Error)]
pub enum ExportError {
    #[error(transparent)]
    Record(#[from] RecordError),
    #[error("recording {path}: {message}")]
    Format { path: PathBuf, message: String },
    #[error("recording {path}: its arena {name:?}: {source} (give the arena file with --arena)")]
    Arena {
        path: PathBuf,
        name: String,
        source: crate::arena::ArenaError,
    },
    #[error("MCAP file {path}: {message}")]
    Mcap { path: PathBuf, message: String },
}

/// What a conversion wrote.
#[derive(Debug, Clone, PartialEq)]
pub struct ExportStats {
    /// The MCAP file.
    pub path: PathBuf,
    /// Lines read from the recording.
    pub lines: usize,
    /// Lines the translator skipped (each named in the debug log).
    pub skipped: usize,
    /// `mission` (a gateway recording) or `episode` (`validate --record`).
    pub format: &'static str,
    /// Unix ns of the recording's `t_s` = 0.
    pub base_ns: u64,
}

/// The drones of a mission header: (name, role).
pub fn header_drones(header: &Value) -> Option<Vec<(String, Role)>> {
    header["drones"]
        .as_array()?
        .iter()
        .map(|d| {
            let name = d["name"].as_str()?.to_string();
            let role: Role = serde_json::from_value(d["role"].clone()).ok()?;
            Some((name, role))
        })
        .collect()
}

/// Unix ns of `t_s` = 0: the header's `started_unix_ms`; for a recording from before it,
/// the file's modification time less its last line's `t_s` (the last line was written
/// about then); else 0.
fn base_ns(path: &Path, lines: &[Value]) -> u64 {
    if let Some(ms) = lines
        .iter()
        .find(|l| l["kind"] == "header")
        .and_then(|h| h["started_unix_ms"].as_u64())
    {
        return ms.saturating_mul(1_000_000);
    }
    let last_t = lines
        .iter()
        .rev()
        .find_map(|l| l["t_s"].as_f64())
        .filter(|t| t.is_finite() && *t >= 0.0)
        .unwrap_or(0.0);
    std::fs::metadata(path)
        .and_then(|m| m.modified())
        .ok()
        .and_then(|t| t.duration_since(std::time::UNIX_EPOCH).ok())
        .map_or(0, |d| {
            (d.as_nanos() as u64).saturating_sub((last_t * 1e9) as u64)
        })
}

/// A `validate --record` episode (header, a line per step, outcome) as mission lines:
/// pursuers `p1`…, the evader `evader`, at a 0.5 m altitude, a step every `dt` seconds
/// (`capture_time_s / steps` when the episode says, else 0.1 s, the environment's step),
/// every pose fresh (`pose_age_ms` 0).
fn episode_lines(lines: &[Value], path: &Path) -> Result<Vec<Value>, ExportError> {
    let header = &lines[0];
    let n = header["pursuers"].as_array().map_or(0, Vec::len);
    if n == 0 {
        return Err(ExportError::Format {
            path: path.into(),
            message: "an episode header without `pursuers`".into(),
        });
    }
    let outcome = lines.iter().rev().find(|l| l.get("outcome").is_some());
    let dt = outcome
        .and_then(|o| Some(o["capture_time_s"].as_f64()? / o["steps"].as_f64()?))
        .filter(|d| d.is_finite() && *d > 0.0)
        .unwrap_or(0.1);
    let names: Vec<String> = (1..=n).map(|k| format!("p{k}")).collect();
    let mut drones: Vec<Value> = names
        .iter()
        .map(|nm| json!({"name": nm, "role": "pursuer"}))
        .collect();
    drones.push(json!({"name": "evader", "role": "evader"}));
    let mut out = vec![
        json!({"kind": "header", "t_s": 0.0, "id": format!("episode-{}", header["episode"]),
        "arena": Value::Null, "policy": "validate --record", "rate_hz": 1.0 / dt, "altitude_m": 0.5,
        "drones": drones, "episode": header["episode"]}),
    ];
    let z = 0.5;
    let at3 = |v: &Value| -> Value {
        match (v[0].as_f64(), v[1].as_f64()) {
            (Some(x), Some(y)) => json!([x, y, z]),
            _ => Value::Null,
        }
    };
    for l in &lines[1..] {
        let Some(t) = l["t"].as_u64() else {
            if l.get("outcome").is_some() {
                let t_s = l["steps"].as_f64().unwrap_or(0.0) * dt;
                out.push(json!({"kind": "summary", "t_s": t_s, "summary": {
                    "outcome": l["outcome"], "capture_time_s": l["capture_time_s"],
                    "pursuit_steps": l["steps"], "error": Value::Null}}));
            }
            continue;
        };
        let mut ds: Vec<Value> = names
            .iter()
            .enumerate()
            .map(|(k, nm)| json!({"name": nm, "position": at3(&l["pursuers"][k]), "pose_age_ms": 0.0}))
            .collect();
        ds.push(json!({"name": "evader", "position": at3(&l["evader"]), "pose_age_ms": 0.0}));
        let ps: Vec<Value> = (0..n)
            .map(|k| {
                json!({"action": l["actions"][k], "lambda": l["lambda"][k], "eta": l["eta"][k],
                       "attention": l["attention"][k], "status": l["status"][k],
                       "heading": l["headings"][k]})
            })
            .collect();
        out.push(
            json!({"kind": "tick", "t_s": t as f64 * dt, "step": t, "drones": ds, "pursuers": ps}),
        );
    }
    Ok(out)
}

/// Writes `out` (default: the recording with `.mcap` for `.jsonl`) from a recording, with
/// the arena `arena` (a name or file) or else the one its header names (`training` for an
/// episode), its chunks compressed by `compression`.
pub fn export_mcap(
    recording: &Path,
    out: Option<&Path>,
    arena: Option<&str>,
    compression: super::Compression,
) -> Result<ExportStats, ExportError> {
    let lines = super::read(recording)?;
    let format_err = |message: String| ExportError::Format {
        path: recording.into(),
        message,
    };
    let first = lines
        .first()
        .ok_or_else(|| format_err("the recording is empty".into()))?;
    let (format, lines) = if first.get("kind").is_some() {
        ("mission", lines)
    } else if first.get("episode").is_some() && first.get("pursuers").is_some() {
        ("episode", episode_lines(&lines, recording)?)
    } else {
        return Err(format_err(
            "neither a mission recording (a `kind` per line) nor a validate --record episode"
                .into(),
        ));
    };
    let header = lines
        .iter()
        .find(|l| l["kind"] == "header")
        .ok_or_else(|| format_err("no header line: the drones are unknown".into()))?;
    let drones = header_drones(header)
        .ok_or_else(|| format_err("the header's `drones` lack names or roles".into()))?;
    let name = arena
        .map(str::to_string)
        .or_else(|| header["arena"].as_str().map(str::to_string))
        .unwrap_or_else(|| "training".into());
    let arena = Arena::load(&name).map_err(|source| ExportError::Arena {
        path: recording.into(),
        name: name.clone(),
        source,
    })?;
    let base_ns = if format == "mission" {
        base_ns(recording, &lines)
    } else {
        0
    };
    let out = out
        .map(Path::to_path_buf)
        .unwrap_or_else(|| recording.with_extension("mcap"));
    let mcap_err = |message: String| ExportError::Mcap {
        path: out.clone(),
        message,
    };
    let file = File::create(&out).map_err(|e| mcap_err(e.to_string()))?;
    let ctx = ::foxglove::Context::new();
    let writer = ctx
        .mcap_writer_with_options(compression.write_options(false))
        .create(BufWriter::new(file))
        .map_err(|e| mcap_err(e.to_string()))?;
    let mut p = Publisher::new(&ctx, &arena, &drones);
    let mut skipped = 0;
    for l in &lines {
        if let Err(e) = p.try_line(l, base_ns) {
            tracing::debug!(error = %e, "line skipped");
            skipped += 1;
        }
    }
    let mut w = writer.close().map_err(|e| mcap_err(e.to_string()))?;
    std::io::Write::flush(&mut w).map_err(|e| mcap_err(e.to_string()))?;
    Ok(ExportStats {
        path: out,
        lines: lines.len(),
        skipped,
        format,
        base_ns,
    })
}
