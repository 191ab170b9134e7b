//! `dacoop bench-api`: live-stream and REST load on `serve`, from a second process.

use std::process::ExitCode;
use std::sync::Arc;

use anyhow::{bail, Context};
use clap::Args;

use dacoop::arena::Arena;

use super::shared::{bench_config, fleet_thread};

#[derive(Args)]
pub struct BenchApiArgs {
    /// Drones in the fleet (N − 1 pursuers and an evader).
    #[arg(long, default_value_t = 50)]
    drones: usize,
    /// Live-stream clients.
    #[arg(long, default_value_t = 10)]
    clients: usize,
    /// REST clients, each looping on GET /api/v1/fleet.
    #[arg(long, default_value_t = 4)]
    rest_clients: usize,
    /// Foxglove live-view viewers (each subscribed to every channel), beside the others.
    #[arg(long, default_value_t = 0)]
    foxglove_clients: usize,
    /// Seconds per measurement.
    #[arg(long, default_value_t = 10.0)]
    seconds: f64,
    /// The mission's MCAP copy: `zstd`, `lz4` or `none` (its chunks' compression), or
    /// `off` (`[recording] mcap = false`).
    #[arg(long, default_value = "zstd")]
    mcap: String,
}

/// CPU seconds used so far by this process's threads, except the simulated fleet's.
fn gateway_cpu_s() -> f64 {
    let mut ticks = 0u64;
    if let Ok(rd) = std::fs::read_dir("/proc/self/task") {
        for t in rd.flatten() {
            let Ok(stat) = std::fs::read_to_string(t.path().join("stat")) else {
                continue;
            };
            let (Some(open), Some(close)) = (stat.find('('), stat.rfind(')')) else {
                continue;
            };
            if stat[open + 1..close].starts_with("sim-fleet") {
                continue;
            }
            let f: Vec<&str> = stat[close + 1..].split_whitespace().collect();
            // utime and stime: fields 14 and 15 of stat(5), 12 and 13 after the name.
            ticks += f.get(11).and_then(|v| v.parse::<u64>().ok()).unwrap_or(0)
                + f.get(12).and_then(|v| v.parse::<u64>().ok()).unwrap_or(0);
        }
    }
    ticks as f64 / 100.0 // USER_HZ
}

pub async fn run(a: BenchApiArgs) -> anyhow::Result<ExitCode> {
    let tmp = std::env::temp_dir().join(format!("dacoop-bench-api-{}", std::process::id()));
    let mut cfg = bench_config(a.drones, 3.0 * a.seconds + 30.0, 100.0, &tmp)?;
    if a.mcap == "off" {
        cfg.recording.mcap = false;
    } else {
        cfg.recording.compression = a
            .mcap
            .parse()
            .map_err(|e| anyhow::anyhow!("--mcap: {e}, or off"))?;
    }
    let arena = Arc::new(Arena::load(&cfg.arena)?);
    let (cfg, stop) = fleet_thread(cfg, arena.clone()).await?;
    let fleet = dacoop::gateway::Fleet::connect(&cfg).await?;
    let app = dacoop::server::App::new(cfg.clone(), arena, fleet.clone(), None);
    let (bound_tx, bound_rx) = tokio::sync::oneshot::channel();
    let (stop_srv, stop_rx) = tokio::sync::oneshot::channel::<()>();
    tokio::spawn(dacoop::server::serve(
        app.clone(),
        "127.0.0.1:0".parse()?,
        bound_tx,
        async {
            let _ = stop_rx.await;
        },
    ));
    let addr = bound_rx.await.context("the web server did not start")?;
    let live = if a.foxglove_clients > 0 {
        Some(dacoop::server::foxglove::start(app.clone(), "127.0.0.1:0".parse()?).await?)
    } else {
        None
    };
    // A mission in flight, so that the stream carries every pursuer's decisions.
    let (code, body) =
        dacoop::server::load::request(addr, "POST", "/api/v1/missions", "{}").await?;
    if code != 201 {
        bail!("creating the bench mission: {code} {body}");
    }
    let id = serde_json::from_str::<serde_json::Value>(&body)?["id"]
        .as_str()
        .unwrap_or_default()
        .to_string();
    dacoop::server::load::request(addr, "POST", &format!("/api/v1/missions/{id}/start"), "")
        .await?;
    let deadline = std::time::Instant::now() + std::time::Duration::from_secs(60);
    loop {
        let (_, m) =
            dacoop::server::load::request(addr, "GET", &format!("/api/v1/missions/{id}"), "")
                .await?;
        if m.contains("\"phase\":\"pursuing\"") {
            break;
        }
        if std::time::Instant::now() > deadline {
            bail!("the bench mission never started pursuing: {m}");
        }
        tokio::time::sleep(std::time::Duration::from_millis(100)).await;
    }
    // The gateway's CPU without clients, then with the load from a second process.
    let (c0, t0) = (gateway_cpu_s(), std::time::Instant::now());
    tokio::time::sleep(std::time::Duration::from_secs_f64(a.seconds)).await;
    let idle = (gateway_cpu_s() - c0) / t0.elapsed().as_secs_f64();
    let (c1, t1) = (gateway_cpu_s(), std::time::Instant::now());
    let mut load = tokio::process::Command::new(std::env::current_exe()?);
    load.args([
        "load",
        &addr.to_string(),
        "--live",
        &a.clients.to_string(),
        "--rest",
        &a.rest_clients.to_string(),
        "--seconds",
        &a.seconds.to_string(),
    ]);
    if let Some(live) = &live {
        load.args([
            "--foxglove".to_string(),
            format!("ws://{}/", live.addr),
            "--foxglove-clients".to_string(),
            a.foxglove_clients.to_string(),
        ]);
    }
    let out = load.output().await.context("running the load process")?;
    let busy = (gateway_cpu_s() - c1) / t1.elapsed().as_secs_f64();
    if !out.status.success() {
        bail!(
            "the load process failed: {}",
            String::from_utf8_lossy(&out.stderr)
        );
    }
    let mut report: serde_json::Value = serde_json::from_slice(&out.stdout)?;
    report["drones"] = a.drones.into();
    report["gateway_cpu_percent_no_clients"] = (idle * 100.0).into();
    report["gateway_cpu_percent_under_load"] = (busy * 100.0).into();
    if let Some(live) = live {
        live.stop().await;
    }
    app.shutdown().await;
    let _ = stop_srv.send(());
    fleet.close();
    stop()?;
    let _ = std::fs::remove_dir_all(&tmp);
    println!("{report}");
    Ok(ExitCode::SUCCESS)
}
