//! One pursuit: reset, the step order, captures, collisions, timeouts and rewards
//! (REFERENCE.md, "Robots", "Step order", "Episode outcome", "Training").

use super::apf::{action_heading, apf_heading, turn_limit, ApfInput, ApfOutput, ApfParams};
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

/// What a pursuer collided with. The order is the one an episode's collision is reported
/// by when several happen in its last step (a captured pursuer first: the reference rule's
/// failure with larger teams).
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord, Hash, serde::Serialize)]
#[serde(rename_all = "snake_case")]
pub enum CollisionKind {
    /// Within the teammate distance of a pursuer that has captured (or captures this step).
    CapturedPursuer,
    /// Within the teammate distance of a pursuer still chasing.
    ActivePursuer,
    /// Within the collision distance of an obstacle.
    Obstacle,
    /// Within the collision distance of the outer wall.
    Wall,
}

impl CollisionKind {
    /// Every kind, in report order.
    pub const ALL: [CollisionKind; 4] = [
        CollisionKind::CapturedPursuer,
        CollisionKind::ActivePursuer,
        CollisionKind::Obstacle,
        CollisionKind::Wall,
    ];

    /// The snake-case name used in JSON and recordings.
    pub fn name(self) -> &'static str {
        match self {
            CollisionKind::CapturedPursuer => "captured_pursuer",
            CollisionKind::ActivePursuer => "active_pursuer",
            CollisionKind::Obstacle => "obstacle",
            CollisionKind::Wall => "wall",
        }
    }
}

/// One collision of one step.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize)]
pub struct Collision {
    /// The pursuer that collided.
    pub pursuer: usize,
    pub kind: CollisionKind,
    /// The other pursuer of a teammate collision (the nearest one counted).
    pub with: Option<usize>,
}

impl Collision {
    /// The collision an episode ending in `collisions` is reported by: the first of the
    /// first kind in [`CollisionKind`]'s order.
    pub fn ending(collisions: &[Collision]) -> Option<Collision> {
        collisions.iter().min_by_key(|c| c.kind).copied()
    }
}

/// What [`World::assess`] found.
#[derive(Debug, Clone, Default)]
pub struct Judgement {
    pub rewards: Vec<f64>,
    /// Pursuers that collided.
    pub collided: Vec<bool>,
    /// Every collision, by pursuer (a pursuer may hit a teammate and an obstacle at once).
    pub collisions: Vec<Collision>,
    /// Set when the episode is over.
    pub outcome: Option<Outcome>,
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
    /// Per pursuer, the index of that sample in [`Arena::samples`].
    pub obstacle_sample: Vec<usize>,
    /// Per pursuer, distance to the evader.
    pub evader_distance: Vec<f64>,
    /// The step of the episode's first capture.
    pub first_capture: Option<u32>,
}

/// What one step did, for rewards, recording and the dashboard.
#[derive(Debug, Clone)]
pub struct StepReport {
    pub rewards: Vec<f64>,
    /// Pursuers that collided during this step.
    pub collided: Vec<bool>,
    /// What they collided with.
    pub collisions: Vec<Collision>,
    pub apf: Vec<ApfOutput>,
    pub evader: EvaderDecision,
    /// Set when the episode is over.
    pub outcome: Option<Outcome>,
}

impl World {
    /// A fresh episode with `n` pursuers: the spawn's [`Formation`] from a uniform base
    /// point, heading (0, 1); the evader uniform in its region, heading (0, 1). Draws, in
    /// order: evader x, evader y, base x, base y (the reference's, for three pursuers in one
    /// row).
    ///
    /// [`Formation`]: crate::arena::Formation
    pub fn reset<D: Draws + ?Sized>(arena: &Arena, n: usize, rng: &mut D) -> World {
        let sp = &arena.spawn;
        let ev = &sp.evader;
        let evader = Vec2::new(
            uniform(rng, ev.min.x, ev.max.x),
            uniform(rng, ev.min.y, ev.max.y),
        );
        let f = sp.formation(n);
        let base = Vec2::new(
            uniform(rng, f.base_x.0, f.base_x.1),
            uniform(rng, f.base_y.0, f.base_y.1),
        );
        let positions: Vec<Vec2> = (0..n).map(|i| base + f.offset(i)).collect();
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
            obstacle_sample: vec![0; n],
            evader_distance: vec![0.0; n],
            first_capture: None,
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
            self.obstacle_sample[i] = idx;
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
        let (apf, evader) = self.plan_headings(arena, cfg, desired, rng);
        self.advance(arena, cfg, mode, apf, evader, &last_distance)
    }

    /// The heading each pursuer's action asks for: a·15° from its own ([`action_heading`]),
    /// a missing action read as 0 (straight on), into `out` (one per pursuer).
    pub fn action_headings(&self, actions: &[Option<u8>], out: &mut [Vec2]) {
        for (i, d) in out.iter_mut().enumerate() {
            let a = actions.get(i).copied().flatten().unwrap_or(0);
            *d = action_heading(a, self.headings[i]);
        }
    }

    /// [`Self::plan`] for pursuers that turn towards headings of their own (within the
    /// turn limit): the field planned with no parameters (its forces unused), each
    /// output's heading the one flown. What [`Self::step_headings`] and the gateway's
    /// tick fly.
    pub fn plan_headings<D: Draws + ?Sized>(
        &mut self,
        arena: &Arena,
        cfg: &EnvConfig,
        desired: &[Vec2],
        rng: &mut D,
    ) -> (Vec<ApfOutput>, EvaderDecision) {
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
        (apf, evader)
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
        let j = self.assess(arena, cfg, mode, last_distance);
        StepReport {
            rewards: j.rewards,
            collided: j.collided,
            collisions: j.collisions,
            apf,
            evader,
            outcome: j.outcome,
        }
    }

    /// Judges the current positions: captures (radius 200, 300 once any pursuer has
    /// captured), timeouts at `max_steps`, collisions (training puts the pursuer back at its
    /// start), rewards against `last_distance`, and whether the episode is over, all under
    /// `cfg.rule`.
    pub fn assess(
        &mut self,
        arena: &Arena,
        cfg: &EnvConfig,
        mode: Mode,
        last_distance: &[f64],
    ) -> Judgement {
        self.update_features(arena);
        let (rewards, collided, collisions) = self.judge(arena, cfg, mode, last_distance);
        self.update_features(arena);
        let captured = self
            .status
            .iter()
            .filter(|s| **s == PursuerStatus::Captured)
            .count();
        let outcome = if collided.iter().any(|&c| c) && mode == Mode::Validation {
            Some(Outcome::Collision)
        } else if captured >= cfg.rule.needed(self.n()) && self.t < cfg.max_steps {
            Some(Outcome::Captured)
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
        Judgement {
            rewards,
            collided,
            collisions,
            outcome,
        }
    }

    /// Captures, timeouts, collisions and rewards after the robots moved.
    fn judge(
        &mut self,
        arena: &Arena,
        cfg: &EnvConfig,
        mode: Mode,
        last_distance: &[f64],
    ) -> (Vec<f64>, Vec<bool>, Vec<Collision>) {
        let n = self.n();
        let radius = if self.any_captured() {
            cfg.capture_radius_after_first
        } else {
            cfg.capture_radius
        };
        let mut rewards = vec![0.0; n];
        let mut collided = vec![false; n];
        let mut collisions = Vec::new();
        let mut status = self.status.clone();
        let mut positions = self.positions.clone();
        // Who is captured after this step (`done` is judged afresh every step).
        let captured = |j: usize| norm(self.positions[j] - self.evader) < radius;
        let exempt = cfg.rule.exempt_captured;
        let mut any_capture = false;
        for i in 0..n {
            let p = self.positions[i];
            if captured(i) {
                any_capture = true;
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
                collisions.push(Collision {
                    pursuer: i,
                    kind: if arena.is_wall_sample(self.obstacle_sample[i]) {
                        CollisionKind::Wall
                    } else {
                        CollisionKind::Obstacle
                    },
                    with: None,
                });
            } else if d_obs <= 150.0 {
                r -= 2.0;
            }
            let nearest_mate = (0..n)
                .filter(|&j| j != i && !(exempt && captured(j)))
                .map(|j| (j, norm(p - self.positions[j])))
                .fold((usize::MAX, f64::INFINITY), |best, c| {
                    if c.1 < best.1 {
                        c
                    } else {
                        best
                    }
                });
            if nearest_mate.1 <= cfg.teammate_collision {
                r -= 20.0;
                hit = true;
                let j = nearest_mate.0;
                collisions.push(Collision {
                    pursuer: i,
                    kind: if captured(j) {
                        CollisionKind::CapturedPursuer
                    } else {
                        CollisionKind::ActivePursuer
                    },
                    with: Some(j),
                });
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
        if any_capture {
            self.first_capture.get_or_insert(self.t);
        }
        self.status = status;
        self.positions = positions;
        (rewards, collided, collisions)
    }
}

fn uniform<D: Draws + ?Sized>(rng: &mut D, lo: f64, hi: f64) -> f64 {
    lo + rng.uniform() * (hi - lo)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::pursuit::decode_action;
    use crate::pursuit::episode_rng;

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

    proptest::proptest! {
        /// Any team of up to 30 at any spacing from 0.2 m starts inside the pursuer region
        /// wherever the base point falls (rows come closer rather than overflow it).
        #[test]
        fn every_formation_stays_inside_its_region(
            n in 1usize..=30,
            spacing in 200.0f64..2000.0,
            w in 1.0f64..4000.0,
            h in 1.0f64..2000.0,
            seed in 0u64..1000,
        ) {
            let mut arena = Arena::training();
            arena.spawn.pursuer_spacing = spacing;
            arena.spawn.pursuers.max = arena.spawn.pursuers.min + Vec2::new(w, h);
            let reg = arena.spawn.pursuers.clone();
            let f = arena.spawn.formation(n);
            // The corners of the draw range place the formation at its extremes.
            for (bx, by) in [(f.base_x.0, f.base_y.0), (f.base_x.1, f.base_y.1)] {
                for i in 0..n {
                    let p = Vec2::new(bx, by) + f.offset(i);
                    proptest::prop_assert!(
                        p.x >= reg.min.x - 1e-9 && p.x <= reg.max.x + 1e-9
                            && p.y >= reg.min.y - 1e-9 && p.y <= reg.max.y + 1e-9,
                        "pursuer {} of {} at {:?} outside {:?}", i, n, p, reg
                    );
                }
            }
            let world = World::reset(&arena, n, &mut episode_rng(seed, 0));
            for p in &world.positions {
                proptest::prop_assert!(
                    p.x >= reg.min.x - 1e-9 && p.x <= reg.max.x + 1e-9
                        && p.y >= reg.min.y - 1e-9 && p.y <= reg.max.y + 1e-9
                );
            }
            // Neighbours in a row keep the spacing; rows keep it when they fit.
            if n > f.per_row && spacing * (f.rows - 1) as f64 <= h {
                proptest::prop_assert_eq!(f.row_pitch, spacing);
            }
        }
    }

    #[test]
    fn ten_pursuers_at_0_7_m_stay_in_the_training_start_region_or_are_refused() {
        // The layout the old row wrap got wrong: 5 a row, the second row at y = 0.9 m.
        let mut arena = Arena::training();
        arena.spawn.pursuer_spacing = 700.0;
        let f = arena.spawn.formation(10);
        assert_eq!((f.per_row, f.rows), (5, 2));
        assert!((f.row_pitch - 600.0).abs() < 1e-9);
        let w = World::reset(&arena, 10, &mut episode_rng(0, 0));
        assert!(
            w.positions.iter().all(|p| p.y <= 800.0),
            "{:?}",
            w.positions
        );
        assert!(arena.check_team(10, 200.0).is_ok());
        // Twenty-one at 0.7 m need five rows: 0.15 m apart, inside the collision distance.
        let e = arena.check_team(21, 200.0).unwrap_err();
        assert!(e.contains("pursuers 0 and 5 start 0.150 m apart"), "{e}");
        // A start region reaching into the band around an obstacle is refused, by pursuer.
        let mut near = Arena::training();
        near.spawn.pursuers.max.y = 900.0;
        let e = near.check_team(3, 200.0).unwrap_err();
        assert!(e.contains("can start 0.100 m from obstacles["), "{e}");
        // The built-in region takes up to 27 (three rows of 9, 0.3 m apart); 28 need a
        // fourth row, 0.2 m apart: refused.
        for n in 2..=27 {
            Arena::training().check_team(n, 200.0).unwrap();
        }
        let e = Arena::training().check_team(28, 200.0).unwrap_err();
        assert!(e.contains("4 rows of 9"), "{e}");
    }

    #[test]
    fn collisions_say_what_was_hit_and_the_exempt_rule_spares_captured_pursuers() {
        // Pursuer 0 has captured (150 from the evader); pursuer 1 stands 150 from it; pursuer
        // 2 is 50 mm from the wall; no pursuer is near another otherwise.
        let place = [(1800.0, 1650.0), (1950.0, 1650.0), (3550.0, 1800.0)];
        let evader = (1800.0, 1800.0);
        let (arena, mut w) = open_world(&place, evader);
        let reference = EnvConfig::default();
        let j = w.assess(
            &arena,
            &reference,
            Mode::Validation,
            &w.evader_distance.clone(),
        );
        assert_eq!(j.outcome, Some(Outcome::Collision));
        assert_eq!(
            j.collisions,
            vec![
                Collision {
                    pursuer: 1,
                    kind: CollisionKind::CapturedPursuer,
                    with: Some(0)
                },
                Collision {
                    pursuer: 2,
                    kind: CollisionKind::Wall,
                    with: None
                },
            ]
        );
        let exempt = EnvConfig {
            rule: "exempt-captured".parse().unwrap(),
            ..EnvConfig::default()
        };
        let (arena, mut w) = open_world(&place, evader);
        let j = w.assess(
            &arena,
            &exempt,
            Mode::Validation,
            &w.evader_distance.clone(),
        );
        assert_eq!(
            j.collisions,
            vec![Collision {
                pursuer: 2,
                kind: CollisionKind::Wall,
                with: None
            }]
        );
        assert_eq!(w.first_capture, Some(0));
        // Two active pursuers too close collide under either rule.
        let close = [(1000.0, 1800.0), (1150.0, 1800.0), (2800.0, 1800.0)];
        for cfg in [&reference, &exempt] {
            let (arena, mut w) = open_world(&close, (1800.0, 4600.0));
            let j = w.assess(&arena, cfg, Mode::Validation, &w.evader_distance.clone());
            assert_eq!(j.collisions.len(), 2);
            assert!(j
                .collisions
                .iter()
                .all(|c| c.kind == CollisionKind::ActivePursuer));
            assert_eq!(j.collisions[0].with, Some(1));
            assert_eq!(w.first_capture, None);
        }
        // An obstacle, not the wall: 90 mm below o3 (y 2450..2550).
        let (arena, mut w) = open_world(
            &[(1800.0, 2360.0), (1000.0, 1800.0), (2600.0, 1800.0)],
            (1800.0, 4600.0),
        );
        let j = w.assess(
            &arena,
            &reference,
            Mode::Validation,
            &w.evader_distance.clone(),
        );
        assert_eq!(j.collisions[0].kind, CollisionKind::Obstacle);
        assert_eq!(arena.sample_owner(w.obstacle_sample[0]), "obstacles[2]");
    }

    #[test]
    fn a_variant_rule_changes_nothing_before_the_first_capture() {
        // Episodes of the fixed-parameter field from the training start, stepped under the
        // reference and under both variants together: identical, step for step, until the
        // first capture.
        let arena = Arena::training();
        let reference = EnvConfig::default();
        let variant = EnvConfig {
            rule: "exempt-captured+quorum-2".parse().unwrap(),
            ..EnvConfig::default()
        };
        let mut diverged_after_capture = 0;
        for seed in 0..40 {
            let mut a = World::reset(&arena, 5, &mut episode_rng(seed, 0));
            let mut b = a.clone();
            let (mut ra, mut rb) = (episode_rng(seed, 1), episode_rng(seed, 1));
            loop {
                let sa = a.step(
                    &arena,
                    &reference,
                    Mode::Validation,
                    &params(5),
                    &[0.0; 20],
                    &mut ra,
                );
                let sb = b.step(
                    &arena,
                    &variant,
                    Mode::Validation,
                    &params(5),
                    &[0.0; 20],
                    &mut rb,
                );
                if a.first_capture.is_none() {
                    assert_eq!(b.first_capture, None);
                    assert_eq!(sa.outcome, sb.outcome, "seed {seed}, step {}", a.t);
                    assert_eq!(a.positions, b.positions);
                    assert_eq!(a.status, b.status);
                    assert_eq!(sa.rewards, sb.rewards);
                } else if sa.outcome != sb.outcome || a.status != b.status {
                    diverged_after_capture += 1;
                }
                if sa.outcome.is_some() || sb.outcome.is_some() {
                    break;
                }
            }
        }
        assert!(
            diverged_after_capture > 0,
            "the variant never changed an outcome"
        );
    }

    #[test]
    fn a_quorum_ends_the_episode_at_its_kth_capture() {
        // Two pursuers within 200 of the evader, one far: the reference goes on, a quorum
        // of 2 succeeds.
        let place = [(1800.0, 1650.0), (1800.0, 1950.0), (600.0, 1800.0)];
        let (arena, mut w) = open_world(&place, (1800.0, 1800.0));
        let j = w.assess(
            &arena,
            &EnvConfig::default(),
            Mode::Validation,
            &w.evader_distance.clone(),
        );
        assert_eq!(j.outcome, None);
        let q2 = EnvConfig {
            rule: "quorum-2".parse().unwrap(),
            ..EnvConfig::default()
        };
        let (arena, mut w) = open_world(&place, (1800.0, 1800.0));
        let j = w.assess(&arena, &q2, Mode::Validation, &w.evader_distance.clone());
        assert_eq!(j.outcome, Some(Outcome::Captured));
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
        w.judge(&arena, &cfg, Mode::Validation, &w.evader_distance.clone());
        assert_eq!(w.status[0], PursuerStatus::Captured);
        assert_eq!(w.status[1], PursuerStatus::Active);
        w.judge(&arena, &cfg, Mode::Validation, &w.evader_distance.clone());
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
        let (arena, mut w) = open_world(&start, (1800.0, 4600.0));
        let (rewards, collided, _) =
            w.judge(&arena, &cfg, Mode::Validation, &w.evader_distance.clone());
        assert_eq!(collided, vec![true, true, false]);
        assert_eq!(w.status[0], PursuerStatus::Collided);
        assert!((rewards[0] + 20.0).abs() < 1e-12);

        let (arena, mut w) = open_world(&start, (1800.0, 4600.0));
        w.positions[0] = Vec2::new(1000.0, 1700.0);
        w.positions[1] = Vec2::new(1100.0, 1750.0);
        let last = w.evader_distance.clone();
        w.update_features(&Arena::training());
        let (rewards, collided, _) = w.judge(&arena, &cfg, Mode::Training, &last);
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
        let (arena, mut w) = open_world(
            &[(1800.0, 2330.0), (1000.0, 1800.0), (2600.0, 1800.0)],
            (1800.0, 4600.0),
        );
        let (r, c, _) = w.judge(&arena, &cfg, Mode::Training, &w.evader_distance.clone());
        assert!(!c[0] && (r[0] + 2.0).abs() < 1e-12, "{r:?}");
        let (arena, mut w) = open_world(
            &[(1800.0, 2360.0), (1000.0, 1800.0), (2600.0, 1800.0)],
            (1800.0, 4600.0),
        );
        w.update_features(&arena);
        let (_, c, _) = w.judge(&arena, &cfg, Mode::Validation, &w.evader_distance.clone());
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
