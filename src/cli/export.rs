//! `dacoop export`: a mission recording to CSV.

use std::path::PathBuf;
use std::process::ExitCode;

use clap::Args;

#[derive(Args)]
pub struct ExportArgs {
    /// A mission recording (.jsonl).
    recording: PathBuf,
    /// Directory for the CSV files.
    #[arg(long, default_value = ".")]
    out: PathBuf,
}

pub fn run(a: ExportArgs) -> anyhow::Result<ExitCode> {
    for f in dacoop::record::export_csv(&a.recording, &a.out)? {
        println!("{}", f.display());
    }
    Ok(ExitCode::SUCCESS)
}
