//! Counterfactual replay: for every tick of a recording, what another policy would have
//! chosen from the same observations (action, λ, η, attention) and the heading that choice
//! gives in the recorded state (APF-A's, or a heading policy's own turn), beside what was
//! flown.
//!
//! Reads mission and campaign-trial recordings (`kind: tick` lines: the observations the
//! policy saw, the poses the tick decided on) and `validate --record` episodes (the state
//! after every step; the observation is rebuilt from the step before, as the reference
//! does). Owns: the comparison and its report. Must not touch: flying, recording.

use std::path::{Path, PathBuf};

use rand::SeedableRng;
use serde::Serialize;
use serde_json::Value;

use crate::arena::Arena;
use crate::geom::Vec2;
use crate::policy::{Decisions, Policy, PolicyError};
use crate::pursuit::{obs_width, EnvConfig, PursuerStatus, World};
use crate::record::RecordError;

/// Why a replay could not be made.
#[derive(Debug, thiserror::Error)]
pub enum ReplayError {
    #[error(transparent)]
    Read(#[from] RecordError),
    #[error("recording {path}: {message}")]
    Format { path: PathBuf, message: String },
    #[error("recording {path}: arena '{arena}': {message} (give one with --arena)")]
    Arena {
        path: PathBuf,
        arena: String,
        message: String,
    },
    #[error("policy: {0}")]
    Policy(#[from] PolicyError),
}

/// One side of a decision.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Choice {
    pub action: Option<u8>,
    pub lambda: f64,
    pub eta: f64,
    pub attention: Vec<f64>,
    /// The APF-A heading (unit-ish; the reference rounds it to 3 decimals).
    pub heading: [f64; 2],
}

/// One pursuer at one tick: what was flown, what the other policy would have chosen.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Decision {
    pub step: u64,
    pub t_s: Option<f64>,
    pub pursuer: String,
    pub flown: Choice,
    pub counterfactual: Choice,
    /// Same action, when both picked one of the 24.
    pub same_action: Option<bool>,
    /// The angle between the two headings (degrees).
    pub heading_diff_deg: f64,
}

/// The whole comparison.
#[derive(Debug, Clone, Serialize)]
pub struct Report {
    pub recording: PathBuf,
    /// `mission` (a mission or campaign-trial recording) or `episode` (`validate --record`).
    pub kind: String,
    /// The policy that flew, as the recording names it.
    pub flown_policy: Option<String>,
    pub policy: String,
    pub ticks: usize,
    pub decisions: usize,
    /// Decisions where both policies picked an action, and of those, the same one.
    pub compared_actions: usize,
    pub agreeing_actions: usize,
    pub action_agreement: Option<f64>,
    pub heading_diff_mean_deg: Option<f64>,
    pub heading_diff_max_deg: Option<f64>,
    /// The decisions that differ most (by heading, then by action), worst first.
    pub worst: Vec<Decision>,
}

/// One tick's inputs, whatever the recording's kind.
pub struct Tick {
    pub step: u64,
    pub t_s: Option<f64>,
    pub names: Vec<String>,
    /// Every pursuer's observation (`5 + 2k` numbers each).
    pub obs: Vec<f64>,
    /// The state the decision was made in (mm), headings before the tick.
    pub world: World,
    pub flown: Vec<Choice>,
}

fn bad(path: &Path, message: impl Into<String>) -> ReplayError {
    ReplayError::Format {
        path: path.to_path_buf(),
        message: message.into(),
    }
}

fn num(v: &Value, path: &Path, what: &str) -> Result<f64, ReplayError> {
    v.as_f64()
        .filter(|x| x.is_finite())
        .ok_or_else(|| bad(path, format!("{what}: {v} is not a number")))
}

fn xy(v: &Value, path: &Path, what: &str) -> Result<[f64; 2], ReplayError> {
    Ok([num(&v[0], path, what)?, num(&v[1], path, what)?])
}

fn mm(p: [f64; 2]) -> Vec2 {
    Vec2::new(p[0] * 1000.0, p[1] * 1000.0)
}

fn status(v: &Value) -> PursuerStatus {
    match v.as_str() {
        Some("captured") => PursuerStatus::Captured,
        Some("timed_out") => PursuerStatus::TimedOut,
        Some("collided") => PursuerStatus::Collided,
        _ => PursuerStatus::Active,
    }
}

fn choice(
    path: &Path,
    action: &Value,
    lambda: &Value,
    eta: &Value,
    attention: &Value,
    heading: &Value,
    what: &str,
) -> Result<Choice, ReplayError> {
    Ok(Choice {
        action: action.as_u64().and_then(|a| u8::try_from(a).ok()),
        lambda: num(lambda, path, &format!("{what} lambda"))?,
        eta: num(eta, path, &format!("{what} eta"))?,
        attention: attention
            .as_array()
            .map(|a| {
                a.iter()
                    .map(|x| num(x, path, &format!("{what} attention")))
                    .collect::<Result<Vec<_>, _>>()
            })
            .transpose()?
            .unwrap_or_default(),
        heading: xy(heading, path, &format!("{what} heading"))?,
    })
}

/// A mission recording's ticks.
fn mission_ticks(path: &Path, arena: &Arena, lines: &[Value]) -> Result<Vec<Tick>, ReplayError> {
    // Which drones (in the ticks' order) are the pursuers and the evader, by the header's
    // roles; pursuers first, then the evader, where it names none.
    let roles: Vec<String> = lines[0]["drones"]
        .as_array()
        .map(|d| {
            d.iter()
                .map(|d| d["role"].as_str().unwrap_or("").to_string())
                .collect()
        })
        .unwrap_or_default();
    let pursuer_at: Vec<usize> = (0..roles.len())
        .filter(|&i| roles[i] == "pursuer")
        .collect();
    let evader_at = (0..roles.len()).find(|&i| roles[i].starts_with("evader"));
    let mut ticks = Vec::new();
    let mut headings: Option<Vec<Vec2>> = None;
    for l in lines.iter().filter(|l| l["kind"] == "tick") {
        let step = l["step"].as_u64().unwrap_or(0);
        let at = |m: &str| format!("step {step}: {m}");
        let ps = l["pursuers"]
            .as_array()
            .ok_or_else(|| bad(path, at("no pursuers")))?;
        let n = ps.len();
        let (p_at, e_at): (Vec<usize>, usize) = if pursuer_at.len() == n {
            (pursuer_at.clone(), evader_at.unwrap_or(n))
        } else {
            ((0..n).collect(), n)
        };
        let names: Vec<String> = l["drones"]
            .as_array()
            .map(|d| {
                p_at.iter()
                    .filter_map(|&i| d.get(i))
                    .map(|d| d["name"].as_str().unwrap_or("?").to_string())
                    .collect()
            })
            .unwrap_or_default();
        let names = if names.len() == n {
            names
        } else {
            (1..=n).map(|i| format!("pursuer {i}")).collect()
        };
        let mut obs = Vec::with_capacity(n * obs_width(n.saturating_sub(1)));
        let mut flown = Vec::with_capacity(n);
        for (i, p) in ps.iter().enumerate() {
            let o = p["observation"]
                .as_array()
                .ok_or_else(|| bad(path, at(&format!("pursuer {i} has no observation"))))?;
            if o.len() != obs_width(n.saturating_sub(1)) {
                return Err(bad(
                    path,
                    at(&format!(
                        "pursuer {i}'s observation has {} numbers, {n} pursuers need {}",
                        o.len(),
                        obs_width(n.saturating_sub(1))
                    )),
                ));
            }
            for x in o {
                obs.push(num(x, path, &at("observation"))?);
            }
            flown.push(choice(
                path,
                &p["action"],
                &p["lambda"],
                &p["eta"],
                &p["attention"],
                &p["heading"],
                &at(&format!("pursuer {i}")),
            )?);
        }
        // The poses the tick decided on; older recordings: the poses recorded with it.
        let (pos, evader) = if l["decided_on"].is_object() {
            let d = &l["decided_on"];
            let pos = (0..n)
                .map(|i| xy(&d["pursuers"][i], path, &at("decided_on")).map(mm))
                .collect::<Result<Vec<_>, _>>()?;
            (pos, mm(xy(&d["evader"], path, &at("decided_on"))?))
        } else {
            let ds = l["drones"]
                .as_array()
                .filter(|d| d.len() > e_at && p_at.iter().all(|&i| i < d.len()))
                .ok_or_else(|| bad(path, at("no poses")))?;
            let pos = p_at
                .iter()
                .map(|&i| xy(&ds[i]["position"], path, &at("position")).map(mm))
                .collect::<Result<Vec<_>, _>>()?;
            (pos, mm(xy(&ds[e_at]["position"], path, &at("position"))?))
        };
        let before = headings
            .take()
            .filter(|h| h.len() == n)
            .unwrap_or_else(|| vec![Vec2::new(0.0, 1.0); n]);
        let mut world = World::from_positions(arena, pos, before, evader);
        world.status = ps.iter().map(|p| status(&p["status"])).collect();
        world.update_features(arena);
        headings = Some(
            flown
                .iter()
                .map(|c| Vec2::new(c.heading[0], c.heading[1]))
                .collect(),
        );
        ticks.push(Tick {
            step,
            t_s: l["t_s"].as_f64(),
            names,
            obs,
            world,
            flown,
        });
    }
    Ok(ticks)
}

/// A `validate --record` episode's steps: each decided in the state the line before
/// records.
fn episode_ticks(
    path: &Path,
    arena: &Arena,
    env: &EnvConfig,
    lines: &[Value],
) -> Result<Vec<Tick>, ReplayError> {
    let state = |l: &Value, at: &str| -> Result<World, ReplayError> {
        let ps = l["pursuers"]
            .as_array()
            .ok_or_else(|| bad(path, format!("{at}: no pursuers")))?;
        let pos = ps
            .iter()
            .map(|p| xy(p, path, at).map(mm))
            .collect::<Result<Vec<_>, _>>()?;
        let hs = l["headings"]
            .as_array()
            .ok_or_else(|| bad(path, format!("{at}: no headings")))?
            .iter()
            .map(|h| xy(h, path, at).map(|h| Vec2::new(h[0], h[1])))
            .collect::<Result<Vec<_>, _>>()?;
        if hs.len() != pos.len() {
            return Err(bad(path, format!("{at}: headings and pursuers differ")));
        }
        let mut w = World::from_positions(arena, pos, hs, mm(xy(&l["evader"], path, at)?));
        if let Some(st) = l["status"].as_array() {
            w.status = st.iter().map(status).collect();
        }
        w.update_features(arena);
        Ok(w)
    };
    let steps: Vec<&Value> = lines.iter().filter(|l| l["t"].is_u64()).collect();
    let mut ticks = Vec::new();
    for pair in steps.windows(2) {
        let (prev, l) = (pair[0], pair[1]);
        let step = l["t"].as_u64().unwrap_or(0);
        let at = format!("step {step}");
        let world = state(prev, &at)?;
        let n = world.n();
        let mut obs = vec![0.0; n * obs_width(n.saturating_sub(1))];
        world.observe(env.perception, &mut obs);
        let flown = (0..n)
            .map(|i| {
                choice(
                    path,
                    &l["actions"][i],
                    &l["lambda"][i],
                    &l["eta"][i],
                    &l["attention"][i],
                    &l["headings"][i],
                    &format!("{at} pursuer {i}"),
                )
            })
            .collect::<Result<Vec<_>, _>>()?;
        ticks.push(Tick {
            step,
            t_s: Some(step as f64 * env.dt),
            names: (1..=n).map(|i| format!("p{i}")).collect(),
            obs,
            world,
            flown,
        });
    }
    Ok(ticks)
}

/// The angle between two headings (degrees).
fn angle_deg(a: [f64; 2], b: [f64; 2]) -> f64 {
    let cross = a[0] * b[1] - a[1] * b[0];
    let dot = a[0] * b[0] + a[1] * b[1];
    cross.atan2(dot).abs().to_degrees()
}

/// A loaded recording: the arena it was flown in, its ticks, its kind and the policy it
/// names.
type Loaded = (Arena, Vec<Tick>, &'static str, Option<String>);

/// A recording's ticks, the arena they were flown in, its kind and the policy it names.
fn load(path: &Path, arena: Option<&str>) -> Result<Loaded, ReplayError> {
    let lines = crate::record::read(path)?;
    let header = lines
        .first()
        .ok_or_else(|| bad(path, "no JSON lines: not a recording"))?;
    let mission = header["kind"] == "header";
    if !mission && !header["episode"].is_u64() {
        return Err(bad(
            path,
            "line 1 is neither a mission header (kind: header) nor an episode's (episode)",
        ));
    }
    let name = arena
        .map(String::from)
        .or_else(|| header["arena"].as_str().map(String::from))
        .unwrap_or_else(|| "training".into());
    let arena = Arena::load(&name).map_err(|e| ReplayError::Arena {
        path: path.to_path_buf(),
        arena: name.clone(),
        message: e.to_string(),
    })?;
    let env = EnvConfig {
        dt: header["rate_hz"]
            .as_f64()
            .filter(|r| *r > 0.0)
            .map_or(EnvConfig::default().dt, |r| 1.0 / r),
        ..EnvConfig::default()
    };
    let ticks = if mission {
        mission_ticks(path, &arena, &lines)?
    } else {
        episode_ticks(path, &arena, &env, &lines)?
    };
    let kind = if mission { "mission" } else { "episode" };
    Ok((
        arena,
        ticks,
        kind,
        header["policy"].as_str().map(String::from),
    ))
}

/// A recording's ticks (what each decided on) and its arena.
pub fn ticks(path: &Path, arena: Option<&str>) -> Result<(Arena, Vec<Tick>), ReplayError> {
    let (arena, ticks, _, _) = load(path, arena)?;
    Ok((arena, ticks))
}

/// Replays `path` with `policy`: every decision, and the report (its `worst` the `top`
/// decisions that differ most). `arena` overrides the recording's own (episodes name none:
/// `training` then).
pub fn replay(
    path: &Path,
    policy: &dyn Policy,
    arena: Option<&str>,
    top: usize,
) -> Result<(Report, Vec<Decision>), ReplayError> {
    let (arena, ticks, kind, flown_policy) = load(path, arena)?;
    let env = EnvConfig::default();
    let mission = kind == "mission";
    let n = ticks.first().map_or(0, |t| t.world.n());
    let mut runner = policy.runner(n.saturating_sub(1))?;
    let headings = policy.picks_headings();
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(0);
    let mut d = Decisions::default();
    let mut decisions = Vec::new();
    for mut t in ticks {
        if t.world.n() != n {
            return Err(bad(
                path,
                format!("step {}: {} pursuers, not {n}", t.step, t.world.n()),
            ));
        }
        let obs: Vec<f32> = t.obs.iter().map(|&x| x as f32).collect();
        d.clear();
        runner.decide(&obs, &mut d)?;
        // A heading policy turns toward its action's heading, with the field planned on
        // zero (λ, η), as the gateway's tick flies it.
        let (apf, _) = if headings {
            let mut desired = vec![Vec2::zeros(); n];
            t.world.action_headings(&d.actions, &mut desired);
            t.world.plan_headings(&arena, &env, &desired, &mut rng)
        } else {
            t.world
                .plan(&arena, &env, &d.params, &d.attention, &mut rng)
        };
        let k = n.saturating_sub(1);
        for (i, flown) in t.flown.into_iter().enumerate() {
            let (lambda, eta) = if headings {
                (0.0, 0.0)
            } else {
                (d.params[i].lambda, d.params[i].eta)
            };
            let counterfactual = Choice {
                action: d.actions.get(i).copied().flatten(),
                lambda,
                eta,
                attention: d.attention[i * k..(i + 1) * k].to_vec(),
                heading: [apf[i].heading.x, apf[i].heading.y],
            };
            let same_action = match (flown.action, counterfactual.action) {
                (Some(a), Some(b)) => Some(a == b),
                _ => None,
            };
            decisions.push(Decision {
                step: t.step,
                t_s: t.t_s,
                pursuer: t.names[i].clone(),
                heading_diff_deg: angle_deg(flown.heading, counterfactual.heading),
                flown,
                counterfactual,
                same_action,
            });
        }
    }
    let compared = decisions.iter().filter(|d| d.same_action.is_some()).count();
    let agreeing = decisions
        .iter()
        .filter(|d| d.same_action == Some(true))
        .count();
    let diffs: Vec<f64> = decisions.iter().map(|d| d.heading_diff_deg).collect();
    let mut worst = decisions.clone();
    worst.sort_by(|a, b| {
        b.heading_diff_deg
            .total_cmp(&a.heading_diff_deg)
            .then(
                (a.same_action == Some(false))
                    .cmp(&(b.same_action == Some(false)))
                    .reverse(),
            )
            .then(a.step.cmp(&b.step))
    });
    worst.truncate(top);
    let ticks = decisions.len().checked_div(n).unwrap_or(0);
    let report = Report {
        recording: path.to_path_buf(),
        kind: if mission { "mission" } else { "episode" }.into(),
        flown_policy,
        policy: policy.describe(),
        ticks,
        decisions: decisions.len(),
        compared_actions: compared,
        agreeing_actions: agreeing,
        action_agreement: (compared > 0).then(|| agreeing as f64 / compared as f64),
        heading_diff_mean_deg: (!diffs.is_empty())
            .then(|| diffs.iter().sum::<f64>() / diffs.len() as f64),
        heading_diff_max_deg: diffs.iter().copied().reduce(f64::max),
        worst,
    };
    Ok((report, decisions))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn angles_between_headings() {
        assert!((angle_deg([1.0, 0.0], [0.0, 1.0]) - 90.0).abs() < 1e-12);
        assert!((angle_deg([1.0, 0.0], [0.0, -2.0]) - 90.0).abs() < 1e-12);
        assert!((angle_deg([1.0, 0.0], [-1.0, 0.0]) - 180.0).abs() < 1e-12);
        assert_eq!(angle_deg([0.6, 0.8], [0.6, 0.8]), 0.0);
    }
}
