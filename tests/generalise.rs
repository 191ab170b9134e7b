//! `dacoop generalise`: the paper's generalisation study from the command line. Every cell
//! is `dacoop validate`'s own run; the ratios and the AHD are checked against what the
//! test computes itself.

mod common;

use common::{assert_one_line_error, dacoop, json};

fn model(fx: &std::path::Path, name: &str) -> String {
    fx.join("policies").join(name).to_str().unwrap().to_string()
}

#[test]
fn the_study_is_validate_cell_by_cell_and_its_ratios_follow_from_the_cells() {
    let fx = need_fixtures!();
    let authors = format!("authors={}", model(&fx, "dacoop_a_authors_anyk.onnx"));
    let tmp = tempfile::tempdir().unwrap();
    // A heading-action model runs beside the APF-A ones.
    let heading = tmp.path().join("me.onnx");
    dacoop::policy::export::write_onnx_headings(
        &dacoop::policy::export::NetWeights::random(3),
        &heading,
    )
    .unwrap();
    let me = format!("me={}", heading.display());
    let plot = tmp.path().join("gen.png");
    let v = json(&dacoop(&[
        "generalise",
        "--policies",
        &authors,
        "default",
        &me,
        "--pursuers",
        "2,4",
        "--arenas",
        "training,boundary-only",
        "--rule",
        "reference,exempt-captured",
        "--seeds",
        "2",
        "--episodes",
        "24",
        "--json",
        "--plot",
        plot.to_str().unwrap(),
    ]));
    assert!(std::fs::metadata(&plot).unwrap().len() > 1000);
    let cells = v["study"]["cells"].as_array().unwrap();
    // 3 policies × 2 rules × (baseline + 2 arenas × 2 sizes) × 2 seeds.
    assert_eq!(cells.len(), 3 * 2 * 5 * 2);
    // A cell is exactly what validate gives for it.
    let cell = cells
        .iter()
        .find(|c| {
            c["label"] == "authors"
                && c["rule"] == "exempt-captured"
                && c["arena"] == "boundary-only"
                && c["pursuers"] == 4
                && c["seed"] == 1
        })
        .unwrap();
    let m = model(&fx, "dacoop_a_authors_anyk.onnx");
    let direct = json(&dacoop(&[
        "validate",
        "--policy",
        &m,
        "--arena",
        "boundary-only",
        "--pursuers",
        "4",
        "--seed",
        "1",
        "--episodes",
        "24",
        "--capture-rule",
        "exempt-captured",
        "--json",
    ]));
    for k in [
        "successes",
        "success_rate",
        "collision_rate",
        "collision_breakdown",
    ] {
        assert_eq!(cell[k], direct[k], "{k}");
    }
    // Every ratio: the mean over seeds of success here / success in the training arena
    // with 3 pursuers, for the same policy, rule and seed.
    let success = |label: &str, rule: &str, arena: &str, n: u64, seed: u64| {
        cells
            .iter()
            .find(|c| {
                c["label"] == label
                    && c["rule"] == rule
                    && c["arena"] == arena
                    && c["pursuers"] == n
                    && c["seed"] == seed
            })
            .unwrap()["success_rate"]
            .as_f64()
            .unwrap()
    };
    let rows = v["study"]["relative"].as_array().unwrap();
    assert_eq!(rows.len(), 3 * 2 * 5);
    let mut checked = 0;
    for r in rows {
        let (label, rule, arena) = (
            r["label"].as_str().unwrap(),
            r["rule"].as_str().unwrap(),
            r["arena"].as_str().unwrap(),
        );
        let n = r["pursuers"].as_u64().unwrap();
        let ratios: Vec<f64> = (0..2)
            .filter_map(|s| {
                let b = success(label, rule, "training", 3, s);
                (b > 0.0).then(|| success(label, rule, arena, n, s) / b)
            })
            .collect();
        match r["relative"].as_f64() {
            Some(got) => {
                let want = ratios.iter().sum::<f64>() / ratios.len() as f64;
                assert!((got - want).abs() < 1e-12, "{r}");
                checked += 1;
            }
            None => assert!(ratios.is_empty(), "{r}"),
        }
        assert_eq!(r["over"], "seeds");
    }
    assert!(checked >= 20, "most rows have a ratio ({checked})");
    // The heading model was run with its own action space.
    assert!(cells.iter().any(|c| c["label"] == "me"));
}

#[test]
fn ahd_is_reproducible_and_tells_networks_apart() {
    let fx = need_fixtures!();
    let authors = format!("authors={}", model(&fx, "dacoop_a_authors_anyk.onnx"));
    let run = || {
        json(&dacoop(&[
            "generalise",
            "--policies",
            &authors,
            "default",
            "--pursuers",
            "3",
            "--arenas",
            "training",
            "--episodes",
            "4",
            "--ahd",
            "--ahd-states",
            "150",
            "--json",
        ]))
    };
    let (a, b) = (run(), run());
    assert_eq!(a["ahd"], b["ahd"], "the same draws give the same AHD");
    let ahd = a["ahd"].as_array().unwrap();
    assert_eq!(ahd.len(), 2);
    let value = |i: usize| ahd[i]["result"]["ahd"].as_f64().unwrap();
    assert!(value(0) > 0.0 && value(1) > 0.0 && value(0) != value(1));
    assert_eq!(ahd[0]["result"]["points_a"], 450);
    assert_eq!(ahd[0]["result"]["points_b"], 1500);
    assert_eq!(a["ahd_groups"]["authors"]["mean"].as_f64(), Some(value(0)));
}

#[test]
fn a_grid_that_cannot_run_is_refused_before_any_episode() {
    let fx = need_fixtures!();
    let fixed = model(&fx, "dacoop_a_authors.onnx");
    let base = ["generalise", "--episodes", "2"];
    let with = |extra: &[&str]| {
        let mut v: Vec<&str> = base.to_vec();
        v.extend_from_slice(extra);
        dacoop(&v)
    };
    let cases: Vec<(Vec<&str>, Vec<&str>)> = vec![
        (
            vec!["--policies", "default", "--pursuers", "1,3"],
            vec!["--pursuers", "2 to 30"],
        ),
        (
            vec![
                "--policies",
                "default",
                "--pursuers",
                "3",
                "--rule",
                "quorum-4",
            ],
            vec!["quorum-4", "never be reached by 3"],
        ),
        (
            vec![
                "--policies",
                "default",
                "--pursuers",
                "3",
                "--rule",
                "quorum",
            ],
            vec!["capture rule 'quorum'"],
        ),
        (
            vec!["--policies", "apf", "--pursuers", "3", "--ahd"],
            vec!["--ahd", "apf"],
        ),
        (
            vec!["--policies", &fixed, "--pursuers", "3,5"],
            vec!["dacoop_a_authors.onnx", "K = 2"],
        ),
        (
            vec![
                "--policies",
                "default",
                "--pursuers",
                "3",
                "--arenas",
                "training,nowhere",
            ],
            vec!["nowhere"],
        ),
    ];
    for (args, needles) in cases {
        let o = with(&args);
        assert_one_line_error(&o, &needles);
        assert!(o.stdout.is_empty(), "{args:?} printed a result");
    }
}
