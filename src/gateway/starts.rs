//! A mission's start: resolving `[mission] start` ([`Start`]) to a point per drone and
//! checking it ([`resolve_starts`]: inside the arena and clear of the obstacles by the
//! safety filter's margins, every two starts at least the minimum separation apart).
//!
//! Owns: what `start = current | reset | NAME=X,Y;…` means for a config's drones. Must not
//! touch: flying there (the positioning planner, `control::positioning`), links, HTTP.

use super::config::{GatewayConfig, Role, Start};
use crate::arena::Arena;
use crate::control::positioning::{dist, P2};
use crate::geom::Vec2;
use crate::pursuit::World;

/// Why a mission's start cannot be used. `origin` says which start: `start`, or `start
/// (reset, seed S, episode K)`.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum StartError {
    #[error("{origin}: {name} at ({:.3}, {:.3}) m is outside the arena", at[0], at[1])]
    Outside {
        origin: String,
        name: String,
        at: P2,
    },
    #[error("{origin}: {name} at ({:.3}, {:.3}) m is {distance:.3} m from the arena's edge, inside the {margin} m geofence margin", at[0], at[1])]
    NearEdge {
        origin: String,
        name: String,
        at: P2,
        distance: f64,
        margin: f64,
    },
    #[error("{origin}: {name} at ({:.3}, {:.3}) m is inside an obstacle", at[0], at[1])]
    InObstacle {
        origin: String,
        name: String,
        at: P2,
    },
    #[error("{origin}: {name} at ({:.3}, {:.3}) m is {distance:.3} m from an obstacle, inside the {margin} m obstacle margin", at[0], at[1])]
    NearObstacle {
        origin: String,
        name: String,
        at: P2,
        distance: f64,
        margin: f64,
    },
    #[error("{origin}: {a} and {b} are {distance:.3} m apart, closer than the {min} m minimum separation")]
    TooClose {
        origin: String,
        a: String,
        b: String,
        distance: f64,
        min: f64,
    },
    #[error("{origin}: {message}")]
    Invalid { origin: String, message: String },
}

/// Checks named starts: inside the arena by the geofence margin, clear of every obstacle
/// by the obstacle margin, every two at least `min_separation_m` apart.
pub fn check_starts(
    arena: &Arena,
    cfg: &GatewayConfig,
    origin: &str,
    starts: &[(String, P2)],
) -> Result<(), StartError> {
    let s = &cfg.safety;
    let (lo, hi) = (arena.boundary.min / 1000.0, arena.boundary.max / 1000.0);
    for (name, at) in starts {
        let (name, at, origin) = (name.clone(), *at, origin.to_string());
        if !(at[0].is_finite() && at[1].is_finite()) {
            return Err(StartError::Invalid {
                origin,
                message: format!("{name}: {at:?} is not a finite position"),
            });
        }
        let wall = (at[0] - lo.x)
            .min(hi.x - at[0])
            .min(at[1] - lo.y)
            .min(hi.y - at[1]);
        if wall < 0.0 {
            return Err(StartError::Outside { origin, name, at });
        }
        if wall < s.geofence_margin_m {
            return Err(StartError::NearEdge {
                origin,
                name,
                at,
                distance: wall,
                margin: s.geofence_margin_m,
            });
        }
        let mm = Vec2::new(at[0] * 1000.0, at[1] * 1000.0);
        if !arena.is_free(mm) {
            return Err(StartError::InObstacle { origin, name, at });
        }
        let (_, d_mm) = arena.nearest_sample(mm);
        if d_mm / 1000.0 < s.obstacle_margin_m {
            return Err(StartError::NearObstacle {
                origin,
                name,
                at,
                distance: d_mm / 1000.0,
                margin: s.obstacle_margin_m,
            });
        }
    }
    for (i, (a, pa)) in starts.iter().enumerate() {
        for (b, pb) in starts.iter().skip(i + 1) {
            let d = dist(*pa, *pb);
            if d < s.min_separation_m {
                return Err(StartError::TooClose {
                    origin: origin.to_string(),
                    a: a.clone(),
                    b: b.clone(),
                    distance: d,
                    min: s.min_separation_m,
                });
            }
        }
    }
    Ok(())
}

/// The reset start of `seed` and `episode`: the start of `dacoop validate --seed S`
/// episode `episode` (`World::reset` on the episode's random stream), per member of
/// `cfg.drones` in metres — pursuers in config order, then the evader.
pub fn reset_starts(arena: &Arena, cfg: &GatewayConfig, seed: u64, episode: u64) -> Vec<P2> {
    let n = cfg
        .drones
        .iter()
        .filter(|d| d.role == Role::Pursuer)
        .count();
    let mut rng = crate::pursuit::episode_rng(seed, episode as usize);
    let w = World::reset(arena, n, &mut rng);
    let mut k = 0;
    cfg.drones
        .iter()
        .map(|d| {
            let p = if d.role == Role::Pursuer {
                k += 1;
                w.positions.get(k - 1).copied().unwrap_or(w.evader)
            } else {
                w.evader
            };
            [p.x / 1000.0, p.y / 1000.0]
        })
        .collect()
}

/// The mission's start per member of `cfg.drones`, checked: `None` for `start = current`
/// (no positioning); otherwise a point for every commanded drone and `None` for a tracked
/// evader (it cannot be flown; it stays wherever it is).
pub fn resolve_starts(
    arena: &Arena,
    cfg: &GatewayConfig,
) -> Result<Option<Vec<Option<P2>>>, StartError> {
    let (targets, origin): (Vec<Option<P2>>, String) = match &cfg.mission.start {
        Start::Current => return Ok(None),
        Start::Reset => {
            let r = reset_starts(arena, cfg, cfg.seed, cfg.mission.episode);
            let t = cfg
                .drones
                .iter()
                .zip(r)
                .map(|(d, p)| (d.role != Role::EvaderTracked).then_some(p))
                .collect();
            (
                t,
                format!(
                    "start (reset, seed {}, episode {})",
                    cfg.seed, cfg.mission.episode
                ),
            )
        }
        Start::Positions(m) => {
            let origin = "start".to_string();
            for name in m.keys() {
                if !cfg.drones.iter().any(|d| &d.name == name) {
                    return Err(StartError::Invalid {
                        origin,
                        message: format!("no drone '{name}'"),
                    });
                }
            }
            let mut t = Vec::new();
            for d in &cfg.drones {
                match (d.role, m.get(&d.name)) {
                    (Role::EvaderTracked, None) => t.push(None),
                    (Role::EvaderTracked, Some(_)) => {
                        return Err(StartError::Invalid {
                            origin,
                            message: format!(
                                "'{}' is tracked only: it cannot be flown to a start",
                                d.name
                            ),
                        })
                    }
                    (_, Some(p)) => t.push(Some(*p)),
                    (_, None) => {
                        return Err(StartError::Invalid {
                            origin,
                            message: format!(
                                "no start for '{}': give every commanded drone one, or use \
                                 \"current\" or \"reset\"",
                                d.name
                            ),
                        })
                    }
                }
            }
            (t, origin)
        }
    };
    let named: Vec<(String, P2)> = cfg
        .drones
        .iter()
        .zip(&targets)
        .filter_map(|(d, t)| Some((d.name.clone(), (*t)?)))
        .collect();
    check_starts(arena, cfg, &origin, &named)?;
    Ok(Some(targets))
}

#[cfg(test)]
mod tests {
    use super::*;

    fn cfg() -> GatewayConfig {
        GatewayConfig::builtin()
    }

    #[test]
    fn bad_starts_are_refused_saying_what_and_where() {
        let arena = Arena::training();
        let cfg = cfg();
        let named = |v: &[(&str, P2)]| {
            v.iter()
                .map(|(n, p)| (n.to_string(), *p))
                .collect::<Vec<_>>()
        };
        let err = |v: &[(&str, P2)]| {
            check_starts(&arena, &cfg, "start", &named(v))
                .unwrap_err()
                .to_string()
        };
        let e = err(&[("p1", [1.2, 1.05])]);
        assert!(
            e.contains("p1") && e.contains("inside an obstacle") && e.contains("(1.200, 1.050)"),
            "{e}"
        );
        let e = err(&[("p1", [1.2, 0.95])]);
        assert!(
            e.contains("p1")
                && e.contains("0.050 m from an obstacle")
                && e.contains("0.15 m obstacle margin"),
            "{e}"
        );
        let e = err(&[("p2", [0.1, 2.0])]);
        assert!(e.contains("p2") && e.contains("geofence margin"), "{e}");
        let e = err(&[("p2", [-1.0, 2.0])]);
        assert!(e.contains("outside the arena"), "{e}");
        let e = err(&[("p1", [0.5, 0.5]), ("p2", [0.6, 0.5])]);
        assert!(
            e.contains("p1 and p2 are 0.100 m apart") && e.contains("0.25 m minimum separation"),
            "{e}"
        );
        assert!(check_starts(
            &arena,
            &cfg,
            "start",
            &named(&[("p1", [0.5, 0.5]), ("p2", [0.75, 0.5])])
        )
        .is_ok());
    }

    #[test]
    fn resolving_a_start() {
        let arena = Arena::training();
        let mut cfg = cfg();
        assert_eq!(
            resolve_starts(&arena, &cfg).unwrap(),
            None,
            "current: no positioning"
        );
        cfg.mission.start = Start::Reset;
        cfg.mission.episode = 3;
        let r = resolve_starts(&arena, &cfg).unwrap().unwrap();
        // The validator's episode 3 of this seed (REFERENCE.md's reset rule, via World::reset).
        let w = World::reset(&arena, 3, &mut crate::pursuit::episode_rng(cfg.seed, 3));
        for (got, p) in r.iter().zip(&w.positions) {
            assert_eq!(*got, Some([p.x / 1000.0, p.y / 1000.0]));
        }
        assert_eq!(r[3], Some([w.evader.x / 1000.0, w.evader.y / 1000.0]));
        cfg.mission.start = "p1=0.5,0.5;p2=1,0.5;p3=1.5,0.5;evader=1.8,4.5"
            .parse()
            .unwrap();
        assert_eq!(
            resolve_starts(&arena, &cfg).unwrap().unwrap()[1],
            Some([1.0, 0.5])
        );
        cfg.mission.start = "p1=0.5,0.5;p2=1,0.5;p3=1.5,0.5".parse().unwrap();
        let e = resolve_starts(&arena, &cfg).unwrap_err().to_string();
        assert!(e.contains("no start for 'evader'"), "{e}");
        cfg.mission.start = "p1=0.5,0.5;p2=1,0.5;p3=1.5,0.5;evader=1.2,1.05"
            .parse()
            .unwrap();
        let e = resolve_starts(&arena, &cfg).unwrap_err().to_string();
        assert!(
            e.contains("evader") && e.contains("inside an obstacle"),
            "{e}"
        );
        assert!("p1=0.5".parse::<Start>().unwrap_err().contains("NAME=X,Y"));
        assert!("p1=a,b".parse::<Start>().is_err());
    }
}
