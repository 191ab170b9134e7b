//! `dacoop run`: fly one mission and print a JSON summary.

use std::path::PathBuf;
use std::process::ExitCode;
use std::sync::Arc;

use clap::Args;

use dacoop::arena::Arena;
use dacoop::gateway::{run_mission, MissionHandle};
use dacoop::policy;
use dacoop::sim::fleet::SimFleet;

use super::shared::load_config;

#[derive(Args)]
pub struct RunArgs {
    /// Gateway config (TOML); default: the built-in three pursuers and an evader drone.
    #[arg(long)]
    config: Option<PathBuf>,
    /// Run the loopback simulated fleet in this process and point every URI at it.
    #[arg(long)]
    sim: bool,
}

pub async fn run(a: RunArgs) -> anyhow::Result<ExitCode> {
    let mut cfg = load_config(&a.config)?;
    let arena = Arc::new(Arena::load(&cfg.arena)?);
    let policy = policy::from_spec(&cfg.policy, cfg.apf_lambda, cfg.apf_eta, false)?;
    let _fleet = if a.sim {
        let fleet = SimFleet::start(&cfg, &arena, true).await?;
        cfg = fleet.config.clone();
        Some(fleet)
    } else {
        None
    };
    let handle = MissionHandle::new();
    let h = handle.clone();
    tokio::spawn(async move {
        if tokio::signal::ctrl_c().await.is_ok() {
            eprintln!("interrupt: aborting, the fleet lands (again to emergency-stop)");
            h.abort();
            if tokio::signal::ctrl_c().await.is_ok() {
                eprintln!("interrupt: emergency stop");
                h.emergency_stop();
            }
        }
    });
    let summary = run_mission(&cfg, arena, policy, handle).await?;
    println!("{}", serde_json::to_string_pretty(&summary)?);
    Ok(ExitCode::SUCCESS)
}
