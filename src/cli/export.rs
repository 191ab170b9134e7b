//! `dacoop export`: a mission recording to CSV, its figures, and MCAP for Foxglove.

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
    /// Write MCAP for Foxglove: to the given file, or without one beside the recording
    /// (`<name>.mcap`). Also takes a `validate --record` episode.
    #[arg(long, num_args = 0..=1, value_name = "PATH")]
    mcap: Option<Option<PathBuf>>,
    /// The arena for --mcap (a name or an arena file) when the recording's is not a
    /// built-in one (default: the one the header names; `training` for an episode).
    #[arg(long, requires = "mcap")]
    arena: Option<String>,
    /// How --mcap compresses its chunks: zstd, lz4 or none.
    #[arg(long, requires = "mcap", default_value_t = dacoop::record::Compression::default())]
    compression: dacoop::record::Compression,
}

pub fn run(a: ExportArgs) -> anyhow::Result<ExitCode> {
    let out = match (&a.out, &a.plot, &a.mcap) {
        (Some(o), _, _) => Some(o.clone()),
        (None, None, None) => Some(PathBuf::from(".")),
        (None, _, _) => None,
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
    if let Some(path) = &a.mcap {
        let st = dacoop::record::export_mcap(
            &a.recording,
            path.as_deref(),
            a.arena.as_deref(),
            a.compression,
        )?;
        println!("{}", st.path.display());
        if st.skipped > 0 {
            eprintln!(
                "{}: {} of {} lines not translated (RUST_LOG=debug names them)",
                a.recording.display(),
                st.skipped,
                st.lines
            );
        }
    }
    Ok(ExitCode::SUCCESS)
}
