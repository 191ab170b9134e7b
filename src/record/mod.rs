//! Mission recordings: JSON lines written as the mission runs (flushed at least every
//! second, so a `kill -9` loses at most the last second), and export to CSV.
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
}

/// Appends JSON lines to a mission file.
pub struct Recorder {
    path: PathBuf,
    out: BufWriter<File>,
    last_flush: Instant,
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
            last_flush: Instant::now(),
        })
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
        serde_json::to_writer(&mut self.out, line).map_err(|e| io(std::io::Error::other(e)))?;
        self.out.write_all(b"\n").map_err(io)?;
        if self.last_flush.elapsed() >= Duration::from_secs(1) {
            self.flush()?;
        }
        Ok(())
    }

    /// Flushes buffered lines to the file.
    pub fn flush(&mut self) -> Result<(), RecordError> {
        self.last_flush = Instant::now();
        self.out.flush().map_err(|source| RecordError::Io {
            path: self.path.clone(),
            source,
        })
    }
}

impl Drop for Recorder {
    fn drop(&mut self) {
        let _ = self.out.flush();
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

/// Writes `poses.csv`, `setpoints.csv`, `attention.csv` and `events.csv` from a
/// recording into `dir`. Returns the files written.
pub fn export_csv(recording: &Path, dir: &Path) -> Result<Vec<PathBuf>, RecordError> {
    let lines = read(recording)?;
    std::fs::create_dir_all(dir).map_err(|source| RecordError::Io {
        path: dir.into(),
        source,
    })?;
    let open = |name: &str, header: &str| -> Result<(PathBuf, BufWriter<File>), RecordError> {
        let p = dir.join(name);
        let mut w = BufWriter::new(File::create(&p).map_err(|source| RecordError::Io {
            path: p.clone(),
            source,
        })?);
        writeln!(w, "{header}").map_err(|source| RecordError::Io {
            path: p.clone(),
            source,
        })?;
        Ok((p, w))
    };
    let (pp, mut poses) = open("poses.csv", "t_s,step,drone,x_m,y_m,z_m,age_ms")?;
    let (sp, mut setpoints) = open("setpoints.csv", "t_s,step,drone,vx_mps,vy_mps,command")?;
    let (ap, mut att) = open(
        "attention.csv",
        "t_s,step,pursuer,action,lambda,eta,attention",
    )?;
    let (ep, mut events) = open("events.csv", "t_s,event,detail")?;
    let num = |v: &Value| v.as_f64().map(|x| x.to_string()).unwrap_or_default();
    let io = |p: &Path| {
        let p = p.to_path_buf();
        move |source| RecordError::Io {
            path: p.clone(),
            source,
        }
    };
    for l in &lines {
        let t = num(&l["t_s"]);
        match l["kind"].as_str() {
            Some("tick") => {
                let step = num(&l["step"]);
                for d in l["drones"].as_array().into_iter().flatten() {
                    let name = d["name"].as_str().unwrap_or("");
                    let p = &d["position"];
                    writeln!(
                        poses,
                        "{t},{step},{name},{},{},{},{}",
                        num(&p[0]),
                        num(&p[1]),
                        num(&p[2]),
                        num(&d["pose_age_ms"])
                    )
                    .map_err(io(&pp))?;
                    let v = &d["setpoint"];
                    writeln!(
                        setpoints,
                        "{t},{step},{name},{},{},{}",
                        num(&v[0]),
                        num(&v[1]),
                        d["command"].as_str().unwrap_or("")
                    )
                    .map_err(io(&sp))?;
                }
                for (i, p) in l["pursuers"].as_array().into_iter().flatten().enumerate() {
                    let a: Vec<String> = p["attention"]
                        .as_array()
                        .into_iter()
                        .flatten()
                        .map(num)
                        .collect();
                    writeln!(
                        att,
                        "{t},{step},{i},{},{},{},{}",
                        num(&p["action"]),
                        num(&p["lambda"]),
                        num(&p["eta"]),
                        a.join(";")
                    )
                    .map_err(io(&ap))?;
                }
            }
            Some("event") => {
                let detail = l["detail"].to_string().replace(',', ";");
                writeln!(events, "{t},{},{detail}", l["event"].as_str().unwrap_or(""))
                    .map_err(io(&ep))?;
            }
            _ => {}
        }
    }
    for (p, w) in [
        (&pp, &mut poses),
        (&sp, &mut setpoints),
        (&ap, &mut att),
        (&ep, &mut events),
    ] {
        w.flush().map_err(io(p))?;
    }
    Ok(vec![pp, sp, ap, ep])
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
