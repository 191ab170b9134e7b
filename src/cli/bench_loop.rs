//! `dacoop bench-loop`: control-loop latency and memory with N simulated drones.

use std::process::ExitCode;
use std::sync::Arc;

use clap::Args;

use dacoop::arena::Arena;
use dacoop::gateway::{run_mission, MissionHandle};
use dacoop::policy;

use super::shared::{bench_config, fleet_thread, memory_kb};

#[derive(Args)]
pub struct BenchLoopArgs {
    /// Drones in the fleet (N − 1 pursuers, alternating MAVLink and CRTP, and an evader).
    #[arg(long, default_value_t = 4)]
    drones: usize,
    /// Seconds of pursuit to measure.
    #[arg(long, default_value_t = 20.0)]
    seconds: f64,
    /// Mocap rate (Hz).
    #[arg(long, default_value_t = 100.0)]
    mocap_hz: f64,
}

pub async fn run(a: BenchLoopArgs) -> anyhow::Result<ExitCode> {
    let tmp = std::env::temp_dir().join(format!("dacoop-bench-{}", std::process::id()));
    let cfg = bench_config(a.drones, a.seconds, a.mocap_hz, &tmp)?;
    let arena = Arc::new(Arena::load(&cfg.arena)?);
    let policy = policy::from_spec(&cfg.policy, cfg.apf_lambda, cfg.apf_eta, false)?;
    let (fleet_cfg, stop) = fleet_thread(cfg, arena.clone()).await?;
    let summary = run_mission(&fleet_cfg, arena, policy, MissionHandle::new()).await?;
    stop()?;
    let _ = std::fs::remove_dir_all(&tmp);
    let (peak, rss) = memory_kb();
    let out = serde_json::json!({
        "drones": a.drones,
        "mocap_hz": a.mocap_hz,
        "pursuit_steps": summary.pursuit_steps,
        "outcome": summary.outcome,
        "loop_latency_p50_ms": summary.loop_latency_p50_ms,
        "loop_latency_p99_ms": summary.loop_latency_p99_ms,
        "peak_rss_mb_gateway_and_sim": peak.map(|k| k as f64 / 1024.0),
        "rss_mb_gateway_and_sim": rss.map(|k| k as f64 / 1024.0),
        "mocap_frames": summary.mocap.frames,
    });
    println!("{out}");
    Ok(ExitCode::SUCCESS)
}
