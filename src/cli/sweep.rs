//! `dacoop sweep`: the paper's learning experiments, algorithms × seeds, on this machine
//! or on Slurm, and the paper's tables from them.

use std::path::PathBuf;
use std::process::ExitCode;
use std::time::Instant;

use anyhow::{bail, Context};
use clap::{Args, Subcommand, ValueEnum};
use dacoop::sweep::{local, report, slurm, CellState, Overrides, Sweep, SweepDir};
use dacoop::train::Algo;

#[derive(Subcommand)]
pub enum SweepCommand {
    /// Run (or go on with) a sweep's cells: on this machine, or as a Slurm job array.
    Run(RunArgs),
    /// Where each cell is: its run directory, and the queue's word on it.
    Status(StatusArgs),
    /// The paper's tables and learning curves from a sweep's run directories.
    Report(ReportArgs),
}

#[derive(Clone, Copy, PartialEq, Eq, ValueEnum)]
pub enum Engine {
    Local,
    Slurm,
}

#[derive(Args)]
pub struct RunArgs {
    /// The sweep file ([sweep] algos, seeds, checkpoints; [train] the base).
    sweep: PathBuf,
    /// The sweep directory: one run directory per cell under cells/.
    #[arg(long)]
    out: PathBuf,
    #[arg(long, value_enum, default_value = "local")]
    engine: Engine,
    /// Algorithms instead of the file's (comma-separated).
    #[arg(long, value_enum, value_delimiter = ',')]
    algos: Option<Vec<Algo>>,
    /// Seeds instead of the file's: a count N (seeds 1 to N), a list `1,4,7`, or `3-5`.
    #[arg(long)]
    seeds: Option<String>,
    /// Episodes per run instead of the file's.
    #[arg(long)]
    episodes: Option<usize>,
    /// Local: cells at a time (default: one per core).
    #[arg(long)]
    jobs: Option<usize>,
    /// Local: collection threads per cell (default: cores / jobs).
    #[arg(long)]
    threads: Option<usize>,
    /// Slurm: the partition.
    #[arg(long)]
    partition: Option<String>,
    /// Slurm: the time limit of a task (sbatch --time).
    #[arg(long)]
    time: Option<String>,
    /// Slurm: CPUs per task (its collection threads).
    #[arg(long, default_value_t = 2)]
    cpus: usize,
    /// Slurm: another #SBATCH argument, as given (repeatable), e.g. `--sbatch-arg=--qos=long`.
    #[arg(long = "sbatch-arg", allow_hyphen_values = true)]
    sbatch_arg: Vec<String>,
    /// The dacoop binary the cells run (default: this one; on a cluster it must be on a
    /// filesystem the nodes share).
    #[arg(long)]
    bin: Option<PathBuf>,
    /// Print what would run (Slurm: the job script) and stop.
    #[arg(long)]
    dry_run: bool,
}

#[derive(Args)]
pub struct StatusArgs {
    /// The sweep directory.
    dir: PathBuf,
    #[arg(long)]
    json: bool,
}

#[derive(Args)]
pub struct ReportArgs {
    /// The sweep directory.
    dir: PathBuf,
    /// The report as one JSON object.
    #[arg(long)]
    json: bool,
    /// Draw the learning curves (mean and 95 % interval over seeds) to this PNG.
    #[arg(long)]
    plot: Option<PathBuf>,
    /// Write TABLE AUC as CSV.
    #[arg(long)]
    csv: Option<PathBuf>,
    /// TABLE kl for each of these readings of R_j: the moving mean of the returns of the
    /// last w episodes (1: each episode's own return).
    #[arg(long, value_delimiter = ',', default_values_t = report::DEFAULT_KL_WINDOWS)]
    kl_windows: Vec<usize>,
}

pub fn run(c: SweepCommand) -> anyhow::Result<ExitCode> {
    match c {
        SweepCommand::Run(a) => run_sweep(a),
        SweepCommand::Status(a) => status(a),
        SweepCommand::Report(a) => report_cmd(a),
    }
}

/// `N`, `a,b,c` or `a-b`.
fn parse_seeds(s: &str) -> anyhow::Result<Vec<u64>> {
    let num = |t: &str| {
        t.trim()
            .parse::<u64>()
            .with_context(|| format!("--seeds {s:?}: {t:?} is not a seed"))
    };
    if s.contains(',') {
        return s
            .split(',')
            .filter(|t| !t.trim().is_empty())
            .map(num)
            .collect();
    }
    if let Some((a, b)) = s.split_once('-') {
        let (a, b) = (num(a)?, num(b)?);
        if a > b {
            bail!("--seeds {s}: the range is empty");
        }
        return Ok((a..=b).collect());
    }
    Ok((1..=num(s)?).collect())
}

fn run_sweep(a: RunArgs) -> anyhow::Result<ExitCode> {
    let o = Overrides {
        algos: a.algos.clone(),
        seeds: a.seeds.as_deref().map(parse_seeds).transpose()?,
        episodes: a.episodes,
    };
    let s = Sweep::load(&a.sweep, &o).map_err(anyhow::Error::msg)?;
    let out = std::path::absolute(&a.out).context("--out")?;
    let dir = SweepDir::new(&out);
    let bin = match a.bin {
        Some(b) => std::path::absolute(b).context("--bin")?,
        None => std::env::current_exe().context("finding this binary")?,
    };
    let cells = s.cells();
    match a.engine {
        Engine::Slurm => {
            let o = slurm::SlurmOptions {
                partition: a.partition,
                time: a.time,
                cpus: a.cpus,
                extra: a.sbatch_arg,
                bin,
            };
            if a.dry_run {
                let all: Vec<usize> = (0..cells.len()).collect();
                print!("{}", slurm::script(&s, &dir, &all, &o));
                return Ok(ExitCode::SUCCESS);
            }
            let sub = slurm::submit(&dir, &s, &o).map_err(anyhow::Error::msg)?;
            for (name, why) in &sub.skipped {
                println!("{name:<18} {why}: not submitted");
            }
            match &sub.job {
                Some(job) => {
                    println!(
                        "submitted job {job}: {} cells ({}), script {}",
                        sub.cells.len(),
                        sub.cells.join(", "),
                        sub.script.display()
                    );
                    println!(
                        "watch with: dacoop sweep status {}; tables: dacoop sweep report {}",
                        out.display(),
                        out.display()
                    );
                }
                None => println!("nothing to submit: every cell is done or queued"),
            }
            Ok(ExitCode::SUCCESS)
        }
        Engine::Local => {
            let cores = std::thread::available_parallelism().map_or(2, |n| n.get());
            let jobs = match a.jobs {
                Some(0) => bail!("--jobs must be at least 1"),
                Some(j) => j,
                None => cores,
            };
            let threads = match a.threads {
                Some(0) => bail!("--threads must be at least 1"),
                Some(t) => t,
                None => (cores / jobs).max(1),
            };
            if a.dry_run {
                for c in &cells {
                    let cdir = dir.cell(&c.name);
                    println!(
                        "{} {}",
                        bin.display(),
                        local::cell_args(&cdir, &threads.to_string()).join(" ")
                    );
                }
                return Ok(ExitCode::SUCCESS);
            }
            let started = Instant::now();
            let opts = local::LocalOptions { jobs, threads, bin };
            let ran = local::run(&dir, &s, &opts, &|e| match e {
                local::Event::Start { cell, resuming } => eprintln!(
                    "{:<18} {}",
                    cell.name,
                    if resuming { "resuming" } else { "starting" }
                ),
                local::Event::End(r) => match r.code {
                    Some(0) => eprintln!("{:<18} done in {:.0} s", r.name, r.wall_s),
                    Some(c) => {
                        eprintln!("{:<18} FAILED (exit {c}) after {:.0} s", r.name, r.wall_s)
                    }
                    None => eprintln!("{:<18} stopped by a signal after {:.0} s", r.name, r.wall_s),
                },
            })
            .map_err(anyhow::Error::msg)?;
            let failed: Vec<_> = ran.iter().filter(|r| r.code != Some(0)).collect();
            println!(
                "sweep {}: {} cells run in {:.0} s wall ({} at a time, {} threads each); {} failed",
                out.display(),
                ran.len(),
                started.elapsed().as_secs_f64(),
                jobs,
                threads,
                failed.len()
            );
            for r in &failed {
                println!("{} failed; the last lines of its log:", r.name);
                for l in &r.tail {
                    println!("  | {l}");
                }
            }
            Ok(if failed.is_empty() {
                ExitCode::SUCCESS
            } else {
                ExitCode::FAILURE
            })
        }
    }
}

fn status(a: StatusArgs) -> anyhow::Result<ExitCode> {
    let dir = SweepDir::new(&a.dir);
    let s = dir.load().map_err(anyhow::Error::msg)?;
    let queue = if dir.slurm().join("jobs").exists() {
        Some(slurm::queue_states(&dir))
    } else {
        None
    };
    let local_pid = local::running(&dir);
    let mut rows = Vec::new();
    for (i, c) in s.cells().iter().enumerate() {
        let p = dir.progress(c);
        let q = match &queue {
            Some(Ok(m)) => m.get(&i).cloned(),
            _ => None,
        };
        let tail = if matches!(p.state, CellState::Failed { .. }) {
            dir.log_tail(c, 6)
        } else {
            Vec::new()
        };
        rows.push((c.name.clone(), p, q, tail));
    }
    if a.json {
        let v: Vec<_> = rows
            .iter()
            .map(|(name, p, q, tail)| {
                serde_json::json!({"cell": name, "progress": p, "queue": q, "log_tail": tail})
            })
            .collect();
        let queue_error = match &queue {
            Some(Err(e)) => Some(e.clone()),
            _ => None,
        };
        println!(
            "{}",
            serde_json::json!({"dir": a.dir, "cells": v, "queue_error": queue_error, "local_run_pid": local_pid})
        );
        return Ok(ExitCode::SUCCESS);
    }
    if let Some(Err(e)) = &queue {
        println!("queue: {e} (states below are the run directories')");
    }
    if let Some(pid) = local_pid {
        println!("a local `dacoop sweep run` (pid {pid}) is running this sweep: its partial cells are running or queued");
    }
    for (name, p, q, tail) in &rows {
        let state = match p.state {
            CellState::Done => "done".to_string(),
            CellState::Partial => "partial".into(),
            CellState::NotStarted => "not started".into(),
            CellState::Failed { code } => format!("failed ({code})"),
        };
        println!(
            "{name:<18} {state:<12} {:>6}/{:<6} validation {:<5} {}",
            p.episodes,
            p.of,
            p.last_val_success
                .map_or_else(|| "-".into(), |v| format!("{v:.2}")),
            q.as_deref()
                .map(|q| format!("slurm {q}"))
                .unwrap_or_default()
        );
        for l in tail {
            println!("    | {l}");
        }
    }
    Ok(ExitCode::SUCCESS)
}

fn report_cmd(a: ReportArgs) -> anyhow::Result<ExitCode> {
    let dir = SweepDir::new(&a.dir);
    let r = report::report(&dir, &a.kl_windows).map_err(anyhow::Error::msg)?;
    if let Some(p) = &a.plot {
        r.plot(p).map_err(anyhow::Error::msg)?;
    }
    if let Some(p) = &a.csv {
        r.write_csv(p).map_err(anyhow::Error::msg)?;
    }
    if a.json {
        println!("{}", serde_json::to_string(&r)?);
    } else {
        print!("{}", r.text());
    }
    Ok(ExitCode::SUCCESS)
}
