//! The `dacoop` command line: parses arguments and wires the library's parts together.
//! Each command lives in its own file under `cli/`.

use std::process::ExitCode;

use clap::{Parser, Subcommand};

mod cli;

use cli::shared::block_on;
use cli::{
    analyse::AnalyseArgs, bench_api::BenchApiArgs, bench_loop::BenchLoopArgs,
    campaign::CampaignArgs, conformance::ConformanceArgs, export::ExportArgs,
    generalise::GeneraliseArgs, load::LoadArgs, mocap::MocapCommand, replay::ReplayArgs,
    run::RunArgs, serve::ServeArgs, sim::SimArgs, train::TrainArgs, validate::ValidateArgs,
};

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
    /// The paper's generalisation study: policies' success over team sizes and arenas
    /// relative to their training scenario, and the AHD of their embeddings.
    Generalise(GeneraliseArgs),
    /// Check the pursuit core (and a policy) against reference vectors.
    Conformance(ConformanceArgs),
    /// Train a policy with DACOOP-A (or one of the paper's comparisons) and export it.
    Train(TrainArgs),
    /// The paper's learning experiments: algorithms × seeds, locally or on Slurm, and
    /// the paper's tables from them.
    Sweep {
        #[command(subcommand)]
        command: cli::sweep::SweepCommand,
    },
    /// Fly one mission and print a JSON summary (default: the built-in fleet, simulated).
    Run(RunArgs),
    /// Fly N trials back to back from reset starts and report their success, collision and
    /// timeout rates beside the validator's predictions for the same starts.
    Campaign(CampaignArgs),
    /// The gateway service: connect the fleet, serve the dashboard and the REST API, fly
    /// missions on request. Ctrl-C lands the fleet and exits.
    Serve(ServeArgs),
    /// Run the simulated fleet alone, on the addresses the config names.
    Sim(SimArgs),
    /// What another policy would have chosen at every tick of a recording (action, λ, η,
    /// attention, APF-A heading), beside what was flown.
    Replay(ReplayArgs),
    /// The paper's analyses of a policy: who is attended to (E1/E2) and the effects of
    /// APF-A (formation scores), on simulated episodes or a recording.
    Analyse(AnalyseArgs),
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
        Command::Validate(a) => cli::validate::run(a),
        Command::Generalise(a) => cli::generalise::run(a),
        Command::Conformance(a) => cli::conformance::run(a),
        Command::Train(a) => cli::train::run(a),
        Command::Sweep { command } => cli::sweep::run(command),
        Command::Run(a) => block_on(cli::run::run(a)),
        Command::Campaign(a) => block_on(cli::campaign::run(a)),
        Command::Serve(a) => block_on(cli::serve::run(a)),
        Command::Sim(a) => block_on(cli::sim::run(a)),
        Command::Export(a) => cli::export::run(a),
        Command::Replay(a) => cli::replay::run(a),
        Command::Analyse(a) => cli::analyse::run(a),
        Command::BenchLoop(a) => block_on(cli::bench_loop::run(a)),
        Command::BenchApi(a) => block_on(cli::bench_api::run(a)),
        Command::Load(a) => block_on(cli::load::run(a)),
        Command::Mocap { command } => block_on(cli::mocap::run(command)),
    };
    match result {
        Ok(code) => code,
        Err(e) => {
            eprintln!("error: {}", format!("{e:#}").replace('\n', " "));
            ExitCode::FAILURE
        }
    }
}
