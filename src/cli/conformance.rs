//! `dacoop conformance`: the pursuit core (and a policy) against reference vectors.

use std::path::PathBuf;
use std::process::ExitCode;

use clap::Args;

use dacoop::policy::OnnxPolicy;

#[derive(Args)]
pub struct ConformanceArgs {
    /// Directory holding observation.json, apf.json, evader.json and/or policy.json.
    dir: PathBuf,
    /// ONNX model for the policy.json cases.
    #[arg(long)]
    policy: Option<String>,
}

pub fn run(a: ConformanceArgs) -> anyhow::Result<ExitCode> {
    let model = a.policy.as_deref().map(OnnxPolicy::load).transpose()?;
    let report = dacoop::conformance::run(&a.dir, model.as_ref())?;
    for f in &report.failed {
        println!(
            "FAIL {} case {}: {} differs by {:.3e} (tolerance {:.0e})",
            f.file, f.index, f.field, f.difference, f.tolerance
        );
    }
    for s in &report.skipped {
        println!("skipped {s}");
    }
    println!("{} passed, {} failed", report.passed, report.failed.len());
    Ok(if report.failed.is_empty() {
        ExitCode::SUCCESS
    } else {
        ExitCode::FAILURE
    })
}
