//! The paper's tables from a sweep's run directories.
//!
//! - TABLE AUC, per algorithm over its finished seeds (mean ± sample standard deviation):
//!   AUC, the mean validation success over the run's checkpoints (`curve.csv`'s rows: the
//!   paper's nine); MSR, the best of them; CRTP, the share of training episodes with a
//!   collision (`train_collision_rate`, weighted by the episodes each row covers).
//! - The learning curves: validation success at each checkpoint, mean over seeds with
//!   its 95 % interval (Student's t).
//! - TABLE kl, from `episodes.csv`: ∇D_j and ∇R_j by first-order forward difference of
//!   the per-episode attention KL and return; for each c_grad, the points with
//!   ∇D_j > c_grad, counted per algorithm (all its seeds), and Pearson(∇D, ∇R) over them
//!   with its two-sided p-value, per algorithm and over DACOOP-A and No-KL together.
//!
//! Only finished cells are averaged; the others are named with their state (and a failed
//! one with its log's last lines).

use std::collections::BTreeMap;
use std::path::Path;

use serde::Serialize;

use super::stats::{ci95_half, mean, pearson, std};
use super::{CellState, SweepDir};
use crate::train::{read_curve_csv, read_episodes_csv, Algo, CurveRow};

/// The paper's TABLE AUC: (AUC, MSR, CRTP), each (mean, std).
pub fn paper_auc(a: Algo) -> [(f64, f64); 3] {
    match a {
        Algo::DacoopA => [(0.57, 0.03), (0.87, 0.03), (0.32, 0.01)],
        Algo::Dacoop => [(0.51, 0.05), (0.81, 0.02), (0.35, 0.02)],
        Algo::Me => [(0.47, 0.02), (0.86, 0.02), (0.48, 0.01)],
        Algo::D3qnAtt => [(0.48, 0.03), (0.87, 0.03), (0.47, 0.01)],
        Algo::DacoopAtt => [(0.54, 0.05), (0.85, 0.04), (0.33, 0.03)],
        Algo::NoKl => [(0.48, 0.04), (0.80, 0.06), (0.35, 0.01)],
        Algo::Maac => [(0.18, 0.06), (0.52, 0.13), (0.73, 0.04)],
    }
}

/// The paper's TABLE kl thresholds, and per threshold its Pearson r, p-value and the
/// counts of No-KL and DACOOP-A.
pub const C_GRAD: [f64; 4] = [1e-5, 3e-5, 5e-5, 7e-5];
pub const PAPER_KL: [(f64, f64, usize, usize); 4] = [
    (-0.33, 1e-19, 195, 149),
    (-0.43, 5e-6, 22, 20),
    (-0.46, 1e-3, 14, 6),
    (-0.50, 0.01, 9, 3),
];

#[derive(Debug, Clone, Copy, Serialize, PartialEq)]
pub struct MeanStd {
    pub mean: f64,
    /// NaN (null in JSON) for one seed.
    pub std: f64,
}

impl MeanStd {
    fn of(x: &[f64]) -> MeanStd {
        MeanStd {
            mean: mean(x),
            std: std(x),
        }
    }
}

/// One cell's results (finished cells only have values).
#[derive(Debug, Clone, Serialize)]
pub struct CellResult {
    pub name: String,
    pub algo: &'static str,
    pub seed: u64,
    #[serde(flatten)]
    pub state: CellState,
    pub episodes: usize,
    pub of: usize,
    pub auc: Option<f64>,
    pub msr: Option<f64>,
    pub crtp: Option<f64>,
    /// A failed cell's last log lines.
    #[serde(skip_serializing_if = "Vec::is_empty")]
    pub log_tail: Vec<String>,
}

#[derive(Debug, Clone, Serialize)]
pub struct AlgoRow {
    pub algo: &'static str,
    /// Seeds averaged (finished cells).
    pub seeds: usize,
    pub auc: MeanStd,
    pub msr: MeanStd,
    pub crtp: MeanStd,
    pub paper: PaperRow,
}

#[derive(Debug, Clone, Serialize)]
pub struct PaperRow {
    pub auc: MeanStd,
    pub msr: MeanStd,
    pub crtp: MeanStd,
}

#[derive(Debug, Clone, Serialize)]
pub struct CurvePoint {
    pub episode: usize,
    pub mean: f64,
    pub ci95: f64,
    pub seeds: usize,
}

#[derive(Debug, Clone, Serialize)]
pub struct KlCell {
    pub algo: String,
    /// Points with ∇D > c_grad over all finished seeds.
    pub points: usize,
    pub pearson: Option<f64>,
    pub p_value: Option<f64>,
}

#[derive(Debug, Clone, Serialize)]
pub struct KlRow {
    /// The reading of R_j: the moving mean of the last `window` episodes' returns (1: the
    /// episode's own).
    pub window: usize,
    pub c_grad: f64,
    pub by_algo: Vec<KlCell>,
    pub paper_pearson: f64,
    pub paper_p_value: f64,
    pub paper_points_no_kl: usize,
    pub paper_points_dacoop_a: usize,
}

#[derive(Debug, Clone, Serialize)]
pub struct Report {
    pub dir: String,
    pub cells: Vec<CellResult>,
    pub table: Vec<AlgoRow>,
    pub curves: BTreeMap<&'static str, Vec<CurvePoint>>,
    /// TABLE kl for every window of [`DEFAULT_KL_WINDOWS`] (or those asked for), window
    /// by window, threshold by threshold.
    pub kl: Vec<KlRow>,
    /// Cells not averaged in, with their state.
    pub incomplete: Vec<String>,
    /// The paper's orderings, checked on the means, where the sweep has both sides.
    pub claims: Vec<Claim>,
}

/// One of the paper's statements about TABLE AUC, and whether this sweep's means agree.
#[derive(Debug, Clone, Serialize)]
pub struct Claim {
    pub claim: String,
    pub holds: bool,
}

/// The readings of R_j that `sweep report` gives TABLE kl for by default: R_j the moving
/// mean of the last w episodes' returns.
pub const DEFAULT_KL_WINDOWS: [usize; 4] = [1, 10, 50, 100];

/// The paper's orderings (§ V-B) that a sweep can test: DACOOP-A's AUC above every other
/// algorithm's, the APF-based algorithms' CRTP below the heading-action ones' (ME,
/// D3QN-att, MAAC), and MAAC's AUC below every other's.
fn claims(table: &[AlgoRow]) -> Vec<Claim> {
    let done: Vec<&AlgoRow> = table.iter().filter(|r| r.seeds > 0).collect();
    let mut out = Vec::new();
    if let Some(a) = done.iter().find(|r| r.algo == Algo::DacoopA.name()) {
        for o in done.iter().filter(|r| r.algo != a.algo) {
            out.push(Claim {
                claim: format!(
                    "AUC: dacoop-a ({:.3}) above {} ({:.3})",
                    a.auc.mean, o.algo, o.auc.mean
                ),
                holds: a.auc.mean > o.auc.mean,
            });
        }
    }
    let heading = |name: &str| {
        [Algo::Me, Algo::D3qnAtt, Algo::Maac]
            .iter()
            .any(|a| a.name() == name)
    };
    for apf in done.iter().filter(|r| !heading(r.algo)) {
        for h in done.iter().filter(|r| heading(r.algo)) {
            out.push(Claim {
                claim: format!(
                    "CRTP: {} ({:.3}) below {} ({:.3})",
                    apf.algo, apf.crtp.mean, h.algo, h.crtp.mean
                ),
                holds: apf.crtp.mean < h.crtp.mean,
            });
        }
    }
    if let Some(m) = done.iter().find(|r| r.algo == Algo::Maac.name()) {
        for o in done.iter().filter(|r| r.algo != m.algo) {
            out.push(Claim {
                claim: format!(
                    "AUC: maac ({:.3}) below {} ({:.3})",
                    m.auc.mean, o.algo, o.auc.mean
                ),
                holds: m.auc.mean < o.auc.mean,
            });
        }
    }
    out
}

/// AUC, MSR and CRTP of one learning curve.
pub fn curve_metrics(rows: &[CurveRow]) -> (f64, f64, f64) {
    let vals: Vec<f64> = rows.iter().map(|r| r.val_success).collect();
    let auc = mean(&vals);
    let msr = vals.iter().cloned().fold(f64::NAN, f64::max);
    let (mut weighted, mut n, mut prev) = (0.0, 0usize, 0usize);
    for r in rows {
        let k = r.episode.saturating_sub(prev);
        weighted += r.train_collision_rate * k as f64;
        n += k;
        prev = r.episode;
    }
    let crtp = if n > 0 { weighted / n as f64 } else { f64::NAN };
    (auc, msr, crtp)
}

/// (∇D_j, ∇R_j) of one run's episode log: forward differences of consecutive episodes
/// that both had learning steps, R_j read as the moving mean of the returns of the last
/// `window` episodes (j's own and those before it; fewer at the start of the log).
pub fn kl_gradients(dir: &Path, window: usize) -> Result<Vec<(f64, f64)>, String> {
    let rows = read_episodes_csv(&dir.join("episodes.csv")).map_err(|e| e.to_string())?;
    let w = window.max(1);
    let mut smooth = Vec::with_capacity(rows.len());
    let mut sum = 0.0;
    for (j, r) in rows.iter().enumerate() {
        sum += r.train_return;
        if j >= w {
            sum -= rows[j - w].train_return;
        }
        smooth.push(sum / (j + 1).min(w) as f64);
    }
    Ok((1..rows.len())
        .filter(|&j| {
            let (a, b) = (&rows[j - 1], &rows[j]);
            b.episode == a.episode + 1 && a.kl.is_finite() && b.kl.is_finite()
        })
        .map(|j| (rows[j].kl - rows[j - 1].kl, smooth[j] - smooth[j - 1]))
        .collect())
}

/// The report of the sweep in `dir`, TABLE kl for each of `kl_windows` (see
/// [`kl_gradients`]).
pub fn report(dir: &SweepDir, kl_windows: &[usize]) -> Result<Report, String> {
    if let Some(w) = kl_windows.iter().find(|&&w| w == 0) {
        return Err(format!("--kl-windows: {w}: a window is at least 1 episode"));
    }
    let sweep = dir.load()?;
    let mut cells = Vec::new();
    let mut curves_of: BTreeMap<Algo, Vec<Vec<CurveRow>>> = BTreeMap::new();
    // Per window, per algorithm.
    let mut grads_of: Vec<BTreeMap<Algo, Vec<(f64, f64)>>> =
        vec![BTreeMap::new(); kl_windows.len()];
    let mut incomplete = Vec::new();
    for c in sweep.cells() {
        let p = dir.progress(&c);
        let cdir = dir.cell(&c.name);
        let mut r = CellResult {
            name: c.name.clone(),
            algo: c.algo.name(),
            seed: c.seed,
            state: p.state,
            episodes: p.episodes,
            of: p.of,
            auc: None,
            msr: None,
            crtp: None,
            log_tail: Vec::new(),
        };
        match p.state {
            CellState::Done => {
                let rows = read_curve_csv(&cdir.join("curve.csv")).map_err(|e| e.to_string())?;
                let (auc, msr, crtp) = curve_metrics(&rows);
                (r.auc, r.msr, r.crtp) = (Some(auc), Some(msr), Some(crtp));
                curves_of.entry(c.algo).or_default().push(rows);
                if !c.algo.mean_embedding() {
                    for (&w, by_algo) in kl_windows.iter().zip(grads_of.iter_mut()) {
                        // A run without the log (trained before it existed) adds no points.
                        if let Ok(g) = kl_gradients(&cdir, w) {
                            by_algo.entry(c.algo).or_default().extend(g);
                        }
                    }
                }
            }
            CellState::Failed { code } => {
                r.log_tail = dir.log_tail(&c, 6);
                incomplete.push(format!("{} failed (exit {code})", c.name));
            }
            CellState::Partial => incomplete.push(format!(
                "{} running or interrupted at episode {} of {}",
                c.name, p.episodes, p.of
            )),
            CellState::NotStarted => incomplete.push(format!("{} not started", c.name)),
        }
        cells.push(r);
    }
    let mut table = Vec::new();
    let mut curves = BTreeMap::new();
    for &algo in &sweep.sweep.algos {
        let done: Vec<&CellResult> = cells
            .iter()
            .filter(|r| r.algo == algo.name() && r.state == CellState::Done)
            .collect();
        let pick = |f: fn(&CellResult) -> Option<f64>| -> Vec<f64> {
            done.iter().filter_map(|r| f(r)).collect()
        };
        let p = paper_auc(algo);
        let ms = |(mean, std): (f64, f64)| MeanStd { mean, std };
        table.push(AlgoRow {
            algo: algo.name(),
            seeds: done.len(),
            auc: MeanStd::of(&pick(|r| r.auc)),
            msr: MeanStd::of(&pick(|r| r.msr)),
            crtp: MeanStd::of(&pick(|r| r.crtp)),
            paper: PaperRow {
                auc: ms(p[0]),
                msr: ms(p[1]),
                crtp: ms(p[2]),
            },
        });
        let runs = curves_of.get(&algo).cloned().unwrap_or_default();
        let mut by_episode: BTreeMap<usize, Vec<f64>> = BTreeMap::new();
        for rows in &runs {
            for r in rows {
                by_episode.entry(r.episode).or_default().push(r.val_success);
            }
        }
        curves.insert(
            algo.name(),
            by_episode
                .into_iter()
                .map(|(episode, v)| CurvePoint {
                    episode,
                    mean: mean(&v),
                    ci95: ci95_half(&v),
                    seeds: v.len(),
                })
                .collect(),
        );
    }
    let mut kl = Vec::new();
    for (&window, grads_of) in kl_windows.iter().zip(&grads_of) {
        kl.extend(kl_rows(window, grads_of));
    }
    Ok(Report {
        dir: dir.root.display().to_string(),
        cells,
        claims: claims(&table),
        table,
        curves,
        kl,
        incomplete,
    })
}

/// TABLE kl's rows, one per threshold, of one reading of R_j.
fn kl_rows(window: usize, grads_of: &BTreeMap<Algo, Vec<(f64, f64)>>) -> Vec<KlRow> {
    let mut kl = Vec::new();
    for (i, &c) in C_GRAD.iter().enumerate() {
        let above = |g: &[(f64, f64)]| -> (Vec<f64>, Vec<f64>) {
            g.iter()
                .filter(|(d, _)| *d > c)
                .map(|&(d, r)| (d, r))
                .unzip()
        };
        let mut by_algo = Vec::new();
        let mut both = (Vec::new(), Vec::new());
        for (algo, g) in grads_of {
            let (d, r) = above(g);
            let pr = pearson(&d, &r);
            if matches!(algo, Algo::DacoopA | Algo::NoKl) {
                both.0.extend(&d);
                both.1.extend(&r);
            }
            by_algo.push(KlCell {
                algo: algo.name().into(),
                points: d.len(),
                pearson: pr.map(|p| p.0),
                p_value: pr.map(|p| p.1),
            });
        }
        if grads_of.contains_key(&Algo::DacoopA) && grads_of.contains_key(&Algo::NoKl) {
            let pr = pearson(&both.0, &both.1);
            by_algo.push(KlCell {
                algo: "dacoop-a + no-kl".into(),
                points: both.0.len(),
                pearson: pr.map(|p| p.0),
                p_value: pr.map(|p| p.1),
            });
        }
        let p = PAPER_KL[i];
        kl.push(KlRow {
            window,
            c_grad: c,
            by_algo,
            paper_pearson: p.0,
            paper_p_value: p.1,
            paper_points_no_kl: p.2,
            paper_points_dacoop_a: p.3,
        });
    }
    kl
}

fn ms(m: MeanStd) -> String {
    if m.mean.is_nan() {
        "—".into()
    } else if m.std.is_nan() {
        format!("{:.2}", m.mean)
    } else {
        format!("{:.2} ± {:.2}", m.mean, m.std)
    }
}

fn opt(x: Option<f64>, digits: usize) -> String {
    x.map_or_else(|| "—".into(), |v| format!("{v:.digits$}"))
}

impl Report {
    /// The tables as text.
    pub fn text(&self) -> String {
        let done = self
            .cells
            .iter()
            .filter(|c| c.state == CellState::Done)
            .count();
        let mut s = format!(
            "sweep {}: {} cells, {done} finished\n\n",
            self.dir,
            self.cells.len()
        );
        s += "TABLE AUC (mean ± std over finished seeds; the paper's beside)\n";
        s += &format!(
            "{:<11} {:>5}  {:<13} {:<13} {:<13}  {:<13} {:<13} {:<13}\n",
            "algorithm", "seeds", "AUC", "MSR", "CRTP", "paper AUC", "paper MSR", "paper CRTP"
        );
        for r in &self.table {
            s += &format!(
                "{:<11} {:>5}  {:<13} {:<13} {:<13}  {:<13} {:<13} {:<13}\n",
                r.algo,
                r.seeds,
                ms(r.auc),
                ms(r.msr),
                ms(r.crtp),
                ms(r.paper.auc),
                ms(r.paper.msr),
                ms(r.paper.crtp)
            );
        }
        if !self.claims.is_empty() {
            s += "\nthe paper's orderings, on these means:\n";
            for c in &self.claims {
                s += &format!("  {:<5} {}\n", if c.holds { "yes" } else { "NO" }, c.claim);
            }
        }
        s += "\ncells\n";
        for c in &self.cells {
            let state = match c.state {
                CellState::Done => "done".to_string(),
                CellState::Partial => "partial".into(),
                CellState::NotStarted => "not started".into(),
                CellState::Failed { code } => format!("failed ({code})"),
            };
            s += &format!(
                "  {:<16} {:<12} {:>6}/{:<6} AUC {:<6} MSR {:<6} CRTP {}\n",
                c.name,
                state,
                c.episodes,
                c.of,
                opt(c.auc, 3),
                opt(c.msr, 3),
                opt(c.crtp, 3)
            );
            for l in &c.log_tail {
                s += &format!("      | {l}\n");
            }
        }
        if !self.kl.is_empty() && self.kl.iter().any(|k| !k.by_algo.is_empty()) {
            s += "\nTABLE kl (points with ∇D > c_grad; Pearson(∇D, ∇R) and p over them; R_j \
                  the moving mean of the returns of the last w episodes)\n";
            for (i, k) in self.kl.iter().enumerate() {
                if i == 0 || self.kl[i - 1].window != k.window {
                    s += &format!("  w = {}\n", k.window);
                }
                s += &format!(
                    "  c_grad {:.0e}: paper r {:.2} (p {:.0e}), points no-kl {} / dacoop-a {}\n",
                    k.c_grad,
                    k.paper_pearson,
                    k.paper_p_value,
                    k.paper_points_no_kl,
                    k.paper_points_dacoop_a
                );
                for a in &k.by_algo {
                    s += &format!(
                        "    {:<18} points {:>6}  r {:<7} p {}\n",
                        a.algo,
                        a.points,
                        opt(a.pearson, 3),
                        a.p_value.map_or_else(|| "—".into(), |p| format!("{p:.1e}"))
                    );
                }
            }
        }
        if !self.incomplete.is_empty() {
            s += "\nnot averaged in:\n";
            for i in &self.incomplete {
                s += &format!("  {i}\n");
            }
        }
        s
    }

    /// TABLE AUC as CSV, one row per algorithm.
    pub fn write_csv(&self, path: &Path) -> Result<(), String> {
        let err = |e: csv::Error| format!("cannot write {}: {e}", path.display());
        let mut w = csv::Writer::from_path(path).map_err(err)?;
        w.write_record([
            "algo",
            "seeds",
            "auc_mean",
            "auc_std",
            "msr_mean",
            "msr_std",
            "crtp_mean",
            "crtp_std",
            "paper_auc",
            "paper_msr",
            "paper_crtp",
        ])
        .map_err(err)?;
        let f = |x: f64| format!("{x:.4}");
        for r in &self.table {
            w.write_record([
                r.algo.to_string(),
                r.seeds.to_string(),
                f(r.auc.mean),
                f(r.auc.std),
                f(r.msr.mean),
                f(r.msr.std),
                f(r.crtp.mean),
                f(r.crtp.std),
                f(r.paper.auc.mean),
                f(r.paper.msr.mean),
                f(r.paper.crtp.mean),
            ])
            .map_err(err)?;
        }
        w.flush()
            .map_err(|e| format!("cannot write {}: {e}", path.display()))
    }

    /// The learning curves with their 95 % intervals, one colour per algorithm.
    pub fn plot(&self, path: &Path) -> Result<(), String> {
        let bands = self
            .curves
            .iter()
            .map(|(algo, pts)| crate::plot::Band {
                label: algo.to_string(),
                points: pts
                    .iter()
                    .map(|p| {
                        let h = if p.ci95.is_finite() { p.ci95 } else { 0.0 };
                        (p.episode as f64, p.mean, p.mean - h, p.mean + h)
                    })
                    .collect(),
            })
            .collect::<Vec<_>>();
        crate::plot::bands(
            path,
            "episode",
            "validation success",
            "learning curves (mean over seeds, 95 % interval)",
            &bands,
            900,
            560,
        )
        .map_err(|e| e.to_string())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::sweep::{Overrides, Sweep};
    use crate::train::episodes::write_episodes_csv;
    use crate::train::{write_curve_csv, EpisodeRow};

    fn row(episode: usize, val: f64, collided: f64) -> CurveRow {
        CurveRow {
            episode,
            env_steps: 0,
            learning_steps: 0,
            epsilon: 0.0,
            wall_s: 0.0,
            train_success: 0.0,
            train_collisions_per_episode: 0.0,
            train_collision_rate: collided,
            train_return: 0.0,
            loss: 0.0,
            val_success: val,
            val_collision: 1.0 - val,
            val_timeout: 0.0,
        }
    }

    fn log(kl: &[f64], ret: &[f64]) -> Vec<EpisodeRow> {
        kl.iter()
            .zip(ret)
            .enumerate()
            .map(|(episode, (&kl, &train_return))| EpisodeRow {
                episode,
                outcome: "timeout".into(),
                steps: 1000,
                collisions: 0,
                train_return,
                learning_steps: if kl.is_nan() { 0 } else { 10 },
                kl,
            })
            .collect()
    }

    #[test]
    fn r_j_is_read_as_a_moving_mean_of_the_returns() {
        let tmp = tempfile::tempdir().unwrap();
        let nan = f64::NAN;
        write_episodes_csv(
            &tmp.path().join("episodes.csv"),
            &log(&[nan, 1e-5, 5e-5, 2e-5, 8e-5], &[0.0, 1.0, -1.0, 2.0, -3.0]),
        )
        .unwrap();
        let close = |a: &[(f64, f64)], b: &[(f64, f64)]| {
            a.len() == b.len()
                && a.iter()
                    .zip(b)
                    .all(|(x, y)| (x.0 - y.0).abs() < 1e-12 && (x.1 - y.1).abs() < 1e-12)
        };
        // w = 1: each episode's own return.
        let g = kl_gradients(tmp.path(), 1).unwrap();
        assert!(
            close(&g, &[(4e-5, -2.0), (-3e-5, 3.0), (6e-5, -5.0)]),
            "{g:?}"
        );
        // w = 2: R = 0, 0.5, 0, 0.5, −0.5 (the first episode alone).
        let g = kl_gradients(tmp.path(), 2).unwrap();
        assert!(
            close(&g, &[(4e-5, -0.5), (-3e-5, 0.5), (6e-5, -1.0)]),
            "{g:?}"
        );
        // w = 10, longer than the log: the mean of everything so far.
        let g = kl_gradients(tmp.path(), 10).unwrap();
        let m = [0.0, 0.5, 0.0, 0.5, -0.2];
        assert!(
            close(
                &g,
                &[
                    (4e-5, m[2] - m[1]),
                    (-3e-5, m[3] - m[2]),
                    (6e-5, m[4] - m[3])
                ]
            ),
            "{g:?}"
        );
    }

    /// Finished cells with known curves and logs, one cell interrupted; the figures are
    /// worked out by hand (AUC, MSR, CRTP, t intervals) and by scipy (Pearson and p).
    #[test]
    fn the_tables_from_known_run_directories() {
        let tmp = tempfile::tempdir().unwrap();
        let dir = SweepDir::new(tmp.path());
        let s = Sweep::parse(
            "[sweep]\nalgos = [\"dacoop-a\", \"me\"]\nseeds = 2\ncheckpoints = 2\n[train]\nepisodes = 20\n",
            &Overrides::default(),
        )
        .unwrap();
        dir.prepare(&s).unwrap();
        let finish = |name: &str, rows: &[CurveRow]| {
            let d = dir.cell(name);
            write_curve_csv(&d.join("curve.csv"), rows).unwrap();
            std::fs::write(d.join("policy.onnx"), b"").unwrap();
        };
        finish("dacoop-a-s1", &[row(10, 0.2, 0.5), row(20, 0.6, 0.3)]);
        finish("dacoop-a-s2", &[row(10, 0.4, 0.7), row(20, 0.8, 0.1)]);
        finish("me-s1", &[row(10, 0.1, 0.9), row(20, 0.3, 0.7)]);
        // me-s2 stopped after its first checkpoint.
        let d = dir.cell("me-s2");
        write_curve_csv(&d.join("curve.csv"), &[row(10, 0.9, 0.0)]).unwrap();
        std::fs::write(d.join("checkpoint.safetensors"), b"").unwrap();
        let nan = f64::NAN;
        write_episodes_csv(
            &dir.cell("dacoop-a-s1").join("episodes.csv"),
            &log(&[nan, 1e-5, 5e-5, 2e-5, 8e-5], &[0.0, 1.0, -1.0, 2.0, -3.0]),
        )
        .unwrap();
        write_episodes_csv(
            &dir.cell("dacoop-a-s2").join("episodes.csv"),
            &log(
                &[1e-5, 3e-5, 7e-5, 7.5e-5, 2e-4],
                &[0.0, -1.0, -3.0, -2.0, -10.0],
            ),
        )
        .unwrap();

        let r = report(&dir, &[1]).unwrap();
        let a = &r.table[0];
        assert_eq!((a.algo, a.seeds), ("dacoop-a", 2));
        let close = |x: f64, y: f64| (x - y).abs() < 1e-9;
        assert!(
            close(a.auc.mean, 0.5) && close(a.auc.std, 0.02f64.sqrt()),
            "{a:?}"
        );
        assert!(
            close(a.msr.mean, 0.7) && close(a.msr.std, 0.02f64.sqrt()),
            "{a:?}"
        );
        assert!(close(a.crtp.mean, 0.4) && close(a.crtp.std, 0.0), "{a:?}");
        // ME: one finished seed (no deviation), the other named, not averaged in.
        let me = &r.table[1];
        assert_eq!(me.seeds, 1);
        assert!(close(me.auc.mean, 0.2) && me.auc.std.is_nan());
        assert!(close(me.crtp.mean, 0.8));
        assert_eq!(r.incomplete.len(), 1);
        assert!(r.incomplete[0].contains("me-s2") && r.incomplete[0].contains("episode 10"));
        // The curve at episode 10: 0.3 ± t(0.975, 1)·s/√2 with s = √0.02.
        let c = &r.curves["dacoop-a"][0];
        assert_eq!((c.episode, c.seeds), (10, 2));
        assert!(
            close(c.mean, 0.3) && (c.ci95 - 12.706 * 0.02f64.sqrt() / 2f64.sqrt()).abs() < 1e-6
        );
        assert_eq!(r.curves["me"].len(), 2, "me-s1's checkpoints only");
        // TABLE kl: ∇D above 1e-5 are 4e-5, 6e-5 (seed 1) and 2e-5, 4e-5, 1.25e-4 (seed 2).
        let points: Vec<usize> = r.kl.iter().map(|k| k.by_algo[0].points).collect();
        assert_eq!(points, [5, 4, 2, 1]);
        let k = &r.kl[0].by_algo[0];
        assert_eq!(k.algo, "dacoop-a");
        // scipy.stats.pearsonr([4e-5, 6e-5, 2e-5, 4e-5, 1.25e-4], [-2, -5, -1, -2, -8]).
        assert!(
            (k.pearson.unwrap() - -0.971_345_794_469_426_9).abs() < 1e-9,
            "{k:?}"
        );
        assert!(
            (k.p_value.unwrap() - 0.005_797_502_092_796_524).abs() < 1e-6,
            "{k:?}"
        );
        assert!(
            r.kl.iter().all(|k| k.by_algo.len() == 1),
            "ME attends to no one"
        );
        // DACOOP-A's AUC 0.5 above ME's 0.2; its CRTP 0.4 below ME's 0.8.
        let claims: Vec<(bool, &str)> = r
            .claims
            .iter()
            .map(|c| (c.holds, c.claim.as_str()))
            .collect();
        assert_eq!(claims.len(), 2, "{claims:?}");
        assert!(claims[0].0 && claims[0].1.starts_with("AUC: dacoop-a (0.500) above me"));
        assert!(claims[1].0 && claims[1].1.starts_with("CRTP: dacoop-a (0.400) below me"));
        let text = r.text();
        assert!(
            text.contains("0.50 ± 0.14") && text.contains("me-s2 running or interrupted"),
            "{text}"
        );
    }
}
