//! Learning steps per second of the trainer's network at batch 128 (K = 2), on this
//! machine's CPU. (The criterion bench `learn_step` measures the same.)
use dacoop::train::net::{Batch, Learner, LearnerConfig};
use rand::{Rng, SeedableRng};

fn main() {
    let mut r = rand_chacha::ChaCha8Rng::seed_from_u64(1);
    let (n, w) = (128, 9);
    let mut v = |m: usize| -> Vec<f32> { (0..m).map(|_| r.random_range(-1.0..1.0)).collect() };
    let b = Batch {
        obs: v(n * w),
        next_obs: v(n * w),
        rewards: v(n),
        actions: (0..n as u32).map(|i| i % 24).collect(),
        done: vec![0.0; n],
        weights: vec![1.0; n],
        width: w,
    };
    let mut l = Learner::new(
        LearnerConfig::default(),
        &dacoop::policy::export::NetWeights::random(1),
    )
    .unwrap();
    for _ in 0..50 {
        l.learn(&b).unwrap();
    }
    let steps = 1000;
    let t = std::time::Instant::now();
    for _ in 0..steps {
        l.learn(&b).unwrap();
    }
    let s = t.elapsed().as_secs_f64();
    println!(
        "{steps} learning steps at batch {n}: {:.2} s, {:.0} steps/s, {:.2} ms/step",
        s,
        steps as f64 / s,
        s * 1000.0 / steps as f64
    );
}
