//! Capture statistics of the authors' policy from fixed start positions (for choosing
//! integration-test scenarios that capture quickly and reliably).
use dacoop::arena::Arena;
use dacoop::geom::Vec2;
use dacoop::policy::{Decisions, OnnxPolicy, Policy};
use dacoop::pursuit::{EnvConfig, Mode, World};
use dacoop::validate::episode_rng;

/// Pursuer starts and the evader's start (mm).
type Start = (Vec<(f64, f64)>, (f64, f64));

fn main() {
    let arena = Arena::load(&std::env::args().nth(1).unwrap_or("training".into())).unwrap();
    let m = OnnxPolicy::load("../shared/fixtures/policies/dacoop_a_authors.onnx").unwrap();
    let env = EnvConfig::default();
    let cands: Vec<Start> = vec![
        (
            vec![(600.0, 3300.0), (1200.0, 3500.0), (1800.0, 3300.0)],
            (1000.0, 4600.0),
        ),
        (
            vec![(400.0, 3300.0), (1000.0, 3300.0), (1600.0, 3300.0)],
            (500.0, 4500.0),
        ),
        (
            vec![(2800.0, 3000.0), (2200.0, 3300.0), (3300.0, 3300.0)],
            (3200.0, 4600.0),
        ),
        (
            vec![(300.0, 2900.0), (900.0, 3100.0), (1500.0, 3300.0)],
            (400.0, 4700.0),
        ),
        (
            vec![(2200.0, 1700.0), (2800.0, 1700.0), (3300.0, 1700.0)],
            (3200.0, 300.0),
        ),
        (
            vec![(600.0, 1700.0), (1200.0, 1700.0), (1800.0, 1700.0)],
            (400.0, 300.0),
        ),
    ];
    for (ps, e) in cands {
        let (mut caps, mut col, mut tsum, mut tmax) = (0, 0, 0, 0);
        for seed in 0..200 {
            let mut rng = episode_rng(seed, 0);
            let mut w = World::from_positions(
                &arena,
                ps.iter().map(|&(x, y)| Vec2::new(x, y)).collect(),
                vec![Vec2::new(0.0, 1.0); 3],
                Vec2::new(e.0, e.1),
            );
            let mut r = m.runner(2).unwrap();
            loop {
                let mut o = vec![0.0; 27];
                w.observe(2000.0, &mut o);
                let of: Vec<f32> = o.iter().map(|&v| v as f32).collect();
                let mut d = Decisions::default();
                r.decide(&of, &mut d).unwrap();
                let rep = w.step(
                    &arena,
                    &env,
                    Mode::Validation,
                    &d.params,
                    &d.attention,
                    &mut rng,
                );
                if let Some(out) = rep.outcome {
                    match out {
                        dacoop::pursuit::Outcome::Captured => {
                            caps += 1;
                            tsum += w.t;
                            tmax = tmax.max(w.t);
                        }
                        dacoop::pursuit::Outcome::Collision => col += 1,
                        _ => {}
                    }
                    break;
                }
            }
        }
        println!(
            "{ps:?} {e:?}: capture {caps}/200 collision {col} mean {:.1} s max {:.1} s",
            tsum as f64 / caps.max(1) as f64 / 10.0,
            tmax as f64 / 10.0
        );
    }
}
