//! Whole reference episodes (`episode.json`): each replayed from its tape of random draws
//! with its recorded actions and attention, compared step by step; and, with a policy,
//! replayed in closed loop with the policy choosing the actions.

use std::path::Path;

use serde::Deserialize;

use super::{
    bad_case, load, v, Checks, ConformanceError, Failure, Mismatch, Worst, P, TOL_F64, TOL_HEADING,
    TOL_NET,
};
use crate::geom::{dot, normalize, Vec2};
use crate::policy::{OnnxPolicy, PolicyError};
use crate::pursuit::{
    decode_action, obs_width, ApfParams, Mode, Outcome, PursuerStatus, StepReport, Tape, World,
    NUM_ACTIONS,
};

const FILE: &str = "episode.json";

#[derive(Deserialize)]
struct EpisodeCase {
    style: String,
    uniform: Vec<f64>,
    randint: Vec<i64>,
    steps: Vec<StepRecord>,
    outcome: String,
    steps_run: u32,
}

/// The state after one step, and what was applied in it.
#[derive(Deserialize)]
struct StepRecord {
    t: u32,
    pursuers: Vec<P>,
    headings: Vec<P>,
    evader: P,
    /// The evader's last velocity (mm/s).
    evader_heading: P,
    done: Vec<u8>,
    #[serde(default)]
    actions: Vec<usize>,
    #[serde(default)]
    attention: Vec<Vec<f64>>,
}

/// One reference episode replayed in closed loop: from its tape, with the policy choosing
/// every action.
#[derive(Debug, Clone, PartialEq)]
pub struct ClosedLoop {
    pub index: usize,
    /// How the recording chose its actions (`policy`, `plain`).
    pub style: String,
    /// Steps the recording ran.
    pub steps: u32,
    /// The policy's actions with the recorded attention: the states stay the recorded
    /// ones for as long as the actions agree, so every disagreement must be a tie.
    pub actions: LoopRun,
    /// The policy's actions and its own attention, as the gateway flies it.
    pub free: LoopRun,
}

/// How far one closed-loop run followed the recording.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct LoopRun {
    /// Steps on which every pursuer's action agreed with the recording, before the first
    /// disagreement (all of them when there is none).
    pub agreed: u32,
    pub disagreement: Option<Disagreement>,
    /// Largest difference between the policy's attention and the recorded attention over
    /// the agreeing steps.
    pub attention_difference: f64,
    /// The first step whose state left the recorded one (beyond the replay's tolerances),
    /// and the field.
    pub parted: Option<(u32, String)>,
}

/// The first step at which the policy chose otherwise than the recording.
#[derive(Debug, Clone, PartialEq)]
pub struct Disagreement {
    pub step: u32,
    pub pursuer: usize,
    pub ours: usize,
    pub recorded: usize,
    /// Q(ours) − Q(recorded) by our runtime: near zero is a float32 tie between runtimes.
    pub q_gap: f64,
}

impl Disagreement {
    /// Whether the gap is within what two float32 runtimes can differ by: each Q-value is
    /// within [`TOL_NET`] of the reference's, so a tie there can open a gap of twice that.
    pub fn is_tie(&self) -> bool {
        self.q_gap <= 2.0 * TOL_NET
    }
}

/// The reference's `done` code.
fn done_code(s: PursuerStatus) -> u8 {
    match s {
        PursuerStatus::Active => 0,
        PursuerStatus::Captured => 1,
        PursuerStatus::TimedOut => 2,
        PursuerStatus::Collided => 3,
    }
}

fn outcome_name(o: Outcome) -> &'static str {
    match o {
        Outcome::Captured => "success",
        Outcome::Collision => "collision",
        Outcome::Timeout => "timeout",
    }
}

fn fmt_v(p: Vec2) -> String {
    format!("({:.9}, {:.9})", p.x, p.y)
}

/// Checks that a case is whole and consistent; returns its pursuer count.
fn shape(path: &Path, i: usize, case: &EpisodeCase) -> Result<usize, ConformanceError> {
    let first = case
        .steps
        .first()
        .ok_or_else(|| bad_case(path, i, "no steps"))?;
    let n = first.pursuers.len();
    if n < 2 {
        return Err(bad_case(
            path,
            i,
            format!("{n} pursuers; at least 2 expected"),
        ));
    }
    if !["success", "collision", "timeout"].contains(&case.outcome.as_str()) {
        return Err(bad_case(
            path,
            i,
            format!(
                "outcome {:?} is not success, collision or timeout",
                case.outcome
            ),
        ));
    }
    if case.steps_run as usize + 1 != case.steps.len() {
        return Err(bad_case(
            path,
            i,
            format!(
                "steps_run is {} but {} states are recorded (expected steps_run + 1)",
                case.steps_run,
                case.steps.len()
            ),
        ));
    }
    for (t, s) in case.steps.iter().enumerate() {
        let at = |m: String| bad_case(path, i, format!("step {t}: {m}"));
        if s.t as usize != t {
            return Err(at(format!("t is {}", s.t)));
        }
        if s.headings.len() != n || s.done.len() != n || s.pursuers.len() != n {
            return Err(at(format!(
                "pursuers, headings and done do not all have {n} entries"
            )));
        }
        if let Some(d) = s.done.iter().find(|&&d| d > 3) {
            return Err(at(format!("done code {d} is not 0..3")));
        }
        if t > 0 {
            if s.actions.len() != n || s.attention.len() != n {
                return Err(at(format!(
                    "actions and attention need {n} entries, have {} and {}",
                    s.actions.len(),
                    s.attention.len()
                )));
            }
            if let Some(a) = s.actions.iter().find(|&&a| a >= NUM_ACTIONS) {
                return Err(at(format!("action {a} is not in 0..23")));
            }
            if s.attention.iter().any(|a| a.len() != n - 1) {
                return Err(at(format!("attention rows need {} scores", n - 1)));
            }
        }
    }
    Ok(n)
}

/// Replays every case of `episode.json`, and in closed loop too when there is a policy.
pub(super) fn check(
    c: &mut Checks,
    path: &Path,
    model: Option<&OnnxPolicy>,
) -> Result<(), ConformanceError> {
    let Some(cases) = load::<EpisodeCase>(path)? else {
        return Ok(());
    };
    for (i, case) in cases.iter().enumerate() {
        let n = shape(path, i, case)?;
        match replay(c, i, n, case) {
            Ok(()) => c.report.passed += 1,
            Err(f) => c.report.failed.push(*f),
        }
    }
    if let Some(model) = model {
        for (i, case) in cases.iter().enumerate() {
            // Random actions cannot be expected to agree with a policy.
            if case.style == "noisy" {
                continue;
            }
            let n = case.steps[0].pursuers.len();
            let actions = closed_loop(c, n, case, model, false)?;
            let free = closed_loop(c, n, case, model, true)?;
            let fail = |field: String, what: String, step: u32| Failure {
                file: format!("{FILE} closed loop"),
                index: i,
                step: Some(step),
                field,
                mismatch: Mismatch::Other(what),
                detail: None,
            };
            let plain = case.style == "plain";
            match &actions.disagreement {
                Some(d) if !d.is_tie() => c.report.failed.push(fail(
                    format!("actions[{}]", d.pursuer),
                    format!(
                        "the policy chose {}, the recording {}; Q gap {:.3e}, more than a \
                         float32 tie ({:.0e})",
                        d.ours,
                        d.recorded,
                        d.q_gap,
                        2.0 * TOL_NET
                    ),
                    d.step,
                )),
                _ if !plain && actions.attention_difference > TOL_NET => {
                    c.report.failed.push(fail(
                        "attention".into(),
                        format!(
                            "the policy's differs from the recorded by {:.3e} (tolerance {:.0e})",
                            actions.attention_difference, TOL_NET
                        ),
                        actions.agreed,
                    ))
                }
                _ => c.report.passed += 1,
            }
            c.report.closed_loop.push(ClosedLoop {
                index: i,
                style: case.style.clone(),
                steps: case.steps_run,
                actions,
                free,
            });
        }
    }
    Ok(())
}

/// The episode from its tape with its recorded actions; the first difference as a failure.
fn replay(c: &Checks, i: usize, n: usize, case: &EpisodeCase) -> Result<(), Box<Failure>> {
    let fail = |step: u32, field: &str, what: String| {
        Box::new(Failure {
            file: FILE.into(),
            index: i,
            step: Some(step),
            field: field.into(),
            mismatch: Mismatch::Other(what),
            detail: None,
        })
    };
    let mut tape = Tape::new(case.uniform.clone(), case.randint.clone());
    let mut w = World::reset(&c.arena, n, &mut tape);
    if let Some(f) = tape.fault() {
        return Err(fail(0, "draws", f.to_string()));
    }
    let worst = compare(&w, &case.steps[0]);
    if worst.failed() {
        let field = worst.field.clone();
        let mut f = worst.into_failure(FILE, i, Some(0));
        f.detail = Some(state_detail(&field, &w, &case.steps[0], None));
        return Err(Box::new(f));
    }
    let last = case.steps.len() - 1;
    for (t, rec) in case.steps.iter().enumerate().skip(1) {
        let t32 = t as u32;
        let before = w.clone();
        let params: Vec<ApfParams> = rec.actions.iter().map(|&a| decode_action(a)).collect();
        let attention: Vec<f64> = rec.attention.iter().flatten().copied().collect();
        let report = w.step(
            &c.arena,
            &c.env,
            Mode::Validation,
            &params,
            &attention,
            &mut tape,
        );
        if let Some(f) = tape.fault() {
            return Err(fail(
                t32,
                "draws",
                format!(
                    "{f} (evader: {})",
                    report.evader.forces.branch(report.evader.zigzag)
                ),
            ));
        }
        let worst = compare(&w, rec);
        if worst.failed() {
            let field = worst.field.clone();
            let mut f = worst.into_failure(FILE, i, Some(t32));
            f.detail = Some(state_detail(&field, &w, rec, Some((&before, &report))));
            return Err(Box::new(f));
        }
        match (report.outcome, t == last) {
            (Some(o), true) if outcome_name(o) != case.outcome => {
                return Err(fail(
                    t32,
                    "outcome",
                    format!("reference {}, ours {}", case.outcome, outcome_name(o)),
                ));
            }
            (Some(_), true) => {}
            (Some(o), false) => {
                return Err(fail(
                    t32,
                    "outcome",
                    format!(
                        "our episode ended ({}) here; the reference's ran on to step {} ({})",
                        outcome_name(o),
                        case.steps_run,
                        case.outcome
                    ),
                ));
            }
            (None, true) => {
                return Err(fail(
                    t32,
                    "outcome",
                    format!(
                        "the reference's episode ended ({}) here; ours runs on",
                        case.outcome
                    ),
                ));
            }
            (None, false) => {}
        }
    }
    let (u, k) = tape.left_over();
    if u + k > 0 {
        return Err(fail(
            case.steps_run,
            "draws",
            format!("{u} uniform and {k} randint draws left over on the tape at the end"),
        ));
    }
    Ok(())
}

/// Our state against a recorded one: done codes exactly, positions to [`TOL_F64`],
/// headings to [`TOL_HEADING`], the evader's last velocity to [`TOL_HEADING`] of its speed.
fn compare(w: &World, rec: &StepRecord) -> Worst {
    let mut worst = Worst::new(TOL_F64);
    for (p, (&s, &want)) in w.status.iter().zip(&rec.done).enumerate() {
        worst.flag(&format!("done[{p}]"), done_code(s), want);
    }
    for p in 0..w.n() {
        worst.vec(&format!("pursuers[{p}]"), w.positions[p], &rec.pursuers[p]);
        worst.vec_within(
            &format!("headings[{p}]"),
            w.headings[p],
            &rec.headings[p],
            TOL_HEADING,
        );
    }
    worst.vec("evader", w.evader, &rec.evader);
    let speed = w.evader_mem.heading.norm().max(1.0);
    worst.vec_within(
        "evader_heading",
        w.evader_mem.heading,
        &rec.evader_heading,
        TOL_HEADING * speed,
    );
    worst
}

/// What the reference and we had at a failing field; at a step, also what each pursuer
/// flew and which branch of the escape policy the evader took on each side.
fn state_detail(
    field: &str,
    w: &World,
    rec: &StepRecord,
    step: Option<(&World, &StepReport)>,
) -> String {
    let name = field.split(['.', ' ']).next().unwrap_or(field);
    let mut out = match name {
        "evader" => format!(
            "reference {}, ours {}",
            fmt_v(v(&rec.evader)),
            fmt_v(w.evader)
        ),
        "evader_heading" => format!(
            "reference {}, ours {}",
            fmt_v(v(&rec.evader_heading)),
            fmt_v(w.evader_mem.heading)
        ),
        _ => {
            let idx = name
                .split_once('[')
                .and_then(|(_, r)| r.trim_end_matches(']').parse::<usize>().ok())
                .filter(|&p| p < w.n());
            match (name.split('[').next(), idx) {
                (Some("pursuers"), Some(p)) => format!(
                    "reference {}, ours {}",
                    fmt_v(v(&rec.pursuers[p])),
                    fmt_v(w.positions[p])
                ),
                (Some("headings"), Some(p)) => format!(
                    "reference {}, ours {}",
                    fmt_v(v(&rec.headings[p])),
                    fmt_v(w.headings[p])
                ),
                _ => format!(
                    "done: reference {:?}, ours {:?}",
                    rec.done,
                    w.status.iter().map(|&s| done_code(s)).collect::<Vec<_>>()
                ),
            }
        }
    };
    let Some((before, report)) = step else {
        return out;
    };
    if let Some(p) = field
        .strip_prefix("pursuers[")
        .or_else(|| field.strip_prefix("headings["))
        .and_then(|r| r.split(']').next())
        .and_then(|r| r.parse::<usize>().ok())
        .filter(|&p| p < w.n())
    {
        let a = &report.apf[p];
        out += &format!(
            "; pursuer {p} flew action {} (our force {}, {}wall following)",
            rec.actions[p],
            fmt_v(a.force),
            if a.wall_following { "" } else { "no " }
        );
    }
    let moved = v(&rec.evader) != before.evader;
    let ours = if before.evader_frozen(&report.evader) {
        "stood still".to_string()
    } else {
        report.evader.forces.branch(report.evader.zigzag)
    };
    let theirs = if moved {
        reference_branch(report, normalize(v(&rec.evader_heading)))
    } else {
        "stood still".into()
    };
    out + &format!("; evader: reference {theirs}, ours {ours}")
}

/// Which of the escape policy's branches, built from our forces at this step, gives the
/// direction the reference's evader took.
fn reference_branch(report: &StepReport, dir: Vec2) -> String {
    let d = &report.evader;
    let f = &d.forces;
    let close = if d.nearest_obstacle < 150.0 {
        f.repulse
    } else {
        Vec2::zeros()
    };
    let escape = if d.zigzag { "zigzag" } else { "flee" };
    let mut candidates = vec![
        (
            format!("{escape} (F_esc + F_r)"),
            normalize(f.escape + f.repulse),
        ),
        (
            format!("{escape}, wall following along n1"),
            normalize(f.normals[0] + close),
        ),
        (
            format!("{escape}, wall following along n2"),
            normalize(f.normals[1] + close),
        ),
    ];
    if d.zigzag {
        candidates.push(("flee (F_esc + F_r)".into(), normalize(f.flee + f.repulse)));
    }
    if let Some(u) = f.gap_direction {
        candidates.push(("slip through the gap (u)".into(), u));
        candidates.push(("slip through the gap (−u)".into(), -u));
    }
    if let Some((name, _)) = candidates.iter().find(|(_, c)| (c - dir).norm() < 1e-6) {
        return name.clone();
    }
    // Zigzagging, F = normalise(z + F_r) for a unit z: z = s·F − F_r with the s > 0 that
    // makes |z| = 1. If that z would not have wall-followed either, the reference drew
    // another angle.
    if d.zigzag && !f.slipped {
        let b = dot(dir, f.repulse);
        let disc = b * b - f.repulse.norm_squared() + 1.0;
        if disc >= 0.0 {
            let z = (b + disc.sqrt()) * dir - f.repulse;
            if dot(z + f.repulse, z) >= 0.0 {
                return format!(
                    "zigzag along θ = {:.6} rad (ours θ = {:.6})",
                    z.y.atan2(z.x),
                    f.escape.y.atan2(f.escape.x)
                );
            }
        }
    }
    format!("moved along {} (none of our branches)", fmt_v(dir))
}

/// The episode from its tape with the policy choosing every action; the field weighs the
/// neighbours by the recorded attention, or by the policy's own with `own_attention`
/// (none for a recording that flew plain APF). Stops at the first disagreement or the end.
fn closed_loop(
    c: &Checks,
    n: usize,
    case: &EpisodeCase,
    model: &OnnxPolicy,
    own_attention: bool,
) -> Result<LoopRun, PolicyError> {
    let k = n - 1;
    let width = obs_width(k);
    let plain = case.style == "plain";
    let mut tape = Tape::new(case.uniform.clone(), case.randint.clone());
    let mut w = World::reset(&c.arena, n, &mut tape);
    let mut run = LoopRun::default();
    let mut obs = vec![0.0; n * width];
    for (t, rec) in case.steps.iter().enumerate().skip(1) {
        w.observe(c.env.perception, &mut obs);
        let obs32: Vec<f32> = obs.iter().map(|&x| x as f32).collect();
        let (q, att) = model.infer(k, &obs32)?;
        let mut actions = Vec::with_capacity(n);
        for p in 0..n {
            let row = &q[p * NUM_ACTIONS..(p + 1) * NUM_ACTIONS];
            // The first of equal maxima, as torch.argmax.
            let best = (0..NUM_ACTIONS).fold(0, |b, a| if row[a] > row[b] { a } else { b });
            if best != rec.actions[p] && run.disagreement.is_none() {
                run.disagreement = Some(Disagreement {
                    step: t as u32,
                    pursuer: p,
                    ours: best,
                    recorded: rec.actions[p],
                    q_gap: (row[best] - row[rec.actions[p]]) as f64,
                });
            }
            actions.push(best);
        }
        if run.disagreement.is_some() {
            break;
        }
        run.agreed += 1;
        if !plain {
            for (p, row) in rec.attention.iter().enumerate() {
                for (j, &want) in row.iter().enumerate() {
                    let d = (att[p * k + j] as f64 - want).abs();
                    run.attention_difference = run.attention_difference.max(d);
                }
            }
        }
        let attention: Vec<f64> = if own_attention && !plain {
            att.iter().map(|&a| a as f64).collect()
        } else {
            rec.attention.iter().flatten().copied().collect()
        };
        let params: Vec<ApfParams> = actions.iter().map(|&a| decode_action(a)).collect();
        let report = w.step(
            &c.arena,
            &c.env,
            Mode::Validation,
            &params,
            &attention,
            &mut tape,
        );
        if run.parted.is_none() {
            let worst = compare(&w, rec);
            if worst.failed() {
                run.parted = Some((t as u32, worst.field));
            }
        }
        if report.outcome.is_some() {
            break;
        }
    }
    Ok(run)
}
