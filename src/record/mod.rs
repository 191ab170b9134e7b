//! Mission recordings: JSON lines written as the mission runs (flushed at least every
//! second, so a `kill -9` loses at most the last second), the same as MCAP beside them
//! (`<id>.mcap`, through [`crate::foxglove::Publisher`], flushed with the lines: a chunk
//! at least every second), and export to CSV and, afterwards, to MCAP ([`export_mcap`]).
//!
//! Owns: the recording format and files. Must not touch: links, mocap, the mission logic.
//!
//! Each line is an object with a `kind`: `header` (config summary), `tick` (poses,
//! setpoints, observations, actions, attention, forces), `event` (state changes, faults)
//! and `summary` (the mission's outcome).

use std::fs::File;
use std::io::{BufRead, BufWriter, Write};
use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

use serde_json::Value;

mod to_mcap;
pub use to_mcap::{export_mcap, header_drones, ExportError, ExportStats};

/// `[recording] compression` (and `export --compression`): how MCAP chunks are compressed.
/// Every MCAP reader of note reads all three (the PyPI `mcap`, Foxglove, `mcap` CLI).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, serde::Deserialize, serde::Serialize)]
#[serde(rename_all = "kebab-case")]
pub enum Compression {
    /// Zstandard (level 1 live, 3 on export; one thread, the writer's own): the smallest
    /// files.
    #[default]
    Zstd,
    /// LZ4: bigger files, less CPU.
    Lz4,
    /// Uncompressed chunks.
    None,
}

/// The zstd level of a mission's MCAP copy (0 is zstd's default, 3).
pub const LIVE_ZSTD_LEVEL: u32 = 1;

impl Compression {
    /// The MCAP writer's options for this compression: chunked, compressed on the
    /// writing thread (no compression threads of its own). A mission's live copy takes
    /// zstd's level 1, `export` its default (3): at 50 drones a tick costs 2.4 ms against
    /// 3.2 ms, for files 7 % bigger (`cargo bench --bench record`, docs/benchmarks.md).
    fn write_options(self, live: bool) -> ::foxglove::McapWriteOptions {
        let c = match self {
            Compression::Zstd => Some(::foxglove::McapCompression::Zstd),
            Compression::Lz4 => Some(::foxglove::McapCompression::Lz4),
            Compression::None => None,
        };
        let level = match (self, live) {
            (Compression::Zstd, true) => LIVE_ZSTD_LEVEL,
            _ => 0,
        };
        ::foxglove::McapWriteOptions::new()
            .compression(c)
            .compression_level(level)
            .compression_threads(0)
    }
}

impl std::str::FromStr for Compression {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        match s {
            "zstd" => Ok(Compression::Zstd),
            "lz4" => Ok(Compression::Lz4),
            "none" => Ok(Compression::None),
            _ => Err(format!("'{s}': one of zstd, lz4, none")),
        }
    }
}

impl std::fmt::Display for Compression {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(match self {
            Compression::Zstd => "zstd",
            Compression::Lz4 => "lz4",
            Compression::None => "none",
        })
    }
}

/// Why a recording could not be written or read.
#[derive(Debug, thiserror::Error)]
pub enum RecordError {
    #[error("recording {path}: {source}")]
    Io {
        path: PathBuf,
        source: std::io::Error,
    },
    #[error("recording {path}: line {line}: {message}")]
    Parse {
        path: PathBuf,
        line: usize,
        message: String,
    },
    #[error("recording {path}: {message}")]
    Format { path: PathBuf, message: String },
}

/// Appends JSON lines to a mission file (and, with [`Recorder::with_mcap`], MCAP).
pub struct Recorder {
    path: PathBuf,
    out: BufWriter<File>,
    /// The line being written, serialised once for both copies.
    text: Vec<u8>,
    last_flush: Instant,
    mcap: Option<Mcap>,
}

/// The MCAP twin of a recording: its own context, so that only this mission's channels
/// are written to it.
struct Mcap {
    path: PathBuf,
    publisher: crate::foxglove::Publisher,
    writer: Option<::foxglove::McapWriterHandle<BufWriter<File>>>,
    base_ns: u64,
    _ctx: std::sync::Arc<::foxglove::Context>,
}

impl Mcap {
    /// Finishes the file (summary and footer); a second call does nothing.
    fn close(&mut self) -> Result<(), String> {
        if let Some(w) = self.writer.take() {
            let mut f = w.close().map_err(|e| e.to_string())?;
            f.flush().map_err(|e| e.to_string())?;
        }
        Ok(())
    }
}

impl Recorder {
    /// Creates `dir/<id>.jsonl` (and `dir`).
    pub fn create(dir: &Path, id: &str) -> Result<Recorder, RecordError> {
        std::fs::create_dir_all(dir).map_err(|source| RecordError::Io {
            path: dir.into(),
            source,
        })?;
        let path = dir.join(format!("{id}.jsonl"));
        let f = File::create(&path).map_err(|source| RecordError::Io {
            path: path.clone(),
            source,
        })?;
        Ok(Recorder {
            path,
            out: BufWriter::new(f),
            text: Vec::new(),
            last_flush: Instant::now(),
            mcap: None,
        })
    }

    /// Also writes every line as MCAP to `dir/<id>.mcap` beside the lines (channels for
    /// `arena` and `drones`; `base_ns` = unix ns of `t_s` = 0). The MCAP file is the
    /// secondary copy: once it fails to be written it is given up (with a warning), and
    /// the mission and its lines go on.
    pub fn with_mcap(
        mut self,
        arena: &crate::arena::Arena,
        drones: &[(String, crate::control::Role)],
        base_ns: u64,
        compression: Compression,
    ) -> Result<Recorder, RecordError> {
        let path = self.path.with_extension("mcap");
        let io = |source| RecordError::Io {
            path: path.clone(),
            source,
        };
        let f = File::create(&path).map_err(io)?;
        let ctx = ::foxglove::Context::new();
        let writer = ctx
            .mcap_writer_with_options(compression.write_options(true))
            .create(BufWriter::new(f))
            .map_err(|e| io(std::io::Error::other(e)))?;
        let publisher = crate::foxglove::Publisher::new(&ctx, arena, drones);
        self.mcap = Some(Mcap {
            path,
            publisher,
            writer: Some(writer),
            base_ns,
            _ctx: ctx,
        });
        Ok(self)
    }

    /// The file being written.
    pub fn path(&self) -> &Path {
        &self.path
    }

    /// Writes one line; flushes when a second has passed since the last flush.
    pub fn write(&mut self, line: &Value) -> Result<(), RecordError> {
        let io = |source| RecordError::Io {
            path: self.path.clone(),
            source,
        };
        self.text.clear();
        serde_json::to_writer(&mut self.text, line).map_err(|e| io(std::io::Error::other(e)))?;
        self.out.write_all(&self.text).map_err(io)?;
        self.out.write_all(b"\n").map_err(io)?;
        if let Some(m) = &mut self.mcap {
            if m.writer.is_some() {
                m.publisher.line_with_text(line, &self.text, m.base_ns);
            }
        }
        if self.last_flush.elapsed() >= Duration::from_secs(1) {
            self.flush()?;
        }
        Ok(())
    }

    /// Flushes buffered lines to the file, and finishes the MCAP file's chunk.
    pub fn flush(&mut self) -> Result<(), RecordError> {
        self.last_flush = Instant::now();
        if let Some(m) = &mut self.mcap {
            if let Some(w) = &m.writer {
                if let Err(e) = w.flush() {
                    tracing::warn!(path = %m.path.display(), error = %e,
                        "cannot write the MCAP recording; going on with the JSON lines alone");
                    m.writer = None;
                }
            }
        }
        self.out.flush().map_err(|source| RecordError::Io {
            path: self.path.clone(),
            source,
        })
    }

    /// Flushes the lines and finishes the MCAP file (its summary and footer). Dropping
    /// does the same, silently.
    pub fn close(mut self) -> Result<(), RecordError> {
        self.flush()?;
        if let Some(m) = &mut self.mcap {
            m.close().map_err(|e| RecordError::Io {
                path: m.path.clone(),
                source: std::io::Error::other(e),
            })?;
        }
        Ok(())
    }
}

impl Drop for Recorder {
    fn drop(&mut self) {
        let _ = self.out.flush();
        if let Some(m) = &mut self.mcap {
            if let Err(e) = m.close() {
                tracing::warn!(path = %m.path.display(), error = %e, "cannot finish the MCAP recording");
            }
        }
    }
}

/// Reads every line of a recording (a truncated last line, as a kill leaves, is skipped).
pub fn read(path: &Path) -> Result<Vec<Value>, RecordError> {
    let f = File::open(path).map_err(|source| RecordError::Io {
        path: path.into(),
        source,
    })?;
    let lines: Vec<String> = std::io::BufReader::new(f)
        .lines()
        .collect::<Result<_, _>>()
        .map_err(|source| RecordError::Io {
            path: path.into(),
            source,
        })?;
    let mut out = Vec::with_capacity(lines.len());
    let last = lines.len();
    for (i, l) in lines.iter().enumerate() {
        if l.trim().is_empty() {
            continue;
        }
        match serde_json::from_str(l) {
            Ok(v) => out.push(v),
            Err(_) if i + 1 == last => break,
            Err(e) => {
                return Err(RecordError::Parse {
                    path: path.into(),
                    line: i + 1,
                    message: e.to_string(),
                })
            }
        }
    }
    Ok(out)
}

/// A row of `poses.csv`.
#[derive(serde::Serialize)]
struct PoseRow<'a> {
    t_s: Option<f64>,
    step: Option<u64>,
    drone: &'a str,
    x_m: Option<f64>,
    y_m: Option<f64>,
    z_m: Option<f64>,
    age_ms: Option<f64>,
}

/// A row of `setpoints.csv`.
#[derive(serde::Serialize)]
struct SetpointRow<'a> {
    t_s: Option<f64>,
    step: Option<u64>,
    drone: &'a str,
    vx_mps: Option<f64>,
    vy_mps: Option<f64>,
    command: &'a str,
}

/// A row of `attention.csv`; `attention` is the scores joined by `;`.
#[derive(serde::Serialize)]
struct AttentionRow {
    t_s: Option<f64>,
    step: Option<u64>,
    pursuer: usize,
    action: Option<u64>,
    lambda: Option<f64>,
    eta: Option<f64>,
    attention: String,
}

/// A row of `events.csv`; `detail` is the event's detail as JSON text.
#[derive(serde::Serialize)]
struct EventRow<'a> {
    t_s: Option<f64>,
    event: &'a str,
    detail: String,
}

/// One CSV file being written, for errors that name it.
struct CsvFile {
    path: PathBuf,
    out: csv::Writer<File>,
}

impl CsvFile {
    fn create(dir: &Path, name: &str) -> Result<CsvFile, RecordError> {
        let path = dir.join(name);
        let out = csv::Writer::from_path(&path).map_err(|e| csv_err(&path, e))?;
        Ok(CsvFile { path, out })
    }

    fn row(&mut self, row: impl serde::Serialize) -> Result<(), RecordError> {
        self.out.serialize(row).map_err(|e| csv_err(&self.path, e))
    }

    /// Writes a header line alone (serde writes one with the first row; a file without
    /// rows still gets its columns).
    fn header_if_empty(&mut self, header: &[&str], rows: usize) -> Result<(), RecordError> {
        if rows == 0 {
            self.out
                .write_record(header)
                .map_err(|e| csv_err(&self.path, e))?;
        }
        Ok(())
    }

    fn finish(mut self) -> Result<PathBuf, RecordError> {
        self.out.flush().map_err(|source| RecordError::Io {
            path: self.path.clone(),
            source,
        })?;
        Ok(self.path)
    }
}

fn csv_err(path: &Path, e: csv::Error) -> RecordError {
    RecordError::Io {
        path: path.into(),
        source: std::io::Error::other(e),
    }
}

const POSES: [&str; 7] = ["t_s", "step", "drone", "x_m", "y_m", "z_m", "age_ms"];
const SETPOINTS: [&str; 6] = ["t_s", "step", "drone", "vx_mps", "vy_mps", "command"];
const ATTENTION: [&str; 7] = [
    "t_s",
    "step",
    "pursuer",
    "action",
    "lambda",
    "eta",
    "attention",
];
const EVENTS: [&str; 3] = ["t_s", "event", "detail"];

/// Writes `poses.csv`, `setpoints.csv`, `attention.csv` and `events.csv` from a
/// recording into `dir` (RFC 4180 CSV: a name with a comma or a quote is quoted, an
/// event's detail is its JSON text in one field; a value the recording lacks is empty).
/// Returns the files written.
pub fn export_csv(recording: &Path, dir: &Path) -> Result<Vec<PathBuf>, RecordError> {
    let lines = read(recording)?;
    std::fs::create_dir_all(dir).map_err(|source| RecordError::Io {
        path: dir.into(),
        source,
    })?;
    let mut poses = CsvFile::create(dir, "poses.csv")?;
    let mut setpoints = CsvFile::create(dir, "setpoints.csv")?;
    let mut att = CsvFile::create(dir, "attention.csv")?;
    let mut events = CsvFile::create(dir, "events.csv")?;
    let (mut n_drones, mut n_pursuers, mut n_events) = (0, 0, 0);
    for l in &lines {
        let t_s = l["t_s"].as_f64();
        match l["kind"].as_str() {
            Some("tick") => {
                let step = l["step"].as_u64();
                for d in l["drones"].as_array().into_iter().flatten() {
                    let drone = d["name"].as_str().unwrap_or("");
                    let p = &d["position"];
                    poses.row(PoseRow {
                        t_s,
                        step,
                        drone,
                        x_m: p[0].as_f64(),
                        y_m: p[1].as_f64(),
                        z_m: p[2].as_f64(),
                        age_ms: d["pose_age_ms"].as_f64(),
                    })?;
                    let v = &d["setpoint"];
                    setpoints.row(SetpointRow {
                        t_s,
                        step,
                        drone,
                        vx_mps: v[0].as_f64(),
                        vy_mps: v[1].as_f64(),
                        command: d["command"].as_str().unwrap_or(""),
                    })?;
                    n_drones += 1;
                }
                for (i, p) in l["pursuers"].as_array().into_iter().flatten().enumerate() {
                    let scores: Vec<String> = p["attention"]
                        .as_array()
                        .into_iter()
                        .flatten()
                        .map(|v| v.as_f64().map(|x| x.to_string()).unwrap_or_default())
                        .collect();
                    att.row(AttentionRow {
                        t_s,
                        step,
                        pursuer: i,
                        action: p["action"].as_u64(),
                        lambda: p["lambda"].as_f64(),
                        eta: p["eta"].as_f64(),
                        attention: scores.join(";"),
                    })?;
                    n_pursuers += 1;
                }
            }
            Some("event") => {
                events.row(EventRow {
                    t_s,
                    event: l["event"].as_str().unwrap_or(""),
                    detail: l["detail"].to_string(),
                })?;
                n_events += 1;
            }
            _ => {}
        }
    }
    poses.header_if_empty(&POSES, n_drones)?;
    setpoints.header_if_empty(&SETPOINTS, n_drones)?;
    att.header_if_empty(&ATTENTION, n_pursuers)?;
    events.header_if_empty(&EVENTS, n_events)?;
    Ok(vec![
        poses.finish()?,
        setpoints.finish()?,
        att.finish()?,
        events.finish()?,
    ])
}

/// A mission recording's pursuit over time, for [`crate::plot::distance`] and
/// [`crate::plot::attention`]: pursuers and the evader by their roles in the header (as
/// the dashboard's replay reads them), the distance in the arena's plane, and pursuer i's
/// k-th attention score on the k-th of its teammates in the header's order.
pub fn trace(recording: &Path, lines: &[Value]) -> Result<crate::plot::PursuitTrace, RecordError> {
    use crate::plot::{PursuerTrace, PursuitTrace};
    let parse = |message: String| RecordError::Format {
        path: recording.into(),
        message,
    };
    let header = lines
        .iter()
        .find(|l| l["kind"] == "header")
        .ok_or_else(|| parse("no header line: the drones' roles are unknown".into()))?;
    let drones = header["drones"]
        .as_array()
        .ok_or_else(|| parse("the header has no `drones` list".into()))?;
    let role_names = |want: &dyn Fn(&str) -> bool| -> Vec<String> {
        drones
            .iter()
            .filter(|d| d["role"].as_str().is_some_and(want))
            .filter_map(|d| d["name"].as_str().map(str::to_string))
            .collect()
    };
    let pursuers = role_names(&|r| r == "pursuer");
    let evader = role_names(&|r| r.starts_with("evader")).into_iter().next();
    let mut out = PursuitTrace {
        evader: evader.clone().unwrap_or_else(|| "(none)".into()),
        pursuers: pursuers
            .iter()
            .map(|name| PursuerTrace {
                name: name.clone(),
                distance_m: Vec::new(),
                attention: pursuers
                    .iter()
                    .filter(|o| *o != name)
                    .map(|o| (o.clone(), Vec::new()))
                    .collect(),
            })
            .collect(),
    };
    for l in lines.iter().filter(|l| l["kind"] == "tick") {
        let t = l["t_s"].as_f64().unwrap_or(f64::NAN);
        let xy = |name: &str| -> Option<(f64, f64)> {
            let d = l["drones"]
                .as_array()?
                .iter()
                .find(|d| d["name"].as_str() == Some(name))?;
            Some((d["position"][0].as_f64()?, d["position"][1].as_f64()?))
        };
        let e = evader.as_deref().and_then(xy);
        for (i, p) in out.pursuers.iter_mut().enumerate() {
            let d = match (xy(&p.name), e) {
                (Some(a), Some(b)) => (a.0 - b.0).hypot(a.1 - b.1),
                _ => f64::NAN,
            };
            p.distance_m.push((t, d));
            let scores = &l["pursuers"][i]["attention"];
            for (k, (_, s)) in p.attention.iter_mut().enumerate() {
                s.push((t, scores[k].as_f64().unwrap_or(f64::NAN)));
            }
        }
    }
    Ok(out)
}

/// Writes `distance.png` and `attention.png` of a recording into `dir`; returns them.
pub fn plot(recording: &Path, dir: &Path) -> Result<Vec<PathBuf>, PlotFilesError> {
    let lines = read(recording)?;
    let tr = trace(recording, &lines)?;
    std::fs::create_dir_all(dir).map_err(|source| RecordError::Io {
        path: dir.into(),
        source,
    })?;
    let (d, a) = (dir.join("distance.png"), dir.join("attention.png"));
    crate::plot::distance(&d, &tr, 900, 400)?;
    let h = (260 * tr.pursuers.len().max(1) as u32).min(crate::plot::MAX_SIDE);
    crate::plot::attention(&a, &tr, 900, h)?;
    Ok(vec![d, a])
}

/// Why a recording's figures were not written.
#[derive(Debug, thiserror::Error)]
pub enum PlotFilesError {
    #[error(transparent)]
    Record(#[from] RecordError),
    #[error(transparent)]
    Plot(#[from] crate::plot::PlotError),
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_killed_writer_loses_at_most_the_unflushed_tail_and_reading_tolerates_a_torn_line() {
        let tmp = tempfile::tempdir().unwrap();
        let mut r = Recorder::create(tmp.path(), "m").unwrap();
        for i in 0..5 {
            r.write(&serde_json::json!({"kind": "tick", "step": i}))
                .unwrap();
        }
        r.flush().unwrap();
        let path = r.path().to_path_buf();
        // A torn last line, as a kill in the middle of a write leaves.
        std::mem::forget(r);
        let mut f = std::fs::OpenOptions::new()
            .append(true)
            .open(&path)
            .unwrap();
        f.write_all(b"{\"kind\": \"ti").unwrap();
        let lines = read(&path).unwrap();
        assert_eq!(lines.len(), 5);
        assert_eq!(lines[4]["step"], 4);
    }

    #[test]
    fn a_corrupt_line_in_the_middle_is_an_error_naming_it() {
        let tmp = tempfile::tempdir().unwrap();
        let p = tmp.path().join("bad.jsonl");
        std::fs::write(&p, "{\"kind\":\"tick\"}\nnot json\n{\"kind\":\"tick\"}\n").unwrap();
        let e = read(&p).unwrap_err().to_string();
        assert!(e.contains("line 2"), "{e}");
    }
}
