//! `dacoop validate`: validation-mode episodes of a policy.

use std::path::PathBuf;
use std::process::ExitCode;
use std::sync::Arc;

use anyhow::bail;
use clap::Args;

use dacoop::arena::Arena;
use dacoop::policy;
use dacoop::pursuit::{CaptureRule, CollisionKind, EnvConfig};
use dacoop::validate::{self, Summary};

/// λ of the fixed-parameter `apf` baseline when none is given: action 9's (4000/7), the
/// pair with the fewest collisions of the 24 in a sweep (docs/training.md, "Baselines").
const DEFAULT_APF_LAMBDA: f64 = 4000.0 / 7.0;
/// η of the fixed-parameter `apf` baseline when none is given (action 9's).
const DEFAULT_APF_ETA: f64 = 1e7;

#[derive(Args)]
pub struct ValidateArgs {
    /// `default` (the project's trained policy), an ONNX model, or `apf` for the
    /// fixed-parameter baseline.
    #[arg(long, default_value = "default")]
    policy: String,
    /// λ for the `apf` baseline (default: action 9's, 4000/7).
    #[arg(long)]
    lambda: Option<f64>,
    /// η for the `apf` baseline (default: action 9's, 1e7).
    #[arg(long)]
    eta: Option<f64>,
    /// Use the model's actions with plain APF (attention ignored by the field, as in DACOOP).
    #[arg(long)]
    plain_apf: bool,
    /// Number of episodes.
    #[arg(long, default_value_t = 1000)]
    episodes: usize,
    /// Random seed; results for a seed do not depend on the thread count.
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// Run the episodes under this many seeds (seed, seed + 1, …) and pool them, as the
    /// reference's figures were made (REFERENCE.md: four runs of 1000).
    #[arg(long, default_value_t = 1)]
    seeds: u64,
    /// A built-in arena (training, boundary-only, circle) or an arena file.
    #[arg(long, default_value = "training")]
    arena: String,
    /// Number of pursuers.
    #[arg(long, default_value_t = 3)]
    pursuers: usize,
    /// The episode rule: `reference` (REFERENCE.md's, the default), `exempt-captured`
    /// (captured pursuers leave the teammate-collision test), `quorum-K` (success once K
    /// pursuers have captured), or `exempt-captured+quorum-K` (docs/experiments.md,
    /// "Generalisation").
    #[arg(long, default_value = "reference")]
    capture_rule: CaptureRule,
    /// `reference` (the reference's kinematics, the paper's validation), or fly the
    /// episodes through the gateway's tick and safety filter with `ideal` vehicles, the
    /// simulated fleet's `lagged` ones, or a vehicle FILE (docs/experiments.md, "Validate a
    /// policy").
    #[arg(long, default_value = "reference")]
    vehicle: String,
    /// Gateway config whose `[safety]`, `[sim]` and `[mocap]` settings a `--vehicle` run
    /// uses (default: the built-in one).
    #[arg(long)]
    config: Option<PathBuf>,
    /// Print one JSON object instead of a table.
    #[arg(long)]
    json: bool,
    /// Write each episode's trajectory as JSON lines into this directory.
    #[arg(long)]
    record: Option<PathBuf>,
    /// Draw the outcome rates with their 95 % intervals as a PNG here (with --seeds, one
    /// group of bars per seed and the pool).
    #[arg(long)]
    plot: Option<PathBuf>,
    /// Worker threads (default: all cores).
    #[arg(long)]
    threads: Option<usize>,
}

pub fn run(a: ValidateArgs) -> anyhow::Result<ExitCode> {
    let seeds = super::shared::episode_plan(a.episodes, a.seed, a.seeds, a.threads)?;
    let arena = Arc::new(Arena::load(&a.arena)?);
    if a.policy != "apf" && (a.lambda.is_some() || a.eta.is_some()) {
        bail!(
            "--lambda and --eta set the apf baseline's parameters; --policy {} picks its own",
            a.policy
        );
    }
    let policy = policy::from_spec(
        &a.policy,
        a.lambda.unwrap_or(DEFAULT_APF_LAMBDA),
        a.eta.unwrap_or(DEFAULT_APF_ETA),
        a.plain_apf,
    )?;
    let vehicle = match a.vehicle.as_str() {
        "reference" => {
            if a.config.is_some() {
                bail!("--config sets the gateway a --vehicle run flies; the reference kinematics use none");
            }
            None
        }
        spec => {
            let gateway = match &a.config {
                Some(p) => dacoop::gateway::config::GatewayConfig::load(p)?,
                None => dacoop::gateway::config::GatewayConfig::builtin(),
            };
            let model =
                validate::VehicleModel::from_spec(spec, &dacoop::loopback::tuning(&gateway))?;
            Some(validate::Flown {
                model,
                rules: gateway.rules(),
                altitude_m: gateway.altitude_m,
            })
        }
    };
    let opts = validate::Options {
        episodes: a.episodes,
        seed: a.seed,
        pursuers: a.pursuers,
        arena,
        env: EnvConfig {
            rule: a.capture_rule,
            ..EnvConfig::default()
        },
        record: a.record.clone(),
        vehicle,
    };
    let bar = super::shared::episode_bar(a.episodes as u64 * a.seeds);
    if seeds.len() == 1 {
        let summary = validate::run(policy.as_ref(), &opts, &|n| bar.inc(n))?;
        bar.finish_and_clear();
        if a.json {
            println!("{}", serde_json::to_string(&summary)?);
        } else {
            print_summary(&summary);
        }
        if let Some(p) = &a.plot {
            plot(p, &summary, std::slice::from_ref(&summary))?;
        }
        return Ok(ExitCode::SUCCESS);
    }
    let (per_seed, pooled) = validate::run_seeds(policy.as_ref(), &opts, &seeds, &|n| bar.inc(n))?;
    bar.finish_and_clear();
    if a.json {
        let out = serde_json::json!({ "per_seed": per_seed, "pooled": pooled });
        println!("{out}");
    } else {
        for s in &per_seed {
            print_seed(s);
        }
        println!();
        print_summary(&pooled);
    }
    if let Some(p) = &a.plot {
        let mut groups = per_seed.clone();
        groups.push(pooled.clone());
        plot(p, &pooled, &groups)?;
    }
    Ok(ExitCode::SUCCESS)
}

/// The outcome bars of `groups` (each seed, and the pool when there are several).
fn plot(path: &std::path::Path, all: &Summary, groups: &[Summary]) -> anyhow::Result<()> {
    use dacoop::plot::{OutcomeGroup, RateCi};
    let pooled = groups.len() > 1;
    let bars: Vec<OutcomeGroup> = groups
        .iter()
        .enumerate()
        .map(|(i, s)| OutcomeGroup {
            label: if pooled && i + 1 == groups.len() {
                format!("pooled (n = {})", s.episodes)
            } else {
                format!("seed {} (n = {})", s.seed, s.episodes)
            },
            success: RateCi::new(s.success_rate, s.success_ci95),
            collision: RateCi::new(s.collision_rate, s.collision_ci95),
            timeout: RateCi::new(s.timeout_rate, s.timeout_ci95),
        })
        .collect();
    let title = format!(
        "{}: {}, {} pursuers, {} vehicles",
        all.policy, all.arena, all.pursuers, all.vehicle
    );
    dacoop::plot::outcomes(path, &title, &bars, 900, 500)?;
    eprintln!("plot       {}", path.display());
    Ok(())
}

/// One line for one seed of a pooled run.
fn print_seed(s: &Summary) {
    let capture = s
        .mean_capture_time_s
        .map_or("-".to_string(), |m| format!("{m:.1} s"));
    println!(
        "seed {:<6} success {:.3} ({})  collision {:.3} ({})  timeout {:.3} ({})  capture {capture}",
        s.seed,
        s.success_rate,
        s.successes,
        s.collision_rate,
        s.collisions,
        s.timeout_rate,
        s.timeouts
    );
}

fn print_summary(s: &Summary) {
    println!("policy     {}", s.policy);
    let seeds = match s.seeds.as_slice() {
        [one] => format!("seed {one}"),
        [first, .., last] => format!("seeds {first}..={last}, pooled"),
        [] => format!("seed {}", s.seed),
    };
    println!("arena      {}, {} pursuers, {seeds}", s.arena, s.pursuers);
    println!("rule       {}", s.rule);
    println!("actions    {}", s.action_space);
    println!("vehicles   {}", s.vehicle);
    println!(
        "episodes   {} in {:.2} s wall ({:.0} steps/s, {} threads)",
        s.episodes, s.wall_s, s.steps_per_s, s.threads
    );
    let row = |name: &str, n: usize, r: f64, ci: [f64; 2]| {
        println!("{name:<10} {r:.3}  95% [{:.3}, {:.3}]  ({n})", ci[0], ci[1]);
    };
    row("success", s.successes, s.success_rate, s.success_ci95);
    row(
        "collision",
        s.collisions,
        s.collision_rate,
        s.collision_ci95,
    );
    if s.collisions > 0 {
        let parts: Vec<String> = CollisionKind::ALL
            .iter()
            .map(|&k| (k, s.collision_breakdown.count(k)))
            .filter(|&(_, c)| c > 0)
            .map(|(k, c)| format!("{} {c}", k.name().replace('_', " ")))
            .collect();
        println!("  with     {}", parts.join(", "));
    }
    row("timeout", s.timeouts, s.timeout_rate, s.timeout_ci95);
    row(
        "1st capt.",
        s.first_captures,
        s.first_capture_rate,
        s.first_capture_ci95,
    );
    match (s.mean_capture_time_s, s.capture_time_ci95_s) {
        (Some(m), Some(ci)) => {
            println!("capture    {m:.1} s mean  ± {ci:.1} s (successful episodes)")
        }
        (Some(m), None) => println!("capture    {m:.1} s mean (one successful episode)"),
        _ => println!("capture    no successful episode"),
    }
    if let Some(t) = s.mean_first_capture_time_s {
        println!("1st capt.  {t:.1} s mean (episodes with a capture)");
    }
}
