//! The Slurm engine: a sweep's unfinished cells as one `sbatch` job array (a task per
//! cell, each `dacoop train --resume`, so a preempted, requeued or resubmitted task goes
//! on from its checkpoint), submitted with the real `sbatch`; and what the queue says of
//! them (`squeue`, then `sacct`, or `scontrol` where accounting is off). Slurm does the
//! scheduling; nothing here waits on a job.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::process::{Command, Output, Stdio};
use std::time::{Duration, Instant};

use super::{local::cell_args, CellState, Sweep, SweepDir};

/// How long a Slurm client command may take (it retries an unreachable controller for
/// its `MessageTimeout` first).
const CLIENT_TIMEOUT: Duration = Duration::from_secs(60);

#[derive(Debug, Clone, Default)]
pub struct SlurmOptions {
    pub partition: Option<String>,
    /// `--time` (Slurm's formats: `MM`, `HH:MM:SS`, `D-HH`…).
    pub time: Option<String>,
    /// CPUs per task; the cell's collection threads.
    pub cpus: usize,
    /// More `#SBATCH` arguments, as given.
    pub extra: Vec<String>,
    /// The `dacoop` binary the tasks run (on a shared filesystem on a real cluster).
    pub bin: PathBuf,
}

/// A command's output, or why there is none; never waits past `timeout`.
pub fn run_bounded(program: &str, args: &[&str], timeout: Duration) -> Result<Output, String> {
    let mut child = Command::new(program)
        .args(args)
        .stdin(Stdio::null())
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .map_err(|e| format!("cannot run {program}: {e}"))?;
    // Pipes are read on threads so that a chatty command cannot block on a full pipe.
    let mut out = child.stdout.take().expect("piped");
    let mut err = child.stderr.take().expect("piped");
    let t_out = std::thread::spawn(move || {
        let mut v = Vec::new();
        let _ = std::io::Read::read_to_end(&mut out, &mut v);
        v
    });
    let t_err = std::thread::spawn(move || {
        let mut v = Vec::new();
        let _ = std::io::Read::read_to_end(&mut err, &mut v);
        v
    });
    let started = Instant::now();
    let status = loop {
        match child.try_wait() {
            Ok(Some(s)) => break s,
            Ok(None) if started.elapsed() < timeout => {
                std::thread::sleep(Duration::from_millis(20))
            }
            Ok(None) => {
                let _ = child.kill();
                let _ = child.wait();
                return Err(format!(
                    "{program} {} did not answer within {} s",
                    args.join(" "),
                    timeout.as_secs()
                ));
            }
            Err(e) => return Err(format!("waiting for {program}: {e}")),
        }
    };
    Ok(Output {
        status,
        stdout: t_out.join().unwrap_or_default(),
        stderr: t_err.join().unwrap_or_default(),
    })
}

fn on_path(program: &str) -> bool {
    std::env::var_os("PATH").is_some_and(|paths| {
        std::env::split_paths(&paths).any(|d| {
            let p = d.join(program);
            p.is_file()
                && std::fs::metadata(&p).is_ok_and(|m| {
                    use std::os::unix::fs::PermissionsExt;
                    m.permissions().mode() & 0o111 != 0
                })
        })
    })
}

/// Checks that Slurm is there and its controller answers, before anything is written or
/// submitted.
pub fn preflight() -> Result<(), String> {
    for p in ["sbatch", "squeue", "sinfo"] {
        if !on_path(p) {
            return Err(format!(
                "{p} is not on PATH: this host has no Slurm client (Debian: slurm-client); \
                 run on a login node of the cluster, or use --engine local"
            ));
        }
    }
    let out = run_bounded("sinfo", &["-h", "-o", "%P %a"], CLIENT_TIMEOUT)?;
    if !out.status.success() {
        return Err(format!(
            "the Slurm controller does not answer (sinfo: {}): is slurmctld running, and \
             SLURM_CONF right?",
            first_line(&out.stderr)
        ));
    }
    Ok(())
}

fn first_line(b: &[u8]) -> String {
    let s = String::from_utf8_lossy(b);
    let s = s.trim();
    if s.is_empty() {
        "no output".into()
    } else {
        s.lines().last().unwrap_or(s).to_string()
    }
}

/// A path as a single-quoted shell word.
fn quote(s: &str) -> String {
    format!("'{}'", s.replace('\'', r"'\''"))
}

/// The job-array script for the cells at `indices` (of `sweep.cells()`).
pub fn script(sweep: &Sweep, dir: &SweepDir, indices: &[usize], o: &SlurmOptions) -> String {
    let root = dir.root.to_string_lossy();
    let slurm = dir.slurm();
    let name = dir
        .root
        .file_name()
        .map_or_else(|| "sweep".into(), |n| n.to_string_lossy().into_owned());
    let array = indices
        .iter()
        .map(|i| i.to_string())
        .collect::<Vec<_>>()
        .join(",");
    let mut s = String::from("#!/bin/bash\n");
    s += &format!("#SBATCH --job-name=dacoop-{name}\n");
    s += &format!("#SBATCH --array={array}\n");
    s += &format!("#SBATCH --cpus-per-task={}\n", o.cpus.max(1));
    s += "#SBATCH --ntasks=1\n";
    s += &format!(
        "#SBATCH --output={}\n",
        slurm.join("%A_%a.out").to_string_lossy()
    );
    s += "#SBATCH --open-mode=append\n";
    // A preempted or failed node's task is put back in the queue; --resume makes the
    // requeued task go on from its checkpoint.
    s += "#SBATCH --requeue\n";
    if let Some(p) = &o.partition {
        s += &format!("#SBATCH --partition={p}\n");
    }
    if let Some(t) = &o.time {
        s += &format!("#SBATCH --time={t}\n");
    }
    for a in &o.extra {
        s += &format!("#SBATCH {a}\n");
    }
    s += &format!(
        "# dacoop sweep: {} cells of {}; every task is one cell, resumed from its checkpoint\n",
        indices.len(),
        root
    );
    s += "set -u\n";
    s += "cells=(";
    for c in sweep.cells() {
        s += &format!(" {}", quote(&c.name));
    }
    s += " )\n";
    s += "cell=${cells[$SLURM_ARRAY_TASK_ID]}\n";
    s += &format!("dir={}/cells/$cell\n", quote(&root));
    s += "rm -f \"$dir/exit\"\n";
    s += "echo \"sweep: $cell on $(hostname), job ${SLURM_ARRAY_JOB_ID}_${SLURM_ARRAY_TASK_ID}, attempt $((${SLURM_RESTART_COUNT:-0} + 1))\" >> \"$dir/train.log\"\n";
    let args: Vec<String> = cell_args(Path::new("DIR"), "THREADS")
        .into_iter()
        .map(|a| {
            if a == "THREADS" {
                "\"${SLURM_CPUS_PER_TASK:-1}\"".to_string()
            } else if let Some(rest) = a.strip_prefix("DIR") {
                format!("\"$dir\"{}", quote(rest).replace("''", ""))
            } else {
                quote(&a)
            }
        })
        .collect();
    s += &format!(
        "{} {} > \"$dir/summary.json.tmp\" 2>> \"$dir/train.log\"\n",
        quote(&o.bin.to_string_lossy()),
        args.join(" ")
    );
    s += "rc=$?\n";
    s += "[ $rc -eq 0 ] && mv \"$dir/summary.json.tmp\" \"$dir/summary.json\"\n";
    s += "echo $rc > \"$dir/exit\"\n";
    s += "exit $rc\n";
    s
}

/// What the queue says of each cell (by index), for the jobs this directory submitted.
pub fn queue_states(dir: &SweepDir) -> Result<BTreeMap<usize, String>, String> {
    let jobs = submitted(dir);
    let mut states = BTreeMap::new();
    if jobs.is_empty() {
        return Ok(states);
    }
    let ids = jobs.join(",");
    // Finished tasks first (the oldest job first, so that a resubmission's state wins),
    // then what is still queued or running.
    let acct = run_bounded(
        "sacct",
        &["-n", "-P", "-X", "-j", &ids, "-o", "JobID,State"],
        CLIENT_TIMEOUT,
    );
    match acct {
        Ok(out) if out.status.success() => {
            for line in String::from_utf8_lossy(&out.stdout).lines() {
                let mut f = line.split('|');
                if let (Some(id), Some(state)) = (f.next(), f.next()) {
                    if let Some(i) = task_index(id) {
                        states.insert(i, first_word(state));
                    }
                }
            }
        }
        // Accounting off (or no sacct): the controller still remembers recent jobs.
        _ => {
            for job in &jobs {
                let Ok(out) = run_bounded("scontrol", &["show", "job", "-o", job], CLIENT_TIMEOUT)
                else {
                    continue;
                };
                for line in String::from_utf8_lossy(&out.stdout).lines() {
                    let field = |k: &str| {
                        line.split_whitespace()
                            .find_map(|w| w.strip_prefix(k))
                            .map(str::to_string)
                    };
                    if let (Some(task), Some(state)) = (field("ArrayTaskId="), field("JobState=")) {
                        if let Ok(i) = task.parse() {
                            states.insert(i, state);
                        }
                    }
                }
            }
        }
    }
    let out = run_bounded(
        "squeue",
        &["-h", "-r", "-j", &ids, "-o", "%K %T"],
        CLIENT_TIMEOUT,
    )?;
    if out.status.success() {
        for line in String::from_utf8_lossy(&out.stdout).lines() {
            let mut f = line.split_whitespace();
            if let (Some(task), Some(state)) = (f.next(), f.next()) {
                if let Ok(i) = task.parse() {
                    states.insert(i, state.to_string());
                }
            }
        }
    }
    Ok(states)
}

fn first_word(s: &str) -> String {
    s.split_whitespace().next().unwrap_or(s).to_string()
}

/// `123_4` → 4.
fn task_index(id: &str) -> Option<usize> {
    id.split_once('_')?.1.parse().ok()
}

/// Whether a queue state means the task will still run.
pub fn queued(state: &str) -> bool {
    matches!(
        state,
        "PENDING"
            | "RUNNING"
            | "CONFIGURING"
            | "COMPLETING"
            | "REQUEUED"
            | "RESIZING"
            | "SUSPENDED"
    )
}

fn submitted(dir: &SweepDir) -> Vec<String> {
    std::fs::read_to_string(dir.slurm().join("jobs"))
        .unwrap_or_default()
        .lines()
        .map(str::trim)
        .filter(|l| !l.is_empty())
        .map(String::from)
        .collect()
}

/// What a submission did.
#[derive(Debug, Clone)]
pub struct Submission {
    pub job: Option<String>,
    pub script: PathBuf,
    pub cells: Vec<String>,
    /// Cells left alone: done, or still in the queue.
    pub skipped: Vec<(String, String)>,
}

/// Submits the cells that are neither done nor still queued, as one job array.
pub fn submit(dir: &SweepDir, sweep: &Sweep, o: &SlurmOptions) -> Result<Submission, String> {
    preflight()?;
    dir.prepare(sweep)?;
    let queue = queue_states(dir)?;
    let mut indices = Vec::new();
    let mut names = Vec::new();
    let mut skipped = Vec::new();
    for (i, c) in sweep.cells().into_iter().enumerate() {
        if dir.progress(&c).state == CellState::Done {
            skipped.push((c.name, "done".into()));
        } else if let Some(q) = queue.get(&i).filter(|q| queued(q)) {
            skipped.push((c.name, q.to_lowercase()));
        } else {
            indices.push(i);
            names.push(c.name);
        }
    }
    let slurm = dir.slurm();
    std::fs::create_dir_all(&slurm)
        .map_err(|e| format!("cannot write {}: {e}", slurm.display()))?;
    let n = (1..)
        .find(|n| !slurm.join(format!("array-{n}.sbatch")).exists())
        .expect("a free name");
    let path = slurm.join(format!("array-{n}.sbatch"));
    if indices.is_empty() {
        return Ok(Submission {
            job: None,
            script: path,
            cells: names,
            skipped,
        });
    }
    let text = script(sweep, dir, &indices, o);
    std::fs::write(&path, &text).map_err(|e| format!("cannot write {}: {e}", path.display()))?;
    let p = path.to_string_lossy();
    let out = run_bounded("sbatch", &["--parsable", &p], CLIENT_TIMEOUT)?;
    if !out.status.success() {
        return Err(format!(
            "sbatch refused {}: {}",
            path.display(),
            first_line(&out.stderr)
        ));
    }
    let stdout = String::from_utf8_lossy(&out.stdout);
    let job = stdout
        .trim()
        .split(';')
        .next()
        .filter(|j| !j.is_empty() && j.chars().all(|c| c.is_ascii_digit()))
        .ok_or_else(|| format!("sbatch answered {stdout:?}, not a job id"))?
        .to_string();
    use std::io::Write;
    let jobs = slurm.join("jobs");
    std::fs::OpenOptions::new()
        .create(true)
        .append(true)
        .open(&jobs)
        .and_then(|mut f| writeln!(f, "{job}"))
        .map_err(|e| {
            format!(
                "job {job} submitted, but cannot record it in {}: {e}",
                jobs.display()
            )
        })?;
    Ok(Submission {
        job: Some(job),
        script: path,
        cells: names,
        skipped,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_script_runs_one_cell_per_task_resumed() {
        let s = super::super::Sweep::parse(
            "[sweep]\nalgos = [\"dacoop-a\", \"me\"]\nseeds = 2\n[train]\nepisodes = 18\n",
            &Default::default(),
        )
        .unwrap();
        let dir = SweepDir::new(Path::new("/data/sweeps/it's"));
        let o = SlurmOptions {
            partition: Some("gpu".into()),
            time: Some("06:00:00".into()),
            cpus: 2,
            extra: vec!["--qos=long".into()],
            bin: "/opt/dacoop".into(),
        };
        let text = script(&s, &dir, &[1, 3], &o);
        for line in [
            "#SBATCH --array=1,3",
            "#SBATCH --cpus-per-task=2",
            "#SBATCH --requeue",
            "#SBATCH --partition=gpu",
            "#SBATCH --time=06:00:00",
            "#SBATCH --qos=long",
            "cells=( 'dacoop-a-s1' 'dacoop-a-s2' 'me-s1' 'me-s2' )",
            r"dir='/data/sweeps/it'\''s'/cells/$cell",
        ] {
            assert!(text.lines().any(|l| l == line), "{line}\n{text}");
        }
        let run = text
            .lines()
            .find(|l| l.starts_with("'/opt/dacoop'"))
            .unwrap();
        assert!(
            run.contains("'train' '--config' \"$dir\"'/train.toml' '--out' \"$dir\""),
            "{run}"
        );
        assert!(
            run.contains("'--resume'") && run.contains("\"${SLURM_CPUS_PER_TASK:-1}\""),
            "{run}"
        );
        assert_eq!(task_index("12_3"), Some(3));
        assert_eq!(task_index("12"), None);
    }
}
