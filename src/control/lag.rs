//! Making the pursuit's setpoints survive vehicles that lag them (`[control]`).
//!
//! Owns: the pose predictor the safety filter also judges, the end-game rule (once the
//! evader is caught by one pursuer, everyone near it flies to a slot of its own on a ring
//! round it, the others along a planned path round the obstacles), and setpoint shaping
//! (an acceleration limit on the commands). Must not
//! touch: the pursuit core (the tick's decisions come in as setpoints), links, clocks.
//! Pure and synchronous, so the mission runner and `dacoop validate --vehicle` run the
//! same code.
//!
//! Why: a vehicle follows a velocity setpoint with a time constant (0.1 s for the
//! simulated fleet) and a frame of mocap is up to a period old, so a drone the safety
//! filter stops at its margin still coasts a few centimetres on, into a teammate or an
//! obstacle. And after the first capture the captured pursuers hover where they caught,
//! often by a wall, and hold the last pursuer off by the teammate separation just outside
//! the capture radius.

use serde::Deserialize;

use super::positioning::{self, Clearances, P2};
use super::{safety_filter, Rules};
use crate::arena::Arena;
use crate::frames::Arena3;
use crate::geom::Vec2;
use crate::pursuit::World;

/// Extra clearance (m) a slot keeps beyond the safety filter's margins, so that a drone
/// on its slot is not held by them.
const SLOT_CLEARANCE_M: f64 = 0.03;
/// Candidate slot angles on the ring.
const SLOT_ANGLES: usize = 72;
/// Gain (1/s) of the flight to a slot: the setpoint is this times the distance left,
/// capped at the pursuer speed, so a drone slows down over its last 0.15 m.
const SLOT_GAIN: f64 = 2.0;
/// A route is planned afresh when its slot has moved this far (m).
const REPLAN_M: f64 = 0.05;
/// Up to this many pursuers, slots are assigned by trying every permutation.
const EXACT_ASSIGNMENT: usize = 6;

/// `[control]`: how the pursuit's setpoints are made to survive real vehicles, which lag
/// their setpoints (this module). The defaults are what `dacoop validate --vehicle lagged`
/// was tuned with (docs/operating.md, "Live pursuits and vehicle lag"). The gateway's
/// config holds it; this module owns it.
#[derive(Debug, Clone, Deserialize, serde::Serialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct ControlConfig {
    /// The safety filter also judges every pose predicted this far ahead (s) at its
    /// velocity over the last control period: roughly the vehicles' velocity time constant
    /// plus mocap latency plus tick jitter. 0 turns the prediction off.
    #[serde(default = "default_lead")]
    pub lead_s: f64,
    /// Once any pursuer has captured (the evader stops), every pursuer within
    /// `endgame_reach_m` of the evader flies to a slot of its own on a ring round it, so
    /// that the captured ones make room for the rest.
    #[serde(default = "default_endgame")]
    pub endgame: bool,
    /// Radius of the end-game ring (m): inside the 0.3 m capture radius after the first
    /// capture, and wide enough that the slots keep `min_separation_m` apart.
    #[serde(default = "default_ring")]
    pub endgame_ring_m: f64,
    /// Pursuers farther than this from the evader (m), or without a straight line to their
    /// slot, keep chasing by the policy...
    #[serde(default = "default_reach")]
    pub endgame_reach_m: f64,
    /// ...unless this is set: then they follow a path planned round the obstacles to their
    /// slot (the positioning planner's).
    #[serde(default = "default_endgame")]
    pub endgame_route: bool,
    /// Largest change of a pursuer's velocity setpoint per control period divided by the
    /// period (m/s²); 0 leaves setpoints unshaped.
    #[serde(default)]
    pub max_accel_mps2: f64,
}

fn default_lead() -> f64 {
    0.12
}
fn default_endgame() -> bool {
    true
}
fn default_ring() -> f64 {
    0.2
}
fn default_reach() -> f64 {
    0.8
}

impl Default for ControlConfig {
    fn default() -> Self {
        ControlConfig {
            lead_s: default_lead(),
            endgame: default_endgame(),
            endgame_ring_m: default_ring(),
            endgame_reach_m: default_reach(),
            endgame_route: default_endgame(),
            max_accel_mps2: 0.0,
        }
    }
}

/// Poses predicted `lead_s` ahead at each drone's velocity over the last call.
#[derive(Debug, Clone)]
pub struct Predictor {
    lead_s: f64,
    period_s: f64,
    last: Vec<Option<Arena3>>,
}

impl Predictor {
    /// A predictor called once every `period_s` seconds.
    pub fn new(lead_s: f64, period_s: f64) -> Predictor {
        Predictor {
            lead_s,
            period_s,
            last: Vec::new(),
        }
    }

    /// Each position moved on by its plane velocity since the last call times the lead;
    /// the height is kept. A drone without a usable last pose (first call, missing or
    /// not finite) is predicted where it is; a missing pose stays missing.
    pub fn predict(&mut self, positions: &[Option<Arena3>]) -> Vec<Option<Arena3>> {
        let k = if self.period_s > 0.0 {
            self.lead_s / self.period_s
        } else {
            0.0
        };
        let out = positions
            .iter()
            .enumerate()
            .map(|(i, p)| {
                let p = (*p)?;
                match self.last.get(i).copied().flatten() {
                    Some(q) if finite(&p) && finite(&q) => Some(Arena3::new(
                        p.x + (p.x - q.x) * k,
                        p.y + (p.y - q.y) * k,
                        p.z,
                    )),
                    _ => Some(p),
                }
            })
            .collect();
        self.last = positions.to_vec();
        out
    }
}

fn finite(v: &Arena3) -> bool {
    v.x.is_finite() && v.y.is_finite() && v.z.is_finite()
}

/// The lag handling of one pursuit: call [`Lag::filter`] instead of [`safety_filter`]
/// once per control period.
#[derive(Debug, Clone)]
pub struct Lag {
    control: ControlConfig,
    predictor: Predictor,
    /// The setpoints sent last period, for the acceleration limit.
    sent: Vec<Arena3>,
    period_s: f64,
    /// Per pursuer, its route to its end-game slot.
    routes: Vec<Option<Route>>,
}

impl Lag {
    /// For the rules' `[control]` and control rate.
    pub fn new(rules: &Rules) -> Lag {
        let period_s = 1.0 / rules.rate_hz;
        Lag {
            control: rules.control.clone(),
            predictor: Predictor::new(rules.control.lead_s, period_s),
            sent: Vec::new(),
            period_s,
            routes: Vec::new(),
        }
    }

    /// [`endgame`], and with `endgame_route` every pursuer it left alone (too far from
    /// the evader, or no straight line to its slot) follows a planned path round the
    /// obstacles to its slot instead of the policy's heading, which can stall behind an
    /// obstacle with the evader just beyond it.
    pub fn endgame(
        &mut self,
        arena: &Arena,
        rules: &Rules,
        world: &World,
        velocity: &mut [Arena3],
    ) {
        let Some((slots, set)) = endgame(arena, rules, world, velocity) else {
            self.routes.clear();
            return;
        };
        if !rules.control.endgame_route {
            return;
        }
        self.routes.resize(slots.len(), None);
        for (i, slot) in slots.iter().enumerate() {
            if set[i] {
                self.routes[i] = None;
                continue;
            }
            let p = world.positions[i] / 1000.0;
            if self.routes[i]
                .as_ref()
                .is_none_or(|r| (r.slot - slot).norm() > REPLAN_M)
            {
                self.routes[i] = route(arena, rules, p, *slot);
            }
            if let Some(r) = self.routes[i].as_mut() {
                let (v, s) = positioning::follow(&r.path, r.s, [p.x, p.y], rules.pursuer_speed_mps);
                r.s = s;
                velocity[i] = Arena3::new(v[0], v[1], velocity[i].z);
            }
        }
    }

    /// No prediction and no shaping: the plain safety filter.
    pub fn plain(rules: &Rules) -> Lag {
        let mut rules = rules.clone();
        rules.control.lead_s = 0.0;
        rules.control.max_accel_mps2 = 0.0;
        Lag::new(&rules)
    }

    /// Shapes the setpoints (the acceleration limit), then the safety filter on the poses
    /// predicted `lead_s` ahead and then, as ever, on the measured poses. The filter only
    /// shortens setpoints and removes components, so everything it guarantees on the
    /// measured poses still holds; the predicted poses make it act before the drones
    /// coast into a margin.
    pub fn filter(
        &mut self,
        arena: &Arena,
        rules: &Rules,
        positions: &[Option<Arena3>],
        setpoints: &mut [Arena3],
        hover: &mut [bool],
    ) {
        let a = self.control.max_accel_mps2;
        if a > 0.0 && self.sent.len() == setpoints.len() {
            let step = a * self.period_s;
            for (s, last) in setpoints.iter_mut().zip(&self.sent) {
                let d = Arena3::new(s.x - last.x, s.y - last.y, 0.0);
                let n = d.norm();
                if n > step && n.is_finite() {
                    *s = Arena3::new(last.x + d.x * step / n, last.y + d.y * step / n, s.z);
                }
            }
        }
        let predicted = self.predictor.predict(positions);
        if self.control.lead_s > 0.0 {
            safety_filter(arena, rules, &predicted, setpoints, hover);
        }
        safety_filter(arena, rules, positions, setpoints, hover);
        self.sent = setpoints.to_vec();
    }
}

/// The end-game rule: once any pursuer has captured, every pursuer that is captured or
/// within `endgame_reach_m` of the evader (and has a clear straight line to its slot)
/// flies to a slot of its own on the `endgame_ring_m` ring round the evader, the slots
/// spread out and clear of the walls and obstacles. `velocity` holds the pursuers'
/// setpoints (m/s), in the world's pursuer order; the others keep the tick's. The safety
/// filter still has the last word.
///
/// Returns each pursuer's slot (m) and whether its setpoint was set, when the rule is at
/// work.
pub fn endgame(
    arena: &Arena,
    rules: &Rules,
    world: &World,
    velocity: &mut [Arena3],
) -> Option<(Vec<Vec2>, Vec<bool>)> {
    let c = &rules.control;
    let n = world.n();
    if !c.endgame || !world.any_captured() || velocity.len() != n || n == 0 {
        return None;
    }
    let evader = world.evader / 1000.0;
    let positions: Vec<Vec2> = world.positions.iter().map(|p| p / 1000.0).collect();
    if !evader.iter().all(|v| v.is_finite())
        || positions
            .iter()
            .any(|p| !(p.x.is_finite() && p.y.is_finite()))
    {
        return None;
    }
    let slots = ring_slots(arena, rules, evader, n, &positions)?;
    let speed = rules.pursuer_speed_mps;
    let mut set = vec![false; n];
    for (i, (p, slot)) in positions.iter().zip(&slots).enumerate() {
        let captured = world.status[i] == crate::pursuit::PursuerStatus::Captured;
        let near = (p - evader).norm() <= c.endgame_reach_m;
        if !(captured || (near && clear_line(arena, rules, *p, *slot))) {
            continue;
        }
        set[i] = true;
        let mut v = (slot - p) * SLOT_GAIN;
        let s = v.norm();
        if s > speed {
            v *= speed / s;
        }
        velocity[i] = Arena3::new(v.x, v.y, velocity[i].z);
    }
    Some((slots, set))
}

/// A path to an end-game slot, and how far along it the pursuer is.
#[derive(Debug, Clone)]
struct Route {
    slot: Vec2,
    path: Vec<P2>,
    s: f64,
}

/// The positioning planner's path from `from` to `to` (m), keeping the wall and obstacle
/// margins; `None` when it finds none.
fn route(arena: &Arena, rules: &Rules, from: Vec2, to: Vec2) -> Option<Route> {
    let clear = Clearances::from_safety(&rules.safety);
    let plan = positioning::plan(arena, &clear, &[[from.x, from.y]], &[[to.x, to.y]]).ok()?;
    let m = plan.stages.first()?.moves.first()?;
    (!m.parking).then(|| Route {
        slot: to,
        path: m.path.clone(),
        s: 0.0,
    })
}

/// Whether a point (m) is clear of the safety filter's margins, with room to spare.
fn clear(arena: &Arena, rules: &Rules, p: Vec2) -> bool {
    let s = &rules.safety;
    let (lo, hi) = (arena.boundary.min / 1000.0, arena.boundary.max / 1000.0);
    let wall = s.geofence_margin_m + SLOT_CLEARANCE_M;
    let inside = p.x > lo.x + wall && p.x < hi.x - wall && p.y > lo.y + wall && p.y < hi.y - wall;
    let at = p * 1000.0;
    inside
        && arena.is_free(at)
        && arena.nearest_sample(at).1 >= (s.obstacle_margin_m + SLOT_CLEARANCE_M) * 1000.0
}

/// Whether the straight line from `a` to `b` (m) stays clear of the obstacle margin.
fn clear_line(arena: &Arena, rules: &Rules, a: Vec2, b: Vec2) -> bool {
    let steps = ((b - a).norm() / 0.05).ceil().max(1.0) as usize;
    let margin = rules.safety.obstacle_margin_m * 1000.0;
    (1..=steps).all(|k| {
        let p = (a + (b - a) * (k as f64 / steps as f64)) * 1000.0;
        arena.is_free(p) && arena.nearest_sample(p).1 >= margin
    })
}

/// `n` slots on the ring round `evader` (m), one per pursuer in order: evenly spaced
/// where a rotation of them is clear everywhere (the one nearest the pursuers), else
/// spread evenly over the longest clear arc. `None` when no point of the ring is clear.
fn ring_slots(
    arena: &Arena,
    rules: &Rules,
    evader: Vec2,
    n: usize,
    positions: &[Vec2],
) -> Option<Vec<Vec2>> {
    let r = rules.control.endgame_ring_m;
    let at = |theta: f64| evader + Vec2::new(theta.cos(), theta.sin()) * r;
    let step = std::f64::consts::TAU / SLOT_ANGLES as f64;
    let free: Vec<bool> = (0..SLOT_ANGLES)
        .map(|k| clear(arena, rules, at(k as f64 * step)))
        .collect();
    let even = std::f64::consts::TAU / n as f64;
    let mut best: Option<(f64, Vec<Vec2>)> = None;
    for k0 in 0..SLOT_ANGLES.div_ceil(n) {
        let slots: Vec<Vec2> = (0..n)
            .map(|j| at(k0 as f64 * step + j as f64 * even))
            .collect();
        if slots.iter().all(|&q| clear(arena, rules, q)) {
            let (cost, assigned) = assign(positions, &slots);
            if best.as_ref().is_none_or(|(c, _)| cost < *c) {
                best = Some((cost, assigned));
            }
        }
    }
    if let Some((_, s)) = best {
        return Some(s);
    }
    // The longest run of clear angles, going round.
    if !free.iter().any(|&f| f) {
        return None;
    }
    let start = (0..SLOT_ANGLES).find(|&k| !free[k]).unwrap_or(0);
    let (mut run, mut best_run) = ((0usize, 0usize), (0usize, 0usize));
    for d in 1..=SLOT_ANGLES {
        let k = (start + d) % SLOT_ANGLES;
        if free[k] {
            if run.1 == 0 {
                run.0 = k;
            }
            run.1 += 1;
            if run.1 > best_run.1 {
                best_run = run;
            }
        } else {
            run = (0, 0);
        }
    }
    let (first, len) = best_run;
    let slots: Vec<Vec2> = (0..n)
        .map(|j| {
            // A whole clear ring (only when no even spread was clear, by rounding):
            // round it; an arc: from end to end.
            let frac = if len == SLOT_ANGLES {
                j as f64 / n as f64
            } else if n > 1 {
                j as f64 / (n - 1) as f64
            } else {
                0.5
            };
            let span = if len == SLOT_ANGLES { len } else { len - 1 };
            at((first as f64 + frac * span as f64) * step)
        })
        .collect();
    Some(assign(positions, &slots).1)
}

/// The slots reordered so that slot i is pursuer i's, with the least total squared
/// distance (every permutation up to [`EXACT_ASSIGNMENT`] pursuers, else greedily).
fn assign(positions: &[Vec2], slots: &[Vec2]) -> (f64, Vec<Vec2>) {
    let n = positions.len().min(slots.len());
    let cost = |i: usize, j: usize| (positions[i] - slots[j]).norm_squared();
    if n <= EXACT_ASSIGNMENT {
        let mut perm: Vec<usize> = (0..n).collect();
        let mut best = (f64::INFINITY, perm.clone());
        permutations(&mut perm, 0, &mut |p| {
            let c: f64 = p.iter().enumerate().map(|(i, &j)| cost(i, j)).sum();
            if c < best.0 {
                best = (c, p.to_vec());
            }
        });
        return (best.0, best.1.iter().map(|&j| slots[j]).collect());
    }
    let mut taken = vec![false; n];
    let mut out = Vec::with_capacity(n);
    let mut total = 0.0;
    for i in 0..n {
        let j = (0..n)
            .filter(|&j| !taken[j])
            .min_by(|&a, &b| cost(i, a).total_cmp(&cost(i, b)))
            .unwrap_or(0);
        taken[j] = true;
        total += cost(i, j);
        out.push(slots[j]);
    }
    (total, out)
}

/// Calls `f` with every permutation of `p[k..]` (Heap-style swaps, in place).
fn permutations(p: &mut [usize], k: usize, f: &mut dyn FnMut(&[usize])) {
    if k + 1 >= p.len() {
        f(p);
        return;
    }
    for i in k..p.len() {
        p.swap(k, i);
        permutations(p, k + 1, f);
        p.swap(k, i);
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::pursuit::PursuerStatus;
    use proptest::prelude::*;

    /// The default rules flying `n` pursuers and an evader, in that order.
    fn config(n: usize) -> Rules {
        Rules::team(n)
    }

    #[test]
    fn the_predictor_predicts_a_constant_velocity_track_exactly() {
        let mut p = Predictor::new(0.12, 0.1);
        let v = Arena3::new(0.3, -0.2, 0.0);
        let at = |k: f64| Arena3::new(1.0 + v.x * 0.1 * k, 2.0 + v.y * 0.1 * k, 0.5);
        let first = p.predict(&[Some(at(0.0)), None]);
        assert_eq!(first, vec![Some(at(0.0)), None], "no history: where it is");
        for k in 1..20 {
            let out = p.predict(&[Some(at(k as f64)), None]);
            let want = at(k as f64 + 1.2);
            let got = out[0].unwrap();
            assert!(
                (got.x - want.x).abs() < 1e-12 && (got.y - want.y).abs() < 1e-12,
                "{got:?} vs {want:?}"
            );
            assert_eq!(got.z, 0.5, "the height is kept");
            assert_eq!(out[1], None);
        }
        // A pose that was missing last time is predicted where it is.
        let mut q = Predictor::new(0.12, 0.1);
        q.predict(&[None]);
        assert_eq!(q.predict(&[Some(at(3.0))]), vec![Some(at(3.0))]);
    }

    /// A pursuer coasting towards an obstacle: the plain filter slows it until the
    /// measured pose is inside the margin; with the lead, the predicted pose stops it a
    /// period earlier.
    #[test]
    fn the_lead_stops_a_drone_before_it_coasts_into_the_obstacle_margin() {
        let arena = Arena::training();
        let cfg = config(3);
        // Below the obstacle at y 1000..1100 (mm), x 900..1550, heading north at 0.3 m/s.
        let margin = cfg.safety.obstacle_margin_m;
        let y0 = 1.0 - margin - 0.02;
        let track = |k: f64| Arena3::new(1.2, y0 - 0.03 + 0.03 * k, 0.5);
        let others = [
            Some(Arena3::new(3.0, 3.0, 0.5)),
            Some(Arena3::new(3.0, 3.5, 0.5)),
            Some(Arena3::new(0.5, 4.5, 0.5)),
        ];
        let run = |mut lag: Lag| {
            let mut sp = [Arena3::default(); 4];
            for k in 0..2 {
                let mut pos = vec![Some(track(k as f64))];
                pos.extend(others);
                sp = [
                    Arena3::new(0.0, 0.3, 0.0),
                    Arena3::default(),
                    Arena3::default(),
                    Arena3::default(),
                ];
                let mut hover = [false; 4];
                lag.filter(&arena, &cfg, &pos, &mut sp, &mut hover);
            }
            sp[0]
        };
        // Outside the margin the plain filter only slows it, to what reaches the margin
        // within a setpoint's lifetime (see safety.rs); it does not stop it.
        let plain = run(Lag::plain(&cfg)).y;
        assert!(
            plain > 0.0 && plain < 0.3,
            "outside the margin: slowed, not stopped: {plain}"
        );
        let led = run(Lag::new(&cfg));
        // Where the lead puts it: 1.2 periods on at 0.3 m/s, inside the margin.
        let ahead = track(1.0 + cfg.control.lead_s * cfg.rate_hz);
        let (k, d) = arena.nearest_sample(ahead.plane_mm());
        assert!(d < margin * 1000.0, "the test's premise: {d} mm");
        let q = arena.samples()[k] / 1000.0;
        let towards = led.x * (q.x - ahead.x) + led.y * (q.y - ahead.y);
        assert!(
            led.y < 0.05 && towards <= 1e-12,
            "not stopped short of the sample: {led:?}"
        );
    }

    #[test]
    fn the_acceleration_limit_bounds_each_change_of_setpoint() {
        let arena = Arena::training();
        let mut cfg = config(3);
        cfg.control.lead_s = 0.0;
        cfg.control.max_accel_mps2 = 1.0;
        let mut lag = Lag::new(&cfg);
        let pos: Vec<Option<Arena3>> = [(1.0, 2.0), (2.0, 2.0), (3.0, 3.0), (0.5, 4.5)]
            .iter()
            .map(|&(x, y)| Some(Arena3::new(x, y, 0.5)))
            .collect();
        let mut last = [Arena3::default(); 4];
        for k in 0..6 {
            let want = if k % 2 == 0 { 0.3 } else { -0.3 };
            let mut sp = [Arena3::new(want, 0.0, 0.0); 4];
            let mut hover = [false; 4];
            lag.filter(&arena, &cfg, &pos, &mut sp, &mut hover);
            for (s, l) in sp.iter().zip(&last) {
                if k > 0 {
                    assert!((s.x - l.x).abs() <= 0.1 + 1e-12, "step {k}: {l:?} -> {s:?}");
                }
            }
            last = sp;
        }
    }

    fn world(arena: &Arena, pursuers: &[Vec2], evader: Vec2, captured: &[bool]) -> World {
        let mut w = World::from_positions(
            arena,
            pursuers.to_vec(),
            vec![Vec2::new(0.0, 1.0); pursuers.len()],
            evader,
        );
        for (s, &c) in w.status.iter_mut().zip(captured) {
            if c {
                *s = PursuerStatus::Captured;
            }
        }
        w
    }

    #[test]
    fn before_the_first_capture_the_endgame_leaves_the_setpoints_alone() {
        let arena = Arena::training();
        let cfg = config(3);
        let w = world(
            &arena,
            &[
                Vec2::new(1800.0, 1800.0),
                Vec2::new(2000.0, 1800.0),
                Vec2::new(1600.0, 1800.0),
            ],
            Vec2::new(1800.0, 2000.0),
            &[false; 3],
        );
        let mut v = vec![Arena3::new(0.1, 0.2, 0.0); 3];
        endgame(&arena, &cfg, &w, &mut v);
        assert_eq!(v, vec![Arena3::new(0.1, 0.2, 0.0); 3]);
    }

    /// The stand-off the rule is for: the evader against the west wall, two captured
    /// pursuers beside it, the third held off by them. The slots are apart by more than
    /// the separation, clear of the walls, inside the capture radius, and everyone near
    /// is sent towards its own.
    #[test]
    fn after_a_capture_the_slots_are_spread_clear_and_inside_the_capture_radius() {
        let arena = Arena::training();
        let cfg = config(3);
        let e = Vec2::new(300.0, 1800.0);
        let ps = [
            Vec2::new(330.0, 2050.0),
            Vec2::new(330.0, 1550.0),
            Vec2::new(620.0, 1800.0),
        ];
        let w = world(&arena, &ps, e, &[true, true, false]);
        let slots = ring_slots(&arena, &cfg, e / 1000.0, 3, &ps.map(|p| p / 1000.0)).unwrap();
        for (i, a) in slots.iter().enumerate() {
            assert!((a - e / 1000.0).norm() < 0.3 - 0.05, "slot {i} at {a:?}");
            assert!(
                a.x > cfg.safety.geofence_margin_m,
                "slot {i} in the west margin"
            );
            for b in &slots[i + 1..] {
                assert!((a - b).norm() > cfg.safety.min_separation_m, "{a:?} {b:?}");
            }
        }
        let mut v = vec![Arena3::default(); 3];
        endgame(&arena, &cfg, &w, &mut v);
        for i in 0..3 {
            let to = slots[i] - ps[i] / 1000.0;
            let vi = Vec2::new(v[i].x, v[i].y);
            assert!(
                vi.norm() > 0.0 && vi.dot(&to) > 0.0,
                "pursuer {i}: {vi:?} not to {to:?}"
            );
            assert!(vi.norm() <= cfg.pursuer_speed_mps + 1e-12);
        }
    }

    /// The evader just north of the middle bar, two pursuers round it having captured,
    /// the third south of the bar: the straight line is blocked and the policy's heading
    /// would press it against the bar. With `endgame_route` it goes round and captures,
    /// never inside the core's 0.1 m obstacle collision distance; without, the end-game
    /// leaves its setpoint alone.
    #[test]
    fn a_pursuer_behind_an_obstacle_is_routed_round_it_to_its_slot() {
        let arena = Arena::training();
        let cfg = config(3);
        let e = Vec2::new(1800.0, 2800.0);
        let mut ps = vec![
            Vec2::new(1550.0, 2850.0),
            Vec2::new(2050.0, 2850.0),
            Vec2::new(1800.0, 2250.0),
        ];
        let status =
            |ps: &[Vec2]| -> Vec<bool> { ps.iter().map(|p| (p - e).norm() < 300.0).collect() };
        assert_eq!(status(&ps), [true, true, false], "the premise");
        let toward_bar = Arena3::new(0.0, 0.3, 0.0);
        let mut off = cfg.clone();
        off.control.endgame_route = false;
        let mut v = vec![toward_bar; 3];
        Lag::new(&off).endgame(&arena, &off, &world(&arena, &ps, e, &status(&ps)), &mut v);
        assert_eq!(v[2], toward_bar, "no route: the policy's setpoint");

        let mut lag = Lag::new(&cfg);
        let dt = 1.0 / cfg.rate_hz;
        let mut captured_at = None;
        for t in 0..400 {
            let caught = status(&ps);
            if caught.iter().all(|&c| c) {
                captured_at = Some(t);
                break;
            }
            let w = world(&arena, &ps, e, &caught);
            let mut v = vec![toward_bar; 3];
            lag.endgame(&arena, &cfg, &w, &mut v);
            v.push(Arena3::default());
            let pos: Vec<Option<Arena3>> = ps
                .iter()
                .chain(std::iter::once(&e))
                .map(|p| Some(Arena3::new(p.x / 1000.0, p.y / 1000.0, 0.5)))
                .collect();
            let mut hover = vec![false; 4];
            lag.filter(&arena, &cfg, &pos, &mut v, &mut hover);
            for (p, v) in ps.iter_mut().zip(&v) {
                *p += Vec2::new(v.x, v.y) * 1000.0 * dt;
            }
            let (_, d) = arena.nearest_sample(ps[2]);
            assert!(
                d >= 100.0,
                "tick {t}: {d} mm from an obstacle at {:?}",
                ps[2]
            );
            for i in 0..3 {
                for j in i + 1..3 {
                    let d = (ps[i] - ps[j]).norm();
                    assert!(d > 200.0, "tick {t}: pursuers {i} and {j} {d} mm apart");
                }
            }
        }
        assert!(captured_at.is_some(), "never captured: {ps:?}");
    }

    proptest! {
        #![proptest_config(ProptestConfig { cases: 2000, failure_persistence: None, ..ProptestConfig::default() })]

        /// The end-game's setpoints, through `Lag::filter`, never close two pursuers inside
        /// the separation nor lead a drone towards an obstacle sample inside the margin,
        /// on the measured poses.
        #[test]
        fn the_endgame_never_commands_a_separation_violation(
            ex in 0.05f64..0.95, ey in 0.05f64..0.95,
            offs in proptest::collection::vec((0.0f64..std::f64::consts::TAU, 0.1f64..0.9), 3),
            moved in proptest::collection::vec((0.0f64..std::f64::consts::TAU, 0.0f64..0.04), 4),
            first in 0usize..3,
        ) {
            let arena = Arena::training();
            let cfg = config(3);
            let (lo, hi) = (arena.boundary.min, arena.boundary.max);
            let e = Vec2::new(lo.x + (hi.x - lo.x) * ex, lo.y + (hi.y - lo.y) * ey);
            let ps: Vec<Vec2> = offs.iter().map(|&(a, r)| e + Vec2::new(a.cos(), a.sin()) * r * 1000.0).collect();
            let mut captured = [false; 3];
            captured[first] = true;
            let w = world(&arena, &ps, e, &captured);
            let mut v = vec![Arena3::default(); 3];
            endgame(&arena, &cfg, &w, &mut v);
            v.push(Arena3::default());
            let pos: Vec<Option<Arena3>> = ps.iter().chain(std::iter::once(&e))
                .map(|p| Some(Arena3::new(p.x / 1000.0, p.y / 1000.0, 0.5))).collect();
            // A history, so the prediction is at work too.
            let before: Vec<Option<Arena3>> = pos.iter().zip(&moved)
                .map(|(p, &(a, d))| p.map(|p| Arena3::new(p.x - a.cos() * d, p.y - a.sin() * d, p.z))).collect();
            let mut lag = Lag::new(&cfg);
            let (mut sp0, mut h0) = (vec![Arena3::default(); 4], vec![false; 4]);
            lag.filter(&arena, &cfg, &before, &mut sp0, &mut h0);
            let mut hover = vec![false; 4];
            lag.filter(&arena, &cfg, &pos, &mut v, &mut hover);
            for i in 0..3 {
                prop_assert!(v[i].x.is_finite() && v[i].y.is_finite());
                prop_assert!(Arena3::new(v[i].x, v[i].y, 0.0).norm() <= cfg.pursuer_speed_mps + 1e-9);
                for j in 0..3 {
                    if i == j { continue; }
                    let u = (ps[j] - ps[i]) / 1000.0;
                    let d = u.norm();
                    if d < cfg.safety.min_separation_m && d > 1e-9 {
                        let closing = (v[i].x * u.x + v[i].y * u.y) / d;
                        prop_assert!(closing <= 1e-9, "{i} closes on {j} at {closing} from {d} m");
                    }
                }
                let (k, dmm) = arena.nearest_sample(ps[i]);
                if dmm < cfg.safety.obstacle_margin_m * 1000.0 && dmm > 1e-6 {
                    let t = (arena.samples()[k] - ps[i]) / dmm;
                    prop_assert!(v[i].x * t.x + v[i].y * t.y <= 1e-9, "{i} towards an obstacle");
                }
            }
        }
    }
}
