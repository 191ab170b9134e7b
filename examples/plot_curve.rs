//! Redraws a training run's learning curve from its `curve.csv`, with the code that
//! `dacoop train` draws `curve.png` with:
//!
//! ```sh
//! cargo run --release --example plot_curve -- runs/default/curve.csv curve.png
//! ```

use std::path::PathBuf;

fn main() -> anyhow::Result<()> {
    let args: Vec<PathBuf> = std::env::args_os().skip(1).map(PathBuf::from).collect();
    let [csv, png] = args.as_slice() else {
        anyhow::bail!("usage: plot_curve CURVE.csv OUT.png");
    };
    let rows = dacoop::train::read_curve_csv(csv)?;
    dacoop::train::plot_curve(png, &rows)?;
    println!("{} rows -> {}", rows.len(), png.display());
    Ok(())
}
