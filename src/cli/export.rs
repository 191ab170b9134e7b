//! `dacoop export`: a mission recording to CSV, and its figures.

use std::path::PathBuf;
use std::process::ExitCode;

use clap::Args;

#[derive(Args)]
pub struct ExportArgs {
    /// A mission recording (.jsonl).
    recording: PathBuf,
    /// Directory for the CSV files (default: the current one, unless only --plot is given).
    #[arg(long)]
    out: Option<PathBuf>,
    /// Directory for distance.png (each pursuer's distance to the evader over time) and
    /// attention.png (each pursuer's attention scores over time).
    #[arg(long)]
    plot: Option<PathBuf>,
}

pub fn run(a: ExportArgs) -> anyhow::Result<ExitCode> {
    let out = match (&a.out, &a.plot) {
        (Some(o), _) => Some(o.clone()),
        (None, None) => Some(PathBuf::from(".")),
        (None, Some(_)) => None,
    };
    if let Some(out) = out {
        for f in dacoop::record::export_csv(&a.recording, &out)? {
            println!("{}", f.display());
        }
    }
    if let Some(dir) = &a.plot {
        for f in dacoop::record::plot(&a.recording, dir)? {
            println!("{}", f.display());
        }
    }
    Ok(ExitCode::SUCCESS)
}
