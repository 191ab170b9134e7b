//! `dacoop load` (hidden): the load generator of bench-api.

use std::process::ExitCode;

use clap::Args;

#[derive(Args)]
pub struct LoadArgs {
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

pub async fn run(a: LoadArgs) -> anyhow::Result<ExitCode> {
    let r = dacoop::server::load::run(a.addr, a.live, a.rest, &a.path, a.seconds).await?;
    println!("{r}");
    Ok(ExitCode::SUCCESS)
}
