//! Prints the first steps of the authors' policy from one start (compare with a live run).
use dacoop::arena::Arena;
use dacoop::geom::Vec2;
use dacoop::policy::{Decisions, OnnxPolicy, Policy};
use dacoop::pursuit::{EnvConfig, Mode, World};

fn main() {
    let arena = Arena::training();
    let m = OnnxPolicy::load("../shared/fixtures/policies/dacoop_a_authors.onnx").unwrap();
    let env = EnvConfig::default();
    let mut rng = dacoop::validate::episode_rng(0, 0);
    let ps = [(2200.0, 1700.0), (2800.0, 1700.0), (3300.0, 1700.0)];
    let mut w = World::from_positions(
        &arena,
        ps.iter().map(|&(x, y)| Vec2::new(x, y)).collect(),
        vec![Vec2::new(0.0, 1.0); 3],
        Vec2::new(3200.0, 300.0),
    );
    let mut r = m.runner(2).unwrap();
    for _ in 0..60 {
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
        if w.t % 5 == 1 {
            println!(
                "{} {:?} ev {:?} act {:?}",
                w.t,
                w.positions
                    .iter()
                    .map(|p| ((p.x / 10.0).round() / 100.0, (p.y / 10.0).round() / 100.0))
                    .collect::<Vec<_>>(),
                (
                    (w.evader.x / 10.0).round() / 100.0,
                    (w.evader.y / 10.0).round() / 100.0
                ),
                d.actions
            );
        }
        if rep.outcome.is_some() {
            println!("{:?} at {}", rep.outcome, w.t);
            break;
        }
    }
}
