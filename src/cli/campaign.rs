//! `dacoop campaign`: fly N trials back to back from reset starts and report their rates
//! beside the validator's predictions for the same starts.

use std::path::PathBuf;
use std::process::ExitCode;
use std::sync::Arc;

use clap::Args;

use dacoop::arena::Arena;
use dacoop::campaign::{self, CampaignHandle, Report, Spec, Status};
use dacoop::gateway::Fleet;
use dacoop::policy;
use dacoop::validate::VehicleModel;

use super::shared::{load_config, report_sim, start_sim, Signals};

#[derive(Args)]
pub struct CampaignArgs {
    /// Gateway config (TOML); default: the built-in three pursuers and an evader drone.
    #[arg(long)]
    config: Option<PathBuf>,
    /// Run the loopback simulated fleet in this process and point every URI at it.
    #[arg(long)]
    sim: bool,
    /// How many trials; trial k flies from the start of `dacoop validate --seed SEED`
    /// episode k.
    #[arg(long)]
    trials: u32,
    /// The campaign's seed (default: the config's `seed`).
    #[arg(long)]
    seed: Option<u64>,
    /// The policy (overrides the config's `policy`): `default`, `apf` or an ONNX model.
    #[arg(long)]
    policy: Option<String>,
    /// The vehicle model of the `lagged` prediction: `lagged` (the simulated fleet's
    /// vehicles), `ideal`, or a vehicle FILE (as `validate --vehicle`).
    #[arg(long, default_value = "lagged")]
    vehicle: String,
    /// Print one JSON document (the report) instead of a table.
    #[arg(long)]
    json: bool,
    /// Only predict: fly the trials' starts in the validator (ideal and modelled
    /// vehicles) and print the predictions; nothing connects or flies.
    #[arg(long)]
    dry_run: bool,
    /// Draw the rates (flown, ideal and lagged predictions; with --dry-run the
    /// predictions) with their 95 % intervals as a PNG here.
    #[arg(long)]
    plot: Option<PathBuf>,
}

pub async fn run(a: CampaignArgs) -> anyhow::Result<ExitCode> {
    let mut cfg = load_config(&a.config)?;
    if let Some(p) = &a.policy {
        cfg.policy = p.clone();
    }
    if let Some(s) = a.seed {
        cfg.seed = s;
    }
    let arena = Arc::new(Arena::load(&cfg.arena)?);
    let spec = Spec {
        trials: a.trials,
        seed: cfg.seed,
        vehicle: VehicleModel::from_spec(&a.vehicle, &dacoop::loopback::tuning(&cfg))?,
    };
    // Refused before anything connects or flies.
    campaign::check(&arena, &cfg, &spec)?;
    let policy = policy::from_spec(&cfg.policy, cfg.apf_lambda, cfg.apf_eta, false)?;
    if a.dry_run {
        return dry_run(&a, &cfg, &arena, policy.as_ref(), &spec);
    }
    let mut signals = Signals::install()?;
    let sim = start_sim(a.sim, &mut cfg, &arena).await?;
    let fleet = Fleet::connect(&cfg).await?;
    let id = format!("campaign-{}", stamp());
    let handle = CampaignHandle::new(&id, &policy.describe(), &spec);
    let slot = fleet.begin_mission(&campaign::report::trial_id(&id, 0), handle.first_trial())?;
    let (f, h) = (fleet.clone(), handle.clone());
    let watcher = tokio::spawn(async move {
        let sig = signals.next().await;
        eprintln!("{sig}: aborting the campaign, the fleet lands (again to emergency-stop)");
        h.abort();
        // Shutting down: no new flight, and "land" lands whatever else is commanding.
        f.begin_shutdown();
        let _ = f.land(None);
        let sig = signals.next().await;
        eprintln!("{sig}: emergency stop");
        f.emergency_stop();
    });
    let bar = if a.json {
        indicatif::ProgressBar::hidden()
    } else {
        indicatif::ProgressBar::new(spec.trials as u64)
    };
    bar.set_style(
        indicatif::ProgressStyle::with_template(
            "{bar:40} {pos}/{len} trials  {elapsed_precise}  {msg}",
        )
        .unwrap_or_else(|_| indicatif::ProgressStyle::default_bar()),
    );
    bar.set_message("predicting");
    let on_trial = |r: &Report| {
        let done = r.trials.iter().filter(|t| t.outcome.is_some()).count();
        bar.set_position(done as u64);
        bar.set_message(format!(
            "{} of {} captured",
            r.rates.successes, r.rates.counted
        ));
    };
    let report = campaign::run(slot, cfg.clone(), arena, policy, spec, handle, on_trial).await;
    bar.finish_and_clear();
    watcher.abort();
    fleet.close();
    report_sim(sim.as_ref());
    if a.json {
        println!("{}", serde_json::to_string_pretty(&report)?);
    } else {
        print_report(&report);
    }
    if let Some(p) = &a.plot {
        let groups = [
            ("flown", &report.rates),
            ("ideal", &report.predictions.ideal.rates),
            (
                report.vehicle.name.as_str(),
                &report.predictions.lagged.rates,
            ),
        ];
        plot(
            p,
            &format!("campaign {}: {}", report.id, report.policy),
            &groups,
        )?;
    }
    // As `dacoop run`: an abort (a signal, the operator) is a safe ending, a failure is not.
    Ok(if report.status == Status::Failed {
        ExitCode::FAILURE
    } else {
        ExitCode::SUCCESS
    })
}

/// The predictions alone: a campaign report whose trials are not flown.
fn dry_run(
    a: &CampaignArgs,
    cfg: &dacoop::gateway::config::GatewayConfig,
    arena: &Arc<Arena>,
    policy: &dyn policy::Policy,
    spec: &Spec,
) -> anyhow::Result<ExitCode> {
    let started = std::time::Instant::now();
    let ideal = campaign::predict(
        policy,
        arena,
        cfg,
        spec.seed,
        spec.trials,
        &VehicleModel::ideal(),
    )?;
    let lagged = campaign::predict(policy, arena, cfg, spec.seed, spec.trials, &spec.vehicle)?;
    let rates = |p: &[campaign::Prediction]| {
        campaign::Rates::of(
            &p.iter()
                .map(|p| (p.outcome, p.capture_time_s))
                .collect::<Vec<_>>(),
        )
    };
    let out = serde_json::json!({
        "policy": policy.describe(),
        "seed": spec.seed,
        "vehicle": spec.vehicle,
        "trials": ideal.iter().zip(&lagged).enumerate()
            .map(|(k, (i, l))| serde_json::json!({"trial": k, "ideal": i, "lagged": l}))
            .collect::<Vec<_>>(),
        "ideal": rates(&ideal),
        "lagged": rates(&lagged),
        "wall_s": started.elapsed().as_secs_f64(),
    });
    if let Some(p) = &a.plot {
        let (i, l) = (rates(&ideal), rates(&lagged));
        let groups = [("ideal", &i), (spec.vehicle.name.as_str(), &l)];
        let title = format!(
            "campaign dry run: {}, seed {}",
            policy.describe(),
            spec.seed
        );
        plot(p, &title, &groups)?;
    }
    if a.json {
        println!("{}", serde_json::to_string_pretty(&out)?);
        return Ok(ExitCode::SUCCESS);
    }
    println!("policy     {}", policy.describe());
    println!(
        "trials     {} predicted, seed {} (nothing flew)",
        spec.trials, spec.seed
    );
    println!();
    println!("{:>5}  {:<16} {:<16}", "trial", "ideal", spec.vehicle.name);
    let cell = |p: &campaign::Prediction| {
        format!(
            "{}{}",
            dacoop::gateway::serde_name(p.outcome),
            p.capture_time_s
                .map_or(String::new(), |s| format!(" {s:.1} s"))
        )
    };
    for (k, (i, l)) in ideal.iter().zip(&lagged).enumerate() {
        println!("{k:>5}  {:<16} {:<16}", cell(i), cell(l));
    }
    println!();
    for (name, r) in [
        ("ideal", rates(&ideal)),
        (spec.vehicle.name.as_str(), rates(&lagged)),
    ] {
        print_rates(name, &r, None);
    }
    println!("wall       {:.1} s", started.elapsed().as_secs_f64());
    Ok(ExitCode::SUCCESS)
}

/// The outcome bars of each named set of rates.
fn plot(
    path: &std::path::Path,
    title: &str,
    groups: &[(&str, &campaign::Rates)],
) -> anyhow::Result<()> {
    use dacoop::plot::{OutcomeGroup, RateCi};
    let bars: Vec<OutcomeGroup> = groups
        .iter()
        .map(|(name, r)| OutcomeGroup {
            label: format!("{name} (n = {})", r.counted),
            success: RateCi::new(r.success_rate, r.success_ci95),
            collision: RateCi::new(r.collision_rate, r.collision_ci95),
            timeout: RateCi::new(r.timeout_rate, r.timeout_ci95),
        })
        .collect();
    dacoop::plot::outcomes(path, title, &bars, 900, 500)?;
    eprintln!("plot       {}", path.display());
    Ok(())
}

fn print_rates(name: &str, x: &campaign::Rates, agreement: Option<f64>) {
    println!(
        "{name:<10} success {} {}  collisions {} {}  timeouts {} {}  mean capture {}{}",
        pct(x.success_rate),
        ci(x.success_ci95),
        pct(x.collision_rate),
        ci(x.collision_ci95),
        pct(x.timeout_rate),
        ci(x.timeout_ci95),
        x.mean_capture_time_s
            .map_or("-".into(), |s| format!("{s:.1} s")),
        agreement.map_or(String::new(), |a| format!("  agrees on {}", pct(a))),
    );
}

fn pct(r: f64) -> String {
    format!("{:5.1} %", 100.0 * r)
}

fn ci(c: [f64; 2]) -> String {
    format!("[{:.3}, {:.3}]", c[0], c[1])
}

fn print_report(r: &Report) {
    println!("campaign   {} ({:?})", r.id, r.status);
    println!("policy     {}", r.policy);
    println!(
        "trials     {} of {} flown to an outcome, seed {}",
        r.rates.counted, r.trials_planned, r.seed
    );
    println!();
    println!(
        "{:>5}  {:<10} {:>9}  {:<10} {:<10}",
        "trial", "flown", "capture s", "ideal", r.vehicle.name
    );
    let outcome = |p: Option<campaign::Prediction>| {
        p.map_or("-".to_string(), |p| dacoop::gateway::serde_name(p.outcome))
    };
    for t in &r.trials {
        println!(
            "{:>5}  {:<10} {:>9}  {:<10} {:<10}",
            t.trial,
            t.outcome.as_deref().unwrap_or("-"),
            t.capture_time_s.map_or("-".into(), |s| format!("{s:.1}")),
            outcome(t.predicted.map(|p| p.ideal)),
            outcome(t.predicted.map(|p| p.lagged)),
        );
    }
    println!();
    print_rates("flown", &r.rates, None);
    print_rates(
        "ideal",
        &r.predictions.ideal.rates,
        r.predictions.ideal.agreement,
    );
    print_rates(
        &r.vehicle.name,
        &r.predictions.lagged.rates,
        r.predictions.lagged.agreement,
    );
    if let Some(e) = &r.ended_by {
        println!(
            "ended by   trial {}: {}{}",
            e.trial,
            e.outcome,
            e.reason
                .as_ref()
                .map_or(String::new(), |w| format!(" ({w})"))
        );
    }
    if let Some(l) = &r.landing {
        println!("landing    {l}");
    }
    if let Some(p) = &r.report_path {
        println!("report     {}", p.display());
    }
}

/// A sortable time stamp for ids.
fn stamp() -> String {
    let now = std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .unwrap_or_default();
    format!("{}-{:03}", now.as_secs(), now.subsec_millis())
}
