//! Other exports of the same network load and compute the same thing: a fixed [1, 9]
//! input, other input/output names, opset 13. Each must pass the policy reference vectors.

mod common;

use common::{dacoop, stdout};

fn passes_policy_vectors(fx: &std::path::Path, model: &std::path::Path) {
    let tmp = tempfile::tempdir().unwrap();
    std::fs::copy(
        fx.join("reference/policy.json"),
        tmp.path().join("policy.json"),
    )
    .unwrap();
    let out = dacoop(&[
        "conformance",
        tmp.path().to_str().unwrap(),
        "--policy",
        model.to_str().unwrap(),
    ]);
    let text = stdout(&out);
    assert!(
        out.status.success(),
        "{}: {text}{}",
        model.display(),
        common::stderr(&out)
    );
    assert!(text.trim_end().ends_with(" passed, 0 failed"), "{text}");
    assert!(!text.starts_with("0 passed"), "{text}");
}

#[test]
fn a_fixed_batch_of_one_export_loads_and_runs_row_by_row() {
    let fx = need_fixtures!();
    let tmp = tempfile::tempdir().unwrap();
    let p = tmp.path().join("fixed.onnx");
    common::onnx_variant(&fx.join("policies/dacoop_a_authors.onnx"), &p, |m| {
        let g = m.graph.as_mut().unwrap();
        common::set_dims(&mut g.input[0], &[Ok(1), Ok(9)]);
        common::set_dims(&mut g.output[0], &[Ok(1), Ok(24)]);
        common::set_dims(&mut g.output[1], &[Ok(1), Ok(2)]);
    });
    let model = dacoop::policy::OnnxPolicy::load(p.to_str().unwrap()).unwrap();
    assert_eq!(model.fixed_batch(), Some(1));
    assert_eq!(model.fixed_k(), Some(2));
    passes_policy_vectors(&fx, &p);
    // And it flies: the same episodes as the symbolic-batch export.
    let a = common::json(&dacoop(&[
        "validate",
        "--policy",
        p.to_str().unwrap(),
        "--episodes",
        "10",
        "--json",
    ]));
    let orig = fx.join("policies/dacoop_a_authors.onnx");
    let b = common::json(&dacoop(&[
        "validate",
        "--policy",
        orig.to_str().unwrap(),
        "--episodes",
        "10",
        "--json",
    ]));
    assert_eq!(a["steps"], b["steps"]);
}

#[test]
fn input_and_output_names_do_not_matter() {
    let fx = need_fixtures!();
    let tmp = tempfile::tempdir().unwrap();
    let p = tmp.path().join("renamed.onnx");
    common::onnx_variant(&fx.join("policies/dacoop_a_authors.onnx"), &p, |m| {
        let g = m.graph.as_mut().unwrap();
        let (i, q, a) = (
            g.input[0].name.clone(),
            g.output[0].name.clone(),
            g.output[1].name.clone(),
        );
        common::rename_value(g, &i, "input.1");
        common::rename_value(g, &q, "output_0");
        common::rename_value(g, &a, "onnx::Softmax_77");
    });
    passes_policy_vectors(&fx, &p);
}

#[test]
fn an_opset_13_conversion_loads() {
    let fx = need_fixtures!();
    let tmp = tempfile::tempdir().unwrap();
    let p = tmp.path().join("opset13.onnx");
    let script = concat!(
        env!("CARGO_MANIFEST_DIR"),
        "/tests/support/convert_opset.py"
    );
    let src = fx.join("policies/dacoop_a_authors.onnx");
    if !common::require_python("onnx", "onnx") {
        return;
    }
    let out = std::process::Command::new(common::python())
        .args([script, src.to_str().unwrap(), p.to_str().unwrap(), "13"])
        .output()
        .unwrap_or_else(|e| panic!("start {}: {e}", common::python().display()));
    if !out.status.success() {
        panic!(
            "conversion failed: {}",
            String::from_utf8_lossy(&out.stderr)
        );
    }
    let m = dacoop::policy::OnnxPolicy::load(p.to_str().unwrap()).unwrap();
    assert!(m.fixed_batch().is_none());
    passes_policy_vectors(&fx, &p);
}

/// Our own network of the DACOOP-A architecture (seeded random weights, not the authors'),
/// exported by torch's TorchScript exporter and by its newer dynamo exporter
/// (`tests/support/export_arch.py`, torch 2.15): both load and reproduce torch's outputs.
#[test]
fn torchscript_and_dynamo_exports_of_our_own_network_reproduce_torch() {
    let root = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("fixtures/policies");
    let tmp = tempfile::tempdir().unwrap();
    std::fs::copy(
        root.join("arch_reference.json"),
        tmp.path().join("policy.json"),
    )
    .unwrap();
    for name in ["arch_torchscript.onnx", "arch_dynamo.onnx"] {
        let model = root.join(name);
        let m = dacoop::policy::OnnxPolicy::load(model.to_str().unwrap()).unwrap();
        assert!(
            m.fixed_batch().is_none(),
            "{name}: batch axis should be symbolic"
        );
        let out = dacoop(&[
            "conformance",
            tmp.path().to_str().unwrap(),
            "--policy",
            model.to_str().unwrap(),
        ]);
        assert!(out.status.success(), "{name}: {}", stdout(&out));
        assert_eq!(stdout(&out).trim_end(), "16 passed, 0 failed", "{name}");
    }
    // The two exports agree on observations neither was exported with.
    let a = dacoop::policy::OnnxPolicy::load(root.join("arch_torchscript.onnx").to_str().unwrap())
        .unwrap();
    let b =
        dacoop::policy::OnnxPolicy::load(root.join("arch_dynamo.onnx").to_str().unwrap()).unwrap();
    let obs: Vec<f32> = (0..50 * 9)
        .map(|i| ((i * 37 % 101) as f32 / 50.0) - 1.0)
        .collect();
    let (qa, aa) = a.infer(2, &obs).unwrap();
    let (qb, ab) = b.infer(2, &obs).unwrap();
    let diff = qa
        .iter()
        .zip(&qb)
        .chain(aa.iter().zip(&ab))
        .map(|(x, y)| (x - y).abs())
        .fold(0f32, f32::max);
    assert!(diff < 1e-4, "exports disagree by {diff}");
}

/// Observation rows spread over the range the policy sees, reproducibly.
fn probe_rows(rows: usize, width: usize, seed: u64) -> Vec<f32> {
    let mut x = seed;
    (0..rows * width)
        .map(|_| {
            x = x
                .wrapping_mul(6_364_136_223_846_793_005)
                .wrapping_add(1_442_695_040_888_963_407);
            (x >> 40) as f32 / (1u64 << 24) as f32 * 2.0 - 1.0
        })
        .collect()
}

#[test]
fn a_row_gives_the_same_bits_whatever_batch_it_runs_in() {
    // Large calls run plans prepared for a concrete, padded batch; small ones the symbolic
    // plan. No row may depend on which: validation's results must not depend on how many
    // episodes shared a call.
    let fx = need_fixtures!();
    for (model, k) in [
        ("policies/dacoop_a_authors.onnx", 2),
        ("policies/dacoop_a_authors_anyk.onnx", 4),
    ] {
        let policy = dacoop::policy::OnnxPolicy::load(fx.join(model).to_str().unwrap()).unwrap();
        let width = 5 + 2 * k;
        let obs = probe_rows(100, width, k as u64);
        let (q_all, att_all) = policy.infer(k, &obs).unwrap();
        assert_eq!((q_all.len(), att_all.len()), (100 * 24, 100 * k));
        for r in 0..100 {
            let (q, att) = policy.infer(k, &obs[r * width..(r + 1) * width]).unwrap();
            assert_eq!(q, q_all[r * 24..(r + 1) * 24], "{model}: row {r} of 100");
            assert_eq!(att, att_all[r * k..(r + 1) * k], "{model}: row {r} of 100");
        }
        // Calls padded up to another concrete batch, and one just under the threshold.
        for rows in [33, 48, 31] {
            let (q, att) = policy.infer(k, &obs[..rows * width]).unwrap();
            assert_eq!(q, q_all[..rows * 24], "{model}: {rows} rows");
            assert_eq!(att, att_all[..rows * k], "{model}: {rows} rows");
        }
    }
}
