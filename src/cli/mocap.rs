//! `dacoop mocap`: motion-capture tools.

use std::process::ExitCode;

use clap::Subcommand;

#[derive(Subcommand)]
pub enum MocapCommand {
    /// Print the bodies a mocap source streams and their rates.
    Watch {
        /// `vrpn://host:3883`, `vrpn+tcp://host:3883` or `natnet://host`.
        uri: String,
        /// Stop after this many seconds.
        #[arg(long)]
        seconds: Option<f64>,
    },
}

pub async fn run(command: MocapCommand) -> anyhow::Result<ExitCode> {
    match command {
        MocapCommand::Watch { uri, seconds } => {
            let mut out = std::io::stdout();
            dacoop::mocap::watch::watch(&uri, seconds, &mut out).await?;
            Ok(ExitCode::SUCCESS)
        }
    }
}
