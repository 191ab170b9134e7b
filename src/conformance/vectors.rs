//! The function vectors: observations, APF-A headings, the evader's non-zigzag decisions
//! and the network, one case at a time.

use std::collections::BTreeMap;
use std::path::Path;

use serde::Deserialize;

use super::{bad_case, load, v, Checks, ConformanceError, Worst, P, TOL_F64, TOL_NET};
use crate::geom::Vec2;
use crate::policy::OnnxPolicy;
use crate::pursuit::{
    apf_heading, decode_action, evader_decision, ApfInput, EvaderMemory, PursuerStatus, Tape, World,
};

#[derive(Deserialize)]
struct ObsCase {
    pursuers: Vec<P>,
    headings: Vec<P>,
    evader: P,
    done: Vec<f64>,
    observations: Vec<Vec<f64>>,
}

#[derive(Deserialize)]
struct ApfCase {
    pursuers: Vec<P>,
    headings: Vec<P>,
    evader: P,
    nearest_obstacle: Vec<P>,
    actions: Vec<usize>,
    attention: Vec<Vec<f64>>,
    force: Vec<P>,
    wall_following: Vec<bool>,
    new_headings: Vec<P>,
}

#[derive(Deserialize)]
struct EvaderCase {
    pursuers: Vec<P>,
    evader: P,
    evader_heading: P,
    slip_flag: u8,
    last_slip_direction: P,
    velocity: P,
    new_slip_flag: u8,
    wall_following: u8,
    new_last_slip_direction: P,
    nearest_obstacle_distance: f64,
}

#[derive(Deserialize)]
struct PolicyCase {
    observation: Vec<f64>,
    q: Vec<f64>,
    attention: Vec<f64>,
}

pub(super) fn observations(c: &mut Checks, path: &Path) -> Result<(), ConformanceError> {
    let Some(cases) = load::<ObsCase>(path)? else {
        return Ok(());
    };
    for (i, case) in cases.iter().enumerate() {
        let n = case.pursuers.len();
        if n < 2 || case.headings.len() != n || case.done.len() != n || case.observations.len() != n
        {
            return Err(bad_case(
                path,
                i,
                format!("{n} pursuers but mismatched headings/done/observations"),
            ));
        }
        let mut w = World::from_positions(
            &c.arena,
            case.pursuers.iter().map(v).collect(),
            case.headings.iter().map(v).collect(),
            v(&case.evader),
        );
        w.status = case
            .done
            .iter()
            .map(|&d| {
                if d == 1.0 {
                    PursuerStatus::Captured
                } else {
                    PursuerStatus::Active
                }
            })
            .collect();
        w.update_features(&c.arena);
        let width = 5 + 2 * (n - 1);
        let mut out = vec![0.0; n * width];
        w.observe(c.env.perception, &mut out);
        let mut worst = Worst::new(TOL_F64);
        for (p, want) in case.observations.iter().enumerate() {
            if want.len() != width {
                return Err(bad_case(
                    path,
                    i,
                    format!(
                        "observation {p} has {} numbers, expected {width}",
                        want.len()
                    ),
                ));
            }
            for (j, &x) in want.iter().enumerate() {
                worst.num(|| format!("observations[{p}][{j}]"), out[p * width + j], x);
            }
        }
        c.judge("observation.json", i, worst);
    }
    Ok(())
}

pub(super) fn apf(c: &mut Checks, path: &Path) -> Result<(), ConformanceError> {
    let Some(cases) = load::<ApfCase>(path)? else {
        return Ok(());
    };
    for (i, case) in cases.iter().enumerate() {
        let n = case.pursuers.len();
        let ok = n >= 2
            && [
                case.headings.len(),
                case.nearest_obstacle.len(),
                case.actions.len(),
                case.attention.len(),
                case.force.len(),
                case.wall_following.len(),
                case.new_headings.len(),
            ]
            .iter()
            .all(|&l| l == n)
            && case.attention.iter().all(|a| a.len() == n - 1)
            && case.actions.iter().all(|&a| a < 24);
        if !ok {
            return Err(bad_case(
                path,
                i,
                "lists do not match the pursuer count, or an action is not in 0..23",
            ));
        }
        let positions: Vec<Vec2> = case.pursuers.iter().map(v).collect();
        let mut worst = Worst::new(TOL_F64);
        for p in 0..n {
            let out = apf_heading(
                &ApfInput {
                    index: p,
                    positions: &positions,
                    heading: v(&case.headings[p]),
                    evader: v(&case.evader),
                    nearest: v(&case.nearest_obstacle[p]),
                    params: decode_action(case.actions[p]),
                    attention: &case.attention[p],
                    perception: c.env.perception,
                },
                c.env.turn_limit,
            );
            worst.vec(&format!("force[{p}]"), out.force, &case.force[p]);
            worst.vec(
                &format!("new_headings[{p}]"),
                out.heading,
                &case.new_headings[p],
            );
            worst.flag(
                &format!("wall_following[{p}]"),
                out.wall_following,
                case.wall_following[p],
            );
        }
        c.judge("apf.json", i, worst);
    }
    Ok(())
}

pub(super) fn evader(c: &mut Checks, path: &Path) -> Result<(), ConformanceError> {
    let Some(cases) = load::<EvaderCase>(path)? else {
        return Ok(());
    };
    for (i, case) in cases.iter().enumerate() {
        if case.pursuers.is_empty() {
            return Err(bad_case(path, i, "no pursuers"));
        }
        let positions: Vec<Vec2> = case.pursuers.iter().map(v).collect();
        let mut mem = EvaderMemory {
            zigzag_count: 0,
            zigzag_direction: Vec2::zeros(),
            slip: case.slip_flag != 0,
            last_slip_direction: v(&case.last_slip_direction),
            heading: v(&case.evader_heading),
        };
        // These cases do not zigzag, so the reference drew nothing: an empty tape.
        let mut tape = Tape::new(Vec::new(), Vec::new());
        let d = evader_decision(
            &c.arena,
            &positions,
            v(&case.evader),
            c.env.evader_speed,
            c.env.pursuer_speed,
            &mut mem,
            &mut tape,
        );
        let mut worst = Worst::new(TOL_F64);
        worst.flag("zigzag", d.zigzag, false);
        let (u, k) = tape.used();
        worst.flag("random draws", u + k, 0);
        worst.vec("velocity", d.velocity, &case.velocity);
        worst.flag("new_slip_flag", mem.slip, case.new_slip_flag != 0);
        worst.flag("wall_following", d.wall_following, case.wall_following != 0);
        worst.vec(
            "new_last_slip_direction",
            mem.last_slip_direction,
            &case.new_last_slip_direction,
        );
        worst.num(
            || "nearest_obstacle_distance".into(),
            d.nearest_obstacle,
            case.nearest_obstacle_distance,
        );
        c.judge("evader.json", i, worst);
    }
    Ok(())
}

pub(super) fn policy(
    c: &mut Checks,
    path: &Path,
    model: Option<&OnnxPolicy>,
) -> Result<(), ConformanceError> {
    if !path.exists() {
        return Ok(());
    }
    let Some(model) = model else {
        c.report.skipped.push("policy.json: needs --policy".into());
        return Ok(());
    };
    let cases = load::<PolicyCase>(path)?.unwrap_or_default();
    let mut by_k: BTreeMap<usize, Vec<usize>> = BTreeMap::new();
    for (i, case) in cases.iter().enumerate() {
        let w = case.observation.len();
        if w < 7 || (w - 5) % 2 != 0 || case.q.len() != 24 || case.attention.len() != (w - 5) / 2 {
            return Err(bad_case(
                path,
                i,
                format!(
                    "observation of {w} numbers, {} Q-values, {} scores do not fit",
                    case.q.len(),
                    case.attention.len()
                ),
            ));
        }
        by_k.entry((w - 5) / 2).or_default().push(i);
    }
    for (k, idx) in by_k {
        let obs: Vec<f32> = idx
            .iter()
            .flat_map(|&i| cases[i].observation.iter().map(|&x| x as f32))
            .collect();
        let (q, att) = model.infer(k, &obs)?;
        for (row, &i) in idx.iter().enumerate() {
            let mut worst = Worst::new(TOL_NET);
            for (j, &want) in cases[i].q.iter().enumerate() {
                worst.num(|| format!("q[{j}]"), q[row * 24 + j] as f64, want);
            }
            for (j, &want) in cases[i].attention.iter().enumerate() {
                worst.num(|| format!("attention[{j}]"), att[row * k + j] as f64, want);
            }
            c.judge("policy.json", i, worst);
        }
    }
    Ok(())
}
