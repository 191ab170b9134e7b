//! Picks integration-test starts that capture robustly under vehicle lag: random starts
//! near the evader, each flown (`dacoop::validate::fly`, what `validate --vehicle` runs)
//! over a grid of vehicle time constants and timing seeds, ranked by captures.
//!
//! `lag_study CANDIDATES` — with `LAG_NEAR=arc` the pursuers start on an arc 0.5–0.9 m
//! round the evader, else in a row 1–1.6 m from it; `LAG_FROM` is the first candidate,
//! `LAG_TAUS` the time constants (default 0.08,0.1,0.12), `LAG_REPS` the timing seeds per
//! time constant (24). For a policy's rates under lag use `dacoop validate --vehicle`.
use std::sync::Arc;

use rand::Rng;
use rayon::prelude::*;

use dacoop::arena::Arena;
use dacoop::gateway::config::GatewayConfig;
use dacoop::geom::Vec2;
use dacoop::policy::OnnxPolicy;
use dacoop::pursuit::{EnvConfig, Outcome, World};
use dacoop::validate::{episode_rng, fly, timing_rng, Flown, VehicleModel};

fn env_or<T: std::str::FromStr>(key: &str, default: T) -> T {
    std::env::var(key)
        .ok()
        .and_then(|s| s.parse().ok())
        .unwrap_or(default)
}

/// A start near the evader, from candidate `c`.
fn start(arena: &Arena, c: u64, arc: bool) -> (Vec<Vec2>, Vec2) {
    let mut rng = episode_rng(c, 0);
    let (lo, hi) = (arena.boundary.min, arena.boundary.max);
    let ok = |p: Vec2| {
        p.x > lo.x + 250.0
            && p.x < hi.x - 250.0
            && p.y > lo.y + 250.0
            && p.y < hi.y - 250.0
            && arena.nearest_sample(p).1 > 300.0
    };
    loop {
        let e = Vec2::new(rng.random_range(lo.x..hi.x), rng.random_range(lo.y..hi.y));
        let ps: Vec<Vec2> = if arc {
            let r = rng.random_range(500.0..900.0);
            let th0: f64 = rng.random_range(0.0..std::f64::consts::TAU);
            let dth: f64 = rng.random_range(0.7..1.2);
            (0..3)
                .map(|k| {
                    let th = th0 + dth * k as f64;
                    e + Vec2::new(th.cos(), th.sin()) * r
                })
                .collect()
        } else {
            let d = rng.random_range(1000.0..1600.0);
            let ang: f64 = rng.random_range(0.0..std::f64::consts::TAU);
            let (u, v) = (
                Vec2::new(ang.cos(), ang.sin()),
                Vec2::new(-ang.sin(), ang.cos()),
            );
            [-600.0, 0.0, 600.0]
                .iter()
                .map(|&o| e - u * d + v * o)
                .collect()
        };
        if ok(e) && ps.iter().all(|&p| ok(p)) {
            return (ps, e);
        }
    }
}

fn main() -> anyhow::Result<()> {
    let candidates: u64 = std::env::args()
        .nth(1)
        .and_then(|s| s.parse().ok())
        .unwrap_or(100);
    let arena = Arc::new(Arena::training());
    let env = EnvConfig::default();
    let policy = OnnxPolicy::load("../shared/fixtures/policies/dacoop_a_authors.onnx")?;
    let gateway = GatewayConfig::builtin();
    let base = VehicleModel::lagged(&dacoop::loopback::tuning(&gateway));
    let flown = Flown {
        model: base.clone(),
        rules: gateway.rules(),
        altitude_m: gateway.altitude_m,
    };
    let cfg = flown.rules_for(3);
    let arc = std::env::var("LAG_NEAR").as_deref() == Ok("arc");
    let taus: Vec<f64> = std::env::var("LAG_TAUS")
        .map(|s| s.split(',').filter_map(|x| x.parse().ok()).collect())
        .unwrap_or_else(|_| vec![0.08, 0.1, 0.12]);
    let reps: u64 = env_or("LAG_REPS", 24);
    let from: u64 = env_or("LAG_FROM", 0);
    let mut rows: Vec<(u64, usize, f64, usize)> = (from..from + candidates)
        .into_par_iter()
        .map(|c| {
            let (ps, e) = start(&arena, c, arc);
            let world = World::from_positions(&arena, ps.clone(), vec![Vec2::new(0.0, 1.0); 3], e);
            let runs: Vec<(Outcome, u32)> = taus
                .iter()
                .flat_map(|&tau| (0..reps).map(move |r| (tau, r)))
                .map(|(tau, r)| {
                    let model = VehicleModel {
                        tau_s: tau,
                        ..base.clone()
                    };
                    fly(
                        &policy,
                        &arena,
                        &env,
                        &model,
                        &cfg,
                        flown.altitude_m,
                        &world,
                        episode_rng(r, 1),
                        timing_rng(r, c as usize),
                    )
                    .map_or((Outcome::Timeout, 0), |e| (e.outcome, e.steps))
                })
                .collect();
            let caps: Vec<u32> = runs
                .iter()
                .filter(|x| x.0 == Outcome::Captured)
                .map(|x| x.1)
                .collect();
            let mean = caps.iter().sum::<u32>() as f64 / caps.len().max(1) as f64;
            let cols = runs.iter().filter(|x| x.0 == Outcome::Collision).count();
            (c, caps.len(), mean, cols)
        })
        .collect();
    rows.sort_by(|a, b| b.1.cmp(&a.1).then(a.2.total_cmp(&b.2)));
    let total = taus.len() as u64 * reps;
    for (c, k, mean, cols) in rows.iter().take(10) {
        let (ps, e) = start(&arena, *c, arc);
        println!(
            "start {c}: {k}/{total} captured, {cols} collisions, mean {mean:.0} ticks; pursuers {:?} evader {:?}",
            ps.iter().map(|p| (p.x.round(), p.y.round())).collect::<Vec<_>>(),
            (e.x.round(), e.y.round())
        );
    }
    Ok(())
}
