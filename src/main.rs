//! The `dacoop` command line: parses arguments and wires the library's parts together.

use std::path::PathBuf;
use std::process::ExitCode;
use std::sync::Arc;

use anyhow::{bail, Context};
use clap::{Args, Parser, Subcommand};

use dacoop::arena::Arena;
use dacoop::gateway::config::GatewayConfig;
use dacoop::gateway::{run_mission, MissionHandle};
use dacoop::policy::{self, OnnxPolicy};
use dacoop::pursuit::EnvConfig;
use dacoop::sim::fleet::SimFleet;
use dacoop::validate::{self, Summary};

/// λ of the fixed-parameter `apf` baseline when none is given: action 9's (4000/7), the
/// pair with the fewest collisions of the 24 in a sweep (README, "Baselines").
const DEFAULT_APF_LAMBDA: f64 = 4000.0 / 7.0;
/// η of the fixed-parameter `apf` baseline when none is given (action 9's).
const DEFAULT_APF_ETA: f64 = 1e7;

#[derive(Parser)]
#[command(
    name = "dacoop",
    version,
    about = "DACOOP-A cooperative pursuit: simulator, validator and gateway"
)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand)]
enum Command {
    /// Run validation-mode episodes of a policy and report success, collision and timeout rates.
    Validate(ValidateArgs),
    /// Check the pursuit core (and a policy) against reference vectors.
    Conformance(ConformanceArgs),
    /// Train a policy with DACOOP-A (or one of the paper's comparisons) and export it.
    Train(TrainArgs),
    /// Fly one mission and print a JSON summary (default: the built-in fleet, simulated).
    Run(RunArgs),
    /// The gateway service: connect the fleet, serve the dashboard and the REST API, fly
    /// missions on request. Ctrl-C lands the fleet and exits.
    Serve(ServeArgs),
    /// Run the simulated fleet alone, on the addresses the config names.
    Sim(SimArgs),
    /// Export a mission recording to CSV.
    Export(ExportArgs),
    /// Control-loop latency and memory with N simulated drones at 100 Hz mocap.
    BenchLoop(BenchLoopArgs),
    /// Live-stream and REST load on `serve` with N simulated drones, from a second process.
    BenchApi(BenchApiArgs),
    /// The load generator of bench-api (live-stream and REST clients).
    #[command(hide = true)]
    Load(LoadArgs),
    /// Motion-capture tools.
    Mocap {
        #[command(subcommand)]
        command: MocapCommand,
    },
}

#[derive(Args)]
struct RunArgs {
    /// Gateway config (TOML); default: the built-in three pursuers and an evader drone.
    #[arg(long)]
    config: Option<PathBuf>,
    /// Run the loopback simulated fleet in this process and point every URI at it.
    #[arg(long)]
    sim: bool,
}

#[derive(Args)]
struct ServeArgs {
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
}

#[derive(Args)]
struct SimArgs {
    /// Gateway config (TOML) naming the fleet and mocap addresses.
    #[arg(long)]
    config: Option<PathBuf>,
}

#[derive(Args)]
struct BenchLoopArgs {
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

#[derive(Args)]
struct BenchApiArgs {
    /// Drones in the fleet (N − 1 pursuers and an evader).
    #[arg(long, default_value_t = 50)]
    drones: usize,
    /// Live-stream clients.
    #[arg(long, default_value_t = 10)]
    clients: usize,
    /// REST clients, each looping on GET /api/v1/fleet.
    #[arg(long, default_value_t = 4)]
    rest_clients: usize,
    /// Seconds per measurement.
    #[arg(long, default_value_t = 10.0)]
    seconds: f64,
}

#[derive(Args)]
struct LoadArgs {
    addr: std::net::SocketAddr,
    #[arg(long, default_value_t = 10)]
    live: usize,
    #[arg(long, default_value_t = 4)]
    rest: usize,
    #[arg(long, default_value = "/api/v1/fleet")]
    path: String,
    #[arg(long, default_value_t = 10.0)]
    seconds: f64,
}

#[derive(Args)]
struct ExportArgs {
    /// A mission recording (.jsonl).
    recording: PathBuf,
    /// Directory for the CSV files.
    #[arg(long, default_value = ".")]
    out: PathBuf,
}

#[derive(Subcommand)]
enum MocapCommand {
    /// Print the bodies a mocap source streams and their rates.
    Watch {
        /// `vrpn://host:3883`, `vrpn+tcp://host:3883` or `natnet://host`.
        uri: String,
        /// Stop after this many seconds.
        #[arg(long)]
        seconds: Option<f64>,
    },
}

#[derive(Args)]
struct ValidateArgs {
    /// `default` (the project's trained policy), an ONNX model, or `apf` for the
    /// fixed-parameter baseline.
    #[arg(long, default_value = "default")]
    policy: String,
    /// λ for the `apf` baseline (default: action 9's, 4000/7).
    #[arg(long)]
    lambda: Option<f64>,
    /// η for the `apf` baseline (default: action 9's, 1e7).
    #[arg(long)]
    eta: Option<f64>,
    /// Use the model's actions with plain APF (attention ignored by the field, as in DACOOP).
    #[arg(long)]
    plain_apf: bool,
    /// Number of episodes.
    #[arg(long, default_value_t = 1000)]
    episodes: usize,
    /// Random seed; results for a seed do not depend on the thread count.
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// A built-in arena (training, boundary-only, circle) or an arena file.
    #[arg(long, default_value = "training")]
    arena: String,
    /// Number of pursuers.
    #[arg(long, default_value_t = 3)]
    pursuers: usize,
    /// Print one JSON object instead of a table.
    #[arg(long)]
    json: bool,
    /// Write each episode's trajectory as JSON lines into this directory.
    #[arg(long)]
    record: Option<PathBuf>,
    /// Worker threads (default: all cores).
    #[arg(long)]
    threads: Option<usize>,
}

#[derive(Args)]
struct TrainArgs {
    /// Training config (TOML, a [train] table); default: the paper's setup.
    #[arg(long)]
    config: Option<PathBuf>,
    /// Run directory: checkpoints, curve.csv, curve.png, best.onnx, policy.onnx.
    #[arg(long)]
    out: PathBuf,
    /// The algorithm (overrides the config's).
    #[arg(long, value_enum)]
    algo: Option<dacoop::train::Algo>,
    /// Random seed (overrides the config's).
    #[arg(long)]
    seed: Option<u64>,
    /// Episodes (overrides the config's).
    #[arg(long)]
    episodes: Option<usize>,
    /// Go on with the run in --out from its last checkpoint.
    #[arg(long)]
    resume: bool,
    /// Stop at the first checkpoint at or after this episode (resume later with --resume).
    #[arg(long)]
    stop_after: Option<usize>,
    /// Collection threads (default: all cores). Learning always runs on one.
    #[arg(long)]
    threads: Option<usize>,
    /// Print the summary as one JSON object.
    #[arg(long)]
    json: bool,
}

#[derive(Args)]
struct ConformanceArgs {
    /// Directory holding observation.json, apf.json, evader.json and/or policy.json.
    dir: PathBuf,
    /// ONNX model for the policy.json cases.
    #[arg(long)]
    policy: Option<String>,
}

fn main() -> ExitCode {
    let cli = match Cli::try_parse() {
        Ok(c) => c,
        Err(e) => {
            use clap::error::ErrorKind;
            if matches!(
                e.kind(),
                ErrorKind::DisplayHelp
                    | ErrorKind::DisplayVersion
                    | ErrorKind::DisplayHelpOnMissingArgumentOrSubcommand
            ) {
                let _ = e.print();
                return ExitCode::SUCCESS;
            }
            // One line: clap's first, without the usage block.
            let msg = e.to_string();
            let first = msg
                .lines()
                .next()
                .unwrap_or("error: bad arguments")
                .trim_end();
            eprintln!("{first} (see 'dacoop --help')");
            return ExitCode::from(2);
        }
    };
    tracing_subscriber::fmt()
        .with_env_filter(
            tracing_subscriber::EnvFilter::try_from_env("DACOOP_LOG")
                .unwrap_or_else(|_| "warn".into()),
        )
        .with_writer(std::io::stderr)
        .init();
    let result = match cli.command {
        Command::Validate(a) => cmd_validate(a),
        Command::Conformance(a) => cmd_conformance(a),
        Command::Train(a) => cmd_train(a),
        Command::Run(a) => runtime().and_then(|rt| rt.block_on(cmd_run(a))),
        Command::Serve(a) => runtime().and_then(|rt| rt.block_on(cmd_serve(a))),
        Command::Sim(a) => runtime().and_then(|rt| rt.block_on(cmd_sim(a))),
        Command::Export(a) => cmd_export(a),
        Command::BenchLoop(a) => runtime().and_then(|rt| rt.block_on(cmd_bench_loop(a))),
        Command::BenchApi(a) => runtime().and_then(|rt| rt.block_on(cmd_bench_api(a))),
        Command::Load(a) => runtime().and_then(|rt| {
            rt.block_on(async {
                let r =
                    dacoop::server::load::run(a.addr, a.live, a.rest, &a.path, a.seconds).await?;
                println!("{r}");
                Ok(ExitCode::SUCCESS)
            })
        }),
        Command::Mocap {
            command: MocapCommand::Watch { uri, seconds },
        } => runtime().and_then(|rt| {
            rt.block_on(async {
                let mut out = std::io::stdout();
                dacoop::mocap::watch::watch(&uri, seconds, &mut out).await?;
                Ok(ExitCode::SUCCESS)
            })
        }),
    };
    match result {
        Ok(code) => code,
        Err(e) => {
            eprintln!("error: {}", format!("{e:#}").replace('\n', " "));
            ExitCode::FAILURE
        }
    }
}

fn cmd_validate(a: ValidateArgs) -> anyhow::Result<ExitCode> {
    if a.episodes == 0 {
        bail!("--episodes must be at least 1");
    }
    if let Some(t) = a.threads {
        if t == 0 {
            bail!("--threads must be at least 1");
        }
        rayon::ThreadPoolBuilder::new()
            .num_threads(t)
            .build_global()
            .context("starting worker threads")?;
    }
    let arena = Arc::new(Arena::load(&a.arena)?);
    if a.policy != "apf" && (a.lambda.is_some() || a.eta.is_some()) {
        bail!(
            "--lambda and --eta set the apf baseline's parameters; --policy {} picks its own",
            a.policy
        );
    }
    let policy = policy::from_spec(
        &a.policy,
        a.lambda.unwrap_or(DEFAULT_APF_LAMBDA),
        a.eta.unwrap_or(DEFAULT_APF_ETA),
        a.plain_apf,
    )?;
    let opts = validate::Options {
        episodes: a.episodes,
        seed: a.seed,
        pursuers: a.pursuers,
        arena,
        env: EnvConfig::default(),
        record: a.record.clone(),
    };
    let bar = indicatif::ProgressBar::new(a.episodes as u64);
    bar.set_style(
        indicatif::ProgressStyle::with_template(
            "{bar:40} {pos}/{len} episodes  {elapsed_precise} (eta {eta})",
        )
        .unwrap_or_else(|_| indicatif::ProgressStyle::default_bar()),
    );
    let summary = validate::run(policy.as_ref(), &opts, &|n| bar.inc(n))?;
    bar.finish_and_clear();
    if a.json {
        println!("{}", serde_json::to_string(&summary)?);
    } else {
        print_summary(&summary);
    }
    Ok(ExitCode::SUCCESS)
}

fn print_summary(s: &Summary) {
    println!("policy     {}", s.policy);
    println!(
        "arena      {}, {} pursuers, seed {}",
        s.arena, s.pursuers, s.seed
    );
    println!(
        "episodes   {} in {:.2} s wall ({:.0} steps/s, {} threads)",
        s.episodes, s.wall_s, s.steps_per_s, s.threads
    );
    let row = |name: &str, n: usize, r: f64, ci: [f64; 2]| {
        println!("{name:<10} {r:.3}  95% [{:.3}, {:.3}]  ({n})", ci[0], ci[1]);
    };
    row("success", s.successes, s.success_rate, s.success_ci95);
    row(
        "collision",
        s.collisions,
        s.collision_rate,
        s.collision_ci95,
    );
    row("timeout", s.timeouts, s.timeout_rate, s.timeout_ci95);
    match (s.mean_capture_time_s, s.capture_time_ci95_s) {
        (Some(m), Some(ci)) => {
            println!("capture    {m:.1} s mean  ± {ci:.1} s (successful episodes)")
        }
        (Some(m), None) => println!("capture    {m:.1} s mean (one successful episode)"),
        _ => println!("capture    no successful episode"),
    }
}

fn cmd_train(a: TrainArgs) -> anyhow::Result<ExitCode> {
    use dacoop::train;
    let mut cfg = match &a.config {
        Some(p) => train::TrainConfig::load(p).map_err(anyhow::Error::msg)?,
        None => train::TrainConfig::default(),
    };
    if let Some(algo) = a.algo {
        cfg.algo = algo;
    }
    if let Some(seed) = a.seed {
        cfg.seed = seed;
    }
    if let Some(e) = a.episodes {
        cfg.episodes = e;
    }
    let threads = match a.threads {
        Some(0) => bail!("--threads must be at least 1"),
        Some(t) => t,
        None => std::thread::available_parallelism().map_or(2, |n| n.get()),
    };
    // candle's matrix products read RAYON_NUM_THREADS: one thread learns fastest here
    // (measured: 7 ms a step at batch 128 against 11.5 ms on two), and leaves the other
    // cores to collection.
    if std::env::var_os("RAYON_NUM_THREADS").is_none() {
        std::env::set_var("RAYON_NUM_THREADS", "1");
    }
    let pool = rayon::ThreadPoolBuilder::new()
        .num_threads(threads)
        .thread_name(|i| format!("collect-{i}"))
        .build()
        .context("starting collection threads")?;
    let bar = indicatif::ProgressBar::new(cfg.episodes as u64);
    bar.set_style(
        indicatif::ProgressStyle::with_template(
            "{bar:40} {pos}/{len} episodes  {elapsed_precise} (eta {eta})  {msg}",
        )
        .unwrap_or_else(|_| indicatif::ProgressStyle::default_bar()),
    );
    let opts = train::RunOptions {
        resume: a.resume,
        stop_after: a.stop_after,
    };
    let s = train::train(&cfg, &a.out, opts, &pool, &|p| {
        bar.set_position(p.episode as u64);
        let val = p
            .last_validation
            .map_or_else(|| "-".to_string(), |v| format!("{v:.2}"));
        bar.set_message(format!(
            "ε {:.3}  memory {}  learning steps {}  validation {val}",
            p.epsilon, p.memory, p.learning_steps
        ));
        if let Some(r) = &p.checkpoint {
            bar.suspend(|| {
                eprintln!(
                    "episode {:>5}  validation success {:.2} collision {:.2} timeout {:.2}  training success {:.2}  ε {:.3}  {} learning steps  {:.0} s",
                    r.episode, r.val_success, r.val_collision, r.val_timeout, r.train_success, r.epsilon, r.learning_steps, r.wall_s
                )
            });
        }
    })?;
    bar.finish_and_clear();
    if a.json {
        println!("{}", serde_json::to_string(&s)?);
        return Ok(ExitCode::SUCCESS);
    }
    println!("algo       {} (seed {})", s.algo, s.seed);
    println!(
        "trained    {} episodes, {} environment steps, {} learning steps in {:.0} s wall",
        s.episodes, s.env_steps, s.learning_steps, s.wall_s
    );
    println!(
        "speed      {:.0} environment steps/s collecting, {:.1} learning steps/s",
        s.env_steps_per_s, s.learning_steps_per_s
    );
    if let (Some(b), Some(e)) = (s.best_val_success, s.best_episode) {
        println!(
            "validation best {b:.2} at episode {e}, last {:.2}",
            s.final_val_success.unwrap_or(f64::NAN)
        );
    }
    println!("policy     {}", s.final_policy.display());
    if let Some(b) = &s.best_policy {
        println!("best       {}", b.display());
    }
    println!(
        "curve      {}, {}",
        s.curve_csv.display(),
        s.curve_png.display()
    );
    Ok(ExitCode::SUCCESS)
}

fn cmd_conformance(a: ConformanceArgs) -> anyhow::Result<ExitCode> {
    let model = a.policy.as_deref().map(OnnxPolicy::load).transpose()?;
    let report = dacoop::conformance::run(&a.dir, model.as_ref())?;
    for f in &report.failed {
        println!(
            "FAIL {} case {}: {} differs by {:.3e} (tolerance {:.0e})",
            f.file, f.index, f.field, f.difference, f.tolerance
        );
    }
    for s in &report.skipped {
        println!("skipped {s}");
    }
    println!("{} passed, {} failed", report.passed, report.failed.len());
    Ok(if report.failed.is_empty() {
        ExitCode::SUCCESS
    } else {
        ExitCode::FAILURE
    })
}

fn runtime() -> anyhow::Result<tokio::runtime::Runtime> {
    tokio::runtime::Builder::new_multi_thread()
        .enable_all()
        .build()
        .context("starting the async runtime")
}

fn load_config(path: &Option<PathBuf>) -> anyhow::Result<GatewayConfig> {
    Ok(match path {
        Some(p) => GatewayConfig::load(p)?,
        None => GatewayConfig::builtin(),
    })
}

async fn cmd_run(a: RunArgs) -> anyhow::Result<ExitCode> {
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

async fn cmd_serve(a: ServeArgs) -> anyhow::Result<ExitCode> {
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
    let arena = Arc::new(Arena::load(&cfg.arena)?);
    // The configured policy must load before anything flies.
    policy::from_spec(&cfg.policy, cfg.apf_lambda, cfg.apf_eta, false)?;
    let _fleet = if a.sim {
        let fleet = SimFleet::start(&cfg, &arena, true).await?;
        cfg = fleet.config.clone();
        Some(fleet)
    } else {
        None
    };
    let fleet = Arc::new(dacoop::gateway::Fleet::connect(&cfg).await?);
    let app = dacoop::server::App::new(cfg.clone(), arena, fleet.clone(), token);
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
    eprintln!(
        "{} drones, mocap {}, recordings in {}; Ctrl-C lands the fleet and exits",
        cfg.drones.len(),
        cfg.mocap.uri,
        cfg.recordings_dir.display()
    );
    tokio::signal::ctrl_c()
        .await
        .context("waiting for Ctrl-C")?;
    eprintln!("interrupt: landing (again to emergency-stop)");
    let app2 = app.clone();
    tokio::select! {
        _ = app.shutdown() => {}
        r = tokio::signal::ctrl_c() => {
            if r.is_ok() {
                eprintln!("interrupt: emergency stop");
                app2.emergency_stop();
                tokio::time::sleep(std::time::Duration::from_millis(300)).await;
            }
        }
    }
    let _ = stop_tx.send(());
    fleet.close();
    Ok(ExitCode::SUCCESS)
}

async fn cmd_sim(a: SimArgs) -> anyhow::Result<ExitCode> {
    let cfg = load_config(&a.config)?;
    let arena = Arena::load(&cfg.arena)?;
    let fleet = SimFleet::start(&cfg, &arena, false).await?;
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

fn cmd_export(a: ExportArgs) -> anyhow::Result<ExitCode> {
    for f in dacoop::record::export_csv(&a.recording, &a.out)? {
        println!("{}", f.display());
    }
    Ok(ExitCode::SUCCESS)
}

/// Peak and current resident memory of this process (kB), from /proc.
fn memory_kb() -> (Option<u64>, Option<u64>) {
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
fn bench_config(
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
async fn fleet_thread(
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
            match SimFleet::start(&cfg, &arena, true).await {
                Ok(fleet) => {
                    let _ = cfg_tx.send(Ok(fleet.config.clone()));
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

async fn cmd_bench_loop(a: BenchLoopArgs) -> anyhow::Result<ExitCode> {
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

async fn cmd_bench_api(a: BenchApiArgs) -> anyhow::Result<ExitCode> {
    let tmp = std::env::temp_dir().join(format!("dacoop-bench-api-{}", std::process::id()));
    let cfg = bench_config(a.drones, 3.0 * a.seconds + 30.0, 100.0, &tmp)?;
    let arena = Arc::new(Arena::load(&cfg.arena)?);
    let (cfg, stop) = fleet_thread(cfg, arena.clone()).await?;
    let fleet = Arc::new(dacoop::gateway::Fleet::connect(&cfg).await?);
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
    let out = tokio::process::Command::new(std::env::current_exe()?)
        .args([
            "load",
            &addr.to_string(),
            "--live",
            &a.clients.to_string(),
            "--rest",
            &a.rest_clients.to_string(),
            "--seconds",
            &a.seconds.to_string(),
        ])
        .output()
        .await
        .context("running the load process")?;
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
    app.shutdown().await;
    let _ = stop_srv.send(());
    fleet.close();
    stop()?;
    let _ = std::fs::remove_dir_all(&tmp);
    println!("{report}");
    Ok(ExitCode::SUCCESS)
}
