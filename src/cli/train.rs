//! `dacoop train`: train a policy and export it.

use std::path::PathBuf;
use std::process::ExitCode;

use anyhow::{bail, Context};
use clap::Args;

#[derive(Args)]
pub struct TrainArgs {
    /// Training config (TOML, a [train] table); default: the paper's setup.
    #[arg(long)]
    config: Option<PathBuf>,
    /// Run directory: checkpoints, curve.csv, curve.png, best.onnx, policy.onnx.
    #[arg(long)]
    out: PathBuf,
    /// The algorithm (overrides the config's).
    #[arg(long, value_enum)]
    algo: Option<dacoop::train::Algo>,
    /// Random seed (overrides the config's).
    #[arg(long)]
    seed: Option<u64>,
    /// Episodes (overrides the config's).
    #[arg(long)]
    episodes: Option<usize>,
    /// Go on with the run in --out from its last checkpoint.
    #[arg(long)]
    resume: bool,
    /// Stop at the first checkpoint at or after this episode (resume later with --resume).
    #[arg(long)]
    stop_after: Option<usize>,
    /// Collection threads (default: all cores). Learning always runs on the main thread.
    #[arg(long)]
    threads: Option<usize>,
    /// Print the summary as one JSON object.
    #[arg(long)]
    json: bool,
}

pub fn run(a: TrainArgs) -> anyhow::Result<ExitCode> {
    use dacoop::train;
    let mut cfg = match &a.config {
        Some(p) => train::TrainConfig::load(p).map_err(anyhow::Error::msg)?,
        None => train::TrainConfig::default(),
    };
    if let Some(algo) = a.algo {
        cfg.algo = algo;
    }
    if let Some(seed) = a.seed {
        cfg.seed = seed;
    }
    if let Some(e) = a.episodes {
        cfg.episodes = e;
    }
    let threads = match a.threads {
        Some(0) => bail!("--threads must be at least 1"),
        Some(t) => t,
        None => std::thread::available_parallelism().map_or(2, |n| n.get()),
    };
    let pool = rayon::ThreadPoolBuilder::new()
        .num_threads(threads)
        .thread_name(|i| format!("collect-{i}"))
        .build()
        .context("starting collection threads")?;
    let bar = indicatif::ProgressBar::new(cfg.episodes as u64);
    bar.set_style(
        indicatif::ProgressStyle::with_template(
            "{bar:40} {pos}/{len} episodes  {elapsed_precise} (eta {eta})  {msg}",
        )
        .unwrap_or_else(|_| indicatif::ProgressStyle::default_bar()),
    );
    let opts = train::RunOptions {
        resume: a.resume,
        stop_after: a.stop_after,
    };
    let s = train::train(&cfg, &a.out, opts, &pool, &|p| {
        bar.set_position(p.episode as u64);
        let val = p
            .last_validation
            .map_or_else(|| "-".to_string(), |v| format!("{v:.2}"));
        bar.set_message(format!(
            "ε {:.3}  memory {}  learning steps {}  validation {val}",
            p.epsilon, p.memory, p.learning_steps
        ));
        if let Some(r) = &p.checkpoint {
            bar.suspend(|| {
                eprintln!(
                    "episode {:>5}  validation success {:.2} collision {:.2} timeout {:.2}  training success {:.2}  ε {:.3}  {} learning steps  {:.0} s",
                    r.episode, r.val_success, r.val_collision, r.val_timeout, r.train_success, r.epsilon, r.learning_steps, r.wall_s
                )
            });
        }
    })?;
    bar.finish_and_clear();
    if a.json {
        println!("{}", serde_json::to_string(&s)?);
        return Ok(ExitCode::SUCCESS);
    }
    println!("algo       {} (seed {})", s.algo, s.seed);
    println!(
        "trained    {} episodes, {} environment steps, {} learning steps in {:.0} s wall",
        s.episodes, s.env_steps, s.learning_steps, s.wall_s
    );
    println!(
        "time       {:.0} s collecting, {:.0} s learning, {:.0} s in validation checkpoints",
        s.collect_s, s.learn_s, s.checkpoint_s
    );
    println!(
        "speed      {:.0} environment steps/s collecting, {:.1} learning steps/s",
        s.env_steps_per_s, s.learning_steps_per_s
    );
    if let (Some(b), Some(e)) = (s.best_val_success, s.best_episode) {
        println!(
            "validation best {b:.2} at episode {e}, last {:.2}",
            s.final_val_success.unwrap_or(f64::NAN)
        );
    }
    println!("policy     {}", s.final_policy.display());
    if let Some(b) = &s.best_policy {
        println!("best       {}", b.display());
    }
    println!(
        "curve      {}, {}",
        s.curve_csv.display(),
        s.curve_png.display()
    );
    Ok(ExitCode::SUCCESS)
}
