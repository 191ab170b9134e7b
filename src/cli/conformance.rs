//! `dacoop conformance`: the pursuit core (and a policy) against reference cases.

use std::path::PathBuf;
use std::process::ExitCode;

use clap::Args;

use dacoop::conformance::{LoopRun, Report};
use dacoop::policy::OnnxPolicy;

#[derive(Args)]
pub struct ConformanceArgs {
    /// Directory holding any of observation.json, apf.json, evader.json, policy.json and
    /// episode.json.
    dir: PathBuf,
    /// ONNX model for the policy.json cases and the closed-loop episodes.
    #[arg(long)]
    policy: Option<String>,
}

pub fn run(a: ConformanceArgs) -> anyhow::Result<ExitCode> {
    let model = a.policy.as_deref().map(OnnxPolicy::load_apf).transpose()?;
    let report = dacoop::conformance::run(&a.dir, model.as_ref())?;
    for f in &report.failed {
        println!("FAIL {f}");
    }
    for s in &report.skipped {
        println!("skipped {s}");
    }
    print_closed_loop(&report);
    println!("{} passed, {} failed", report.passed, report.failed.len());
    Ok(if report.failed.is_empty() {
        ExitCode::SUCCESS
    } else {
        ExitCode::FAILURE
    })
}

/// One line per episode that parted from its recording, then the tally.
fn print_closed_loop(report: &Report) {
    let runs = &report.closed_loop;
    if runs.is_empty() {
        return;
    }
    let disagreement = |r: &LoopRun| match &r.disagreement {
        None => "agree on every step".to_string(),
        Some(d) => format!(
            "agree for {} steps; at step {} pursuer {} chose {}, the recording {}, Q gap {:.2e}{}",
            r.agreed,
            d.step,
            d.pursuer,
            d.ours,
            d.recorded,
            d.q_gap,
            if d.is_tie() { " (a float32 tie)" } else { "" }
        ),
    };
    for c in runs {
        if c.actions.disagreement.is_some() {
            println!(
                "closed loop case {} ({}, {} steps): the policy's actions {}",
                c.index,
                c.style,
                c.steps,
                disagreement(&c.actions)
            );
        }
        if let Some((step, field)) = &c.free.parted {
            println!(
                "closed loop case {} ({}, {} steps), the policy's own attention applied: the \
                 state parts from the recording at step {step} ({field}); its actions {}",
                c.index,
                c.style,
                c.steps,
                disagreement(&c.free)
            );
        }
    }
    let n = runs.len();
    let whole = runs
        .iter()
        .filter(|c| c.actions.disagreement.is_none())
        .count();
    let agreed: u32 = runs.iter().map(|c| c.actions.agreed).sum();
    let total: u32 = runs.iter().map(|c| c.steps).sum();
    let att = runs
        .iter()
        .map(|c| c.actions.attention_difference)
        .fold(0.0, f64::max);
    let stayed = runs.iter().filter(|c| c.free.parted.is_none()).count();
    let free_whole = runs
        .iter()
        .filter(|c| c.free.disagreement.is_none())
        .count();
    println!(
        "closed loop: {n} episodes; with the recorded attention the policy's actions agree on \
         {agreed} of {total} steps ({whole} episodes whole, attention within {att:.1e}); with \
         its own attention {stayed} stay on the recorded states throughout and {free_whole} \
         agree on every action"
    );
}
