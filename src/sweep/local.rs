//! The local engine: a sweep's unfinished cells on this machine, `jobs` at a time, each a
//! `dacoop train --resume` process of its own (so a cell interrupted by anything, this
//! process's own Ctrl-C included, goes on from its checkpoint the next time).

use std::collections::VecDeque;
use std::fs::OpenOptions;
use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::sync::Mutex;
use std::time::Instant;

use super::{Cell, CellState, Sweep, SweepDir};

#[derive(Debug, Clone)]
pub struct LocalOptions {
    /// Cells at a time.
    pub jobs: usize,
    /// Collection threads per cell (learning is one thread).
    pub threads: usize,
    /// The `dacoop` binary the cells run.
    pub bin: PathBuf,
}

/// How one cell's attempt ended.
#[derive(Debug, Clone)]
pub struct CellRun {
    pub name: String,
    /// The exit code; None when a signal ended it (it stays resumable).
    pub code: Option<i32>,
    pub wall_s: f64,
    /// The last lines of its log, when it failed.
    pub tail: Vec<String>,
}

/// What the engine tells as it goes.
pub enum Event<'a> {
    Start { cell: &'a Cell, resuming: bool },
    End(&'a CellRun),
}

/// The arguments of `dacoop` that run one cell: its config, its directory, resumed.
pub fn cell_args(dir: &Path, threads: &str) -> Vec<String> {
    let s = |p: &Path| p.to_string_lossy().into_owned();
    vec![
        "train".into(),
        "--config".into(),
        s(&dir.join("train.toml")),
        "--out".into(),
        s(dir),
        "--resume".into(),
        "--threads".into(),
        threads.into(),
        "--json".into(),
    ]
}

/// Runs every cell not done yet; returns the attempts in the order they ended.
pub fn run(
    dir: &SweepDir,
    sweep: &Sweep,
    opts: &LocalOptions,
    on_event: &(dyn Fn(Event) + Sync),
) -> Result<Vec<CellRun>, String> {
    dir.prepare(sweep)?;
    let _lock = lock(dir)?;
    let todo: VecDeque<(Cell, bool)> = sweep
        .cells()
        .into_iter()
        .filter_map(|c| match dir.progress(&c).state {
            CellState::Done => None,
            s => Some((c, s == CellState::Partial)),
        })
        .collect();
    let queue = Mutex::new(todo);
    let ended = Mutex::new(Vec::new());
    let jobs = opts.jobs.max(1);
    std::thread::scope(|scope| {
        for _ in 0..jobs {
            scope.spawn(|| loop {
                let Some((cell, resuming)) = queue.lock().expect("queue").pop_front() else {
                    return;
                };
                on_event(Event::Start {
                    cell: &cell,
                    resuming,
                });
                let r = run_cell(dir, &cell, opts);
                on_event(Event::End(&r));
                ended.lock().expect("results").push(r);
            });
        }
    });
    Ok(ended.into_inner().expect("results"))
}

/// Holds the directory's `local.lock` (flock) while this process runs its cells: a second
/// `sweep run` into the same directory would run the same cells into the same files.
fn lock(dir: &SweepDir) -> Result<std::fs::File, String> {
    use std::os::fd::AsRawFd;
    let path = dir.root.join("local.lock");
    let f = OpenOptions::new()
        .create(true)
        .truncate(false)
        .read(true)
        .write(true)
        .open(&path)
        .map_err(|e| format!("cannot open {}: {e}", path.display()))?;
    // SAFETY: flock on a descriptor this function owns.
    if unsafe { libc::flock(f.as_raw_fd(), libc::LOCK_EX | libc::LOCK_NB) } != 0 {
        let holder = std::fs::read_to_string(&path).unwrap_or_default();
        return Err(format!(
            "another `dacoop sweep run` is running this sweep ({}{}); wait for it, or stop it",
            path.display(),
            if holder.trim().is_empty() {
                String::new()
            } else {
                format!(", pid {}", holder.trim())
            }
        ));
    }
    let _ = f.set_len(0);
    let _ = std::io::Write::write_all(&mut &f, std::process::id().to_string().as_bytes());
    Ok(f)
}

/// The pid of a `sweep run` that holds this directory now, if one does.
pub fn running(dir: &SweepDir) -> Option<u32> {
    use std::os::fd::AsRawFd;
    let path = dir.root.join("local.lock");
    let f = OpenOptions::new().read(true).open(&path).ok()?;
    // SAFETY: flock on a descriptor this function owns; released when it is dropped.
    let free = unsafe { libc::flock(f.as_raw_fd(), libc::LOCK_SH | libc::LOCK_NB) } == 0;
    if free {
        return None;
    }
    std::fs::read_to_string(&path).ok()?.trim().parse().ok()
}

fn run_cell(dir: &SweepDir, cell: &Cell, opts: &LocalOptions) -> CellRun {
    let cdir = dir.cell(&cell.name);
    let started = Instant::now();
    let _ = std::fs::remove_file(cdir.join("exit"));
    let ended = |code: Option<i32>, note: Option<String>| {
        if let Some(n) = &note {
            append(&cdir.join("train.log"), n);
        }
        if let Some(c) = code {
            let _ = super::write_atomic(&cdir.join("exit"), &format!("{c}\n"));
        }
        let failed = code.is_some_and(|c| c != 0);
        CellRun {
            name: cell.name.clone(),
            code,
            wall_s: started.elapsed().as_secs_f64(),
            tail: if failed {
                dir.log_tail(cell, 8)
            } else {
                Vec::new()
            },
        }
    };
    let log = match OpenOptions::new()
        .create(true)
        .append(true)
        .open(cdir.join("train.log"))
    {
        Ok(f) => f,
        Err(e) => return ended(Some(1), Some(format!("sweep: cannot open train.log: {e}"))),
    };
    let summary_tmp = cdir.join("summary.json.tmp");
    let summary = match std::fs::File::create(&summary_tmp) {
        Ok(f) => f,
        Err(e) => return ended(Some(1), Some(format!("sweep: cannot write summary: {e}"))),
    };
    let child = Command::new(&opts.bin)
        .args(cell_args(&cdir, &opts.threads.max(1).to_string()))
        .stdin(Stdio::null())
        .stdout(summary)
        .stderr(log)
        .status();
    match child {
        Ok(status) => match status.code() {
            Some(0) => {
                let _ = std::fs::rename(&summary_tmp, cdir.join("summary.json"));
                ended(Some(0), None)
            }
            Some(c) => ended(Some(c), None),
            None => ended(
                None,
                Some(format!("sweep: the run ended by a signal ({status})")),
            ),
        },
        Err(e) => ended(
            Some(127),
            Some(format!("sweep: cannot start {}: {e}", opts.bin.display())),
        ),
    }
}

fn append(path: &Path, line: &str) {
    use std::io::Write;
    if let Ok(mut f) = OpenOptions::new().create(true).append(true).open(path) {
        let _ = writeln!(f, "{line}");
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn one_run_at_a_time_per_directory() {
        let tmp = tempfile::tempdir().unwrap();
        let dir = SweepDir::new(tmp.path());
        let held = lock(&dir).unwrap();
        let e = lock(&dir).unwrap_err();
        assert!(
            e.contains("another") && e.contains(&std::process::id().to_string()),
            "{e}"
        );
        assert_eq!(running(&dir), Some(std::process::id()));
        drop(held);
        assert_eq!(running(&dir), None);
        lock(&dir).unwrap();
    }
}
