//! Conformance against cases recorded from the authors' environment
//! (`../shared/fixtures/reference`, format in its README): function vectors, whole
//! episodes replayed draw for draw, and the same episodes in closed loop with a policy.
//!
//! Owns: reading those files and comparing the pursuit core (and optionally a policy)
//! case by case. Must not touch: anything but the files it is pointed at.

mod episodes;
mod vectors;

use std::path::{Path, PathBuf};

use serde::Deserialize;

use crate::arena::Arena;
use crate::geom::Vec2;
use crate::policy::{OnnxPolicy, PolicyError};
use crate::pursuit::EnvConfig;

pub use episodes::{ClosedLoop, Disagreement, LoopRun};

/// Tolerance on observations, forces and positions (f64, mm).
pub const TOL_F64: f64 = 1e-6;
/// Tolerance on headings in whole episodes.
pub const TOL_HEADING: f64 = 1e-9;
/// Tolerance on Q-values and attention (f32 network).
pub const TOL_NET: f64 = 1e-4;

/// The files a reference directory may hold, in the order they are checked.
pub const FILES: [&str; 5] = [
    "observation.json",
    "apf.json",
    "evader.json",
    "policy.json",
    "episode.json",
];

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
    #[error("{dir}: none of {} is there", FILES.join(", "))]
    Empty { dir: PathBuf },
    #[error(transparent)]
    Policy(#[from] PolicyError),
}

/// How a failing case differs.
#[derive(Debug, Clone, PartialEq)]
pub enum Mismatch {
    /// A number off by more than its tolerance (infinite for a flag or code that differs).
    Number { difference: f64, tolerance: f64 },
    /// Something that is not a number: a tape that ran out, an outcome, a step count.
    Other(String),
}

/// One failing case.
#[derive(Debug, Clone, PartialEq)]
pub struct Failure {
    pub file: String,
    pub index: usize,
    /// The first step that differs, for whole episodes.
    pub step: Option<u32>,
    /// What differed most, e.g. `force[1].x` or `pursuers[2].y`.
    pub field: String,
    pub mismatch: Mismatch,
    /// What the reference and we had there.
    pub detail: Option<String>,
}

impl std::fmt::Display for Failure {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "{} case {}", self.file, self.index)?;
        if let Some(s) = self.step {
            write!(f, " step {s}")?;
        }
        match &self.mismatch {
            Mismatch::Number {
                difference,
                tolerance,
            } if difference.is_finite() => write!(
                f,
                ": {} differs by {difference:.3e} (tolerance {tolerance:.0e})",
                self.field
            )?,
            Mismatch::Number { .. } => write!(f, ": {} differs", self.field)?,
            Mismatch::Other(what) => write!(f, ": {}: {what}", self.field)?,
        }
        if let Some(d) = &self.detail {
            write!(f, "; {d}")?;
        }
        Ok(())
    }
}

/// The result of a run.
#[derive(Debug, Clone, Default)]
pub struct Report {
    pub passed: usize,
    pub failed: Vec<Failure>,
    /// Files skipped and why (e.g. policy.json without a policy).
    pub skipped: Vec<String>,
    /// Whole episodes replayed with the policy choosing the actions (with `--policy`).
    pub closed_loop: Vec<ClosedLoop>,
}

type P = [f64; 2];

#[derive(Deserialize)]
struct Cases<T> {
    cases: Vec<T>,
}

fn v(p: &P) -> Vec2 {
    Vec2::new(p[0], p[1])
}

/// Tracks the field furthest outside its tolerance in one case (or one step).
struct Worst {
    tolerance: f64,
    field: String,
    diff: f64,
    /// `diff` over its field's tolerance.
    excess: f64,
    field_tolerance: f64,
}

impl Worst {
    fn new(tolerance: f64) -> Worst {
        Worst {
            tolerance,
            field: String::new(),
            diff: 0.0,
            excess: 0.0,
            field_tolerance: tolerance,
        }
    }

    fn num(&mut self, field: impl FnOnce() -> String, got: f64, want: f64) {
        self.num_within(field, got, want, self.tolerance);
    }

    fn num_within(&mut self, field: impl FnOnce() -> String, got: f64, want: f64, tol: f64) {
        let d = if got.is_nan() || want.is_nan() {
            f64::INFINITY
        } else {
            (got - want).abs()
        };
        let excess = d / tol;
        if excess > self.excess || (excess.is_infinite() && self.excess.is_finite()) {
            self.diff = d;
            self.excess = excess;
            self.field_tolerance = tol;
            self.field = field();
        }
    }

    fn vec(&mut self, field: &str, got: Vec2, want: &P) {
        self.vec_within(field, got, want, self.tolerance);
    }

    fn vec_within(&mut self, field: &str, got: Vec2, want: &P, tol: f64) {
        self.num_within(|| format!("{field}.x"), got.x, want[0], tol);
        self.num_within(|| format!("{field}.y"), got.y, want[1], tol);
    }

    /// A flag or code that must agree exactly.
    fn flag<T: std::fmt::Display + PartialEq>(&mut self, field: &str, got: T, want: T) {
        if got != want && self.excess.is_finite() {
            self.diff = f64::INFINITY;
            self.excess = f64::INFINITY;
            self.field = format!("{field} (reference {want}, ours {got})");
        }
    }

    fn failed(&self) -> bool {
        self.excess > 1.0
    }

    fn into_failure(self, file: &str, index: usize, step: Option<u32>) -> Failure {
        Failure {
            file: file.into(),
            index,
            step,
            field: self.field,
            mismatch: Mismatch::Number {
                difference: self.diff,
                tolerance: self.field_tolerance,
            },
            detail: None,
        }
    }
}

/// What every check shares: the reference arena and constants, and the report.
struct Checks {
    arena: Arena,
    env: EnvConfig,
    report: Report,
}

impl Checks {
    /// Counts a case as passed, or records its worst field as the failure.
    fn judge(&mut self, file: &str, index: usize, w: Worst) {
        if w.failed() {
            self.report.failed.push(w.into_failure(file, index, None));
        } else {
            self.report.passed += 1;
        }
    }
}

fn bad_case(path: &Path, index: usize, message: impl Into<String>) -> ConformanceError {
    ConformanceError::Case {
        path: path.into(),
        index,
        message: message.into(),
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

/// Checks every case of every reference file present in `dir`; policy cases and the
/// closed-loop episodes need `policy`.
pub fn run(dir: &Path, policy: Option<&OnnxPolicy>) -> Result<Report, ConformanceError> {
    if !FILES.iter().any(|f| dir.join(f).exists()) {
        return Err(ConformanceError::Empty { dir: dir.into() });
    }
    let mut checks = Checks {
        arena: Arena::training(),
        env: EnvConfig::default(),
        report: Report::default(),
    };
    vectors::observations(&mut checks, &dir.join("observation.json"))?;
    vectors::apf(&mut checks, &dir.join("apf.json"))?;
    vectors::evader(&mut checks, &dir.join("evader.json"))?;
    vectors::policy(&mut checks, &dir.join("policy.json"), policy)?;
    episodes::check(&mut checks, &dir.join("episode.json"), policy)?;
    Ok(checks.report)
}
