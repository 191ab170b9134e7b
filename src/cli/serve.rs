//! `dacoop serve`: the gateway service (dashboard, REST API, missions on request).

use std::path::PathBuf;
use std::process::ExitCode;
use std::sync::Arc;

use anyhow::bail;
use clap::Args;

use dacoop::arena::Arena;
use dacoop::policy;

use super::shared::{load_config, report_landing, report_sim, start_sim, Signals};

#[derive(Args)]
pub struct ServeArgs {
    /// Gateway config (TOML); default: the built-in three pursuers and an evader drone.
    #[arg(long)]
    config: Option<PathBuf>,
    /// Run the loopback simulated fleet in this process and point every URI at it.
    #[arg(long)]
    sim: bool,
    /// Address of the dashboard and REST API.
    #[arg(long, default_value = "127.0.0.1:8080")]
    bind: std::net::SocketAddr,
    /// Token for mutating requests and the live stream (or DACOOP_TOKEN, or [server]
    /// token); required when --bind is not a loopback address.
    #[arg(long)]
    token: Option<String>,
    /// Where a mission's `policy` model names are looked up (default: [server]
    /// policies_dir, `policies`).
    #[arg(long, value_name = "DIR")]
    policies: Option<PathBuf>,
    /// Also serve the Foxglove live view (Foxglove WebSocket protocol) here, e.g.
    /// 127.0.0.1:8765 (or [server] foxglove); off by default. Beyond loopback it needs
    /// the token.
    #[arg(long, value_name = "ADDR:PORT")]
    foxglove: Option<std::net::SocketAddr>,
}

pub async fn run(a: ServeArgs) -> anyhow::Result<ExitCode> {
    let mut cfg = load_config(&a.config)?;
    if let Some(dir) = &a.policies {
        cfg.server.policies_dir = dir.clone();
    }
    let token = a
        .token
        .clone()
        .or_else(|| std::env::var("DACOOP_TOKEN").ok())
        .or_else(|| cfg.server.token.clone())
        .filter(|t| !t.is_empty());
    if !a.bind.ip().is_loopback() && token.is_none() {
        return Err(dacoop::server::ServerError::NoToken(a.bind).into());
    }
    let foxglove = a.foxglove.or(cfg.server.foxglove);
    if let Some(fg) = foxglove.filter(|fg| !fg.ip().is_loopback() && token.is_none()) {
        return Err(dacoop::server::ServerError::NoFoxgloveToken(fg).into());
    }
    let arena = Arc::new(Arena::load(&cfg.arena)?);
    // The configured policy must load before anything flies.
    policy::from_spec(&cfg.policy, cfg.apf_lambda, cfg.apf_eta, false)?;
    let mut signals = Signals::install()?;
    let sim = start_sim(a.sim, &mut cfg, &arena).await?;
    let fleet = dacoop::gateway::Fleet::connect(&cfg).await?;
    let app = dacoop::server::App::new(cfg.clone(), arena, fleet.clone(), token);
    let sim = sim.map(Arc::new);
    if let Some(sim) = &sim {
        app.attach_sim(sim.clone());
    }
    let (bound_tx, bound_rx) = tokio::sync::oneshot::channel();
    let (stop_tx, stop_rx) = tokio::sync::oneshot::channel::<()>();
    let server = tokio::spawn(dacoop::server::serve(
        app.clone(),
        a.bind,
        bound_tx,
        async {
            let _ = stop_rx.await;
        },
    ));
    let Ok(addr) = bound_rx.await else {
        return match server.await {
            Ok(Err(e)) => Err(e.into()),
            _ => bail!("the web server did not start"),
        };
    };
    println!("dacoop serve: dashboard and API at http://{addr}/");
    let live = match foxglove {
        Some(fg) => {
            let live = dacoop::server::foxglove::start(app.clone(), fg).await?;
            println!("dacoop serve: Foxglove live view at ws://{}/", live.addr);
            Some(live)
        }
        None => None,
    };
    eprintln!(
        "{} drones, mocap {}, recordings in {}; Ctrl-C or SIGTERM lands the fleet and exits",
        cfg.drones.len(),
        cfg.mocap.uri,
        cfg.recordings_dir.display()
    );
    let sig = signals.next().await;
    eprintln!(
        "{sig}: shutting down: no new flight; aborting what flies and landing the fleet \
         (again to emergency-stop)"
    );
    let landing = tokio::select! {
        l = fleet.shutdown() => l,
        sig = signals.next() => {
            eprintln!("{sig}: emergency stop");
            fleet.emergency_stop();
            // Keep sending it for a moment: radio links may drop packets.
            tokio::time::sleep(std::time::Duration::from_millis(300)).await;
            fleet.emergency_stop();
            dacoop::gateway::Landing::EmergencyStopped
        }
    };
    report_landing(&landing);
    let fell = fleet.emergency_stopped_in_air();
    if !fell.is_empty() {
        eprintln!(
            "the emergency stop cut the motors of {} in the air: check them",
            fell.join(", ")
        );
    }
    if let Some(live) = live {
        live.stop().await;
    }
    let _ = stop_tx.send(());
    fleet.close();
    report_sim(sim.as_deref());
    // Drones not confirmed down, or cut in the air: the operator must look (and a
    // supervisor sees a failure). 0 only when every drone was confirmed down under command.
    Ok(match landing {
        dacoop::gateway::Landing::TimedOut(_) => ExitCode::from(LANDING_UNCONFIRMED),
        _ if !fell.is_empty() => ExitCode::from(STOPPED_IN_AIR),
        _ => ExitCode::SUCCESS,
    })
}

/// The exit status of a shutdown whose landing was not confirmed in time.
pub const LANDING_UNCONFIRMED: u8 = 3;
/// The exit status when an emergency stop (latched, or the second signal) cut the motors
/// of a drone that was not down.
pub const STOPPED_IN_AIR: u8 = 4;
