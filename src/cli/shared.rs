//! Helpers shared by the commands: the async runtime, configs, the benchmarks' fleet.

use std::path::PathBuf;
use std::sync::Arc;

use anyhow::{bail, Context};

use dacoop::arena::Arena;
use dacoop::gateway::config::GatewayConfig;
use dacoop::sim::fleet::SimFleet;

/// SIGINT and SIGTERM as one stream, for the commands that fly: the first lands the
/// fleet, the second is the emergency stop. Installing it also keeps SIGXFSZ from killing
/// the process: past a file-size limit (`ulimit -f`) a recording write fails instead, and
/// the mission fails safe.
pub struct Signals {
    int: tokio::signal::unix::Signal,
    term: tokio::signal::unix::Signal,
    _xfsz: tokio::signal::unix::Signal,
}

impl Signals {
    pub fn install() -> anyhow::Result<Signals> {
        use tokio::signal::unix::{signal, SignalKind};
        let on = |k: SignalKind| signal(k).context("installing the signal handlers");
        Ok(Signals {
            int: on(SignalKind::interrupt())?,
            term: on(SignalKind::terminate())?,
            _xfsz: on(SignalKind::from_raw(libc::SIGXFSZ))?,
        })
    }

    /// Waits for the next SIGINT or SIGTERM and names it.
    pub async fn next(&mut self) -> &'static str {
        tokio::select! {
            _ = self.int.recv() => "SIGINT",
            _ = self.term.recv() => "SIGTERM",
        }
    }
}

/// Says how a shutdown's landing ended.
/// The checks and setup every episode-running command shares: at least one episode and
/// one seed, seeds `seed ..= seed + seeds − 1` (returned), and a global pool of `threads`
/// workers when given.
pub fn episode_plan(
    episodes: usize,
    seed: u64,
    seeds: u64,
    threads: Option<usize>,
) -> anyhow::Result<Vec<u64>> {
    if episodes == 0 {
        bail!("--episodes must be at least 1");
    }
    if seeds == 0 {
        bail!("--seeds must be at least 1");
    }
    let Some(last_seed) = seed.checked_add(seeds - 1) else {
        bail!("--seed {seed} with --seeds {seeds} runs past the largest seed");
    };
    if let Some(t) = threads {
        if t == 0 {
            bail!("--threads must be at least 1");
        }
        rayon::ThreadPoolBuilder::new()
            .num_threads(t)
            .build_global()
            .context("starting worker threads")?;
    }
    Ok((seed..=last_seed).collect())
}

/// The progress bar of a command that runs `total` episodes.
pub fn episode_bar(total: u64) -> indicatif::ProgressBar {
    let bar = indicatif::ProgressBar::new(total);
    bar.set_style(
        indicatif::ProgressStyle::with_template(
            "{bar:40} {pos}/{len} episodes  {elapsed_precise} (eta {eta})",
        )
        .unwrap_or_else(|_| indicatif::ProgressStyle::default_bar()),
    );
    bar
}

pub fn report_landing(landing: &dacoop::gateway::Landing) {
    use dacoop::gateway::Landing;
    match landing {
        Landing::Landed => eprintln!("every drone has landed"),
        Landing::TimedOut(up) => eprintln!(
            "not confirmed down within the land timeout: {} (check them)",
            up.join(", ")
        ),
        Landing::EmergencyStopped => eprintln!("emergency-stopped: motors off"),
    }
}

/// With `--sim`, the loopback simulated fleet, in this process, with every URI of `cfg`
/// pointed at it.
pub async fn start_sim(
    sim: bool,
    cfg: &mut GatewayConfig,
    arena: &Arena,
) -> anyhow::Result<Option<SimFleet>> {
    if !sim {
        return Ok(None);
    }
    let (fleet, pointed) = dacoop::loopback::start(cfg, arena, true).await?;
    *cfg = pointed;
    Ok(Some(fleet))
}

/// With `--sim`, what the simulated vehicles did, as the process exits (one JSON line).
pub fn report_sim(sim: Option<&SimFleet>) {
    if let Some(sim) = sim {
        let report = serde_json::to_string(&sim.report()).unwrap_or_default();
        eprintln!("simulated fleet at exit: {report}");
    }
}

/// Runs a command on the async runtime, then shuts the runtime down without waiting more
/// than a second for blocking work still running (a decision or a replay nobody waits
/// for any more): the process's exit is bounded.
pub fn block_on(
    f: impl std::future::Future<Output = anyhow::Result<std::process::ExitCode>>,
) -> anyhow::Result<std::process::ExitCode> {
    let rt = runtime()?;
    let out = rt.block_on(f);
    rt.shutdown_timeout(std::time::Duration::from_secs(1));
    out
}

pub fn runtime() -> anyhow::Result<tokio::runtime::Runtime> {
    tokio::runtime::Builder::new_multi_thread()
        .enable_all()
        .build()
        .context("starting the async runtime")
}

pub fn load_config(path: &Option<PathBuf>) -> anyhow::Result<GatewayConfig> {
    Ok(match path {
        Some(p) => GatewayConfig::load(p)?,
        None => GatewayConfig::builtin(),
    })
}

/// Peak and current resident memory of this process (kB), from /proc.
pub fn memory_kb() -> (Option<u64>, Option<u64>) {
    let status = std::fs::read_to_string("/proc/self/status").unwrap_or_default();
    let field = |name: &str| {
        status
            .lines()
            .find(|l| l.starts_with(name))
            .and_then(|l| l.split_whitespace().nth(1))
            .and_then(|v| v.parse().ok())
    };
    (field("VmHWM:"), field("VmRSS:"))
}

/// The benchmarks' fleet: N − 1 pursuers (alternating MAVLink and CRTP) and an evader
/// drone in a 14 × 14 m hall, so that a big swarm does not collide within the measurement.
pub fn bench_config(
    drones: usize,
    seconds: f64,
    mocap_hz: f64,
    tmp: &std::path::Path,
) -> anyhow::Result<GatewayConfig> {
    if drones < 3 {
        bail!("--drones must be at least 3 (two pursuers and an evader)");
    }
    if !(seconds > 0.0 && mocap_hz > 0.0) {
        bail!("--seconds and --mocap-hz must be positive");
    }
    std::fs::create_dir_all(tmp).context("creating a temporary directory")?;
    let arena_file = tmp.join("hall.toml");
    std::fs::write(
        &arena_file,
        "[boundary]\nmin = [0.0, 0.0]\nmax = [14.0, 14.0]\n[spawn]\npursuer_spacing = 1.2\n\
         pursuers = { min = [0.5, 0.5], max = [13.5, 6.0] }\nevader = { min = [6.0, 12.5], max = [8.0, 13.0] }\n",
    )
    .context("writing the bench arena")?;
    let mut text = format!(
        "arena = \"{}\"\npolicy = \"apf\"\napf_lambda = 4000.0\nmax_duration_s = {}\nrecordings_dir = \"{}\"\n\
         [mocap]\nuri = \"vrpn://127.0.0.1:3883\"\nsim_rate_hz = {}\n[safety]\nsetup_timeout_s = 60.0\n",
        arena_file.display(),
        seconds,
        tmp.display(),
        mocap_hz
    );
    for i in 0..drones - 1 {
        let link = if i % 2 == 0 {
            "udpout:127.0.0.1:1"
        } else {
            "udp://127.0.0.1:1"
        };
        text += &format!("[[drone]]\nname = \"p{i}\"\nrole = \"pursuer\"\nlink = \"{link}\"\n");
    }
    text += "[[drone]]\nname = \"evader\"\nrole = \"evader\"\nlink = \"udpout:127.0.0.1:1\"\n";
    Ok(GatewayConfig::parse(
        &text,
        std::path::Path::new("<bench>"),
    )?)
}

/// The simulated fleet on its own runtime and threads (named `sim-fleet`), as it would be
/// another process on a lab machine: its 100 Hz tasks must not queue ahead of the
/// gateway's. Returns the rewritten config and a stop handle.
pub async fn fleet_thread(
    cfg: GatewayConfig,
    arena: Arc<Arena>,
) -> anyhow::Result<(GatewayConfig, impl FnOnce() -> anyhow::Result<()>)> {
    let (cfg_tx, cfg_rx) = tokio::sync::oneshot::channel();
    let (stop_tx, stop_rx) = tokio::sync::oneshot::channel::<()>();
    let thread = std::thread::spawn(move || -> anyhow::Result<()> {
        let rt = tokio::runtime::Builder::new_multi_thread()
            .enable_all()
            .thread_name("sim-fleet")
            .build()
            .context("starting the simulated fleet's runtime")?;
        rt.block_on(async move {
            match dacoop::loopback::start(&cfg, &arena, true).await {
                Ok((fleet, pointed)) => {
                    let _ = cfg_tx.send(Ok(pointed));
                    let _ = stop_rx.await;
                    drop(fleet);
                }
                Err(e) => {
                    let _ = cfg_tx.send(Err(e));
                }
            }
        });
        Ok(())
    });
    let cfg = cfg_rx
        .await
        .context("the simulated fleet's thread ended")??;
    let stop = move || {
        let _ = stop_tx.send(());
        match thread.join() {
            Ok(r) => r,
            Err(_) => bail!("the simulated fleet's thread panicked"),
        }
    };
    Ok((cfg, stop))
}
