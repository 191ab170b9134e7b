//! One control tick of the pursuit: the same core functions as `dacoop validate`, fed by
//! mocap instead of by its own kinematics. Pure and synchronous: poses in, setpoints out.

use rand_chacha::ChaCha8Rng;

use crate::arena::Arena;
use crate::frames::Arena3;
use crate::geom::Vec2;
use crate::policy::{Decisions, PolicyError, Runner};
use crate::pursuit::apf::inter_force;
use crate::pursuit::{
    obs_width, ApfOutput, ApfParams, Collision, EnvConfig, Mode, Outcome, PursuerStatus, World,
};

/// What a tick decided.
#[derive(Debug, Clone)]
pub struct TickOutput {
    /// Step count after this tick.
    pub t: u32,
    /// Set when the pursuit is over (judged on the poses this tick received).
    pub outcome: Option<Outcome>,
    /// Per pursuer: horizontal velocity setpoint (m/s, arena frame).
    pub pursuer_velocity: Vec<Arena3>,
    /// The evader drone's velocity when it flies the escape policy.
    pub evader_velocity: Arena3,
    pub status: Vec<PursuerStatus>,
    /// Per pursuer: the APF-A forces and heading.
    pub apf: Vec<ApfOutput>,
    /// Per pursuer: the plain-APF (unweighted) inter-robot force, for comparison.
    pub plain_inter: Vec<Vec2>,
    /// Per pursuer: action index (when the policy picks one), λ, η, and attention.
    pub actions: Vec<Option<u8>>,
    pub lambda: Vec<f64>,
    pub eta: Vec<f64>,
    pub attention: Vec<Vec<f64>>,
    pub observations: Vec<Vec<f64>>,
    /// What collided this tick, and with what.
    pub collisions: Vec<Collision>,
}

/// The pursuit state the gateway carries from tick to tick.
pub struct Pursuit {
    arena: std::sync::Arc<Arena>,
    env: EnvConfig,
    world: World,
    runner: Box<dyn Runner>,
    rng: ChaCha8Rng,
    obs64: Vec<f64>,
    obs: Vec<f32>,
    decisions: Decisions,
    /// The policy's actions are headings (ME, D3QN-att, MAAC), not APF-A parameters.
    headings: bool,
}

impl Pursuit {
    /// Starts a pursuit from the first poses (mm). Headings start at (0, 1), as in the
    /// reference. `env` carries the speeds (mm/s), the step (s) and the step limit.
    pub fn new(
        arena: std::sync::Arc<Arena>,
        env: EnvConfig,
        runner: Box<dyn Runner>,
        pursuers: &[Vec2],
        evader: Vec2,
        seed: u64,
    ) -> Pursuit {
        let n = pursuers.len();
        let world = World::from_positions(
            &arena,
            pursuers.to_vec(),
            vec![Vec2::new(0.0, 1.0); n],
            evader,
        );
        let w = obs_width(n.saturating_sub(1));
        Pursuit {
            arena,
            env,
            world,
            runner,
            rng: crate::pursuit::episode_rng(seed, 0),
            obs64: vec![0.0; n * w],
            obs: vec![0.0; n * w],
            decisions: Decisions::default(),
            headings: false,
        }
    }

    /// Flies a heading-action policy (see [`crate::policy::Policy::picks_headings`]): each
    /// pursuer turns toward a·15° from its own heading, as `World::step_headings` (the
    /// validator and the trainer) has it, instead of following APF-A.
    pub fn with_headings(mut self, headings: bool) -> Pursuit {
        self.headings = headings;
        self
    }

    /// Draws the evader's zigzag from `rng` instead: a validation episode's own stream,
    /// continued after its reset.
    pub fn with_rng(mut self, rng: ChaCha8Rng) -> Pursuit {
        self.rng = rng;
        self
    }

    /// The world as the last tick saw it.
    pub fn world(&self) -> &World {
        &self.world
    }

    /// One tick: judge the poses just measured (mm), then decide every pursuer's next
    /// heading with one batched policy call, and the evader's escape.
    pub fn tick(&mut self, pursuers: &[Vec2], evader: Vec2) -> Result<TickOutput, PolicyError> {
        let n = self.world.n();
        let k = n.saturating_sub(1);
        let last_distance = self.world.evader_distance.clone();
        self.world.t += 1;
        self.world.positions.copy_from_slice(&pursuers[..n]);
        self.world.evader = evader;
        let judged = self
            .world
            .assess(&self.arena, &self.env, Mode::Validation, &last_distance);
        let outcome = judged.outcome;

        self.world.observe(self.env.perception, &mut self.obs64);
        for (o, v) in self.obs.iter_mut().zip(&self.obs64) {
            *o = *v as f32;
        }
        self.decisions.clear();
        self.runner.decide(&self.obs, &mut self.decisions)?;
        // A heading policy's field is planned with zero (λ, η) (`World::plan_headings`), and
        // that is what the tick reports, not its action index read as APF-A parameters.
        let params = if self.headings {
            vec![
                ApfParams {
                    lambda: 0.0,
                    eta: 0.0
                };
                n
            ]
        } else {
            self.decisions.params.clone()
        };
        let attention = self.decisions.attention.clone();
        let (apf, evader_decision) = if self.headings {
            let mut desired = vec![Vec2::zeros(); n];
            self.world
                .action_headings(&self.decisions.actions, &mut desired);
            self.world
                .plan_headings(&self.arena, &self.env, &desired, &mut self.rng)
        } else {
            self.world
                .plan(&self.arena, &self.env, &params, &attention, &mut self.rng)
        };

        let speed = self.env.pursuer_speed / 1000.0;
        let mut pursuer_velocity = Vec::with_capacity(n);
        for (i, out) in apf.iter().enumerate() {
            self.world.headings[i] = out.heading;
            let active = !self.world.status[i].is_done() && outcome.is_none();
            pursuer_velocity.push(if active {
                Arena3::new(out.heading.x * speed, out.heading.y * speed, 0.0)
            } else {
                Arena3::default()
            });
        }
        let evader_velocity = if self.world.evader_frozen(&evader_decision) || outcome.is_some() {
            Arena3::default()
        } else {
            self.world.evader_mem.heading = evader_decision.velocity;
            Arena3::new(
                evader_decision.velocity.x / 1000.0,
                evader_decision.velocity.y / 1000.0,
                0.0,
            )
        };
        let plain_inter = (0..n)
            .map(|i| {
                inter_force(
                    i,
                    &self.world.positions,
                    params[i].lambda,
                    &[],
                    self.env.perception,
                )
            })
            .collect();
        let w = obs_width(k);
        Ok(TickOutput {
            t: self.world.t,
            outcome,
            pursuer_velocity,
            evader_velocity,
            status: self.world.status.clone(),
            apf,
            plain_inter,
            actions: self.decisions.actions.clone(),
            lambda: params.iter().map(|p| p.lambda).collect(),
            eta: params.iter().map(|p| p.eta).collect(),
            attention: attention.chunks(k.max(1)).map(|c| c.to_vec()).collect(),
            observations: self.obs64.chunks(w).map(|c| c.to_vec()).collect(),
            collisions: judged.collisions,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::policy::{FixedApf, Policy};
    use crate::pursuit::action_heading;
    use std::sync::Arc;

    /// Moves the poses by the tick's setpoints for one period `dt` (ideal kinematics) and
    /// asserts they land where the simulator's step put its world.
    fn integrate_and_compare(
        out: &TickOutput,
        dt: f64,
        pos: &mut [Vec2],
        ev: &mut Vec2,
        sim: &World,
    ) {
        for (p, v) in pos.iter_mut().zip(&out.pursuer_velocity) {
            *p += Vec2::new(v.x, v.y) * 1000.0 * dt;
        }
        *ev += Vec2::new(out.evader_velocity.x, out.evader_velocity.y) * 1000.0 * dt;
        for (a, b) in pos.iter().zip(&sim.positions) {
            assert!((a - b).norm() < 1e-6, "pursuer drifted: {a:?} vs {b:?}");
        }
        assert!((*ev - sim.evader).norm() < 1e-6);
    }

    /// The gateway's tick, fed with the kinematics the validator uses, flies the same
    /// trajectory as `World::step`.
    #[test]
    fn ticks_fed_with_ideal_kinematics_reproduce_the_simulator() {
        let arena = Arc::new(Arena::training());
        let env = EnvConfig::default();
        let policy = FixedApf {
            params: ApfParams {
                lambda: 4000.0 / 7.0,
                eta: 1e7,
            },
        };
        let mut rng = crate::pursuit::episode_rng(5, 0);
        let mut sim = World::reset(&arena, 3, &mut rng);
        let mut pursuit = Pursuit::new(
            arena.clone(),
            env.clone(),
            policy.runner(2).unwrap(),
            &sim.positions,
            sim.evader,
            99,
        );
        // Same evader random stream on both sides.
        pursuit.rng = crate::pursuit::episode_rng(5, 1);
        let mut sim_rng = crate::pursuit::episode_rng(5, 1);
        let mut runner = policy.runner(2).unwrap();
        let (mut pos, mut ev) = (sim.positions.clone(), sim.evader);
        for _ in 0..200 {
            let out = pursuit.tick(&pos, ev).unwrap();
            if out.outcome.is_some() {
                break;
            }
            let mut obs64 = vec![0.0; 27];
            sim.observe(env.perception, &mut obs64);
            let obs: Vec<f32> = obs64.iter().map(|&v| v as f32).collect();
            let mut d = Decisions::default();
            runner.decide(&obs, &mut d).unwrap();
            let rep = sim.step(
                &arena,
                &env,
                Mode::Validation,
                &d.params,
                &d.attention,
                &mut sim_rng,
            );
            // Integrate the gateway's setpoints for one period.
            integrate_and_compare(&out, env.dt, &mut pos, &mut ev, &sim);
            if rep.outcome.is_some() {
                break;
            }
        }
    }

    /// A heading policy whose actions change from call to call and pursuer to pursuer.
    struct Turner(usize);
    impl Runner for Turner {
        fn decide(&mut self, obs: &[f32], out: &mut Decisions) -> Result<(), PolicyError> {
            self.0 += 1;
            for (j, _) in obs.chunks(9).enumerate() {
                let a = ((self.0 / 4 + 7 * j) % 24) as u8;
                // As an ONNX heading runner does: the index read as (λ, η) too.
                out.params.push(crate::pursuit::decode_action(a as usize));
                out.actions.push(Some(a));
                out.attention.extend([0.5, 0.5]);
            }
            Ok(())
        }
    }

    /// With a heading policy the tick flies what `World::step_headings` (the validator,
    /// the trainer) flies: the action's heading, turn-limited, not APF-A's.
    #[test]
    fn heading_policies_fly_the_validators_headings() {
        let arena = Arc::new(Arena::training());
        let env = EnvConfig::default();
        let mut rng = crate::pursuit::episode_rng(8, 0);
        let mut sim = World::reset(&arena, 3, &mut rng);
        let mut pursuit = Pursuit::new(
            arena.clone(),
            env.clone(),
            Box::new(Turner(0)),
            &sim.positions,
            sim.evader,
            99,
        )
        .with_headings(true);
        pursuit.rng = crate::pursuit::episode_rng(8, 1);
        let mut sim_rng = crate::pursuit::episode_rng(8, 1);
        let mut turner = Turner(0);
        let (mut pos, mut ev) = (sim.positions.clone(), sim.evader);
        let mut turned = 0;
        for _ in 0..150 {
            let out = pursuit.tick(&pos, ev).unwrap();
            // The field was planned with zero (λ, η), and that is what the tick reports.
            assert!(
                out.lambda.iter().chain(&out.eta).all(|&x| x == 0.0),
                "{out:?}"
            );
            if out.outcome.is_some() {
                break;
            }
            let mut obs64 = vec![0.0; 27];
            sim.observe(env.perception, &mut obs64);
            let obs: Vec<f32> = obs64.iter().map(|&v| v as f32).collect();
            let mut d = Decisions::default();
            turner.decide(&obs, &mut d).unwrap();
            let desired: Vec<Vec2> = (0..3)
                .map(|j| action_heading(d.actions[j].unwrap(), sim.headings[j]))
                .collect();
            let before = sim.headings.clone();
            let rep = sim.step_headings(&arena, &env, Mode::Validation, &desired, &mut sim_rng);
            turned += before
                .iter()
                .zip(&sim.headings)
                .filter(|(a, b)| (*a - *b).norm() > 1e-3)
                .count();
            integrate_and_compare(&out, env.dt, &mut pos, &mut ev, &sim);
            if rep.outcome.is_some() {
                break;
            }
        }
        assert!(turned > 20, "the headings hardly turned: {turned}");
    }
}
