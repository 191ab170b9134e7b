//! Sweeps: the paper's learning experiments as algorithms × seeds over one `[train]` base,
//! run on this machine (`local`) or on a Slurm cluster (`slurm`), and the paper's tables
//! from their run directories (`report`).
//!
//! Owns: the sweep file, the sweep directory's layout, each cell's state as its run
//! directory shows it. Must not touch: training itself (every cell is an ordinary
//! `dacoop train` run in its own process, resumable as any), scheduling (Slurm schedules;
//! the local engine only runs J processes at a time).
//!
//! A sweep directory:
//!
//! ```text
//! DIR/sweep.toml                 the sweep as run (after overrides); a rerun must agree
//! DIR/cells/<algo>-s<seed>/      one `dacoop train` run directory per cell, and in it
//!     train.toml                 the cell's whole [train] table
//!     train.log                  the trainer's stderr, every attempt appended
//!     summary.json               the trainer's --json summary of its last finished attempt
//!     exit                       the last attempt's exit code (absent while one runs)
//! DIR/slurm/array-N.sbatch       each submission's job-array script
//! DIR/slurm/jobs                 the submitted job ids, one a line
//! ```

pub mod local;
pub mod report;
pub mod slurm;
pub mod stats;

use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};

use crate::train::{read_curve_csv, Algo, TrainConfig};

/// The `[sweep]` table.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SweepTable {
    /// The algorithms, by their `--algo` names.
    pub algos: Vec<Algo>,
    /// The seeds: a list, or a count `n` for seeds 1 to n.
    pub seeds: Seeds,
    /// Validation checkpoints per run, evenly spaced, the last at the last episode (the
    /// paper's nine). Sets the cells' `validate_every`.
    #[serde(default = "nine")]
    pub checkpoints: usize,
}

fn nine() -> usize {
    9
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(untagged)]
pub enum Seeds {
    Count(u64),
    List(Vec<u64>),
}

impl Seeds {
    pub fn list(&self) -> Vec<u64> {
        match self {
            Seeds::Count(n) => (1..=*n).collect(),
            Seeds::List(l) => l.clone(),
        }
    }
}

/// A sweep: algorithms × seeds, each cell the `[train]` base with its algorithm, seed and
/// checkpoint spacing.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Sweep {
    pub sweep: SweepTable,
    pub train: TrainConfig,
}

/// What the command line changes in a sweep file.
#[derive(Debug, Clone, Default)]
pub struct Overrides {
    pub algos: Option<Vec<Algo>>,
    pub seeds: Option<Vec<u64>>,
    pub episodes: Option<usize>,
}

/// Keys of `[train]` that a sweep sets per cell, and where to set them instead.
const CELL_KEYS: [(&str, &str); 3] = [
    ("algo", "[sweep] algos"),
    ("seed", "[sweep] seeds"),
    ("validate_every", "[sweep] checkpoints"),
];

impl Sweep {
    /// Reads a sweep file and applies the overrides; every error names the file and what
    /// is wrong in it.
    pub fn load(path: &Path, o: &Overrides) -> Result<Sweep, String> {
        let text = std::fs::read_to_string(path)
            .map_err(|e| format!("cannot read {}: {e}", path.display()))?;
        Self::parse(&text, o).map_err(|e| format!("{}: {e}", path.display()))
    }

    pub fn parse(text: &str, o: &Overrides) -> Result<Sweep, String> {
        let raw: toml::Table = toml::from_str(text).map_err(|e| e.message().to_string())?;
        if let Some(train) = raw.get("train").and_then(|t| t.as_table()) {
            for (key, instead) in CELL_KEYS {
                if train.contains_key(key) {
                    return Err(format!(
                        "train.{key}: a sweep sets it per cell; use {instead}"
                    ));
                }
            }
        }
        let mut s: Sweep = toml::from_str(text).map_err(|e| e.message().to_string())?;
        if let Some(a) = &o.algos {
            s.sweep.algos = a.clone();
        }
        if let Some(seeds) = &o.seeds {
            s.sweep.seeds = Seeds::List(seeds.clone());
        }
        if let Some(e) = o.episodes {
            s.train.episodes = e;
        }
        s.check()?;
        Ok(s)
    }

    /// Checks the sweep as a whole and every cell's config.
    pub fn check(&self) -> Result<(), String> {
        if self.sweep.algos.is_empty() {
            return Err("sweep.algos is empty: name at least one algorithm".into());
        }
        let seeds = self.sweep.seeds.list();
        if seeds.is_empty() {
            return Err("sweep.seeds: there must be at least one seed".into());
        }
        for (i, a) in self.sweep.algos.iter().enumerate() {
            if self.sweep.algos[..i].contains(a) {
                return Err(format!("sweep.algos names {} twice", a.name()));
            }
        }
        for (i, s) in seeds.iter().enumerate() {
            if seeds[..i].contains(s) {
                return Err(format!("sweep.seeds names seed {s} twice"));
            }
        }
        if self.sweep.checkpoints == 0 {
            return Err("sweep.checkpoints must be at least 1".into());
        }
        if self.sweep.checkpoints > self.train.episodes {
            return Err(format!(
                "sweep.checkpoints = {} is more than the {} episodes of a run",
                self.sweep.checkpoints, self.train.episodes
            ));
        }
        for c in self.cells() {
            c.config
                .check()
                .map_err(|e| format!("cell {}: {e}", c.name))?;
        }
        // Every cell would fail on an arena that does not load: say so before any runs.
        crate::arena::Arena::load(&self.train.arena)
            .map_err(|e| format!("train.arena = {:?}: {e}", self.train.arena))?;
        Ok(())
    }

    /// Episodes between checkpoints: the run's episodes in `checkpoints` steps, rounded up
    /// (the last checkpoint is the last episode's).
    pub fn validate_every(&self) -> usize {
        self.train.episodes.div_ceil(self.sweep.checkpoints).max(1)
    }

    /// The cells, algorithm-major, in a fixed order (a Slurm array task's index).
    pub fn cells(&self) -> Vec<Cell> {
        let every = self.validate_every();
        let mut cells = Vec::new();
        for &algo in &self.sweep.algos {
            for seed in self.sweep.seeds.list() {
                let config = TrainConfig {
                    algo,
                    seed,
                    validate_every: every,
                    ..self.train.clone()
                };
                cells.push(Cell {
                    name: format!("{}-s{seed}", algo.name()),
                    algo,
                    seed,
                    config,
                });
            }
        }
        cells
    }

    /// The sweep as a file: the `[train]` base without the keys each cell sets.
    pub fn to_toml(&self) -> String {
        let mut t = toml::Table::try_from(self).expect("a sweep serialises");
        if let Some(train) = t.get_mut("train").and_then(|v| v.as_table_mut()) {
            for (key, _) in CELL_KEYS {
                train.remove(key);
            }
        }
        toml::to_string(&t).expect("a table serialises")
    }
}

/// One run of a sweep.
#[derive(Debug, Clone, PartialEq)]
pub struct Cell {
    pub name: String,
    pub algo: Algo,
    pub seed: u64,
    pub config: TrainConfig,
}

/// A sweep directory.
#[derive(Debug, Clone)]
pub struct SweepDir {
    pub root: PathBuf,
}

impl SweepDir {
    pub fn new(root: &Path) -> SweepDir {
        SweepDir {
            root: root.to_path_buf(),
        }
    }
    pub fn sweep_file(&self) -> PathBuf {
        self.root.join("sweep.toml")
    }
    pub fn cell(&self, name: &str) -> PathBuf {
        self.root.join("cells").join(name)
    }
    pub fn slurm(&self) -> PathBuf {
        self.root.join("slurm")
    }

    /// The sweep this directory holds.
    pub fn load(&self) -> Result<Sweep, String> {
        let f = self.sweep_file();
        if !f.exists() {
            return Err(format!(
                "{} is not a sweep directory (no sweep.toml): run `dacoop sweep run` into it first",
                self.root.display()
            ));
        }
        Sweep::load(&f, &Overrides::default())
    }

    /// Writes the sweep and every cell's `train.toml`. A directory that already holds a
    /// sweep must hold this one (the cells go on from their checkpoints); the error names
    /// the first difference.
    pub fn prepare(&self, s: &Sweep) -> Result<(), String> {
        let f = self.sweep_file();
        if f.exists() {
            let old = self.load()?;
            if old != *s {
                return Err(format!(
                    "{} holds another sweep ({}); choose another --out, or run the sweep it holds",
                    self.root.display(),
                    difference(&old, s)
                ));
            }
        }
        let io = |p: &Path, e: std::io::Error| format!("cannot write {}: {e}", p.display());
        std::fs::create_dir_all(&self.root).map_err(|e| io(&self.root, e))?;
        for c in s.cells() {
            let dir = self.cell(&c.name);
            std::fs::create_dir_all(&dir).map_err(|e| io(&dir, e))?;
            let t = dir.join("train.toml");
            let text = toml::to_string(&TrainFile {
                train: c.config.clone(),
            })
            .map_err(|e| e.to_string())?;
            write_atomic(&t, &text).map_err(|e| io(&t, e))?;
        }
        write_atomic(&f, &s.to_toml()).map_err(|e| io(&f, e))
    }

    /// Where each cell is, as its run directory shows it.
    pub fn progress(&self, c: &Cell) -> CellProgress {
        let dir = self.cell(&c.name);
        let rows = read_curve_csv(&dir.join("curve.csv")).unwrap_or_default();
        let episodes = rows.last().map_or(0, |r| r.episode);
        let done = episodes >= c.config.episodes && dir.join("policy.onnx").exists();
        let exit = std::fs::read_to_string(dir.join("exit"))
            .ok()
            .and_then(|s| s.trim().parse::<i32>().ok());
        let state = if done {
            CellState::Done
        } else if let Some(code) = exit.filter(|&c| c != 0) {
            CellState::Failed { code }
        } else if dir.join("checkpoint.safetensors").exists() {
            CellState::Partial
        } else {
            CellState::NotStarted
        };
        CellProgress {
            state,
            episodes,
            of: c.config.episodes,
            last_val_success: rows.last().map(|r| r.val_success),
        }
    }

    /// The last `n` lines of a cell's log (for a failed cell's report).
    pub fn log_tail(&self, c: &Cell, n: usize) -> Vec<String> {
        let text =
            std::fs::read_to_string(self.cell(&c.name).join("train.log")).unwrap_or_default();
        let lines: Vec<&str> = text
            .lines()
            .map(|l| l.rsplit('\r').next().unwrap_or(l))
            .filter(|l| !l.trim().is_empty())
            .collect();
        lines[lines.len().saturating_sub(n)..]
            .iter()
            .map(|s| s.to_string())
            .collect()
    }
}

#[derive(Serialize)]
struct TrainFile {
    train: TrainConfig,
}

/// A cell as its run directory shows it.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(tag = "state", rename_all = "snake_case")]
pub enum CellState {
    NotStarted,
    /// Has a checkpoint and no failed exit: running, or interrupted (and resumable).
    Partial,
    Done,
    /// The last attempt exited with this code.
    Failed {
        code: i32,
    },
}

#[derive(Debug, Clone, Serialize)]
pub struct CellProgress {
    #[serde(flatten)]
    pub state: CellState,
    /// Episodes up to the last checkpoint.
    pub episodes: usize,
    pub of: usize,
    pub last_val_success: Option<f64>,
}

/// The first key where two sweeps differ, for an error.
fn difference(a: &Sweep, b: &Sweep) -> String {
    if a.sweep != b.sweep {
        let (x, y) = (
            toml::to_string(&a.sweep).unwrap_or_default(),
            toml::to_string(&b.sweep).unwrap_or_default(),
        );
        for (l, r) in x.lines().zip(y.lines()) {
            if l != r {
                return format!("[sweep] {l} there, {r} here");
            }
        }
        return "[sweep] differs".into();
    }
    crate::train::config::first_difference(&a.train, &b.train)
        .map_or_else(|| "[train] differs".into(), |d| format!("train.{d}"))
}

/// Writes `text` to a temporary file beside `path` and renames it over `path`.
pub fn write_atomic(path: &Path, text: &str) -> std::io::Result<()> {
    let tmp = path.with_extension("tmp");
    std::fs::write(&tmp, text)?;
    std::fs::rename(&tmp, path)
}

#[cfg(test)]
mod tests {
    use super::*;

    const FILE: &str = r#"
[sweep]
algos = ["dacoop-a", "me"]
seeds = 2
[train]
episodes = 90
memory = 5000
"#;

    #[test]
    fn cells_are_algorithms_by_seeds_with_nine_checkpoints() {
        let s = Sweep::parse(FILE, &Overrides::default()).unwrap();
        let cells = s.cells();
        let names: Vec<&str> = cells.iter().map(|c| c.name.as_str()).collect();
        assert_eq!(names, ["dacoop-a-s1", "dacoop-a-s2", "me-s1", "me-s2"]);
        assert!(cells.iter().all(|c| c.config.validate_every == 10));
        assert_eq!(cells[3].config.algo, Algo::Me);
        assert_eq!(cells[3].config.seed, 2);
        assert_eq!(cells[3].config.memory, 5000);
        // 4000 episodes in nine: every 445, the last at 4000 — nine checkpoints.
        let paper = Sweep::parse(
            FILE,
            &Overrides {
                episodes: Some(4000),
                ..Overrides::default()
            },
        )
        .unwrap();
        let every = paper.validate_every();
        let points: Vec<usize> = (1..)
            .map(|k| (k * every).min(4000))
            .take_while(|&e| e < 4000)
            .chain([4000])
            .collect();
        assert_eq!(points.len(), 9, "{points:?}");
    }

    #[test]
    fn overrides_replace_the_file() {
        let o = Overrides {
            algos: Some(vec![Algo::NoKl]),
            seeds: Some(vec![7, 9]),
            episodes: Some(18),
        };
        let s = Sweep::parse(FILE, &o).unwrap();
        let names: Vec<String> = s.cells().into_iter().map(|c| c.name).collect();
        assert_eq!(names, ["no-kl-s7", "no-kl-s9"]);
        assert_eq!(s.validate_every(), 2);
    }

    #[test]
    fn bad_sweeps_are_named() {
        let e =
            Sweep::parse(&FILE.replace("\"me\"", "\"dqn\""), &Overrides::default()).unwrap_err();
        assert!(e.contains("dqn"), "{e}");
        let e = Sweep::parse(
            &FILE.replace("seeds = 2", "seeds = 0"),
            &Overrides::default(),
        )
        .unwrap_err();
        assert!(e.contains("seed"), "{e}");
        let e = Sweep::parse(
            &FILE.replace("seeds = 2", "seeds = []"),
            &Overrides::default(),
        )
        .unwrap_err();
        assert!(e.contains("seed"), "{e}");
        let e = Sweep::parse(&format!("{FILE}seed = 3\n"), &Overrides::default()).unwrap_err();
        assert!(
            e.contains("train.seed") && e.contains("[sweep] seeds"),
            "{e}"
        );
        let e = Sweep::parse(&format!("{FILE}gamma = 2.0\n"), &Overrides::default()).unwrap_err();
        assert!(
            e.contains("cell dacoop-a-s1") && e.contains("train.gamma"),
            "{e}"
        );
        let e = Sweep::parse(
            &FILE.replace("seeds = 2", "seeds = [3, 3]"),
            &Overrides::default(),
        )
        .unwrap_err();
        assert!(e.contains("twice"), "{e}");
        let e = Sweep::parse(&format!("{FILE}batchh = 2\n"), &Overrides::default()).unwrap_err();
        assert!(e.contains("batchh"), "{e}");
    }

    #[test]
    fn a_directory_holds_one_sweep() {
        let dir = tempfile::tempdir().unwrap();
        let d = SweepDir::new(dir.path());
        let s = Sweep::parse(FILE, &Overrides::default()).unwrap();
        d.prepare(&s).unwrap();
        d.prepare(&s).unwrap();
        let back = TrainConfig::load(&d.cell("me-s2").join("train.toml")).unwrap();
        assert_eq!(back, s.cells()[3].config);
        assert_eq!(d.load().unwrap(), s);
        let other = Sweep::parse(
            &FILE.replace("memory = 5000", "memory = 6000"),
            &Overrides::default(),
        )
        .unwrap();
        let e = d.prepare(&other).unwrap_err();
        assert!(e.contains("memory"), "{e}");
        assert_eq!(d.progress(&s.cells()[0]).state, CellState::NotStarted);
    }
}
