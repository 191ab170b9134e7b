//! Conformance against reference vectors recorded from the authors' environment
//! (`../shared/fixtures/reference`, format in its README).
//!
//! Owns: reading those files and comparing the pursuit core (and optionally a policy)
//! case by case. Must not touch: anything but the files it is pointed at.

use std::path::{Path, PathBuf};

use serde::Deserialize;

use crate::arena::Arena;
use crate::geom::Vec2;
use crate::policy::{OnnxPolicy, PolicyError};
use crate::pursuit::{
    apf_heading, decode_action, evader_decision, ApfInput, EnvConfig, EvaderMemory, PursuerStatus,
    World,
};

/// Tolerance on observations, forces and headings (f64).
pub const TOL_F64: f64 = 1e-6;
/// Tolerance on Q-values and attention (f32 network).
pub const TOL_NET: f64 = 1e-4;

/// Why a conformance run could not be carried out (as opposed to cases failing).
#[derive(Debug, thiserror::Error)]
pub enum ConformanceError {
    #[error("cannot read {path}: {source}")]
    Read {
        path: PathBuf,
        source: std::io::Error,
    },
    #[error("{path}: {message}")]
    Parse { path: PathBuf, message: String },
    #[error("{path}: case {index}: {message}")]
    Case {
        path: PathBuf,
        index: usize,
        message: String,
    },
    #[error("{dir}: none of observation.json, apf.json, evader.json, policy.json is there")]
    Empty { dir: PathBuf },
    #[error(transparent)]
    Policy(#[from] PolicyError),
}

/// One failing case.
#[derive(Debug, Clone, PartialEq)]
pub struct Failure {
    pub file: String,
    pub index: usize,
    /// What differed most, e.g. `force[1]`.
    pub field: String,
    pub difference: f64,
    pub tolerance: f64,
}

/// The result of a run.
#[derive(Debug, Clone, Default)]
pub struct Report {
    pub passed: usize,
    pub failed: Vec<Failure>,
    /// Files skipped and why (e.g. policy.json without a policy).
    pub skipped: Vec<String>,
}

type P = [f64; 2];

#[derive(Deserialize)]
struct Cases<T> {
    cases: Vec<T>,
}

#[derive(Deserialize)]
struct ObsCase {
    pursuers: Vec<P>,
    headings: Vec<P>,
    evader: P,
    done: Vec<f64>,
    observations: Vec<Vec<f64>>,
}

#[derive(Deserialize)]
struct ApfCase {
    pursuers: Vec<P>,
    headings: Vec<P>,
    evader: P,
    nearest_obstacle: Vec<P>,
    actions: Vec<usize>,
    attention: Vec<Vec<f64>>,
    force: Vec<P>,
    wall_following: Vec<bool>,
    new_headings: Vec<P>,
}

#[derive(Deserialize)]
struct EvaderCase {
    pursuers: Vec<P>,
    evader: P,
    evader_heading: P,
    slip_flag: u8,
    last_slip_direction: P,
    velocity: P,
    new_slip_flag: u8,
    wall_following: u8,
    new_last_slip_direction: P,
    nearest_obstacle_distance: f64,
}

#[derive(Deserialize)]
struct PolicyCase {
    observation: Vec<f64>,
    q: Vec<f64>,
    attention: Vec<f64>,
}

fn v(p: &P) -> Vec2 {
    Vec2::new(p[0], p[1])
}

/// Tracks the largest difference in one case.
struct Worst {
    field: String,
    diff: f64,
}

impl Worst {
    fn new() -> Worst {
        Worst {
            field: String::new(),
            diff: 0.0,
        }
    }
    fn num(&mut self, field: impl FnOnce() -> String, got: f64, want: f64) {
        let d = if got.is_nan() || want.is_nan() {
            f64::INFINITY
        } else {
            (got - want).abs()
        };
        if d > self.diff || (d.is_infinite() && self.diff.is_finite()) {
            self.diff = d;
            self.field = field();
        }
    }
    fn vec(&mut self, field: &str, got: Vec2, want: &P) {
        self.num(|| format!("{field}.x"), got.x, want[0]);
        self.num(|| format!("{field}.y"), got.y, want[1]);
    }
    fn flag(&mut self, field: &str, got: bool, want: bool) {
        if got != want {
            self.diff = f64::INFINITY;
            self.field = format!("{field} (got {got}, want {want})");
        }
    }
}

fn load<T: for<'de> Deserialize<'de>>(path: &Path) -> Result<Option<Vec<T>>, ConformanceError> {
    if !path.exists() {
        return Ok(None);
    }
    let text = std::fs::read_to_string(path).map_err(|source| ConformanceError::Read {
        path: path.into(),
        source,
    })?;
    let c: Cases<T> = serde_json::from_str(&text).map_err(|e| ConformanceError::Parse {
        path: path.into(),
        message: e.to_string(),
    })?;
    Ok(Some(c.cases))
}

/// Checks every case in `dir`; policy cases need `policy`.
pub fn run(dir: &Path, policy: Option<&OnnxPolicy>) -> Result<Report, ConformanceError> {
    let arena = Arena::training();
    let env = EnvConfig::default();
    let mut report = Report::default();
    let mut any = false;
    let judge = |report: &mut Report, file: &str, index: usize, w: Worst, tol: f64| {
        if w.diff > tol {
            report.failed.push(Failure {
                file: file.into(),
                index,
                field: w.field,
                difference: w.diff,
                tolerance: tol,
            });
        } else {
            report.passed += 1;
        }
    };
    let bad_case = |path: &Path, index: usize, message: String| ConformanceError::Case {
        path: path.into(),
        index,
        message,
    };

    let path = dir.join("observation.json");
    if let Some(cases) = load::<ObsCase>(&path)? {
        any = true;
        for (i, c) in cases.iter().enumerate() {
            let n = c.pursuers.len();
            if n < 2 || c.headings.len() != n || c.done.len() != n || c.observations.len() != n {
                return Err(bad_case(
                    &path,
                    i,
                    format!("{n} pursuers but mismatched headings/done/observations"),
                ));
            }
            let mut w = World::from_positions(
                &arena,
                c.pursuers.iter().map(v).collect(),
                c.headings.iter().map(v).collect(),
                v(&c.evader),
            );
            w.status = c
                .done
                .iter()
                .map(|&d| {
                    if d == 1.0 {
                        PursuerStatus::Captured
                    } else {
                        PursuerStatus::Active
                    }
                })
                .collect();
            w.update_features(&arena);
            let width = 5 + 2 * (n - 1);
            let mut out = vec![0.0; n * width];
            w.observe(env.perception, &mut out);
            let mut worst = Worst::new();
            for (p, want) in c.observations.iter().enumerate() {
                if want.len() != width {
                    return Err(bad_case(
                        &path,
                        i,
                        format!(
                            "observation {p} has {} numbers, expected {width}",
                            want.len()
                        ),
                    ));
                }
                for (j, &x) in want.iter().enumerate() {
                    worst.num(|| format!("observations[{p}][{j}]"), out[p * width + j], x);
                }
            }
            judge(&mut report, "observation.json", i, worst, TOL_F64);
        }
    }

    let path = dir.join("apf.json");
    if let Some(cases) = load::<ApfCase>(&path)? {
        any = true;
        for (i, c) in cases.iter().enumerate() {
            let n = c.pursuers.len();
            let ok = n >= 2
                && [
                    c.headings.len(),
                    c.nearest_obstacle.len(),
                    c.actions.len(),
                    c.attention.len(),
                    c.force.len(),
                    c.wall_following.len(),
                    c.new_headings.len(),
                ]
                .iter()
                .all(|&l| l == n)
                && c.attention.iter().all(|a| a.len() == n - 1)
                && c.actions.iter().all(|&a| a < 24);
            if !ok {
                return Err(bad_case(
                    &path,
                    i,
                    "lists do not match the pursuer count, or an action is not in 0..23".into(),
                ));
            }
            let positions: Vec<Vec2> = c.pursuers.iter().map(v).collect();
            let mut worst = Worst::new();
            for p in 0..n {
                let out = apf_heading(
                    &ApfInput {
                        index: p,
                        positions: &positions,
                        heading: v(&c.headings[p]),
                        evader: v(&c.evader),
                        nearest: v(&c.nearest_obstacle[p]),
                        params: decode_action(c.actions[p]),
                        attention: &c.attention[p],
                        perception: env.perception,
                    },
                    env.turn_limit,
                );
                worst.vec(&format!("force[{p}]"), out.force, &c.force[p]);
                worst.vec(
                    &format!("new_headings[{p}]"),
                    out.heading,
                    &c.new_headings[p],
                );
                worst.flag(
                    &format!("wall_following[{p}]"),
                    out.wall_following,
                    c.wall_following[p],
                );
            }
            judge(&mut report, "apf.json", i, worst, TOL_F64);
        }
    }

    let path = dir.join("evader.json");
    if let Some(cases) = load::<EvaderCase>(&path)? {
        any = true;
        let mut rng = crate::validate::episode_rng(0, 0);
        for (i, c) in cases.iter().enumerate() {
            if c.pursuers.is_empty() {
                return Err(bad_case(&path, i, "no pursuers".into()));
            }
            let positions: Vec<Vec2> = c.pursuers.iter().map(v).collect();
            let mut mem = EvaderMemory {
                zigzag_count: 0,
                zigzag_direction: Vec2::zeros(),
                slip: c.slip_flag != 0,
                last_slip_direction: v(&c.last_slip_direction),
                heading: v(&c.evader_heading),
            };
            let d = evader_decision(
                &arena,
                &positions,
                v(&c.evader),
                env.evader_speed,
                env.pursuer_speed,
                &mut mem,
                &mut rng,
            );
            let mut worst = Worst::new();
            worst.flag("zigzag", d.zigzag, false);
            worst.vec("velocity", d.velocity, &c.velocity);
            worst.flag("new_slip_flag", mem.slip, c.new_slip_flag != 0);
            worst.flag("wall_following", d.wall_following, c.wall_following != 0);
            worst.vec(
                "new_last_slip_direction",
                mem.last_slip_direction,
                &c.new_last_slip_direction,
            );
            worst.num(
                || "nearest_obstacle_distance".into(),
                d.nearest_obstacle,
                c.nearest_obstacle_distance,
            );
            judge(&mut report, "evader.json", i, worst, TOL_F64);
        }
    }

    let path = dir.join("policy.json");
    if path.exists() {
        any = true;
        match policy {
            None => report.skipped.push("policy.json: needs --policy".into()),
            Some(model) => {
                let cases = load::<PolicyCase>(&path)?.unwrap_or_default();
                let mut by_k: std::collections::BTreeMap<usize, Vec<usize>> = Default::default();
                for (i, c) in cases.iter().enumerate() {
                    let w = c.observation.len();
                    if w < 7
                        || (w - 5) % 2 != 0
                        || c.q.len() != 24
                        || c.attention.len() != (w - 5) / 2
                    {
                        return Err(bad_case(
                            &path,
                            i,
                            format!(
                                "observation of {w} numbers, {} Q-values, {} scores do not fit",
                                c.q.len(),
                                c.attention.len()
                            ),
                        ));
                    }
                    by_k.entry((w - 5) / 2).or_default().push(i);
                }
                for (k, idx) in by_k {
                    let obs: Vec<f32> = idx
                        .iter()
                        .flat_map(|&i| cases[i].observation.iter().map(|&x| x as f32))
                        .collect();
                    let (q, att) = model.infer(k, &obs)?;
                    for (row, &i) in idx.iter().enumerate() {
                        let mut worst = Worst::new();
                        for (j, &want) in cases[i].q.iter().enumerate() {
                            worst.num(|| format!("q[{j}]"), q[row * 24 + j] as f64, want);
                        }
                        for (j, &want) in cases[i].attention.iter().enumerate() {
                            worst.num(|| format!("attention[{j}]"), att[row * k + j] as f64, want);
                        }
                        judge(&mut report, "policy.json", i, worst, TOL_NET);
                    }
                }
            }
        }
    }
    if !any {
        return Err(ConformanceError::Empty { dir: dir.into() });
    }
    Ok(report)
}
