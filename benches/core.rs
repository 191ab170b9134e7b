//! Criterion benches of the pursuit core and the policy runtime.
//!
//! - `env_step/apf` and `env_step/policy`: one environment step with 3 pursuers, with the
//!   fixed-parameter baseline and with the authors' ONNX policy (observation, inference,
//!   APF-A, evader, judging).
//! - `inference/batch_3`, `inference/batch_32`: one batched policy call.
//!
//! The policy benches need `../shared/fixtures/policies/dacoop_a_authors.onnx`; they are
//! skipped, with a message, without it.

use std::hint::black_box;

use criterion::{criterion_group, criterion_main, Criterion};
use dacoop::arena::Arena;
use dacoop::policy::{Decisions, FixedApf, OnnxPolicy, Policy};
use dacoop::pursuit::{obs_width, ApfParams, EnvConfig, Mode, World};
use dacoop::validate::episode_rng;

const MODEL: &str = "../shared/fixtures/policies/dacoop_a_authors.onnx";

fn bench_step(c: &mut Criterion, name: &str, policy: &dyn Policy) {
    let arena = Arena::training();
    let env = EnvConfig::default();
    let n = 3;
    let width = obs_width(n - 1);
    let mut runner = policy.runner(n - 1).expect("runner");
    let mut rng = episode_rng(1, 0);
    let mut world = World::reset(&arena, n, &mut rng);
    let mut obs64 = vec![0.0; n * width];
    let mut obs = vec![0.0f32; n * width];
    let mut d = Decisions::default();
    c.bench_function(name, |b| {
        b.iter(|| {
            world.observe(env.perception, &mut obs64);
            for (o, v) in obs.iter_mut().zip(&obs64) {
                *o = *v as f32;
            }
            d.clear();
            runner.decide(&obs, &mut d).expect("decide");
            let r = world.step(
                &arena,
                &env,
                Mode::Training,
                &d.params,
                &d.attention,
                &mut rng,
            );
            if r.outcome.is_some() {
                world = World::reset(&arena, n, &mut rng);
            }
            black_box(&world);
        })
    });
}

fn benches(c: &mut Criterion) {
    bench_step(
        c,
        "env_step/apf",
        &FixedApf {
            params: ApfParams {
                lambda: 2000.0,
                eta: 1e7,
            },
        },
    );
    if !std::path::Path::new(MODEL).exists() {
        eprintln!("skipping policy benches: {MODEL} not found");
        return;
    }
    let model = OnnxPolicy::load(MODEL).expect("load model");
    bench_step(c, "env_step/policy", &model);
    for batch in [3usize, 32] {
        let mut runner = model.runner(2).expect("runner");
        let obs: Vec<f32> = (0..batch * 9)
            .map(|i| ((i * 7919) % 1000) as f32 / 1000.0)
            .collect();
        let mut d = Decisions::default();
        c.bench_function(&format!("inference/batch_{batch}"), |b| {
            b.iter(|| {
                d.clear();
                runner.decide(black_box(&obs), &mut d).expect("decide");
            })
        });
    }
}

criterion_group!(core, benches);
criterion_main!(core);
