//! `dacoop sim`: the simulated fleet alone.

use std::path::PathBuf;
use std::process::ExitCode;

use anyhow::Context;
use clap::Args;

use dacoop::arena::Arena;

use super::shared::load_config;

#[derive(Args)]
pub struct SimArgs {
    /// Gateway config (TOML) naming the fleet and mocap addresses.
    #[arg(long)]
    config: Option<PathBuf>,
}

pub async fn run(a: SimArgs) -> anyhow::Result<ExitCode> {
    let cfg = load_config(&a.config)?;
    let arena = Arena::load(&cfg.arena)?;
    let (fleet, _) = dacoop::loopback::start(&cfg, &arena, false).await?;
    for d in &fleet.drones {
        let at = d
            .addr
            .map(|a| a.to_string())
            .unwrap_or_else(|| "tracked only".into());
        println!("drone {} ({}) on {at}", d.name, d.body);
    }
    println!(
        "mocap {} at {} Hz; Ctrl-C to stop",
        cfg.mocap.uri, cfg.mocap.sim_rate_hz
    );
    tokio::signal::ctrl_c()
        .await
        .context("waiting for Ctrl-C")?;
    Ok(ExitCode::SUCCESS)
}
