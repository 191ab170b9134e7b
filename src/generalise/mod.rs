//! The paper's generalisation study (Fig. generalization, TABLE variation): each policy's
//! success in other team sizes and arenas relative to its own success in the training
//! scenario, and how far its embeddings move between team sizes ([`ahd`]).
//!
//! Owns: the grid of scenarios, the relative-performance arithmetic and its report.
//! Must not touch: terminals and files (the CLI prints and plots); episodes are
//! [`crate::validate::run`]'s, so every cell is exactly what `dacoop validate` gives for
//! that policy, arena, team size, rule and seed.
//!
//! Relative performance of a scenario = success there / success in the training scenario
//! (the training arena with 3 pursuers), both under the same rule and seeds. Policies that
//! share a label form a group (several trained seeds of one algorithm, as in the paper): a
//! group of one gives mean ± s.d. over the validation seeds; a larger group pools each
//! policy's seeds and gives mean ± s.d. over its policies.

pub mod ahd;

use std::collections::BTreeMap;
use std::sync::Arc;

use serde::Serialize;

use crate::arena::Arena;
use crate::policy::Policy;
use crate::pursuit::{CaptureRule, EnvConfig};
use crate::sweep::stats;
use crate::validate::{self, CollisionBreakdown, ValidateError};

/// A policy of the study: its label (its group) and what `policy::from_spec` loads.
#[derive(Clone)]
pub struct Entry {
    pub label: String,
    pub spec: String,
    pub policy: Arc<dyn Policy>,
}

/// What to run.
#[derive(Clone)]
pub struct StudyOptions {
    pub policies: Vec<Entry>,
    pub arenas: Vec<Arc<Arena>>,
    pub pursuers: Vec<usize>,
    pub rules: Vec<CaptureRule>,
    pub seeds: Vec<u64>,
    pub episodes: usize,
    /// The training scenario every ratio is taken against.
    pub baseline_arena: Arc<Arena>,
    pub baseline_pursuers: usize,
}

/// One validation run of the grid.
#[derive(Debug, Clone, Serialize)]
pub struct Cell {
    pub label: String,
    pub policy: String,
    pub rule: String,
    pub arena: String,
    pub pursuers: usize,
    pub seed: u64,
    pub episodes: usize,
    pub successes: usize,
    pub success_rate: f64,
    pub collision_rate: f64,
    pub timeout_rate: f64,
    pub first_capture_rate: f64,
    pub collision_breakdown: CollisionBreakdown,
}

/// A group's relative performance in one scenario under one rule.
#[derive(Debug, Clone, Serialize)]
pub struct Relative {
    pub label: String,
    pub rule: String,
    pub arena: String,
    pub pursuers: usize,
    /// Mean success over the samples, and over the baseline's.
    pub success: f64,
    pub baseline_success: f64,
    /// Mean and sample standard deviation of the ratio (None for one sample); None when
    /// no sample's baseline succeeded at all.
    pub relative: Option<f64>,
    pub relative_sd: Option<f64>,
    /// The samples: policies (a group of several) or seeds (a group of one).
    pub samples: usize,
    pub over: &'static str,
}

/// Everything the study found.
#[derive(Debug, Clone, Serialize)]
pub struct Study {
    pub episodes: usize,
    pub seeds: Vec<u64>,
    pub baseline: String,
    pub cells: Vec<Cell>,
    pub relative: Vec<Relative>,
}

impl StudyOptions {
    /// The scenarios of the grid, the baseline first (and only once).
    pub fn scenarios(&self) -> Vec<(Arc<Arena>, usize)> {
        let mut scenarios = vec![(self.baseline_arena.clone(), self.baseline_pursuers)];
        for arena in &self.arenas {
            for &n in &self.pursuers {
                if !(arena.name == self.baseline_arena.name && n == self.baseline_pursuers) {
                    scenarios.push((arena.clone(), n));
                }
            }
        }
        scenarios
    }

    /// Validation episodes the whole grid runs.
    pub fn total_episodes(&self) -> u64 {
        (self.policies.len()
            * self.rules.len()
            * self.scenarios().len()
            * self.seeds.len()
            * self.episodes) as u64
    }
}

/// Runs the grid: every policy × rule × (baseline + arenas × team sizes) × seed, each
/// cell `episodes` validation episodes. `progress` is called with episodes done.
pub fn run(opts: &StudyOptions, progress: &(dyn Fn(u64) + Sync)) -> Result<Study, ValidateError> {
    let scenarios = opts.scenarios();
    // Refuse a grid that cannot run before running any of it.
    for (arena, n) in &scenarios {
        if *n < 2 {
            return Err(ValidateError::Invalid(format!(
                "--pursuers {n}: a team needs at least 2 pursuers"
            )));
        }
        for rule in &opts.rules {
            rule.check(*n).map_err(ValidateError::Invalid)?;
        }
        arena
            .check_team(*n, EnvConfig::default().teammate_collision)
            .map_err(ValidateError::Invalid)?;
        for e in &opts.policies {
            drop(e.policy.runner(n - 1)?);
        }
    }
    let mut cells = Vec::new();
    for e in &opts.policies {
        for rule in &opts.rules {
            for (arena, n) in &scenarios {
                for &seed in &opts.seeds {
                    let vopts = validate::Options {
                        episodes: opts.episodes,
                        seed,
                        pursuers: *n,
                        arena: arena.clone(),
                        env: EnvConfig {
                            rule: *rule,
                            ..EnvConfig::default()
                        },
                        record: None,
                        vehicle: None,
                    };
                    let s = validate::run(e.policy.as_ref(), &vopts, progress)?;
                    cells.push(Cell {
                        label: e.label.clone(),
                        policy: e.spec.clone(),
                        rule: rule.to_string(),
                        arena: arena.name.clone(),
                        pursuers: *n,
                        seed,
                        episodes: s.episodes,
                        successes: s.successes,
                        success_rate: s.success_rate,
                        collision_rate: s.collision_rate,
                        timeout_rate: s.timeout_rate,
                        first_capture_rate: s.first_capture_rate,
                        collision_breakdown: s.collision_breakdown,
                    });
                }
            }
        }
    }
    let baseline = (opts.baseline_arena.name.clone(), opts.baseline_pursuers);
    let relative = relative_table(&cells, &baseline);
    Ok(Study {
        episodes: opts.episodes,
        seeds: opts.seeds.clone(),
        baseline: format!("{} arena, {} pursuers", baseline.0, baseline.1),
        cells,
        relative,
    })
}

/// The relative performance of every (label, rule, scenario) in `cells` against
/// `baseline` (arena name, team size); the baseline's own rows are 1 where defined.
pub fn relative_table(cells: &[Cell], baseline: &(String, usize)) -> Vec<Relative> {
    // (label, rule) → policy → scenario → its cells (one a seed).
    type Key = (String, String);
    type ByScenario<'a> = BTreeMap<(String, usize), Vec<&'a Cell>>;
    let mut by: BTreeMap<Key, BTreeMap<String, ByScenario>> = BTreeMap::new();
    let mut order: Vec<(String, usize)> = Vec::new();
    let mut keys: Vec<Key> = Vec::new();
    for c in cells {
        let scenario = (c.arena.clone(), c.pursuers);
        if !order.contains(&scenario) {
            order.push(scenario.clone());
        }
        let key = (c.label.clone(), c.rule.clone());
        if !keys.contains(&key) {
            keys.push(key);
        }
        by.entry((c.label.clone(), c.rule.clone()))
            .or_default()
            .entry(c.policy.clone())
            .or_default()
            .entry(scenario)
            .or_default()
            .push(c);
    }
    let rate = |cs: &[&Cell]| {
        let (s, n) = cs.iter().fold((0usize, 0usize), |(s, n), c| {
            (s + c.successes, n + c.episodes)
        });
        if n == 0 {
            f64::NAN
        } else {
            s as f64 / n as f64
        }
    };
    // Scenarios by arena (in the order first met), then team size.
    let arena_rank = |a: &str| order.iter().position(|s| s.0 == a).unwrap_or(usize::MAX);
    let mut sorted = order.clone();
    sorted.sort_by_key(|s| (arena_rank(&s.0), s.1));
    let order = sorted;
    // Rules outer, labels inner, each in the order given.
    keys.sort_by_key(|k| keys_rank(cells, &k.1));
    let mut out = Vec::new();
    for key in &keys {
        let (label, rule) = key;
        let policies = &by[key];
        for scenario in &order {
            // One sample per policy (pooled over seeds), or per seed for a lone policy.
            let mut ratios = Vec::new();
            let mut succ = Vec::new();
            let mut base = Vec::new();
            let lone = policies.len() == 1;
            for scenarios in policies.values() {
                let (Some(here), Some(there)) = (scenarios.get(scenario), scenarios.get(baseline))
                else {
                    continue;
                };
                let pairs: Vec<(f64, f64)> = if lone {
                    here.iter()
                        .filter_map(|c| {
                            there
                                .iter()
                                .find(|b| b.seed == c.seed)
                                .map(|b| (c.success_rate, b.success_rate))
                        })
                        .collect()
                } else {
                    vec![(rate(here), rate(there))]
                };
                for (s, b) in pairs {
                    succ.push(s);
                    base.push(b);
                    if b > 0.0 {
                        ratios.push(s / b);
                    }
                }
            }
            if succ.is_empty() {
                continue;
            }
            let sd = stats::std(&ratios);
            out.push(Relative {
                label: label.clone(),
                rule: rule.clone(),
                arena: scenario.0.clone(),
                pursuers: scenario.1,
                success: stats::mean(&succ),
                baseline_success: stats::mean(&base),
                relative: (!ratios.is_empty()).then(|| stats::mean(&ratios)),
                relative_sd: sd.is_finite().then_some(sd),
                samples: ratios.len(),
                over: if lone { "seeds" } else { "policies" },
            });
        }
    }
    out
}

/// Where `rule` first appears in `cells`.
fn keys_rank(cells: &[Cell], rule: &str) -> usize {
    cells
        .iter()
        .position(|c| c.rule == rule)
        .unwrap_or(usize::MAX)
}

/// A group's mean relative performance over every scenario but the baseline, under
/// `rule`: one number to order the groups by.
pub fn mean_relative(
    rows: &[Relative],
    label: &str,
    rule: &str,
    baseline: &(String, usize),
) -> Option<f64> {
    let xs: Vec<f64> = rows
        .iter()
        .filter(|r| r.label == label && r.rule == rule)
        .filter(|r| !(r.arena == baseline.0 && r.pursuers == baseline.1))
        .filter_map(|r| r.relative)
        .collect();
    (!xs.is_empty()).then(|| stats::mean(&xs))
}

#[cfg(test)]
mod tests {
    use super::*;

    fn cell(label: &str, policy: &str, arena: &str, n: usize, seed: u64, successes: usize) -> Cell {
        Cell {
            label: label.into(),
            policy: policy.into(),
            rule: "reference".into(),
            arena: arena.into(),
            pursuers: n,
            seed,
            episodes: 100,
            successes,
            success_rate: successes as f64 / 100.0,
            collision_rate: 0.0,
            timeout_rate: 0.0,
            first_capture_rate: 0.0,
            collision_breakdown: CollisionBreakdown::default(),
        }
    }

    #[test]
    fn ratios_are_over_seeds_for_one_policy_and_over_policies_for_a_group() {
        let base = ("training".to_string(), 3);
        let cells = vec![
            // One policy, two seeds: 80 → 40 and 50 → 30.
            cell("a", "a.onnx", "training", 3, 0, 80),
            cell("a", "a.onnx", "training", 3, 1, 50),
            cell("a", "a.onnx", "training", 5, 0, 40),
            cell("a", "a.onnx", "training", 5, 1, 30),
            // A group of two policies, one seed each... and a baseline of 0 for another.
            cell("b", "b1.onnx", "training", 3, 0, 50),
            cell("b", "b1.onnx", "training", 5, 0, 25),
            cell("b", "b2.onnx", "training", 3, 0, 40),
            cell("b", "b2.onnx", "training", 5, 0, 30),
            cell("c", "c.onnx", "training", 3, 0, 0),
            cell("c", "c.onnx", "training", 5, 0, 10),
        ];
        let t = relative_table(&cells, &base);
        let get = |l: &str, n: usize| t.iter().find(|r| r.label == l && r.pursuers == n).unwrap();
        let a5 = get("a", 5);
        assert_eq!((a5.samples, a5.over), (2, "seeds"));
        let want = [0.5, 0.6];
        assert!((a5.relative.unwrap() - 0.55).abs() < 1e-12);
        assert!((a5.relative_sd.unwrap() - stats::std(&want)).abs() < 1e-12);
        assert!((a5.success - 0.35).abs() < 1e-12 && (a5.baseline_success - 0.65).abs() < 1e-12);
        let a3 = get("a", 3);
        assert_eq!(a3.relative, Some(1.0));
        let b5 = get("b", 5);
        assert_eq!((b5.samples, b5.over), (2, "policies"));
        assert!((b5.relative.unwrap() - (0.5 + 0.75) / 2.0).abs() < 1e-12);
        // No baseline success: no ratio, but the success is still reported.
        let c5 = get("c", 5);
        assert_eq!((c5.relative, c5.samples), (None, 0));
        assert!((c5.success - 0.1).abs() < 1e-12);
        assert_eq!(mean_relative(&t, "a", "reference", &base), Some(0.55));
    }
}
