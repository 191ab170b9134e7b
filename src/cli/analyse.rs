//! `dacoop analyse`: the paper's attention and formation analyses of a policy, on
//! simulated episodes or on a flight's recording.

use std::path::PathBuf;
use std::process::ExitCode;

use anyhow::bail;
use clap::Args;

use dacoop::analysis::{self, Report};
use dacoop::arena::Arena;
use dacoop::policy::{self, OnnxPolicy, Policy};

#[derive(Args)]
pub struct AnalyseArgs {
    /// A mission or campaign-trial recording to analyse; without one, simulated episodes.
    recording: Option<PathBuf>,
    /// The policy whose value stream judges the states (and, simulated, flies the
    /// episodes): `default` or an ONNX model.
    #[arg(long, default_value = "default")]
    policy: String,
    /// Simulated episodes (the paper used 3000).
    #[arg(long, default_value_t = 3000)]
    episodes: usize,
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// A built-in arena or an arena file (default: training; a recording's own).
    #[arg(long)]
    arena: Option<String>,
    #[arg(long)]
    json: bool,
    /// Also draw the formation-score comparison (the paper's Fig. "Effects of APF-A" (b)):
    /// the frequency of S^APF-A > S^APF and of S^APF-A ≤ S^APF against α0.
    #[arg(long)]
    plot: Option<PathBuf>,
}

fn onnx(spec: &str) -> anyhow::Result<OnnxPolicy> {
    Ok(match spec {
        policy::DEFAULT_SPEC => policy::default_policy()?,
        "apf" => bail!("policy apf has no value stream: analyse needs a DACOOP-A model (default or an ONNX file)"),
        path => {
            let p = OnnxPolicy::load(path)?;
            if p.picks_headings() {
                bail!(
                    "{path} picks headings (trained with --algo me, d3qn-att or maac): analyse studies \
                     the attention and APF-A of models that pick (λ, η); validate, generalise, run \
                     and serve fly heading models"
                );
            }
            p
        }
    })
}

pub fn run(a: AnalyseArgs) -> anyhow::Result<ExitCode> {
    let policy = onnx(&a.policy)?;
    let label = a.policy.clone();
    let report = match &a.recording {
        Some(rec) => analysis::recording(&policy, &label, rec, a.arena.as_deref())?,
        None => {
            let arena = Arena::load(a.arena.as_deref().unwrap_or("training"))?;
            analysis::simulated(&policy, &label, &arena, a.episodes, a.seed)?
        }
    };
    if let Some(p) = &a.plot {
        plot(p, &report)?;
    }
    if a.json {
        println!("{}", serde_json::to_string_pretty(&report)?);
    } else {
        print(&report);
    }
    Ok(ExitCode::SUCCESS)
}

fn pct(x: Option<f64>) -> String {
    x.map_or("-".into(), |x| format!("{:.1} %", 100.0 * x))
}

fn print(r: &Report) {
    let c = &r.counts;
    println!("policy     {}", r.policy);
    println!("source     {}", r.source);
    println!("states     {} pursuer states", c.states);
    println!();
    println!("Who is attended to (E1: the neighbour with more influence on V gets more attention)");
    println!(
        "  E1 {}  E2 {}   ({} and {} states; {} skipped: captured or a neighbour unseen)",
        pct(r.e1_rate),
        pct(r.e1_rate.map(|x| 1.0 - x)),
        c.events.e1,
        c.events.e2,
        c.events.skipped
    );
    println!();
    println!("Effects of APF-A (states where the farther neighbour is attended, near the evader)");
    println!("  {:>4}  {:>8}  {:>16}", "α0", "states", "S^APF-A > S^APF");
    for (f, (_, rate)) in c.formation.iter().zip(&r.formation_rates) {
        println!("  {:>4.1}  {:>8}  {:>16}", f.alpha0, f.selected, pct(*rate));
    }
    println!();
    println!("wall       {:.1} s", r.wall_s);
}

/// The formation-score comparison against α0, with E1's rate in the title.
fn plot(path: &std::path::Path, r: &Report) -> anyhow::Result<()> {
    use dacoop::plot::{Panel, Series};
    let points = |above: bool| -> Vec<(f64, f64)> {
        r.formation_rates
            .iter()
            .filter_map(|(a, rate)| rate.map(|x| (*a, if above { x } else { 1.0 - x })))
            .collect()
    };
    let title = format!(
        "{}: S^APF-A vs S^APF over the 24 pairs (E1 {})",
        r.policy,
        pct(r.e1_rate)
    );
    dacoop::plot::lines(
        path,
        "α0",
        &[Panel {
            title,
            y_label: "frequency".into(),
            y_range: Some((0.0, 1.0)),
            series: vec![
                Series {
                    label: "S^APF-A > S^APF".into(),
                    points: points(true),
                },
                Series {
                    label: "S^APF-A ≤ S^APF".into(),
                    points: points(false),
                },
            ],
        }],
        900,
        500,
    )?;
    Ok(())
}
