//! `dacoop generalise`: the paper's generalisation study (relative performance over team
//! sizes and arenas, and AHD of the embeddings) for several policies.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::process::ExitCode;
use std::sync::Arc;
use std::time::Instant;

use anyhow::{bail, Context};
use clap::Args;

use dacoop::arena::Arena;
use dacoop::generalise::{self, ahd, Entry, Relative, Study, StudyOptions};
use dacoop::policy;
use dacoop::pursuit::CaptureRule;

#[derive(Args)]
pub struct GeneraliseArgs {
    /// The policies: `default`, ONNX files, or `LABEL=SPEC`. Policies sharing a label are
    /// one group (e.g. several seeds of one algorithm); the label defaults to the file
    /// stem.
    #[arg(long, num_args = 1.., required = true)]
    policies: Vec<String>,
    /// Team sizes: `A..B`, or a list `2,3,5`.
    #[arg(long, default_value = "2..10")]
    pursuers: String,
    /// Arenas: built-in names or arena files, comma-separated.
    #[arg(long, default_value = "training,boundary-only,circle")]
    arenas: String,
    /// Episode rules, comma-separated (`reference`, `exempt-captured`, `quorum-K`, …; see
    /// `dacoop validate --help`).
    #[arg(long, default_value = "reference")]
    rule: String,
    /// Validation seeds per cell: seed, seed + 1, ….
    #[arg(long, default_value_t = 1)]
    seeds: u64,
    /// The first seed.
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// Episodes per cell.
    #[arg(long, default_value_t = 1000)]
    episodes: usize,
    /// The training scenario the ratios are taken against: its arena…
    #[arg(long, default_value = "training")]
    baseline_arena: String,
    /// …and its team size.
    #[arg(long, default_value_t = 3)]
    baseline_pursuers: usize,
    /// Also measure each policy's AHD: integrated embeddings of uniform states of the
    /// baseline team size against `--ahd-large`-pursuer states, in the baseline arena.
    #[arg(long)]
    ahd: bool,
    /// States per set for the AHD (docs/experiments.md gives the figure's convergence).
    #[arg(long, default_value_t = 3000)]
    ahd_states: usize,
    /// The larger team of the AHD.
    #[arg(long, default_value_t = 10)]
    ahd_large: usize,
    /// Print one JSON object instead of tables.
    #[arg(long)]
    json: bool,
    /// Draw relative performance over team size, a panel per rule and arena, as a PNG.
    #[arg(long)]
    plot: Option<PathBuf>,
    /// Worker threads (default: all cores).
    #[arg(long)]
    threads: Option<usize>,
}

/// `A..B`, `A..=B` or `a,b,c`.
fn parse_sizes(s: &str) -> anyhow::Result<Vec<usize>> {
    let num = |t: &str| {
        t.trim()
            .parse::<usize>()
            .with_context(|| format!("--pursuers {s:?}: {t:?} is not a team size"))
    };
    let sizes: Vec<usize> = if let Some((a, b)) = s.split_once("..") {
        let (a, b) = (num(a)?, num(b.trim_start_matches('='))?);
        if a > b {
            bail!("--pursuers {s}: the range is empty");
        }
        (a..=b).collect()
    } else {
        s.split(',').map(num).collect::<Result<_, _>>()?
    };
    if let Some(n) = sizes.iter().find(|&&n| !(2..=30).contains(&n)) {
        bail!("--pursuers {s}: {n} pursuers; a team here is 2 to 30");
    }
    Ok(sizes)
}

fn label_of(spec: &str) -> (String, String) {
    if let Some((label, spec)) = spec.split_once('=') {
        return (label.to_string(), spec.to_string());
    }
    let label = Path::new(spec)
        .file_stem()
        .map_or(spec.to_string(), |s| s.to_string_lossy().into_owned());
    (label, spec.to_string())
}

pub fn run(a: GeneraliseArgs) -> anyhow::Result<ExitCode> {
    let seeds = super::shared::episode_plan(a.episodes, a.seed, a.seeds, a.threads)?;
    let pursuers = parse_sizes(&a.pursuers)?;
    let arenas: Vec<Arc<Arena>> = a
        .arenas
        .split(',')
        .map(|n| Arena::load(n.trim()).map(Arc::new))
        .collect::<Result<_, _>>()?;
    let rules: Vec<CaptureRule> = a
        .rule
        .split(',')
        .map(|r| r.trim().parse().map_err(anyhow::Error::msg))
        .collect::<anyhow::Result<_>>()?;
    let baseline_arena = Arc::new(Arena::load(&a.baseline_arena)?);
    let mut policies = Vec::new();
    for p in &a.policies {
        let (label, spec) = label_of(p);
        let policy =
            policy::from_spec(&spec, 0.0, 0.0, false).with_context(|| format!("--policies {p}"))?;
        policies.push(Entry {
            label,
            spec,
            policy,
        });
    }
    let opts = StudyOptions {
        policies,
        arenas,
        pursuers,
        rules,
        seeds: seeds.clone(),
        episodes: a.episodes,
        baseline_arena: baseline_arena.clone(),
        baseline_pursuers: a.baseline_pursuers,
    };
    let ahd_opts = ahd::AhdOptions {
        states: a.ahd_states,
        small: a.baseline_pursuers,
        large: a.ahd_large,
        seed: a.seed,
        perception: dacoop::pursuit::EnvConfig::default().perception,
    };
    // The networks' weights are read before any episode runs, so a policy the AHD cannot
    // read fails at once.
    let weights = if a.ahd {
        opts.policies
            .iter()
            .map(|e| {
                policy::weights_of_spec(&e.spec)
                    .with_context(|| format!("--ahd: {} has no network to embed with", e.spec))
            })
            .collect::<anyhow::Result<Vec<_>>>()?
    } else {
        Vec::new()
    };
    let bar = super::shared::episode_bar(opts.total_episodes());
    let started = Instant::now();
    let study = generalise::run(&opts, &|n| bar.inc(n))?;
    bar.finish_and_clear();
    let episodes_s = started.elapsed().as_secs_f64();
    let mut ahds = Vec::new();
    let ahd_started = Instant::now();
    for (e, w) in opts.policies.iter().zip(&weights) {
        for &seed in &seeds {
            let r = ahd::measure(
                w,
                &baseline_arena,
                &ahd::AhdOptions {
                    seed,
                    ..ahd_opts.clone()
                },
            )
            .map_err(anyhow::Error::msg)
            .with_context(|| format!("AHD of {}", e.spec))?;
            ahds.push((e.label.clone(), e.spec.clone(), r));
        }
    }
    let ahd_s = ahd_started.elapsed().as_secs_f64();
    let baseline = (baseline_arena.name.clone(), a.baseline_pursuers);
    if a.json {
        let ahd_json: Vec<_> = ahds
            .iter()
            .map(|(label, spec, r)| serde_json::json!({ "label": label, "policy": spec, "result": r }))
            .collect();
        let out = serde_json::json!({
            "study": study,
            "ahd": ahd_json,
            "ahd_groups": ahd_groups(&ahds),
            "wall_s": { "episodes": episodes_s, "ahd": ahd_s },
        });
        println!("{out}");
    } else {
        print_tables(&study, &baseline);
        if !ahds.is_empty() {
            print_ahd(&ahds, &ahd_opts);
        }
        let n: usize = study.cells.iter().map(|c| c.episodes).sum();
        println!(
            "\n{n} episodes in {episodes_s:.1} s ({:.0} episodes/s){}",
            n as f64 / episodes_s.max(1e-9),
            if ahds.is_empty() {
                String::new()
            } else {
                format!("; AHD in {ahd_s:.1} s")
            }
        );
    }
    if let Some(p) = &a.plot {
        plot(p, &study)?;
    }
    Ok(ExitCode::SUCCESS)
}

/// A label's AHD over its policies and seeds.
#[derive(serde::Serialize)]
struct AhdGroup {
    mean: f64,
    /// Sample s.d.; None for one sample.
    sd: Option<f64>,
    samples: usize,
}

/// Per label: mean and sample s.d. of the AHD over its policies and seeds.
fn ahd_groups(ahds: &[(String, String, ahd::Ahd)]) -> BTreeMap<String, AhdGroup> {
    let mut by: BTreeMap<String, Vec<f64>> = BTreeMap::new();
    for (label, _, r) in ahds {
        by.entry(label.clone()).or_default().push(r.ahd);
    }
    by.into_iter()
        .map(|(l, xs)| {
            let sd = dacoop::sweep::stats::std(&xs);
            let g = AhdGroup {
                mean: dacoop::sweep::stats::mean(&xs),
                sd: sd.is_finite().then_some(sd),
                samples: xs.len(),
            };
            (l, g)
        })
        .collect()
}

fn fmt_rel(r: &Relative) -> String {
    match (r.relative, r.relative_sd) {
        (Some(m), Some(sd)) => format!("{m:.2} ± {sd:.2} ({:.2})", r.success),
        (Some(m), None) => format!("{m:.2} ({:.2})", r.success),
        (None, _) => format!("- ({:.2})", r.success),
    }
}

fn print_tables(study: &Study, baseline: &(String, usize)) {
    let mut labels: Vec<&str> = Vec::new();
    let mut rules: Vec<&str> = Vec::new();
    let mut scenarios: Vec<(&str, usize)> = Vec::new();
    for r in &study.relative {
        if !labels.contains(&r.label.as_str()) {
            labels.push(&r.label);
        }
        if !rules.contains(&r.rule.as_str()) {
            rules.push(&r.rule);
        }
        if !scenarios.contains(&(r.arena.as_str(), r.pursuers)) {
            scenarios.push((&r.arena, r.pursuers));
        }
    }
    for rule in &rules {
        println!(
            "rule {rule}: success relative to the {} (= 1), mean ± s.d.; raw success in brackets",
            study.baseline
        );
        print!("{:<16} {:>3}", "arena", "N");
        for l in &labels {
            print!("  {l:<22}");
        }
        println!();
        for (arena, n) in &scenarios {
            print!("{arena:<16} {n:>3}");
            for l in &labels {
                let cell = study
                    .relative
                    .iter()
                    .find(|r| {
                        r.rule == *rule && r.label == *l && r.arena == *arena && r.pursuers == *n
                    })
                    .map_or("".to_string(), fmt_rel);
                print!("  {cell:<22}");
            }
            println!();
        }
        let mut order: Vec<(&str, f64)> = labels
            .iter()
            .filter_map(|l| {
                generalise::mean_relative(&study.relative, l, rule, baseline).map(|m| (*l, m))
            })
            .collect();
        order.sort_by(|a, b| b.1.total_cmp(&a.1));
        let line: Vec<String> = order.iter().map(|(l, m)| format!("{l} {m:.3}")).collect();
        println!(
            "mean relative performance over the other scenarios: {}\n",
            line.join(", ")
        );
    }
}

fn print_ahd(ahds: &[(String, String, ahd::Ahd)], opts: &ahd::AhdOptions) {
    println!(
        "AHD of the integrated embeddings, {} → {} pursuers, {} uniform states a set",
        opts.small, opts.large, opts.states
    );
    for (label, spec, r) in ahds {
        println!(
            "  {label:<16} seed {:<4} {:.4} ± {:.4} (95 % over B's {} points; A has {})  {spec}",
            r.seed, r.ahd, r.ci95, r.points_b, r.points_a
        );
    }
    for (label, g) in ahd_groups(ahds) {
        let sd = g.sd.map_or(String::new(), |s| format!(" ± {s:.4}"));
        println!("  {label:<16} mean {:.4}{sd} over {}", g.mean, g.samples);
    }
}

/// Relative performance against team size: a panel per rule and arena, a line per label.
fn plot(path: &Path, study: &Study) -> anyhow::Result<()> {
    use dacoop::plot::{Panel, Series};
    let mut panels: Vec<Panel> = Vec::new();
    let mut keys: Vec<(String, String)> = Vec::new();
    for r in &study.relative {
        let k = (r.rule.clone(), r.arena.clone());
        if !keys.contains(&k) {
            keys.push(k);
        }
    }
    for (rule, arena) in &keys {
        let mut series: Vec<Series> = Vec::new();
        for r in study
            .relative
            .iter()
            .filter(|r| &r.rule == rule && &r.arena == arena)
        {
            let point = (r.pursuers as f64, r.relative.unwrap_or(f64::NAN));
            match series.iter_mut().find(|s| s.label == r.label) {
                Some(s) => s.points.push(point),
                None => series.push(Series {
                    label: r.label.clone(),
                    points: vec![point],
                }),
            }
        }
        for s in &mut series {
            s.points.sort_by(|a, b| a.0.total_cmp(&b.0));
        }
        panels.push(Panel {
            title: format!("{arena} arena, rule {rule}"),
            y_label: "relative success".into(),
            y_range: None,
            series,
        });
    }
    // One y scale for every panel, from 0, so that the panels compare at a glance.
    let top = panels
        .iter()
        .flat_map(|p| p.series.iter().flat_map(|s| s.points.iter().map(|q| q.1)))
        .filter(|y| y.is_finite())
        .fold(1.0f64, f64::max);
    for p in &mut panels {
        p.y_range = Some((0.0, top * 1.05));
    }
    let height = 60 + 220 * panels.len() as u32;
    dacoop::plot::lines(path, "pursuers", &panels, 900, height)?;
    eprintln!("plot       {}", path.display());
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn team_sizes_and_labels_parse() {
        assert_eq!(parse_sizes("2..5").unwrap(), vec![2, 3, 4, 5]);
        assert_eq!(parse_sizes("2..=4").unwrap(), vec![2, 3, 4]);
        assert_eq!(parse_sizes("3,10").unwrap(), vec![3, 10]);
        assert!(parse_sizes("5..2")
            .unwrap_err()
            .to_string()
            .contains("empty"));
        assert!(parse_sizes("1,3")
            .unwrap_err()
            .to_string()
            .contains("2 to 30"));
        assert!(parse_sizes("x").unwrap_err().to_string().contains("\"x\""));
        assert_eq!(
            label_of("me=runs/me/best.onnx"),
            ("me".into(), "runs/me/best.onnx".into())
        );
        assert_eq!(
            label_of("runs/me/best.onnx"),
            ("best".into(), "runs/me/best.onnx".into())
        );
        assert_eq!(label_of("default"), ("default".into(), "default".into()));
    }
}
