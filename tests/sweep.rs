//! `dacoop sweep`: a tiny sweep through a real single-node Slurm cluster (one task
//! cancelled mid-run with `scancel` and resubmitted, resuming from its checkpoint), the
//! same sweep on the local engine giving the same curves, the report's tables against a
//! computation of our own from the run directories, and bad input refused before
//! anything is submitted.

mod common;

use std::collections::BTreeMap;
use std::path::Path;
use std::process::{Command, Output};
use std::time::Duration;

use common::proc::wait;
use common::slurm::Cluster;
use serde_json::Value;

/// 2 algorithms × 2 seeds, 24 episodes, 4 checkpoints of 4 validation episodes (a few
/// seconds a cell: long enough to cancel one after its first checkpoint).
const TINY: &str = r#"
[sweep]
algos = ["dacoop-a", "me"]
seeds = 2
checkpoints = 4
[train]
episodes = 24
parallel_episodes = 2
memory = 4000
learning_starts = 1500
learn_steps_per_episode = 12
batch = 32
target_sync = 50
epsilon_decay = 0.05
validation_episodes = 4
"#;

const CELLS: [&str; 4] = ["dacoop-a-s1", "dacoop-a-s2", "me-s1", "me-s2"];

fn sweep(args: &[&str], env: &[(&str, &Path)]) -> Output {
    let mut c = Command::new(env!("CARGO_BIN_EXE_dacoop"));
    c.arg("sweep").args(args);
    for (k, v) in env {
        c.env(k, v);
    }
    c.output().expect("run dacoop sweep")
}

fn ok(o: &Output) -> String {
    assert!(
        o.status.success(),
        "status {:?}\nstdout {}\nstderr {}",
        o.status,
        common::stdout(o),
        common::stderr(o)
    );
    common::stdout(o)
}

/// A CSV file as rows of named fields.
fn csv_rows(p: &Path) -> Vec<BTreeMap<String, String>> {
    let text = std::fs::read_to_string(p).unwrap_or_else(|e| panic!("{}: {e}", p.display()));
    let mut lines = text.lines();
    let header: Vec<String> = lines.next().unwrap().split(',').map(String::from).collect();
    lines
        .map(|l| {
            header
                .iter()
                .cloned()
                .zip(l.split(',').map(String::from))
                .collect()
        })
        .collect()
}

/// A curve without its wall-clock column (the only one that may differ between runs).
fn curve_sans_wall(p: &Path) -> Vec<BTreeMap<String, String>> {
    let mut rows = csv_rows(p);
    for r in &mut rows {
        r.remove("wall_s");
    }
    rows
}

fn status(dir: &Path, conf: &Path) -> Value {
    let o = sweep(
        &["status", dir.to_str().unwrap(), "--json"],
        &[("SLURM_CONF", conf)],
    );
    serde_json::from_str(&ok(&o)).unwrap()
}

fn cell_state(st: &Value, cell: &str) -> String {
    st["cells"]
        .as_array()
        .unwrap()
        .iter()
        .find(|c| c["cell"] == cell)
        .map(|c| c["progress"]["state"].as_str().unwrap().to_string())
        .unwrap()
}

fn mean_std(x: &[f64]) -> (f64, f64) {
    let m = x.iter().sum::<f64>() / x.len() as f64;
    let s = (x.iter().map(|v| (v - m).powi(2)).sum::<f64>() / (x.len() as f64 - 1.0)).sqrt();
    (m, s)
}

#[test]
fn a_sweep_on_slurm_resumes_a_cancelled_task_and_matches_the_local_engine() {
    if let Some(why) = common::slurm::unavailable() {
        common::skip(&common::test_name(), &why);
        return;
    }
    let cluster = Cluster::start();
    let conf = cluster.conf.clone();
    let work = tempfile::tempdir().unwrap();
    let file = common::write(work.path(), "tiny.toml", TINY);
    let on_slurm = work.path().join("slurm-sweep");
    let on_local = work.path().join("local-sweep");
    let s = on_slurm.to_str().unwrap();

    // --dry-run prints the array script and submits nothing.
    let dry = ok(&sweep(
        &[
            "run",
            &file,
            "--out",
            s,
            "--engine",
            "slurm",
            "--cpus",
            "1",
            "--dry-run",
        ],
        &[("SLURM_CONF", &conf)],
    ));
    assert!(
        dry.contains("#SBATCH --array=0,1,2,3") && dry.contains("'--resume'"),
        "{dry}"
    );
    assert!(!on_slurm.exists(), "a dry run wrote {}", on_slurm.display());

    let out = ok(&sweep(
        &["run", &file, "--out", s, "--engine", "slurm", "--cpus", "1"],
        &[("SLURM_CONF", &conf)],
    ));
    let job = out
        .split_whitespace()
        .skip_while(|w| *w != "job")
        .nth(1)
        .unwrap_or_else(|| panic!("no job id in {out}"))
        .trim_end_matches(':')
        .to_string();

    // Cancel me-s1 (array index 2) once it has written its first checkpoint.
    let victim = on_slurm.join("cells/me-s1");
    wait(Duration::from_secs(120), "me-s1's first checkpoint", || {
        victim.join("checkpoint.safetensors").exists()
    });
    let ok_cancel = cluster
        .cmd("scancel")
        .arg(format!("{job}_2"))
        .status()
        .unwrap();
    assert!(ok_cancel.success(), "scancel");
    let mut st = Value::Null;
    wait(
        Duration::from_secs(60),
        "the cancelled task to leave the queue",
        || {
            st = status(&on_slurm, &conf);
            let c = st["cells"]
                .as_array()
                .unwrap()
                .iter()
                .find(|c| c["cell"] == "me-s1")
                .unwrap();
            c["queue"]
                .as_str()
                .is_some_and(|q| q.starts_with("CANCELLED"))
        },
    );
    let cut = st["cells"][2]["progress"]["episodes"].as_u64().unwrap();
    assert_eq!(
        cell_state(&st, "me-s1"),
        "partial",
        "me-s1 was cancelled at {cut} episodes: {st}\n{}",
        cluster.logs()
    );
    assert!(cut < 24, "me-s1 finished before the cancel landed: {st}");

    // Resubmitting sends only what is neither done nor queued.
    let again = ok(&sweep(
        &["run", &file, "--out", s, "--engine", "slurm", "--cpus", "1"],
        &[("SLURM_CONF", &conf)],
    ));
    assert!(
        again.contains("submitted job") && again.contains("(me-s1"),
        "{again}"
    );
    // Done by its files, and its task over (the script writes `exit` last).
    wait(Duration::from_secs(240), "every cell done", || {
        st = status(&on_slurm, &conf);
        CELLS.iter().all(|c| {
            cell_state(&st, c) == "done"
                && std::fs::read_to_string(on_slurm.join("cells").join(c).join("exit"))
                    .is_ok_and(|e| e.trim() == "0")
        })
    });
    let summary: Value =
        serde_json::from_str(&std::fs::read_to_string(victim.join("summary.json")).unwrap())
            .unwrap();
    let resumed = summary["resumed_from"].as_u64().expect("me-s1 resumed");
    assert!(resumed > 0 && resumed as usize >= cut as usize, "{summary}");
    let attempts = std::fs::read_to_string(victim.join("train.log"))
        .unwrap()
        .lines()
        .filter(|l| l.starts_with("sweep: me-s1"))
        .count();
    assert_eq!(attempts, 2, "me-s1 ran twice");

    // The local engine gives the same curves and episode logs, cell by cell.
    let l = on_local.to_str().unwrap();
    let local = ok(&sweep(
        &["run", &file, "--out", l, "--jobs", "2", "--threads", "1"],
        &[],
    ));
    assert!(local.contains("0 failed"), "{local}");
    for c in CELLS {
        let a = curve_sans_wall(&on_slurm.join("cells").join(c).join("curve.csv"));
        let b = curve_sans_wall(&on_local.join("cells").join(c).join("curve.csv"));
        assert_eq!(a.len(), 4, "{c}: four checkpoints");
        assert_eq!(a, b, "{c}: Slurm and local curves differ");
        let a =
            std::fs::read_to_string(on_slurm.join("cells").join(c).join("episodes.csv")).unwrap();
        let b =
            std::fs::read_to_string(on_local.join("cells").join(c).join("episodes.csv")).unwrap();
        assert_eq!(a.lines().count(), 25, "{c}: a row per episode");
        assert_eq!(a, b, "{c}: episode logs differ");
    }
    // Seeds differ from each other (the comparison above is not of constants).
    assert_ne!(
        csv_rows(&on_local.join("cells/dacoop-a-s1/episodes.csv")),
        csv_rows(&on_local.join("cells/dacoop-a-s2/episodes.csv"))
    );

    // The report's TABLE AUC against our own reading of the curves.
    let csv_out = work.path().join("table.csv");
    let png = work.path().join("curves.png");
    let rep: Value = serde_json::from_str(&ok(&sweep(
        &[
            "report",
            s,
            "--json",
            "--csv",
            csv_out.to_str().unwrap(),
            "--plot",
            png.to_str().unwrap(),
        ],
        &[],
    )))
    .unwrap();
    assert!(rep["incomplete"].as_array().unwrap().is_empty(), "{rep}");
    for algo in ["dacoop-a", "me"] {
        let (mut aucs, mut msrs, mut crtps) = (vec![], vec![], vec![]);
        for seed in [1, 2] {
            let rows = csv_rows(&on_slurm.join(format!("cells/{algo}-s{seed}/curve.csv")));
            let val: Vec<f64> = rows
                .iter()
                .map(|r| r["val_success"].parse().unwrap())
                .collect();
            aucs.push(val.iter().sum::<f64>() / val.len() as f64);
            msrs.push(val.iter().cloned().fold(0.0, f64::max));
            let mut prev = 0.0;
            let (mut w, mut n) = (0.0, 0.0);
            for r in &rows {
                let ep: f64 = r["episode"].parse().unwrap();
                let rate: f64 = r["train_collision_rate"].parse().unwrap();
                w += rate * (ep - prev);
                n += ep - prev;
                prev = ep;
            }
            crtps.push(w / n);
        }
        let row = rep["table"]
            .as_array()
            .unwrap()
            .iter()
            .find(|r| r["algo"] == algo)
            .unwrap();
        assert_eq!(row["seeds"], 2);
        for (key, vals) in [("auc", &aucs), ("msr", &msrs), ("crtp", &crtps)] {
            let (m, sd) = mean_std(vals);
            let got = (
                row[key]["mean"].as_f64().unwrap(),
                row[key]["std"].as_f64().unwrap(),
            );
            assert!(
                (got.0 - m).abs() < 1e-9 && (got.1 - sd).abs() < 1e-9,
                "{algo} {key}: {got:?} against {m} ± {sd}"
            );
        }
        // The curve: a point per checkpoint, averaged over both seeds.
        let curve = rep["curves"][algo].as_array().unwrap();
        assert_eq!(curve.len(), 4);
        assert!(curve.iter().all(|p| p["seeds"] == 2));
    }
    assert_eq!(rep["table"][0]["paper"]["auc"]["mean"], 0.57);
    let table = csv_rows(&csv_out);
    assert_eq!(table.len(), 2);
    assert_eq!(table[1]["algo"], "me");
    let auc: f64 = table[0]["auc_mean"].parse().unwrap();
    assert!((auc - rep["table"][0]["auc"]["mean"].as_f64().unwrap()).abs() < 1e-4);
    assert_eq!(&std::fs::read(&png).unwrap()[..4], b"\x89PNG");
    // TABLE kl: DACOOP-A's points above each threshold, from its episode logs.
    // Four thresholds under each default reading of R_j, each entry naming its window.
    let all = rep["kl"].as_array().unwrap();
    let windows: Vec<u64> = all.iter().map(|k| k["window"].as_u64().unwrap()).collect();
    assert_eq!(
        windows,
        [1, 1, 1, 1, 10, 10, 10, 10, 50, 50, 50, 50, 100, 100, 100, 100]
    );
    // ∇D does not depend on the reading: the counts agree across windows.
    let points = |k: &serde_json::Value| k["by_algo"][0]["points"].as_u64();
    assert!(all
        .chunks(4)
        .all(|c| c.iter().map(points).eq(all[..4].iter().map(points))));
    let kl: Vec<&serde_json::Value> = all.iter().filter(|k| k["window"] == 1).collect();
    assert_eq!(kl.len(), 4);
    let mut grads = Vec::new();
    for seed in [1, 2] {
        let rows = csv_rows(&on_slurm.join(format!("cells/dacoop-a-s{seed}/episodes.csv")));
        for w in rows.windows(2) {
            let (d0, d1): (f64, f64) = (w[0]["kl"].parse().unwrap(), w[1]["kl"].parse().unwrap());
            if d0.is_finite() && d1.is_finite() {
                grads.push(d1 - d0);
            }
        }
    }
    assert!(!grads.is_empty(), "no learning steps were logged");
    for k in kl {
        let c = k["c_grad"].as_f64().unwrap();
        let cell = k["by_algo"]
            .as_array()
            .unwrap()
            .iter()
            .find(|a| a["algo"] == "dacoop-a")
            .unwrap();
        let expect = grads.iter().filter(|g| **g > c).count();
        assert_eq!(
            cell["points"].as_u64().unwrap() as usize,
            expect,
            "c_grad {c}"
        );
    }
    drop(cluster);
}

#[test]
fn bad_sweeps_and_an_unreachable_slurm_are_refused_before_anything_is_submitted() {
    let work = tempfile::tempdir().unwrap();
    let out = work.path().join("never");
    let o = out.to_str().unwrap();
    let bad_algo = common::write(work.path(), "algo.toml", &TINY.replace("\"me\"", "\"dqn\""));
    let r = sweep(&["run", &bad_algo, "--out", o], &[]);
    common::assert_one_line_error(&r, &["algo.toml", "dqn"]);
    let no_seeds = common::write(
        work.path(),
        "seeds.toml",
        &TINY.replace("seeds = 2", "seeds = 0"),
    );
    let r = sweep(&["run", &no_seeds, "--out", o], &[]);
    common::assert_one_line_error(&r, &["seeds.toml", "seed"]);
    let good = common::write(work.path(), "good.toml", TINY);
    let r = sweep(&["run", &good, "--out", o, "--seeds", "0"], &[]);
    common::assert_one_line_error(&r, &["seed"]);
    // No Slurm client on PATH.
    let empty = tempfile::tempdir().unwrap();
    let r = sweep(
        &["run", &good, "--out", o, "--engine", "slurm"],
        &[("PATH", empty.path())],
    );
    common::assert_one_line_error(&r, &["sbatch", "PATH"]);
    // A controller that is not there (a configuration pointing at a closed port).
    if common::slurm::unavailable().is_none() {
        let d = tempfile::tempdir().unwrap();
        let conf = d.path().join("slurm.conf");
        std::fs::write(&conf, common::slurm::conf_text(d.path(), 9, 9)).unwrap();
        let r = sweep(
            &["run", &good, "--out", o, "--engine", "slurm"],
            &[("SLURM_CONF", &conf)],
        );
        common::assert_one_line_error(&r, &["controller", "slurmctld"]);
    }
    assert!(!out.exists(), "a refused sweep wrote {}", out.display());
    // A directory that holds no sweep.
    let r = sweep(&["status", o], &[]);
    common::assert_one_line_error(&r, &["not a sweep directory"]);
}

#[test]
fn a_failed_cell_is_named_with_its_log_and_not_averaged_in() {
    let work = tempfile::tempdir().unwrap();
    let one = TINY
        .replace("algos = [\"dacoop-a\", \"me\"]", "algos = [\"me\"]")
        .replace("seeds = 2", "seeds = [1, 2]")
        .replace("episodes = 24", "episodes = 4")
        .replace("checkpoints = 4", "checkpoints = 2");
    let file = common::write(work.path(), "one.toml", &one);
    let dir = work.path().join("sweep");
    let d = dir.to_str().unwrap();
    // me-s2 holds a checkpoint that is not one (a disk that filled, say).
    std::fs::create_dir_all(dir.join("cells/me-s2")).unwrap();
    std::fs::write(
        dir.join("cells/me-s2/checkpoint.safetensors"),
        b"not a checkpoint",
    )
    .unwrap();
    let r = sweep(
        &["run", &file, "--out", d, "--jobs", "2", "--threads", "1"],
        &[],
    );
    assert!(
        !r.status.success(),
        "a sweep with a failed cell exits non-zero"
    );
    let text = common::stdout(&r);
    assert!(
        text.contains("1 failed") && text.contains("me-s2 failed"),
        "{text}"
    );
    assert!(
        text.contains("| ") && text.contains("checkpoint"),
        "the log's last lines: {text}"
    );
    let rep: Value = serde_json::from_str(&ok(&sweep(&["report", d, "--json"], &[]))).unwrap();
    assert_eq!(
        rep["table"][0]["seeds"], 1,
        "only the finished seed is averaged: {rep}"
    );
    let inc = rep["incomplete"].as_array().unwrap();
    assert!(
        inc.len() == 1 && inc[0].as_str().unwrap().contains("me-s2 failed"),
        "{rep}"
    );
    let failed = rep["cells"]
        .as_array()
        .unwrap()
        .iter()
        .find(|c| c["name"] == "me-s2")
        .unwrap();
    assert_eq!(failed["state"], "failed");
    assert!(
        failed["log_tail"]
            .as_array()
            .unwrap()
            .iter()
            .any(|l| l.as_str().unwrap().contains("checkpoint")),
        "{failed}"
    );
    let text = ok(&sweep(&["report", d], &[]));
    assert!(
        text.contains("me-s2 failed") && text.contains("not averaged in"),
        "{text}"
    );
}
