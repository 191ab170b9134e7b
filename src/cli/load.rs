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
    /// Foxglove viewers on this live view (`ws://…/`), beside the others.
    #[arg(long)]
    foxglove: Option<String>,
    #[arg(long, default_value_t = 1)]
    foxglove_clients: usize,
}

pub async fn run(a: LoadArgs) -> anyhow::Result<ExitCode> {
    let viewers = a.foxglove.clone().map(|url| {
        let (n, s) = (a.foxglove_clients, a.seconds);
        tokio::spawn(async move { dacoop::server::load::foxglove(&url, n, s).await })
    });
    let mut r = dacoop::server::load::run(a.addr, a.live, a.rest, &a.path, a.seconds).await?;
    if let Some(v) = viewers {
        if let (serde_json::Value::Object(f), Some(o)) = (v.await??, r.as_object_mut()) {
            o.extend(f);
        }
    }
    println!("{r}");
    Ok(ExitCode::SUCCESS)
}
