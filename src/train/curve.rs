//! The learning curve: one row per validation checkpoint, as `curve.csv` holds it and
//! `curve.png` draws it.

use std::path::Path;

use serde::{Deserialize, Serialize};

use super::{write_err, TrainError};

/// One row of the learning curve: a validation checkpoint and the training since the
/// previous one.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct CurveRow {
    pub episode: usize,
    pub env_steps: u64,
    pub learning_steps: u64,
    pub epsilon: f64,
    pub wall_s: f64,
    /// Training episodes since the previous row that ended in capture.
    pub train_success: f64,
    pub train_collisions_per_episode: f64,
    /// Training episodes since the previous row with at least one collision: the
    /// paper's CRTP, "collision rate in the training process" (NaN in a curve written
    /// before this column existed).
    #[serde(default = "nan", deserialize_with = "nan_if_null")]
    pub train_collision_rate: f64,
    /// Mean raw return per pursuer.
    pub train_return: f64,
    /// Mean loss of the learning steps since the previous row (NaN before learning).
    #[serde(deserialize_with = "nan_if_null")]
    pub loss: f64,
    pub val_success: f64,
    pub val_collision: f64,
    pub val_timeout: f64,
}

/// JSON has no NaN: serde_json writes one as null, and null reads back as NaN.
pub(super) fn nan_if_null<'de, D: serde::Deserializer<'de>>(d: D) -> Result<f64, D::Error> {
    Ok(Option::<f64>::deserialize(d)?.unwrap_or(f64::NAN))
}

/// The columns of `curve.csv`, the fields of [`CurveRow`] in order.
pub const CSV_HEADER: [&str; 13] = [
    "episode",
    "env_steps",
    "learning_steps",
    "epsilon",
    "wall_s",
    "train_success",
    "train_collisions_per_episode",
    "train_return",
    "loss",
    "val_success",
    "val_collision",
    "val_timeout",
    "train_collision_rate",
];

impl CurveRow {
    /// The row as `curve.csv` holds it: each value to the precision that matters.
    fn csv_record(&self) -> [String; 13] {
        [
            self.episode.to_string(),
            self.env_steps.to_string(),
            self.learning_steps.to_string(),
            format!("{:.4}", self.epsilon),
            format!("{:.1}", self.wall_s),
            format!("{:.4}", self.train_success),
            format!("{:.4}", self.train_collisions_per_episode),
            format!("{:.3}", self.train_return),
            format!("{:.6}", self.loss),
            format!("{:.4}", self.val_success),
            format!("{:.4}", self.val_collision),
            format!("{:.4}", self.val_timeout),
            format!("{:.4}", self.train_collision_rate),
        ]
    }
}

/// Writes a learning curve as `curve.csv` holds it.
pub fn write_curve_csv(path: &Path, rows: &[CurveRow]) -> Result<(), TrainError> {
    let err = |e: csv::Error| TrainError::Write {
        path: path.to_path_buf(),
        source: std::io::Error::other(e),
    };
    let mut w = csv::Writer::from_path(path).map_err(err)?;
    w.write_record(CSV_HEADER).map_err(err)?;
    for r in rows {
        w.write_record(r.csv_record()).map_err(err)?;
    }
    w.flush().map_err(write_err(path))
}

/// Reads a `curve.csv` back (as [`write_curve_csv`] writes it; `NaN` loss before learning).
pub fn read_curve_csv(path: &Path) -> Result<Vec<CurveRow>, TrainError> {
    let err = |e: csv::Error| TrainError::Config(format!("{}: {e}", path.display()));
    let mut r = csv::Reader::from_path(path).map_err(err)?;
    let header: Vec<String> = r.headers().map_err(err)?.iter().map(String::from).collect();
    // A curve from before the collision-rate column reads with that column NaN.
    if header != CSV_HEADER && header != CSV_HEADER[..12] {
        return Err(TrainError::Config(format!(
            "{}: the columns are {header:?}, not {CSV_HEADER:?}",
            path.display()
        )));
    }
    r.deserialize::<CurveRecord>()
        .map(|row| row.map(CurveRow::from).map_err(err))
        .collect()
}

/// A CSV row of the curve (loss as a plain float: `NaN` reads as NaN).
#[derive(Deserialize)]
struct CurveRecord {
    episode: usize,
    env_steps: u64,
    learning_steps: u64,
    epsilon: f64,
    wall_s: f64,
    train_success: f64,
    train_collisions_per_episode: f64,
    train_return: f64,
    loss: f64,
    val_success: f64,
    val_collision: f64,
    val_timeout: f64,
    #[serde(default = "nan")]
    train_collision_rate: f64,
}

pub(super) fn nan() -> f64 {
    f64::NAN
}

impl From<CurveRecord> for CurveRow {
    fn from(r: CurveRecord) -> CurveRow {
        CurveRow {
            episode: r.episode,
            env_steps: r.env_steps,
            learning_steps: r.learning_steps,
            epsilon: r.epsilon,
            wall_s: r.wall_s,
            train_success: r.train_success,
            train_collisions_per_episode: r.train_collisions_per_episode,
            train_return: r.train_return,
            loss: r.loss,
            val_success: r.val_success,
            val_collision: r.val_collision,
            val_timeout: r.val_timeout,
            train_collision_rate: r.train_collision_rate,
        }
    }
}

/// Draws a learning curve: validation outcomes and training success over episodes, and
/// the mean training return per pursuer.
pub fn plot_curve(path: &Path, rows: &[CurveRow]) -> Result<(), crate::plot::PlotError> {
    use crate::plot::{Panel, Series};
    let pick = |label: &str, f: fn(&CurveRow) -> f64| Series {
        label: label.into(),
        points: rows.iter().map(|r| (r.episode as f64, f(r))).collect(),
    };
    let panels = [
        Panel {
            title: "validation outcomes and training success".into(),
            y_label: "rate".into(),
            y_range: Some((0.0, 1.0)),
            series: vec![
                pick("val success", |r| r.val_success),
                pick("val collision", |r| r.val_collision),
                pick("val timeout", |r| r.val_timeout),
                pick("train success", |r| r.train_success),
            ],
        },
        Panel {
            title: "training return per pursuer".into(),
            y_label: "return".into(),
            y_range: None,
            series: vec![pick("return", |r| r.train_return)],
        },
    ];
    crate::plot::lines(path, "episode", &panels, 900, 600)
}
