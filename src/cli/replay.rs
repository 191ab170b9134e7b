//! `dacoop replay`: what another policy would have chosen at every tick of a recording.

use std::io::Write;
use std::path::PathBuf;
use std::process::ExitCode;

use anyhow::Context;
use clap::Args;

use dacoop::counterfactual;
use dacoop::policy;

#[derive(Args)]
pub struct ReplayArgs {
    /// A mission or campaign-trial recording (.jsonl), or a `validate --record` episode.
    recording: PathBuf,
    /// The policy to ask: `default`, `apf`, or an ONNX model.
    #[arg(long)]
    policy: String,
    /// The arena (default: the recording's; `training` for an episode).
    #[arg(long)]
    arena: Option<String>,
    /// How many of the most differing decisions to list.
    #[arg(long, default_value_t = 10)]
    top: usize,
    /// Print the report as one JSON document.
    #[arg(long)]
    json: bool,
    /// Also write every decision, flown and counterfactual, to DIR/counterfactual.jsonl.
    #[arg(long)]
    out: Option<PathBuf>,
}

pub fn run(a: ReplayArgs) -> anyhow::Result<ExitCode> {
    let policy = policy::from_spec(&a.policy, 4000.0 / 7.0, 1e7, false)?;
    let (report, decisions) =
        counterfactual::replay(&a.recording, policy.as_ref(), a.arena.as_deref(), a.top)?;
    if let Some(dir) = &a.out {
        std::fs::create_dir_all(dir).with_context(|| format!("cannot create {}", dir.display()))?;
        let p = dir.join("counterfactual.jsonl");
        let mut f = std::io::BufWriter::new(
            std::fs::File::create(&p).with_context(|| format!("cannot write {}", p.display()))?,
        );
        for d in &decisions {
            serde_json::to_writer(&mut f, d)?;
            f.write_all(b"\n")?;
        }
        f.flush()
            .with_context(|| format!("cannot write {}", p.display()))?;
    }
    if a.json {
        println!("{}", serde_json::to_string_pretty(&report)?);
        return Ok(ExitCode::SUCCESS);
    }
    let opt = |x: Option<f64>, unit: &str| x.map_or("-".into(), |x| format!("{x:.3}{unit}"));
    println!(
        "recording  {} ({})",
        report.recording.display(),
        report.kind
    );
    println!(
        "flown by   {}",
        report.flown_policy.as_deref().unwrap_or("(not recorded)")
    );
    println!("replayed   {}", report.policy);
    println!(
        "ticks      {} ({} decisions)",
        report.ticks, report.decisions
    );
    println!(
        "actions    {} of {} agree ({})",
        report.agreeing_actions,
        report.compared_actions,
        report
            .action_agreement
            .map_or("-".into(), |x| format!("{:.1} %", 100.0 * x))
    );
    println!(
        "headings   mean difference {}, worst {}",
        opt(report.heading_diff_mean_deg, "°"),
        opt(report.heading_diff_max_deg, "°")
    );
    if !report.worst.is_empty() {
        println!();
        println!(
            "{:>6}  {:<10} {:>6} {:>6}  {:>8}  {:>9} {:>9}",
            "step", "pursuer", "flown", "would", "Δheading", "λ flown", "λ would"
        );
        let act = |a: Option<u8>| a.map_or("-".to_string(), |a| a.to_string());
        for d in &report.worst {
            println!(
                "{:>6}  {:<10} {:>6} {:>6}  {:>7.2}°  {:>9.1} {:>9.1}",
                d.step,
                d.pursuer,
                act(d.flown.action),
                act(d.counterfactual.action),
                d.heading_diff_deg,
                d.flown.lambda,
                d.counterfactual.lambda
            );
        }
    }
    Ok(ExitCode::SUCCESS)
}
