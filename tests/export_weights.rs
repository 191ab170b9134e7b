//! Weights written by `policy::export` load in the runtime and compute the network: the
//! authors' weights re-exported reproduce the authors' model, bad weights are refused by
//! name, and an export for another K computes what a plain forward pass computes.

mod common;

use dacoop::policy::export::{
    read_onnx_weights, write_onnx, write_onnx_fixed_k, ExportError, NetWeights, PARAMETERS,
};
use dacoop::policy::OnnxPolicy;
use dacoop::train::net::{Learner, LearnerConfig};
use rand::{Rng, SeedableRng};

/// Observations of width 5 + 2k in the range the environment produces.
fn random_obs(rows: usize, k: usize, seed: u64) -> Vec<f32> {
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
    (0..rows * (5 + 2 * k))
        .map(|_| rng.random_range(-1.0f32..1.0))
        .collect()
}

fn max_abs_diff(a: &[f32], b: &[f32]) -> f32 {
    assert_eq!(a.len(), b.len());
    a.iter()
        .zip(b)
        .map(|(x, y)| (x - y).abs())
        .fold(0f32, f32::max)
}

/// y = x·Wᵀ + b for one row.
fn linear(w: &NetWeights, layer: &str, x: &[f32]) -> Vec<f32> {
    let (s, wd) = &w.tensors[&format!("{layer}.weight")];
    let (_, b) = &w.tensors[&format!("{layer}.bias")];
    assert_eq!(x.len(), s[1], "{layer}");
    (0..s[0])
        .map(|o| b[o] + (0..s[1]).map(|i| wd[o * s[1] + i] * x[i]).sum::<f32>())
        .collect()
}

fn relu(v: Vec<f32>) -> Vec<f32> {
    v.into_iter().map(|x| x.max(0.0)).collect()
}

/// The network of REFERENCE.md ("Training" → "Network") for one observation, in plain
/// loops: (Q, attention).
fn forward(w: &NetWeights, obs: &[f32], k: usize) -> (Vec<f32>, Vec<f32>) {
    let local = &obs[..5];
    let e: Vec<Vec<f32>> = (0..k)
        .map(|j| relu(linear(w, "layer1", &obs[5 + 2 * j..7 + 2 * j])))
        .collect();
    let mean: Vec<f32> = (0..128)
        .map(|c| e.iter().map(|r| r[c]).sum::<f32>() / k as f32)
        .collect();
    let scores: Vec<f32> = e
        .iter()
        .map(|ej| {
            let mut x = relu(linear(w, "key", ej));
            x.extend_from_slice(&mean);
            x.extend_from_slice(local);
            linear(w, "attention", &x)[0]
        })
        .collect();
    let top = scores.iter().cloned().fold(f32::NEG_INFINITY, f32::max);
    let exp: Vec<f32> = scores.iter().map(|s| (s - top).exp()).collect();
    let total: f32 = exp.iter().sum();
    let att: Vec<f32> = exp.iter().map(|x| x / total).collect();
    let mut h: Vec<f32> = local.to_vec();
    h.extend((0..128).map(|c| (0..k).map(|j| att[j] * e[j][c]).sum::<f32>()));
    let h = relu(linear(w, "layer2", &h));
    let adv = linear(w, "layer5", &relu(linear(w, "layer3", &h)));
    let value = linear(w, "layer6", &relu(linear(w, "layer4", &h)))[0];
    let mean_a = adv.iter().sum::<f32>() / adv.len() as f32;
    (adv.iter().map(|a| value + a - mean_a).collect(), att)
}

#[test]
fn the_authors_weights_re_exported_reproduce_the_authors_model() {
    let fx = need_fixtures!();
    let authors = fx.join("policies/dacoop_a_authors.onnx");
    let w = read_onnx_weights(&authors).unwrap();
    assert_eq!(w.tensors.len(), PARAMETERS.len());
    let tmp = tempfile::tempdir().unwrap();
    let ours = tmp.path().join("reexport.onnx");
    write_onnx(&w, &ours).unwrap();

    // Reading our export gives back exactly the same numbers.
    assert_eq!(read_onnx_weights(&ours).unwrap(), w);

    // Every policy reference vector passes.
    let policy = OnnxPolicy::load(ours.to_str().unwrap()).unwrap();
    assert_eq!(policy.fixed_k(), None);
    assert_eq!(policy.fixed_batch(), None);
    let dir = tmp.path().join("vectors");
    std::fs::create_dir(&dir).unwrap();
    std::fs::copy(fx.join("reference/policy.json"), dir.join("policy.json")).unwrap();
    let report = dacoop::conformance::run(&dir, Some(&policy)).unwrap();
    assert!(report.failed.is_empty(), "{:?}", report.failed);
    let cases: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(dir.join("policy.json")).unwrap()).unwrap();
    assert_eq!(report.passed, cases["cases"].as_array().unwrap().len());
    assert!(report.passed > 0);
    eprintln!("policy vectors: {} passed, 0 failed", report.passed);

    // And the two models agree on observations neither was recorded with.
    let original = OnnxPolicy::load(authors.to_str().unwrap()).unwrap();
    let obs = random_obs(400, 2, 7);
    let (qa, aa) = original.infer(2, &obs).unwrap();
    let (qb, ab) = policy.infer(2, &obs).unwrap();
    let (dq, da) = (max_abs_diff(&qa, &qb), max_abs_diff(&aa, &ab));
    eprintln!("400 random observations: max |ΔQ| = {dq:e}, max |Δattention| = {da:e}");
    assert!(dq < 1e-4 && da < 1e-4, "ΔQ {dq}, Δattention {da}");
}

#[test]
fn a_missing_or_misshapen_tensor_is_refused_by_name() {
    let tmp = tempfile::tempdir().unwrap();
    let p = tmp.path().join("bad.onnx");
    let good = NetWeights::random(1);
    write_onnx(&good, &p).unwrap();

    let mut w = good.clone();
    w.tensors.remove("layer4.bias");
    let e = write_onnx(&w, &p).unwrap_err();
    assert!(matches!(e, ExportError::Missing { .. }), "{e}");
    assert!(e.to_string().contains("layer4.bias"), "{e}");

    let mut w = good.clone();
    w.tensors
        .insert("key.weight".into(), (vec![64, 127], vec![0.0; 64 * 127]));
    let e = write_onnx(&w, &p).unwrap_err();
    assert!(matches!(e, ExportError::Shape { .. }), "{e}");
    assert!(e.to_string().contains("key.weight"), "{e}");
    assert!(e.to_string().contains("[64, 128]"), "{e}");

    let mut w = good.clone();
    w.tensors.get_mut("layer2.weight").unwrap().1.pop();
    let e = write_onnx(&w, &p).unwrap_err();
    assert!(e.to_string().contains("layer2.weight"), "{e}");

    let mut w = good.clone();
    w.tensors.get_mut("attention.bias").unwrap().1[0] = f32::NAN;
    let e = write_onnx(&w, &p).unwrap_err();
    assert!(e.to_string().contains("attention.bias"), "{e}");

    let mut w = good.clone();
    let t = w.tensors.remove("layer1.weight").unwrap();
    w.tensors.insert("f_e.weight".into(), t);
    let e = write_onnx(&w, &p).unwrap_err();
    assert!(e.to_string().contains("f_e.weight"), "{e}");

    assert!(matches!(
        write_onnx_fixed_k(&good, 0, &p).unwrap_err(),
        ExportError::BadK { k: 0 }
    ));

    // Reading: not a model, and a model without the network's layers.
    let junk = tmp.path().join("junk.onnx");
    std::fs::write(&junk, b"not a protobuf at all \xff\xff\xff").unwrap();
    assert!(read_onnx_weights(&junk).is_err());
    let e = read_onnx_weights(&tmp.path().join("absent.onnx")).unwrap_err();
    assert!(e.to_string().contains("absent.onnx"), "{e}");
    let empty = tmp.path().join("empty.onnx");
    std::fs::write(
        &empty,
        prost::Message::encode_to_vec(&tract_onnx::pb::ModelProto {
            graph: Some(Default::default()),
            ..Default::default()
        }),
    )
    .unwrap();
    let e = read_onnx_weights(&empty).unwrap_err();
    assert!(e.to_string().contains("is missing"), "{e}");
}

#[test]
fn an_export_for_four_teammates_computes_the_network() {
    let w = NetWeights::random(42);
    let tmp = tempfile::tempdir().unwrap();
    let any = tmp.path().join("anyk.onnx");
    let fixed = tmp.path().join("k4.onnx");
    write_onnx(&w, &any).unwrap();
    write_onnx_fixed_k(&w, 4, &fixed).unwrap();
    let k = 4;
    let rows = 6;
    let obs = random_obs(rows, k, 3);
    let (want_q, want_a): (Vec<f32>, Vec<f32>) = {
        let (mut q, mut a) = (Vec::new(), Vec::new());
        for r in obs.chunks(5 + 2 * k) {
            let (qr, ar) = forward(&w, r, k);
            q.extend(qr);
            a.extend(ar);
        }
        (q, a)
    };
    for (path, fixed_k) in [(&any, None), (&fixed, Some(4))] {
        let m = OnnxPolicy::load(path.to_str().unwrap()).unwrap();
        assert_eq!(m.fixed_k(), fixed_k);
        let (q, att) = m.infer(k, &obs).unwrap();
        assert_eq!(q.len(), rows * 24);
        assert_eq!(att.len(), rows * k);
        for row in att.chunks(k) {
            let s: f32 = row.iter().sum();
            assert!((s - 1.0).abs() < 1e-5, "attention row sums to {s}");
            assert!(row.iter().all(|&a| a > 0.0 && a < 1.0), "{row:?}");
        }
        let (dq, da) = (max_abs_diff(&q, &want_q), max_abs_diff(&att, &want_a));
        assert!(
            dq < 1e-4 && da < 1e-5,
            "{}: ΔQ {dq}, Δattention {da}",
            path.display()
        );
        // The random weights are not degenerate: the attention is not uniform.
        assert!(att.iter().any(|&a| (a - 0.25).abs() > 1e-3));
        // The same weights read back from the export.
        assert_eq!(read_onnx_weights(path).unwrap(), w);
    }
    // The K-agnostic export runs for other K too.
    let m = OnnxPolicy::load(any.to_str().unwrap()).unwrap();
    let obs3 = random_obs(5, 3, 9);
    let (q, att) = m.infer(3, &obs3).unwrap();
    let (want_q, want_a) = forward(&w, &obs3[11 * 4..11 * 5], 3);
    assert!(max_abs_diff(&q[24 * 4..], &want_q) < 1e-4);
    assert!(max_abs_diff(&att[3 * 4..], &want_a) < 1e-5);
}

#[test]
fn the_trainer_learns_the_network_the_runtime_flies() {
    // The learner's candle forward pass (neighbour-major, batched) against the same
    // plain loops the exports are checked against, for several K and rows.
    let w = NetWeights::random(7);
    let learner = Learner::new(LearnerConfig::default(), &w).unwrap();
    for k in 1..=4 {
        let rows = 5;
        let obs = random_obs(rows, k, 10 + k as u64);
        let (q, att) = learner.act(&obs, 5 + 2 * k).unwrap();
        assert_eq!((q.len(), att.len()), (rows * 24, rows * k));
        for (i, r) in obs.chunks(5 + 2 * k).enumerate() {
            let (want_q, want_a) = forward(&w, r, k);
            let dq = max_abs_diff(&q[24 * i..24 * (i + 1)], &want_q);
            let da = max_abs_diff(&att[k * i..k * (i + 1)], &want_a);
            assert!(
                dq < 1e-4 && da < 1e-5,
                "K {k} row {i}: ΔQ {dq}, Δattention {da}"
            );
        }
        if k > 1 {
            assert!(att.iter().any(|&a| (a - 1.0 / k as f32).abs() > 1e-3));
        }
    }
}
