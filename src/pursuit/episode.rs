//! One pursuit: reset, the step order, captures, collisions, timeouts and rewards
//! (REFERENCE.md, "Robots", "Step order", "Episode outcome", "Training").

use super::apf::{apf_heading, turn_limit, ApfInput, ApfOutput, ApfParams};
use super::draws::Draws;
use super::evader::{evader_decision, EvaderDecision, EvaderMemory};
use super::observation::{obs_width, observe_into};
use super::EnvConfig;
use crate::arena::Arena;
use crate::geom::{dist, norm, Vec2};

/// Validation ends an episode at the first collision; training puts the pursuer back at
/// its start and goes on.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Mode {
    Validation,
    Training,
}

/// A pursuer's `done` code in the reference: 0, 1, 2, 3.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize)]
#[serde(rename_all = "snake_case")]
pub enum PursuerStatus {
    Active,
    Captured,
    TimedOut,
    Collided,
}

impl PursuerStatus {
    /// Whether the pursuer no longer moves (the reference's `done != 0`).
    pub fn is_done(self) -> bool {
        self != PursuerStatus::Active
    }
}

/// How an episode ended.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize)]
#[serde(rename_all = "snake_case")]
pub enum Outcome {
    Captured,
    Collision,
    Timeout,
}

/// The state of one pursuit.
#[derive(Debug, Clone)]
pub struct World {
    /// Steps taken.
    pub t: u32,
    pub positions: Vec<Vec2>,
    /// Unit-ish headings (the reference rounds them to 3 decimals, so not exactly unit).
    pub headings: Vec<Vec2>,
    /// Start positions, where training puts a collided pursuer back.
    pub origins: Vec<Vec2>,
    pub status: Vec<PursuerStatus>,
    pub evader: Vec2,
    pub evader_mem: EvaderMemory,
    /// Per pursuer, the point o: nearest obstacle sample or virtual obstacle.
    pub nearest: Vec<Vec2>,
    /// Per pursuer, distance to the nearest real obstacle sample.
    pub obstacle_distance: Vec<f64>,
    /// Per pursuer, distance to the evader.
    pub evader_distance: Vec<f64>,
}

/// What one step did, for rewards, recording and the dashboard.
#[derive(Debug, Clone)]
pub struct StepReport {
    pub rewards: Vec<f64>,
    /// Pursuers that collided during this step.
    pub collided: Vec<bool>,
    pub apf: Vec<ApfOutput>,
    pub evader: EvaderDecision,
    /// Set when the episode is over.
    pub outcome: Option<Outcome>,
}

impl World {
    /// A fresh episode with `n` pursuers: pursuers in a row `spawn.pursuer_spacing` apart
    /// from a uniform base point, heading (0, 1); the evader uniform in its region, heading
    /// (0, 1). Rows wrap when the formation is wider than the pursuer region.
    pub fn reset<D: Draws + ?Sized>(arena: &Arena, n: usize, rng: &mut D) -> World {
        let sp = &arena.spawn;
        let ev = &sp.evader;
        let evader = Vec2::new(
            uniform(rng, ev.min.x, ev.max.x),
            uniform(rng, ev.min.y, ev.max.y),
        );
        let reg = &sp.pursuers;
        let s = sp.pursuer_spacing;
        let per_row = ((((reg.max.x - reg.min.x) / s).floor() as usize) + 1)
            .max(1)
            .min(n.max(1));
        let rows = n.div_ceil(per_row).max(1);
        let base = Vec2::new(
            uniform(
                rng,
                reg.min.x,
                (reg.max.x - s * (per_row - 1) as f64).max(reg.min.x),
            ),
            uniform(
                rng,
                reg.min.y,
                (reg.max.y - s * (rows - 1) as f64).max(reg.min.y),
            ),
        );
        let positions: Vec<Vec2> = (0..n)
            .map(|i| base + Vec2::new(s * (i % per_row) as f64, s * (i / per_row) as f64))
            .collect();
        World::from_positions(arena, positions, vec![Vec2::new(0.0, 1.0); n], evader)
    }

    /// A world at given positions and headings, every pursuer active.
    pub fn from_positions(
        arena: &Arena,
        positions: Vec<Vec2>,
        headings: Vec<Vec2>,
        evader: Vec2,
    ) -> World {
        let n = positions.len();
        let mut w = World {
            t: 0,
            origins: positions.clone(),
            positions,
            headings,
            status: vec![PursuerStatus::Active; n],
            evader,
            evader_mem: EvaderMemory::new(),
            nearest: vec![Vec2::zeros(); n],
            obstacle_distance: vec![0.0; n],
            evader_distance: vec![0.0; n],
        };
        w.update_features(arena);
        w
    }

    /// Number of pursuers.
    pub fn n(&self) -> usize {
        self.positions.len()
    }

    /// Whether any pursuer has captured the evader.
    pub fn any_captured(&self) -> bool {
        self.status.contains(&PursuerStatus::Captured)
    }

    /// Recomputes nearest obstacles (with virtual obstacles at captured pursuers) and
    /// distances to the evader.
    pub fn update_features(&mut self, arena: &Arena) {
        let virtuals: Vec<Vec2> = self
            .positions
            .iter()
            .zip(&self.status)
            .filter(|(_, s)| s.is_done())
            .map(|(p, _)| p + Vec2::new(1.0, 1.0))
            .collect();
        for i in 0..self.n() {
            let p = self.positions[i];
            let (idx, d) = arena.nearest_sample(p);
            self.obstacle_distance[i] = d;
            let mut best = (arena.samples().get(idx).copied().unwrap_or(p), d);
            for &v in &virtuals {
                let dv = dist(v, p);
                if dv < best.1 {
                    best = (v, dv);
                }
            }
            self.nearest[i] = best.0;
            self.evader_distance[i] = dist(p, self.evader);
        }
    }

    /// Writes every pursuer's observation, row after row, into `out`
    /// (`n · obs_width(n − 1)` numbers).
    pub fn observe(&self, perception: f64, out: &mut [f64]) {
        let w = obs_width(self.n().saturating_sub(1));
        let flag = self.any_captured();
        for i in 0..self.n() {
            observe_into(
                i,
                &self.positions,
                &self.headings,
                self.evader,
                self.nearest[i],
                flag,
                perception,
                &mut out[i * w..(i + 1) * w],
            );
        }
    }

    /// The decisions of one step from the current state, without moving anyone: every
    /// pursuer's APF-A heading with its parameters and attention (`attention` holds n − 1
    /// scores per pursuer, row after row), and the evader's escape decision (which updates
    /// its zigzag and slip memory). The live gateway flies these; [`World::step`] moves by
    /// them.
    pub fn plan<D: Draws + ?Sized>(
        &mut self,
        arena: &Arena,
        cfg: &EnvConfig,
        params: &[ApfParams],
        attention: &[f64],
        rng: &mut D,
    ) -> (Vec<ApfOutput>, EvaderDecision) {
        let k = self.n().saturating_sub(1);
        let apf = (0..self.n())
            .map(|i| {
                apf_heading(
                    &ApfInput {
                        index: i,
                        positions: &self.positions,
                        heading: self.headings[i],
                        evader: self.evader,
                        nearest: self.nearest[i],
                        params: params[i],
                        attention: &attention[i * k..(i + 1) * k],
                        perception: cfg.perception,
                    },
                    cfg.turn_limit,
                )
            })
            .collect();
        let evader = evader_decision(
            arena,
            &self.positions,
            self.evader,
            cfg.evader_speed,
            cfg.pursuer_speed,
            &mut self.evader_mem,
            rng,
        );
        (apf, evader)
    }

    /// Whether the evader stands still this step: once any pursuer has captured, or when
    /// it is within 30 mm of an obstacle.
    pub fn evader_frozen(&self, decision: &EvaderDecision) -> bool {
        self.any_captured() || decision.nearest_obstacle < 30.0
    }

    /// Advances one step: [`World::plan`], then pursuers move along their new headings and
    /// the evader by its velocity, then captures, collisions and rewards
    /// ([`World::assess`]).
    pub fn step<D: Draws + ?Sized>(
        &mut self,
        arena: &Arena,
        cfg: &EnvConfig,
        mode: Mode,
        params: &[ApfParams],
        attention: &[f64],
        rng: &mut D,
    ) -> StepReport {
        self.t += 1;
        let last_distance = self.evader_distance.clone();
        let (apf, evader) = self.plan(arena, cfg, params, attention, rng);
        self.advance(arena, cfg, mode, apf, evader, &last_distance)
    }

    /// Advances one step with each pursuer turning towards a heading of its own (within
    /// the turn limit) instead of its APF-A heading: the action space of the paper's ME
    /// and D3QN-att comparisons. The reported `apf` outputs carry the headings flown.
    pub fn step_headings<D: Draws + ?Sized>(
        &mut self,
        arena: &Arena,
        cfg: &EnvConfig,
        mode: Mode,
        desired: &[Vec2],
        rng: &mut D,
    ) -> StepReport {
        self.t += 1;
        let last_distance = self.evader_distance.clone();
        let n = self.n();
        let params = vec![
            ApfParams {
                lambda: 0.0,
                eta: 0.0
            };
            n
        ];
        let attention = vec![0.0; n * n.saturating_sub(1)];
        let (mut apf, evader) = self.plan(arena, cfg, &params, &attention, rng);
        for (i, out) in apf.iter_mut().enumerate() {
            out.heading = turn_limit(self.headings[i], desired[i], cfg.turn_limit);
        }
        self.advance(arena, cfg, mode, apf, evader, &last_distance)
    }

    fn advance(
        &mut self,
        arena: &Arena,
        cfg: &EnvConfig,
        mode: Mode,
        apf: Vec<ApfOutput>,
        evader: EvaderDecision,
        last_distance: &[f64],
    ) -> StepReport {
        let step_len = cfg.pursuer_speed * cfg.dt;
        for (i, out) in apf.iter().enumerate() {
            if !self.status[i].is_done() {
                self.positions[i] += out.heading * step_len;
            }
            self.headings[i] = out.heading;
        }
        if !self.evader_frozen(&evader) {
            self.evader += evader.velocity * cfg.dt;
            self.evader_mem.heading = evader.velocity;
        }
        let (rewards, collided, outcome) = self.assess(arena, cfg, mode, last_distance);
        StepReport {
            rewards,
            collided,
            apf,
            evader,
            outcome,
        }
    }

    /// Judges the current positions: captures (radius 200, 300 once any pursuer has
    /// captured), timeouts at `max_steps`, collisions (training puts the pursuer back at its
    /// start), rewards against `last_distance`, and whether the episode is over.
    pub fn assess(
        &mut self,
        arena: &Arena,
        cfg: &EnvConfig,
        mode: Mode,
        last_distance: &[f64],
    ) -> (Vec<f64>, Vec<bool>, Option<Outcome>) {
        self.update_features(arena);
        let (rewards, collided) = self.judge(cfg, mode, last_distance);
        self.update_features(arena);
        let outcome = if collided.iter().any(|&c| c) && mode == Mode::Validation {
            Some(Outcome::Collision)
        } else if self
            .status
            .iter()
            .all(|s| matches!(s, PursuerStatus::Captured | PursuerStatus::TimedOut))
        {
            Some(if self.t < cfg.max_steps {
                Outcome::Captured
            } else {
                Outcome::Timeout
            })
        } else {
            None
        };
        (rewards, collided, outcome)
    }

    /// Captures, timeouts, collisions and rewards after the robots moved.
    fn judge(
        &mut self,
        cfg: &EnvConfig,
        mode: Mode,
        last_distance: &[f64],
    ) -> (Vec<f64>, Vec<bool>) {
        let n = self.n();
        let radius = if self.any_captured() {
            cfg.capture_radius_after_first
        } else {
            cfg.capture_radius
        };
        let mut rewards = vec![0.0; n];
        let mut collided = vec![false; n];
        let mut status = self.status.clone();
        let mut positions = self.positions.clone();
        for i in 0..n {
            let p = self.positions[i];
            if norm(p - self.evader) < radius {
                rewards[i] = 20.0;
                status[i] = PursuerStatus::Captured;
                continue;
            }
            status[i] = if self.t >= cfg.max_steps {
                PursuerStatus::TimedOut
            } else {
                PursuerStatus::Active
            };
            let d_obs = self.obstacle_distance[i];
            let mut r = 0.0;
            let mut hit = false;
            if d_obs < cfg.obstacle_collision {
                r -= 20.0;
                hit = true;
            } else if d_obs <= 150.0 {
                r -= 2.0;
            }
            let nearest_mate = (0..n)
                .filter(|&j| j != i)
                .map(|j| norm(p - self.positions[j]))
                .fold(f64::INFINITY, f64::min);
            if nearest_mate <= cfg.teammate_collision {
                r -= 20.0;
                hit = true;
            }
            if hit {
                collided[i] = true;
                match mode {
                    Mode::Training => positions[i] = self.origins[i],
                    Mode::Validation => status[i] = PursuerStatus::Collided,
                }
            }
            rewards[i] = r + (last_distance[i] - self.evader_distance[i]) / 200.0;
        }
        self.status = status;
        self.positions = positions;
        (rewards, collided)
    }
}

fn uniform<D: Draws + ?Sized>(rng: &mut D, lo: f64, hi: f64) -> f64 {
    lo + rng.uniform() * (hi - lo)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::pursuit::decode_action;
    use crate::validate::episode_rng;

    fn params(n: usize) -> Vec<ApfParams> {
        vec![decode_action(9); n]
    }

    /// A world in the open middle of the training arena, far from every obstacle.
    fn open_world(positions: &[(f64, f64)], evader: (f64, f64)) -> (Arena, World) {
        let arena = Arena::training();
        let ps: Vec<Vec2> = positions.iter().map(|&(x, y)| Vec2::new(x, y)).collect();
        let n = ps.len();
        let w = World::from_positions(
            &arena,
            ps,
            vec![Vec2::new(0.0, 1.0); n],
            Vec2::new(evader.0, evader.1),
        );
        (arena, w)
    }

    #[test]
    fn reset_places_a_row_inside_the_spawn_regions() {
        let arena = Arena::training();
        for seed in 0..50 {
            let w = World::reset(&arena, 3, &mut episode_rng(seed, 0));
            let base = w.positions[0];
            assert!(
                (200.0..=2600.0).contains(&base.x) && (200.0..=800.0).contains(&base.y),
                "{base:?}"
            );
            assert!((w.positions[1] - base - Vec2::new(400.0, 0.0)).norm() < 1e-9);
            assert!((w.positions[2] - base - Vec2::new(800.0, 0.0)).norm() < 1e-9);
            assert!(
                (200.0..=3400.0).contains(&w.evader.x) && (4200.0..=4800.0).contains(&w.evader.y)
            );
            assert!(w.headings.iter().all(|h| *h == Vec2::new(0.0, 1.0)));
            assert_eq!(w.origins, w.positions);
        }
        // Twelve pursuers do not fit one row of the 3.2 m region: they wrap, 0.4 m apart.
        let w = World::reset(&arena, 12, &mut episode_rng(1, 0));
        assert!((w.positions[9] - w.positions[0] - Vec2::new(0.0, 400.0)).norm() < 1e-9);
        assert!(w.positions.iter().all(|p| p.x <= 3400.0 && p.y <= 800.0));
    }

    #[test]
    fn capture_radius_grows_to_300_after_the_first_capture() {
        // Pursuer 0 is 150 from the evader (captured at 200); pursuer 1 is 250 away: it is
        // not captured in the first step, but is once the radius is 300.
        let (arena, mut w) = open_world(
            &[(1800.0, 1650.0), (2050.0, 1800.0), (600.0, 1800.0)],
            (1800.0, 1800.0),
        );
        let cfg = EnvConfig::default();
        w.judge(&cfg, Mode::Validation, &w.evader_distance.clone());
        assert_eq!(w.status[0], PursuerStatus::Captured);
        assert_eq!(w.status[1], PursuerStatus::Active);
        w.judge(&cfg, Mode::Validation, &w.evader_distance.clone());
        assert_eq!(w.status[1], PursuerStatus::Captured);
        assert_eq!(w.status[2], PursuerStatus::Active);
        // Once any pursuer has captured, the evader stays put.
        let before = w.evader;
        let mut rng = episode_rng(0, 0);
        w.step(
            &arena,
            &cfg,
            Mode::Validation,
            &params(3),
            &[0.0; 6],
            &mut rng,
        );
        assert_eq!(w.evader, before);
    }

    #[test]
    fn a_teammate_collision_ends_validation_but_resets_the_pursuer_in_training() {
        let cfg = EnvConfig::default();
        let start = [(1000.0, 1800.0), (1150.0, 1800.0), (2500.0, 1800.0)];
        let (_, mut w) = open_world(&start, (1800.0, 4600.0));
        let (rewards, collided) = w.judge(&cfg, Mode::Validation, &w.evader_distance.clone());
        assert_eq!(collided, vec![true, true, false]);
        assert_eq!(w.status[0], PursuerStatus::Collided);
        assert!((rewards[0] + 20.0).abs() < 1e-12);

        let (_, mut w) = open_world(&start, (1800.0, 4600.0));
        w.positions[0] = Vec2::new(1000.0, 1700.0);
        w.positions[1] = Vec2::new(1100.0, 1750.0);
        let last = w.evader_distance.clone();
        w.update_features(&Arena::training());
        let (rewards, collided) = w.judge(&cfg, Mode::Training, &last);
        assert!(collided[0] && collided[1]);
        assert_eq!(
            w.positions[0],
            Vec2::new(1000.0, 1800.0),
            "put back at its start"
        );
        assert_eq!(w.status[0], PursuerStatus::Active);
        // −20, plus the approach term for having moved (last distance minus the new one) / 200.
        let moved = Vec2::new(1000.0, 1700.0);
        let approach = (last[0] - (w.evader - moved).norm()) / 200.0;
        assert!(
            (rewards[0] - (-20.0 + approach)).abs() < 1e-9,
            "{}",
            rewards[0]
        );
    }

    #[test]
    fn obstacle_proximity_costs_2_within_150_and_collides_within_100() {
        let cfg = EnvConfig::default();
        // o3 spans y 2450..2550; stand below it at 120 mm and at 90 mm.
        let (_, mut w) = open_world(
            &[(1800.0, 2330.0), (1000.0, 1800.0), (2600.0, 1800.0)],
            (1800.0, 4600.0),
        );
        let (r, c) = w.judge(&cfg, Mode::Training, &w.evader_distance.clone());
        assert!(!c[0] && (r[0] + 2.0).abs() < 1e-12, "{r:?}");
        let (arena, mut w) = open_world(
            &[(1800.0, 2360.0), (1000.0, 1800.0), (2600.0, 1800.0)],
            (1800.0, 4600.0),
        );
        w.update_features(&arena);
        let (_, c) = w.judge(&cfg, Mode::Validation, &w.evader_distance.clone());
        assert!(c[0]);
        assert_eq!(w.status[0], PursuerStatus::Collided);
    }

    #[test]
    fn an_episode_that_runs_out_of_steps_is_a_timeout() {
        let (arena, mut w) = open_world(
            &[(600.0, 1800.0), (1100.0, 1800.0), (1600.0, 1800.0)],
            (3000.0, 4600.0),
        );
        let cfg = EnvConfig {
            max_steps: 5,
            ..EnvConfig::default()
        };
        let mut rng = episode_rng(3, 0);
        let mut outcome = None;
        for _ in 0..5 {
            assert!(outcome.is_none());
            outcome = w
                .step(
                    &arena,
                    &cfg,
                    Mode::Validation,
                    &params(3),
                    &[0.0; 6],
                    &mut rng,
                )
                .outcome;
        }
        assert_eq!(outcome, Some(Outcome::Timeout));
        assert!(w.status.iter().all(|s| *s == PursuerStatus::TimedOut));
    }

    #[test]
    fn captured_pursuers_become_virtual_obstacles_for_everyone() {
        let (arena, mut w) = open_world(
            &[(1800.0, 1700.0), (1800.0, 2000.0), (3000.0, 1800.0)],
            (1800.0, 1800.0),
        );
        w.status[0] = PursuerStatus::Captured;
        w.update_features(&arena);
        assert_eq!(w.nearest[0], Vec2::new(1801.0, 1701.0));
        assert_eq!(
            w.nearest[1],
            Vec2::new(1801.0, 1701.0),
            "300 mm away, nearer than any wall"
        );
        let mut obs = vec![0.0; 3 * 9];
        w.observe(2000.0, &mut obs);
        assert_eq!(obs[4], 1.0);
        assert_eq!(obs[9 + 4], 1.0);
    }
}
