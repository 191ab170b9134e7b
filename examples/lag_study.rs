//! How vehicle lag changes a policy's captures: the gateway's control tick and safety
//! filter driving first-order vehicles (the simulated fleet's dynamics) instead of the
//! reference kinematics. Used to pick integration-test starts that capture robustly.
//!
//! `lag_study rate TAU LATENCY_MS EPISODES` — random starts, the validation rule.
//! `lag_study search CANDIDATES` — random starts ranked by captures over a grid of lags.
use std::collections::VecDeque;
use std::sync::Arc;

use rayon::prelude::*;

use dacoop::arena::Arena;
use dacoop::frames::Arena3;
use dacoop::gateway::config::GatewayConfig;
use dacoop::gateway::control::Pursuit;
use dacoop::gateway::safety_filter;
use dacoop::geom::Vec2;
use dacoop::policy::{OnnxPolicy, Policy};
use dacoop::pursuit::{EnvConfig, Outcome, World};
use dacoop::sim::dynamics::{DynamicsParams, Vehicle};
use dacoop::validate::episode_rng;

struct Setup {
    arena: Arc<Arena>,
    policy: OnnxPolicy,
    cfg: GatewayConfig,
    env: EnvConfig,
}

fn episode(s: &Setup, ps: &[Vec2], e: Vec2, tau: f64, lat_ms: usize, seed: u64) -> (Outcome, u32) {
    let p = DynamicsParams {
        tau,
        accel_limit: 4.0,
        max_speed: 2.0,
    };
    let mut veh: Vec<Vehicle> = ps
        .iter()
        .chain(std::iter::once(&e))
        .map(|q| Vehicle::at(Arena3::new(q.x / 1000.0, q.y / 1000.0, 0.5)))
        .collect();
    let mut pursuit = Pursuit::new(
        s.arena.clone(),
        s.env.clone(),
        s.policy.runner(ps.len() - 1).unwrap(),
        ps,
        e,
        seed,
    );
    let n = veh.len();
    let mut targets = vec![Arena3::default(); n];
    let mut queue: VecDeque<(usize, Vec<Arena3>)> = VecDeque::new();
    let mut step = 0usize;
    let mut refs: Vec<Arena3> = veh.iter().map(|v| v.position).collect();
    // Timing jitter: each tick's setpoints land 0–20 ms late, poses carry 1 mm noise.
    let mut jitter = episode_rng(seed, 7);
    use rand::Rng;
    loop {
        let pos: Vec<Vec2> = veh
            .iter()
            .map(|v| {
                v.position.plane_mm()
                    + Vec2::new(
                        jitter.random_range(-1.0..1.0),
                        jitter.random_range(-1.0..1.0),
                    )
            })
            .collect();
        let out = pursuit.tick(&pos[..n - 1], pos[n - 1]).unwrap();
        if let Some(o) = out.outcome {
            return (o, out.t);
        }
        let mut t = out.pursuer_velocity.clone();
        t.push(out.evader_velocity);
        let positions: Vec<Option<Arena3>> = veh.iter().map(|v| Some(v.position)).collect();
        let mut hover = vec![false; n];
        safety_filter(&s.arena, &s.cfg, &positions, &mut t, &mut hover);
        for (x, h) in t.iter_mut().zip(hover) {
            if h {
                *x = Arena3::default();
            }
        }
        // LAG_KP: track the reference kinematics (feed-forward plus position feedback).
        let kp = std::env::var("LAG_KP").map_or(0.0, |s| s.parse().unwrap());
        if kp > 0.0 {
            for i in 0..n {
                let q = veh[i].position;
                let r = refs[i];
                if ((r.x - q.x).powi(2) + (r.y - q.y).powi(2)).sqrt() > 0.15 {
                    refs[i] = q;
                }
                let r = refs[i];
                let c = t[i];
                refs[i] = Arena3::new(r.x + c.x * 0.1, r.y + c.y * 0.1, r.z);
                t[i] = Arena3::new(c.x + kp * (r.x - q.x), c.y + kp * (r.y - q.y), 0.0);
            }
        }
        let late = lat_ms / 10 + jitter.random_range(0..=2);
        queue.push_back((step + late, t));
        for _ in 0..10 {
            while queue.front().is_some_and(|(at, _)| *at <= step) {
                targets = queue.pop_front().unwrap().1;
            }
            for (i, (v, t)) in veh.iter_mut().zip(&targets).enumerate() {
                // LAG_WHICH=pursuers|evader: only those lag; the rest move ideally.
                let lagged = match std::env::var("LAG_WHICH").as_deref() {
                    Ok("pursuers") => i < n - 1,
                    Ok("evader") => i == n - 1,
                    Ok("none") => false,
                    _ => true,
                };
                let ideal = DynamicsParams {
                    tau: 0.0,
                    accel_limit: f64::INFINITY,
                    max_speed: 2.0,
                };
                v.step(*t, 0.01, if lagged { &p } else { &ideal });
            }
            step += 1;
        }
    }
}

fn main() {
    let a: Vec<String> = std::env::args().collect();
    let mut cfg = GatewayConfig::builtin();
    let knob = |k: &str, d: f64| std::env::var(k).map_or(d, |s| s.parse().unwrap());
    cfg.safety.min_separation_m = knob("LAG_SEP", cfg.safety.min_separation_m);
    cfg.safety.evader_separation_m = knob("LAG_ESEP", cfg.safety.evader_separation_m);
    cfg.safety.obstacle_margin_m = knob("LAG_OBS", cfg.safety.obstacle_margin_m);
    let max_steps: u32 = std::env::var("LAG_STEPS").map_or(1000, |s| s.parse().unwrap());
    let s = Setup {
        arena: Arc::new(Arena::training()),
        policy: OnnxPolicy::load("../shared/fixtures/policies/dacoop_a_authors.onnx").unwrap(),
        cfg,
        env: EnvConfig {
            max_steps,
            ..EnvConfig::default()
        },
    };
    // Random starts by the validation rule, or (LAG_NEAR=1) a row of pursuers 1–1.6 m
    // from the evader, which makes shorter test missions.
    let near = std::env::var("LAG_NEAR").is_ok();
    let start = |seed: u64| {
        let mut rng = episode_rng(seed, 0);
        if !near {
            let w = World::reset(&s.arena, 3, &mut rng);
            return (w.positions, w.evader);
        }
        use rand::Rng;
        let (lo, hi) = (s.arena.boundary.min, s.arena.boundary.max);
        let ok = |p: Vec2| {
            p.x > lo.x + 250.0
                && p.x < hi.x - 250.0
                && p.y > lo.y + 250.0
                && p.y < hi.y - 250.0
                && s.arena.nearest_sample(p).1 > 300.0
        };
        let arc = std::env::var("LAG_NEAR").as_deref() == Ok("arc");
        loop {
            let e = Vec2::new(rng.random_range(lo.x..hi.x), rng.random_range(lo.y..hi.y));
            if arc {
                // Pursuers on an arc 0.5–0.9 m round the evader.
                let r = rng.random_range(500.0..900.0);
                let th0: f64 = rng.random_range(0.0..std::f64::consts::TAU);
                let dth: f64 = rng.random_range(0.7..1.2);
                let ps: Vec<Vec2> = (0..3)
                    .map(|k| {
                        let th = th0 + dth * k as f64;
                        e + Vec2::new(th.cos(), th.sin()) * r
                    })
                    .collect();
                if ok(e) && ps.iter().all(|&p| ok(p)) {
                    return (ps, e);
                }
                continue;
            }
            let d = rng.random_range(1000.0..1600.0);
            let ang: f64 = rng.random_range(0.0..std::f64::consts::TAU);
            let (u, v) = (
                Vec2::new(ang.cos(), ang.sin()),
                Vec2::new(-ang.sin(), ang.cos()),
            );
            let ps: Vec<Vec2> = [-600.0, 0.0, 600.0]
                .iter()
                .map(|&o| e - u * d + v * o)
                .collect();
            if ok(e) && ps.iter().all(|&p| ok(p)) {
                return (ps, e);
            }
        }
    };
    match a.get(1).map(String::as_str) {
        Some("search") => {
            let n: u64 = a.get(2).map_or(100, |x| x.parse().unwrap());
            let taus: Vec<f64> = std::env::var("LAG_TAUS").map_or(vec![0.08, 0.1, 0.12], |s| {
                s.split(",").map(|x| x.parse().unwrap()).collect()
            });
            let grid: Vec<(f64, usize, u64)> = taus
                .iter()
                .flat_map(|&tau| {
                    (0..std::env::var("LAG_REPS").map_or(24, |s| s.parse().unwrap()))
                        .map(move |sd| (tau, 0, sd))
                })
                .collect();
            let from: u64 = std::env::var("LAG_FROM").map_or(0, |s| s.parse().unwrap());
            let mut rows: Vec<(u64, usize, f64, u32, usize)> = (from..from + n)
                .into_par_iter()
                .map(|c| {
                    let (ps, e) = start(c);
                    let r: Vec<(Outcome, u32)> = grid
                        .iter()
                        .map(|&(tau, l, sd)| episode(&s, &ps, e, tau, l, sd))
                        .collect();
                    let caps: Vec<u32> = r
                        .iter()
                        .filter(|x| x.0 == Outcome::Captured)
                        .map(|x| x.1)
                        .collect();
                    let mean = caps.iter().sum::<u32>() as f64 / caps.len().max(1) as f64;
                    let cols = r.iter().filter(|x| x.0 == Outcome::Collision).count();
                    (
                        c,
                        caps.len(),
                        mean,
                        caps.iter().copied().max().unwrap_or(0),
                        cols,
                    )
                })
                .collect();
            rows.sort_by(|a, b| b.1.cmp(&a.1).then(a.2.total_cmp(&b.2)));
            for (c, k, mean, max, cols) in rows.iter().take(10) {
                let (ps, e) = start(*c);
                println!(
                    "start seed {c}: {k}/{} captured, {cols} collisions, mean {mean:.0} steps, max {max}; pursuers {:?} evader {:?}",
                    grid.len(),
                    ps.iter().map(|p| (p.x.round(), p.y.round())).collect::<Vec<_>>(),
                    (e.x.round(), e.y.round())
                );
            }
        }
        _ => {
            let tau: f64 = a.get(2).map_or(0.1, |x| x.parse().unwrap());
            let lat: usize = a.get(3).map_or(0, |x| x.parse().unwrap());
            let eps: u64 = a.get(4).map_or(300, |x| x.parse().unwrap());
            let r: Vec<(Outcome, u32)> = (0..eps)
                .into_par_iter()
                .map(|sd| {
                    let (ps, e) = start(sd);
                    episode(&s, &ps, e, tau, lat, sd)
                })
                .collect();
            let count = |o| r.iter().filter(|x| x.0 == o).count();
            println!(
                "tau {tau} s, latency {lat} ms, {eps} random starts: captured {}, collisions {}, timeouts {}",
                count(Outcome::Captured),
                count(Outcome::Collision),
                count(Outcome::Timeout)
            );
        }
    }
}
