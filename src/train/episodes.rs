//! The per-episode log of a training run, `episodes.csv`: what each training episode did
//! and what the learning after it did to the attention. It is what the paper's TABLE kl
//! and CRTP are computed from (`dacoop sweep report`).
//!
//! The paper records "the KL divergence of attention scores D_j and accumulated rewards
//! R_j at each training step j". A return exists per episode, not per gradient step, so
//! the step here is the episode: R_j is episode j's mean raw return per pursuer and D_j
//! the mean of KL(α_target ‖ α_online) over the learning steps that follow episode j
//! (the `learn_steps_per_episode` steps a round takes for it, in order). One row per
//! episode keeps a paper-budget run's log near 200 kB, where one per learning step
//! would be 4 × 10⁶ rows.

use std::path::Path;

use serde::{Deserialize, Serialize};

use super::curve::{nan, nan_if_null};
use super::{write_err, TrainError};
use crate::pursuit::Outcome;

/// One training episode.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct EpisodeRow {
    /// 0-based.
    pub episode: usize,
    /// `captured`, `collision` (never in training mode, where collisions go on) or
    /// `timeout`.
    pub outcome: String,
    pub steps: u32,
    /// Collisions in the episode (each puts a pursuer back at its start).
    pub collisions: u32,
    /// R_j: the sum of raw rewards of active pursuers, divided by the pursuer count.
    pub train_return: f64,
    /// Learning steps taken for this episode (0 before the memory fills).
    pub learning_steps: u32,
    /// D_j: mean attention KL over those steps; NaN when there were none.
    #[serde(default = "nan", deserialize_with = "nan_if_null")]
    pub kl: f64,
}

pub fn outcome_name(o: Outcome) -> &'static str {
    match o {
        Outcome::Captured => "captured",
        Outcome::Collision => "collision",
        Outcome::Timeout => "timeout",
    }
}

/// The columns of `episodes.csv`.
pub const EPISODES_HEADER: [&str; 7] = [
    "episode",
    "outcome",
    "steps",
    "collisions",
    "train_return",
    "learning_steps",
    "kl",
];

/// Writes the log whole (a resumed run's log is the checkpoint's, never a row more).
pub fn write_episodes_csv(path: &Path, rows: &[EpisodeRow]) -> Result<(), TrainError> {
    let err = |e: csv::Error| TrainError::Write {
        path: path.to_path_buf(),
        source: std::io::Error::other(e),
    };
    let mut w = csv::Writer::from_path(path).map_err(err)?;
    w.write_record(EPISODES_HEADER).map_err(err)?;
    for r in rows {
        w.write_record([
            r.episode.to_string(),
            r.outcome.clone(),
            r.steps.to_string(),
            r.collisions.to_string(),
            format!("{:.4}", r.train_return),
            r.learning_steps.to_string(),
            // KL values of interest are ~1e-5 apart: keep six significant digits.
            format!("{:.6e}", r.kl),
        ])
        .map_err(err)?;
    }
    w.flush().map_err(write_err(path))
}

/// Reads `episodes.csv` back; errors name the file and the row.
pub fn read_episodes_csv(path: &Path) -> Result<Vec<EpisodeRow>, TrainError> {
    let err = |e: csv::Error| TrainError::Config(format!("{}: {e}", path.display()));
    let mut r = csv::Reader::from_path(path).map_err(err)?;
    let header: Vec<String> = r.headers().map_err(err)?.iter().map(String::from).collect();
    if header != EPISODES_HEADER {
        return Err(TrainError::Config(format!(
            "{}: the columns are {header:?}, not {EPISODES_HEADER:?}",
            path.display()
        )));
    }
    #[derive(Deserialize)]
    struct Record {
        episode: usize,
        outcome: String,
        steps: u32,
        collisions: u32,
        train_return: f64,
        learning_steps: u32,
        kl: f64,
    }
    r.deserialize::<Record>()
        .map(|row| {
            row.map_err(err).map(|r| EpisodeRow {
                episode: r.episode,
                outcome: r.outcome,
                steps: r.steps,
                collisions: r.collisions,
                train_return: r.train_return,
                learning_steps: r.learning_steps,
                kl: r.kl,
            })
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_log_round_trips_with_nan_before_learning() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("episodes.csv");
        let rows = vec![
            EpisodeRow {
                episode: 0,
                outcome: "timeout".into(),
                steps: 1000,
                collisions: 3,
                train_return: -12.5,
                learning_steps: 0,
                kl: f64::NAN,
            },
            EpisodeRow {
                episode: 1,
                outcome: "captured".into(),
                steps: 412,
                collisions: 0,
                train_return: 4.25,
                learning_steps: 10,
                kl: 3.25e-5,
            },
        ];
        write_episodes_csv(&p, &rows).unwrap();
        let back = read_episodes_csv(&p).unwrap();
        assert!(back[0].kl.is_nan());
        assert_eq!(back[1], rows[1]);
        assert_eq!(back[0].steps, 1000);
        std::fs::write(&p, "episode,kl\n0,1\n").unwrap();
        let e = read_episodes_csv(&p).unwrap_err().to_string();
        assert!(e.contains("episodes.csv") && e.contains("columns"), "{e}");
    }
}
