//! Criterion benches of the trainer.
//!
//! - `train/collect`: eight training-mode episodes (3 pursuers, ε = 1, the current network
//!   exported to ONNX and run by tract) in parallel on one collection thread per core;
//!   throughput in environment steps.
//! - `train/learn_step_batch_128`: one learning step as the trainer takes it — a
//!   prioritised sample of 128 from the replay, the double-Q TD loss with the KL term,
//!   backward, Adam, new priorities. The step is the learner's hand-written forward and
//!   backward pass (`train::net`), its matrix products on the calling thread whatever
//!   `RAYON_NUM_THREADS` says: about 1.1 ms (900 steps/s) on the 2-core development
//!   machine, against 4.4 to 5.6 ms for the candle-autodiff step before it (whose
//!   products did read it). Figures to compare with earlier ones come from
//!   `RAYON_NUM_THREADS=1 cargo bench --bench train -- learn_step`.

use std::hint::black_box;

use criterion::{criterion_group, criterion_main, Criterion, Throughput};
use dacoop::arena::Arena;
use dacoop::policy::export::{write_onnx, NetWeights};
use dacoop::policy::OnnxPolicy;
use dacoop::pursuit::{EnvConfig, Mode};
use dacoop::train::net::{Learner, LearnerConfig};
use dacoop::train::replay::{Replay, Transition};
use dacoop::train::rollout::{self, RolloutOptions};
use dacoop::train::ActionSpace;
use rand::{Rng, SeedableRng};

fn benches(c: &mut Criterion) {
    let dir = tempfile::tempdir().expect("temp dir");
    let path = dir.path().join("bench.onnx");
    write_onnx(&NetWeights::random(1), &path).expect("export");
    let policy = OnnxPolicy::load(path.to_str().expect("utf-8")).expect("load");
    let arena = Arena::training();
    let env = EnvConfig::default();
    let opts = RolloutOptions {
        arena: &arena,
        env: &env,
        pursuers: 3,
        mode: Mode::Training,
        actions: ActionSpace::ApfA,
        seed: 1,
        collect: true,
    };
    let idx: Vec<(usize, f64)> = (0..8).map(|i| (i, 1.0)).collect();
    // Collection threads as `dacoop train` starts them: one per core.
    let pool = rayon::ThreadPoolBuilder::new()
        .num_threads(std::thread::available_parallelism().map_or(2, |n| n.get()))
        .build()
        .expect("collection threads");
    let steps: u64 = rollout::run(&policy, &opts, &idx)
        .expect("rollout")
        .iter()
        .map(|r| r.steps as u64)
        .sum();
    let mut g = c.benchmark_group("train");
    g.sample_size(10);
    g.throughput(Throughput::Elements(steps));
    g.bench_function("collect", |b| {
        b.iter(|| black_box(pool.install(|| rollout::run(&policy, &opts, &idx).expect("rollout"))))
    });

    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(2);
    let mut replay = Replay::new(20_000, 9, 0.6, 0.01);
    for _ in 0..20_000 {
        let mut v = || {
            (0..9)
                .map(|_| rng.random_range(-1.0..1.0))
                .collect::<Vec<f32>>()
        };
        let (obs, next_obs) = (v(), v());
        replay.push(&Transition {
            obs,
            next_obs,
            action: rng.random_range(0..24),
            reward: rng.random_range(-1.0..1.0),
            done: rng.random_bool(0.01),
        });
    }
    let mut learner =
        Learner::new(LearnerConfig::default(), &NetWeights::random(3)).expect("learner");
    g.throughput(Throughput::Elements(1));
    g.sample_size(20);
    g.bench_function("learn_step_batch_128", |b| {
        b.iter(|| {
            let s = replay.sample(128, 0.5, &mut rng).expect("sample");
            let r = learner.learn(&s.batch).expect("learn");
            replay.update(&s.slots, &r.td_abs);
            black_box(r.loss)
        })
    });
    g.finish();
}

criterion_group!(train, benches);
criterion_main!(train);
