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
    /// Print the vehicles' true state every this many ms, one JSON line each
    /// (`sim report: [...]`, as `serve --sim` prints at exit): how a test or a lab script
    /// sees what the vehicles did when the gateway runs apart from them.
    #[arg(long, value_parser = clap::value_parser!(u64).range(10..=60_000))]
    report_ms: Option<u64>,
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
    let report = async {
        let Some(ms) = a.report_ms else {
            return std::future::pending().await;
        };
        let mut tick = tokio::time::interval(std::time::Duration::from_millis(ms));
        loop {
            tick.tick().await;
            let line = serde_json::to_string(&fleet.report()).unwrap_or_default();
            println!("sim report: {line}");
        }
    };
    tokio::select! {
        r = tokio::signal::ctrl_c() => r.context("waiting for Ctrl-C")?,
        () = report => {}
    }
    Ok(ExitCode::SUCCESS)
}
