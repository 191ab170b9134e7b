//! `dacoop run`: fly one mission and print a JSON summary.

use std::path::PathBuf;
use std::process::ExitCode;
use std::sync::Arc;

use clap::Args;

use dacoop::arena::Arena;
use dacoop::gateway::config::Start;
use dacoop::gateway::{fly_mission, starts, Fleet, MissionHandle};
use dacoop::policy;

use super::shared::{load_config, report_sim, start_sim, Signals};

#[derive(Args)]
pub struct RunArgs {
    /// Gateway config (TOML); default: the built-in three pursuers and an evader drone.
    #[arg(long)]
    config: Option<PathBuf>,
    /// Run the loopback simulated fleet in this process and point every URI at it.
    #[arg(long)]
    sim: bool,
    /// Where the pursuit starts (overrides `[mission] start`): `current`, `reset` (the start
    /// of `dacoop validate --seed SEED` episode `--episode`), or `NAME=X,Y;NAME=X,Y;…` in
    /// arena metres for every commanded drone. Anything but `current` flies the drones
    /// there after takeoff (the `positioning` phase).
    #[arg(long)]
    start: Option<Start>,
    /// With `--start reset`: which episode of the seed (overrides `[mission] episode`).
    #[arg(long)]
    episode: Option<u64>,
    /// The mission's seed (overrides `seed`).
    #[arg(long)]
    seed: Option<u64>,
}

pub async fn run(a: RunArgs) -> anyhow::Result<ExitCode> {
    let mut cfg = load_config(&a.config)?;
    let arena = Arc::new(Arena::load(&cfg.arena)?);
    if let Some(s) = a.start {
        cfg.mission.start = s;
    }
    if let Some(k) = a.episode {
        cfg.mission.episode = k;
    }
    if let Some(s) = a.seed {
        cfg.seed = s;
    }
    cfg.validate(std::path::Path::new("--start"))?;
    // A bad start is refused before anything connects or flies.
    starts::resolve_starts(&arena, &cfg)?;
    let policy = policy::from_spec(&cfg.policy, cfg.apf_lambda, cfg.apf_eta, false)?;
    let mut signals = Signals::install()?;
    let sim = start_sim(a.sim, &mut cfg, &arena).await?;
    let fleet = Fleet::connect(&cfg).await?;
    // A signal before the mission has claimed the fleet still reaches it: through its handle.
    let handle = MissionHandle::new();
    let (f, h) = (fleet.clone(), handle.clone());
    let watcher = tokio::spawn(async move {
        let sig = signals.next().await;
        eprintln!("{sig}: aborting the mission, the fleet lands (again to emergency-stop)");
        h.abort();
        // Shutting down: no new flight, and "land" lands whatever else is commanding.
        f.begin_shutdown();
        let _ = f.land(None);
        let sig = signals.next().await;
        eprintln!("{sig}: emergency stop");
        f.emergency_stop();
    });
    let summary = fly_mission(&fleet, &cfg, arena, policy, handle).await;
    // Whatever the mission left up (nothing, as it lands before it ends) lands too.
    if let Ok(s) = &summary {
        if !s.emergency_stopped {
            let _ = fleet.land_and_wait(|| false).await;
        }
    }
    watcher.abort();
    fleet.close();
    report_sim(sim.as_ref());
    let summary = summary?;
    println!("{}", serde_json::to_string_pretty(&summary)?);
    Ok(if summary.outcome == "failed" {
        ExitCode::FAILURE
    } else {
        ExitCode::SUCCESS
    })
}
