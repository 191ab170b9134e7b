//! `dacoop conformance` against the reference vectors recorded from the authors'
//! environment, and proof that it notices a difference.

mod common;

use common::{dacoop, stdout};

fn case_count(path: &std::path::Path) -> usize {
    let v: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(path).unwrap()).unwrap();
    v["cases"].as_array().unwrap().len()
}

#[test]
fn every_reference_case_passes_with_the_authors_policy() {
    let fx = need_fixtures!();
    let dir = fx.join("reference");
    let total: usize = ["observation.json", "apf.json", "evader.json", "policy.json"]
        .iter()
        .map(|f| case_count(&dir.join(f)))
        .sum();
    let model = fx.join("policies/dacoop_a_authors.onnx");
    let out = dacoop(&[
        "conformance",
        dir.to_str().unwrap(),
        "--policy",
        model.to_str().unwrap(),
    ]);
    let text = stdout(&out);
    assert!(out.status.success(), "conformance failed:\n{text}");
    assert_eq!(
        text.lines().last().unwrap(),
        format!("{total} passed, 0 failed")
    );
}

#[test]
fn the_any_k_export_matches_the_policy_vectors_too() {
    let fx = need_fixtures!();
    let dir = fx.join("reference");
    let model = fx.join("policies/dacoop_a_authors_anyk.onnx");
    let out = dacoop(&[
        "conformance",
        dir.to_str().unwrap(),
        "--policy",
        model.to_str().unwrap(),
    ]);
    assert!(out.status.success(), "{}", stdout(&out));
    assert!(stdout(&out).ends_with(" passed, 0 failed\n"));
}

#[test]
fn a_perturbed_case_is_reported_by_file_index_and_difference() {
    let fx = need_fixtures!();
    let tmp = tempfile::tempdir().unwrap();
    let mut apf: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(fx.join("reference/apf.json")).unwrap())
            .unwrap();
    let x = apf["cases"][3]["force"][1][0].as_f64().unwrap();
    apf["cases"][3]["force"][1][0] = (x + 2e-3).into();
    std::fs::write(tmp.path().join("apf.json"), apf.to_string()).unwrap();
    let out = dacoop(&["conformance", tmp.path().to_str().unwrap()]);
    let text = stdout(&out);
    assert!(!out.status.success());
    let n = apf["cases"].as_array().unwrap().len();
    assert_eq!(
        text.lines().last().unwrap(),
        format!("{} passed, 1 failed", n - 1)
    );
    let fail = text.lines().find(|l| l.starts_with("FAIL")).unwrap();
    assert!(
        fail.contains("apf.json case 3") && fail.contains("force[1].x"),
        "{fail}"
    );
    assert!(
        fail.contains("2.000e-3"),
        "largest difference not reported: {fail}"
    );
}

#[test]
fn policy_cases_without_a_policy_are_skipped_and_said_so() {
    let fx = need_fixtures!();
    let tmp = tempfile::tempdir().unwrap();
    std::fs::copy(
        fx.join("reference/policy.json"),
        tmp.path().join("policy.json"),
    )
    .unwrap();
    let out = dacoop(&["conformance", tmp.path().to_str().unwrap()]);
    let text = stdout(&out);
    assert!(
        text.contains("skipped policy.json: needs --policy"),
        "{text}"
    );
    assert_eq!(text.lines().last().unwrap(), "0 passed, 0 failed");
}

#[test]
fn an_empty_directory_is_an_error_not_a_pass() {
    let tmp = tempfile::tempdir().unwrap();
    let out = dacoop(&["conformance", tmp.path().to_str().unwrap()]);
    common::assert_one_line_error(&out, &["none of observation.json"]);
}
