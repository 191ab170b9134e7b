//! A campaign's report: its trials as flown beside their predictions, and the rates of
//! each with 95 % intervals. Everything in it is counted from `trials`, so the numbers
//! always match the trials they summarise.

use std::path::PathBuf;

use serde::Serialize;
use utoipa::ToSchema;

use super::predict::Prediction;
use crate::pursuit::Outcome;
pub use crate::validate::Rates;
use crate::validate::VehicleModel;

/// Where a campaign is, or how it ended.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, ToSchema)]
#[serde(rename_all = "snake_case")]
pub enum Status {
    /// The validator flies the trials' starts first (ideal and modelled vehicles).
    Predicting,
    Flying,
    /// Every trial is flown; the fleet lands.
    Landing,
    /// Every trial flown and the fleet down.
    Completed,
    /// An abort (the operator, a signal, a lost link, stale mocap) ended it early; the
    /// fleet landed.
    Aborted,
    /// A trial failed (see `ended_by`), or the landing was not confirmed; the fleet landed
    /// (or holds, see the fleet's landing hold).
    Failed,
    EmergencyStopped,
}

impl Status {
    /// Whether the campaign is over.
    pub fn is_final(self) -> bool {
        !matches!(self, Status::Predicting | Status::Flying | Status::Landing)
    }
}

/// The two predictions of one trial.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, ToSchema)]
pub struct Predicted {
    /// Ideal vehicles: the gateway's tick and safety filter, nothing else.
    pub ideal: Prediction,
    /// The campaign's vehicle model (`lagged`: the simulated fleet's vehicles).
    pub lagged: Prediction,
}

/// One trial: trial k flies from the start of `dacoop validate --seed S` episode k.
#[derive(Debug, Clone, Serialize, ToSchema)]
pub struct Trial {
    /// k, from 0: the validation episode whose start it flies.
    pub trial: u32,
    /// The trial's mission (its recording is `<mission>.jsonl`).
    pub mission: String,
    /// `captured`, `timeout`, `collision`, or `aborted` / `failed` / `vehicle_lost` /
    /// `gateway_stalled` (which end the campaign); None until flown.
    pub outcome: Option<String>,
    pub reason: Option<String>,
    pub capture_time_s: Option<f64>,
    pub pursuit_steps: Option<u32>,
    /// Time spent flying to the start (s).
    pub positioning_s: Option<f64>,
    /// The trial's recording file, once flown.
    #[schema(value_type = Option<String>)]
    pub recording: Option<PathBuf>,
    /// None until the predictions are made.
    pub predicted: Option<Predicted>,
}

impl Trial {
    /// Flown to an outcome of the pursuit (counted in the rates).
    pub fn counted(&self) -> Option<Outcome> {
        match self.outcome.as_deref() {
            Some("captured") => Some(Outcome::Captured),
            Some("timeout") => Some(Outcome::Timeout),
            Some("collision") => Some(Outcome::Collision),
            _ => None,
        }
    }
}

/// A prediction over the same trials as the flown rates, and how often it was right.
#[derive(Debug, Clone, PartialEq, Serialize, ToSchema)]
pub struct PredictionRates {
    #[serde(flatten)]
    pub rates: Rates,
    /// Of the trials counted, those whose flown outcome is the predicted one.
    pub agreement: Option<f64>,
}

/// Both predictions.
#[derive(Debug, Clone, PartialEq, Serialize, ToSchema)]
pub struct Predictions {
    pub ideal: PredictionRates,
    pub lagged: PredictionRates,
}

/// Which trial ended the campaign early, and why.
#[derive(Debug, Clone, PartialEq, Serialize, ToSchema)]
pub struct EndedBy {
    pub trial: u32,
    pub outcome: String,
    pub reason: Option<String>,
}

/// What `dacoop campaign --json` prints, `GET /api/v1/campaigns/{id}` answers, and the
/// campaign writes to `<recordings_dir>/<id>.json` after every trial.
#[derive(Debug, Clone, Serialize, ToSchema)]
#[schema(as = CampaignReport)]
pub struct Report {
    pub id: String,
    pub status: Status,
    pub policy: String,
    pub seed: u64,
    /// The vehicle model of the `lagged` prediction.
    #[schema(value_type = Object)]
    pub vehicle: VehicleModel,
    pub trials_planned: u32,
    /// Every planned trial, flown or not.
    pub trials: Vec<Trial>,
    /// Over the trials flown to an outcome (`counted` of them).
    #[serde(flatten)]
    pub rates: Rates,
    /// The same trials' predictions.
    pub predictions: Predictions,
    pub ended_by: Option<EndedBy>,
    /// How the fleet came down: `landed`, `landing_timeout` or `emergency_stopped`.
    pub landing: Option<String>,
    pub duration_s: f64,
    /// This report's file.
    #[schema(value_type = Option<String>)]
    pub report_path: Option<PathBuf>,
}

impl Report {
    /// A report of `trials` planned trials, none flown or predicted.
    pub fn new(id: &str, policy: &str, seed: u64, vehicle: VehicleModel, trials: u32) -> Report {
        let trials: Vec<Trial> = (0..trials)
            .map(|k| Trial {
                trial: k,
                mission: trial_id(id, k),
                outcome: None,
                reason: None,
                capture_time_s: None,
                pursuit_steps: None,
                positioning_s: None,
                recording: None,
                predicted: None,
            })
            .collect();
        let mut r = Report {
            id: id.to_string(),
            status: Status::Predicting,
            policy: policy.to_string(),
            seed,
            vehicle,
            trials_planned: trials.len() as u32,
            trials,
            rates: Rates::of(&[]),
            predictions: Predictions {
                ideal: PredictionRates {
                    rates: Rates::of(&[]),
                    agreement: None,
                },
                lagged: PredictionRates {
                    rates: Rates::of(&[]),
                    agreement: None,
                },
            },
            ended_by: None,
            landing: None,
            duration_s: 0.0,
            report_path: None,
        };
        r.recount();
        r
    }

    /// Recomputes every rate from `trials`.
    pub fn recount(&mut self) {
        let counted: Vec<(&Trial, Outcome)> = self
            .trials
            .iter()
            .filter_map(|t| t.counted().map(|o| (t, o)))
            .collect();
        let flown: Vec<(Outcome, Option<f64>)> = counted
            .iter()
            .map(|(t, o)| (*o, t.capture_time_s))
            .collect();
        self.rates = Rates::of(&flown);
        let side = |pick: fn(&Predicted) -> Prediction| {
            let pairs: Vec<(Outcome, Prediction)> = counted
                .iter()
                .filter_map(|(t, o)| t.predicted.as_ref().map(|p| (*o, pick(p))))
                .collect();
            let outcomes: Vec<(Outcome, Option<f64>)> = pairs
                .iter()
                .map(|(_, p)| (p.outcome, p.capture_time_s))
                .collect();
            let agree = pairs.iter().filter(|(o, p)| *o == p.outcome).count();
            PredictionRates {
                rates: Rates::of(&outcomes),
                agreement: (!pairs.is_empty()).then(|| agree as f64 / pairs.len() as f64),
            }
        };
        self.predictions = Predictions {
            ideal: side(|p| p.ideal),
            lagged: side(|p| p.lagged),
        };
    }
}

/// Trial k's mission id.
pub fn trial_id(campaign: &str, k: u32) -> String {
    format!("{campaign}-trial-{k:03}")
}

#[cfg(test)]
mod tests {
    use super::*;

    fn prediction(outcome: Outcome, steps: u32) -> Prediction {
        Prediction {
            outcome,
            steps,
            capture_time_s: (outcome == Outcome::Captured).then_some(steps as f64 / 10.0),
        }
    }

    #[test]
    fn rates_are_counted_from_the_trials_that_reached_an_outcome() {
        let mut r = Report::new("c", "apf", 3, VehicleModel::ideal(), 5);
        let flown = [
            (
                Some("captured"),
                Some(10.0),
                Outcome::Captured,
                Outcome::Timeout,
            ),
            (Some("timeout"), None, Outcome::Timeout, Outcome::Timeout),
            (
                Some("captured"),
                Some(20.0),
                Outcome::Captured,
                Outcome::Captured,
            ),
            (
                Some("aborted"),
                None,
                Outcome::Collision,
                Outcome::Collision,
            ),
            (None, None, Outcome::Captured, Outcome::Captured),
        ];
        for (t, (outcome, time, ideal, lagged)) in r.trials.iter_mut().zip(flown) {
            t.outcome = outcome.map(String::from);
            t.capture_time_s = time;
            t.predicted = Some(Predicted {
                ideal: prediction(ideal, 100),
                lagged: prediction(lagged, 200),
            });
        }
        r.recount();
        // Counted: trials 0, 1, 2 (an abort and a trial not flown are not outcomes).
        assert_eq!(
            (r.rates.counted, r.rates.successes, r.rates.timeouts),
            (3, 2, 1)
        );
        assert_eq!(r.rates.collisions, 0);
        assert!((r.rates.success_rate - 2.0 / 3.0).abs() < 1e-12);
        assert_eq!(r.rates.mean_capture_time_s, Some(15.0));
        let [lo, hi] = r.rates.success_ci95;
        assert!(lo < 2.0 / 3.0 && 2.0 / 3.0 < hi && lo > 0.0 && hi < 1.0);
        // Ideal predicted captured, timeout, captured: all three agree.
        assert_eq!(r.predictions.ideal.rates.successes, 2);
        assert_eq!(r.predictions.ideal.agreement, Some(1.0));
        assert_eq!(r.predictions.ideal.rates.mean_capture_time_s, Some(10.0));
        // Lagged predicted timeout, timeout, captured: trial 0 disagrees.
        assert_eq!(r.predictions.lagged.rates.successes, 1);
        assert_eq!(r.predictions.lagged.rates.timeouts, 2);
        assert_eq!(r.predictions.lagged.agreement, Some(2.0 / 3.0));
    }

    #[test]
    fn a_report_with_nothing_flown_has_empty_rates() {
        let r = Report::new("c", "apf", 0, VehicleModel::ideal(), 2);
        assert_eq!(r.trials.len(), 2);
        assert_eq!(r.trials[1].mission, "c-trial-001");
        assert_eq!(r.rates.counted, 0);
        assert_eq!(r.rates.mean_capture_time_s, None);
        assert_eq!(r.predictions.lagged.agreement, None);
        assert_eq!(r.rates.success_ci95, [0.0, 1.0]);
    }
}
