//! One mission's flight as a sequence of phases: connect (every link and every body
//! heard), take off, position (fly to the mission's start, when it has one), pursue, land. Every error is returned, never swallowed, so that the
//! supervisor can land the fleet whatever went wrong; every command goes through the
//! fleet, so that its latch and its watchdog apply.

use std::sync::Arc;
use std::time::{Duration, Instant};

use serde_json::json;

use super::config::{GatewayConfig, Role};
use super::fleet::{Fleet, Landing};
use super::{AttentionScore, MissionSummary, Phase};
use super::{DroneStats, LivePursuer, LiveTick, MissionHandle};
use crate::arena::Arena;
use crate::control::{self, lag, positioning, Rules};
use crate::frames::Arena3;
use crate::link::Command;
use crate::policy::{Policy, PolicyError, Runner};
use crate::pursuit::{EnvConfig, Outcome};
use crate::record::{RecordError, Recorder};

mod vigil;

/// Why a mission failed in flight.
#[derive(Debug, thiserror::Error)]
pub(crate) enum MissionError {
    #[error("recording failed: {0}")]
    Record(#[from] RecordError),
    #[error("policy failed: {0}")]
    Policy(#[from] PolicyError),
    #[error("{0}")]
    Setup(String),
    #[error("the mission panicked: {0}")]
    Panic(String),
    #[error("positioning failed: {0}")]
    Positioning(String),
    #[error("the policy missed its deadline: {0}")]
    Deadline(String),
}

/// The pursuit's decisions (inference, the end-game's planning: CPU work) on a thread of
/// the mission's own, off the async workers, so that however long one takes the links,
/// mocap, the watchdog and every command go on. A std thread rather than
/// `spawn_blocking`: a decision that never returns must not hold up the runtime's
/// shutdown, and the process exits without it.
/// After a missed deadline, how long a late decision may still turn out to be a panic
/// (whose message then names the failure) while the drones hover.
const PANIC_GRACE: Duration = Duration::from_secs(2);

struct Decider {
    jobs: std::sync::mpsc::Sender<Box<dyn FnOnce() + Send>>,
}

type Decided<T> = tokio::sync::oneshot::Receiver<std::thread::Result<T>>;

impl Decider {
    fn start() -> Result<Decider, MissionError> {
        let (jobs, rx) = std::sync::mpsc::channel::<Box<dyn FnOnce() + Send>>();
        std::thread::Builder::new()
            .name("decisions".into())
            .spawn(move || {
                while let Ok(job) = rx.recv() {
                    job();
                }
            })
            .map_err(|e| MissionError::Setup(format!("cannot start the decision thread: {e}")))?;
        Ok(Decider { jobs })
    }

    /// Runs `f` on the thread; its result (or its panic) arrives on the receiver.
    fn run<T: Send + 'static>(&self, f: impl FnOnce() -> T + Send + 'static) -> Decided<T> {
        let (tx, rx) = tokio::sync::oneshot::channel();
        let job = move || {
            let r = std::panic::catch_unwind(std::panic::AssertUnwindSafe(f));
            // Nobody waits for a late decision: it is dropped.
            let _ = tx.send(r);
        };
        // A send fails only if the thread has gone: the receiver then says so.
        let _ = self.jobs.send(Box::new(job));
        rx
    }
}

/// How a flight begins and ends. A mission takes off and lands; a campaign's trials fly
/// back to back: every trial after the first starts in the air, and a trial that ends
/// with an outcome (captured, timeout, collision) leaves the fleet hovering for the next.
/// Whatever else ends a flight (an abort, a lost link, stale mocap, a failure) lands it.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Legs {
    pub take_off: bool,
    pub land: bool,
}

impl Legs {
    /// A mission: take off, land.
    pub const MISSION: Legs = Legs {
        take_off: true,
        land: true,
    };
}

/// How long every drone must stay within the tolerance of its start before the pursuit.
const SETTLE: Duration = Duration::from_secs(1);

/// Whether the mission goes on to its next phase.
#[derive(Debug, PartialEq)]
enum Next {
    Go,
    /// Stopped: an emergency stop, an abort, or a reason to land (in `Flight::reason`).
    Stop,
}

/// A fleet member's statistics during the mission.
struct Member {
    name: String,
    role: Role,
    last_pos: Option<Arena3>,
    distance: f64,
    min_evader: f64,
    updates: u64,
    max_gap: Duration,
    last_seen: Option<Instant>,
    status: String,
}

/// One mission in flight.
struct Flight {
    fleet: Arc<Fleet>,
    cfg: GatewayConfig,
    /// What the control law is told of the fleet (`cfg.rules()`).
    rules: Arc<Rules>,
    arena: Arc<Arena>,
    handle: MissionHandle,
    rec: Recorder,
    started: Instant,
    t0: Instant,
    members: Vec<Member>,
    /// Members with a link (commanded), by index.
    flying: Vec<usize>,
    env: EnvConfig,
    outcome: Option<String>,
    reason: Option<String>,
    latencies: Vec<f64>,
    capture_time: Option<f64>,
    steps: u32,
    legs: Legs,
    /// The terminal phase the flight ended in, published with the summary by `finish`.
    ending: Option<(Phase, String)>,
    /// Drones lost to the mission, as "p1: pilot_takeover (mode POSCTL)".
    lost: Vec<String>,
}

/// Flies one mission on a fleet it has claimed: connect, take off, pursue, land.
pub(crate) async fn fly(
    fleet: Arc<Fleet>,
    cfg: GatewayConfig,
    arena: Arc<Arena>,
    policy: Arc<dyn Policy>,
    handle: MissionHandle,
    id: String,
    legs: Legs,
) -> Result<MissionSummary, MissionError> {
    let mut f = Flight::new(fleet, cfg, arena, policy.as_ref(), handle, &id)?;
    f.legs = legs;
    // The runner is not `Sync`: it stays out of `Flight`, which phases borrow across awaits.
    let runner = policy.runner(f.pursuers().len().saturating_sub(1))?;
    if f.connect().await? == Next::Go
        && f.take_off().await? == Next::Go
        && f.position().await? == Next::Go
    {
        f.pursue(runner, policy.picks_headings()).await?;
    }
    f.land().await?;
    f.finish()
}

impl Flight {
    fn new(
        fleet: Arc<Fleet>,
        cfg: GatewayConfig,
        arena: Arc<Arena>,
        policy: &dyn Policy,
        handle: MissionHandle,
        id: &str,
    ) -> Result<Flight, MissionError> {
        let t0 = Instant::now();
        let started_unix_ms = crate::foxglove::unix_ms_now();
        let mut rec = Recorder::create(&cfg.recordings_dir, id)?;
        if cfg.recording.mcap {
            let drones: Vec<(String, Role)> = cfg
                .drones
                .iter()
                .map(|d| (d.name.clone(), d.role))
                .collect();
            rec = rec.with_mcap(
                &arena,
                &drones,
                started_unix_ms.saturating_mul(1_000_000),
                cfg.recording.compression,
            )?;
        }
        let header = json!({"kind": "header", "t_s": 0.0, "id": id, "arena": arena.name,
            "started_unix_ms": started_unix_ms,
            "policy": policy.describe(), "rate_hz": cfg.rate_hz, "altitude_m": cfg.altitude_m,
            "drones": cfg.drones.iter().map(|d| json!({"name": d.name, "role": d.role, "link": d.link, "body": d.body()})).collect::<Vec<_>>() });
        rec.write(&header)?;
        handle.tap(header);
        let same = fleet.names().len() == cfg.drones.len()
            && fleet
                .names()
                .iter()
                .zip(&cfg.drones)
                .all(|(n, d)| *n == d.name);
        if !same {
            return Err(MissionError::Setup(
                "the mission's drones differ from the connected fleet's".into(),
            ));
        }
        let env = cfg.env();
        let members = cfg
            .drones
            .iter()
            .map(|d| Member {
                name: d.name.clone(),
                role: d.role,
                last_pos: None,
                distance: 0.0,
                min_evader: f64::INFINITY,
                updates: 0,
                max_gap: Duration::ZERO,
                last_seen: None,
                status: "connecting".into(),
            })
            .collect();
        let flying = fleet.commanded().collect();
        let rules = Arc::new(cfg.rules());
        Ok(Flight {
            fleet,
            rules,
            cfg,
            arena,
            handle,
            rec,
            started: t0,
            t0,
            members,
            flying,
            env,
            outcome: None,
            reason: None,
            latencies: Vec::new(),
            capture_time: None,
            steps: 0,
            legs: Legs::MISSION,
            ending: None,
            lost: Vec::new(),
        })
    }

    /// Pursuer members, by index.
    fn pursuers(&self) -> Vec<usize> {
        (0..self.members.len())
            .filter(|&i| self.members[i].role == Role::Pursuer)
            .collect()
    }

    fn ts(&self) -> f64 {
        self.t0.elapsed().as_secs_f64()
    }

    /// `t_s` of the instant `at`.
    fn since_t0(&self, at: Instant) -> f64 {
        at.saturating_duration_since(self.t0).as_secs_f64()
    }

    fn event(&mut self, event: &str, detail: serde_json::Value) -> Result<(), MissionError> {
        let line = json!({"kind": "event", "t_s": self.ts(), "event": event, "detail": detail});
        self.record(line)
    }

    /// Writes a line to the recording and hands it to the live listeners.
    fn record(&mut self, line: serde_json::Value) -> Result<(), MissionError> {
        self.rec.write(&line)?;
        self.handle.tap(line);
        Ok(())
    }

    /// An emergency stop or an abort has been asked for.
    fn interrupted(&self) -> bool {
        self.handle.is_estopped() || self.handle.is_aborted()
    }

    fn link_lost(&self) -> Option<usize> {
        self.flying.iter().copied().find(|&i| {
            self.fleet
                .link_at(i)
                .is_some_and(|l| !l.telemetry().connected)
        })
    }

    /// Every setpoint through the safety filter (with `lag`'s prediction and shaping, see
    /// [`lag::Lag::filter`]), then to every flying drone: a velocity at the mission
    /// altitude, or a hover where the filter (or the caller) says so.
    fn send_filtered(
        &self,
        lag: &mut lag::Lag,
        positions: &[Option<Arena3>],
        setpoints: &mut [Arena3],
        hover: &mut [bool],
    ) {
        lag.filter(&self.arena, &self.rules, positions, setpoints, hover);
        for &i in &self.flying {
            let cmd = if hover[i] {
                Command::Hover
            } else {
                Command::Velocity {
                    velocity: setpoints[i],
                    altitude: self.cfg.altitude_m,
                }
            };
            self.fleet.send(i, cmd);
        }
    }

    /// Stale mocap: every drone whose pose is older than `stale` hovers (`hover[i]`), and
    /// the first one stale for `stale_land_s` is returned, for the caller to land on.
    fn stale_hover(
        &self,
        stale: Duration,
        now: Instant,
        stale_since: &mut [Option<Instant>],
        hover: &mut [bool],
    ) -> Option<usize> {
        let mut first = None;
        for (i, since) in stale_since.iter_mut().enumerate() {
            if self.fresh(i, stale) {
                *since = None;
            } else {
                let since = *since.get_or_insert(now);
                hover[i] = true;
                if now.duration_since(since).as_secs_f64() >= self.cfg.safety.stale_land_s {
                    first.get_or_insert(i);
                }
            }
        }
        first
    }

    fn fresh(&self, i: usize, stale: Duration) -> bool {
        self.fleet
            .pose_at(i)
            .is_some_and(|p| p.received.elapsed() < stale)
    }

    /// Connecting: waits for every link and every body.
    async fn connect(&mut self) -> Result<Next, MissionError> {
        self.handle.set_phase(Phase::Connecting, "start");
        self.event("connecting", json!({}))?;
        let deadline = self.started + Duration::from_secs_f64(self.cfg.safety.setup_timeout_s);
        let stale = Duration::from_millis(self.cfg.mocap.stale_ms);
        loop {
            if self.interrupted() {
                return Ok(Next::Stop);
            }
            let links_up = self.link_lost().is_none();
            let seen = (0..self.members.len()).all(|i| self.fresh(i, stale));
            if links_up && seen {
                return Ok(Next::Go);
            }
            if Instant::now() > deadline {
                let missing: Vec<String> = (0..self.members.len())
                    .filter(|&i| {
                        !self.fresh(i, stale)
                            || self
                                .fleet
                                .link_at(i)
                                .is_some_and(|l| !l.telemetry().connected)
                    })
                    .map(|i| self.members[i].name.clone())
                    .collect();
                self.reason = Some(format!(
                    "setup timed out: no link or no mocap for {}",
                    missing.join(", ")
                ));
                return Ok(Next::Stop);
            }
            self.wait_or_signal(Duration::from_millis(20)).await;
        }
    }

    /// The pre-flight checks of the drones about to take off. A failure that may pass by
    /// itself (a pose not yet fresh, a link just up) is waited for, within the setup
    /// timeout; a definite one, or the timeout, fails the mission before anything takes
    /// off.
    async fn preflight(&mut self) -> Result<(), MissionError> {
        let deadline = self.started + Duration::from_secs_f64(self.cfg.safety.setup_timeout_s);
        loop {
            let checks = self.fleet.preflight_of(&self.flying);
            let Some(why) = super::preflight::failures(&checks, false) else {
                return Ok(());
            };
            let definite = super::preflight::failures(&checks, true).is_some();
            if definite || Instant::now() > deadline || self.interrupted() {
                return Err(MissionError::Setup(format!(
                    "pre-flight check failed: {why}"
                )));
            }
            self.wait_or_signal(Duration::from_millis(20)).await;
        }
    }

    /// Taking off: every drone with a link climbs to the flight altitude. A flight that
    /// starts in the air (a campaign's next trial) checks instead that every drone is up.
    async fn take_off(&mut self) -> Result<Next, MissionError> {
        self.handle.set_phase(Phase::Ready, "links and mocap up");
        let altitude = self.cfg.altitude_m;
        if !self.legs.take_off {
            let down: Vec<String> = self
                .flying
                .iter()
                .filter(|&&i| {
                    self.fleet.landed(i)
                        || !self
                            .fleet
                            .pose_at(i)
                            .is_some_and(|p| p.position.z > altitude - 0.1)
                })
                .map(|&i| self.members[i].name.clone())
                .collect();
            if !down.is_empty() {
                return Err(MissionError::Setup(format!(
                    "the trial starts in the air but {} not at the flight altitude",
                    if down.len() == 1 {
                        format!("{} is", down[0])
                    } else {
                        format!("{} are", down.join(", "))
                    }
                )));
            }
            self.event("airborne", json!({"altitude_m": altitude}))?;
            return Ok(Next::Go);
        }
        self.preflight().await?;
        self.handle.set_phase(Phase::TakingOff, "takeoff");
        self.event("takeoff", json!({"altitude_m": altitude}))?;
        for &i in &self.flying {
            self.fleet.send(i, Command::Takeoff { altitude });
        }
        let deadline = self.started + Duration::from_secs_f64(self.cfg.safety.setup_timeout_s);
        let mut due = Instant::now();
        loop {
            if self.interrupted() {
                return Ok(Next::Stop);
            }
            if self.stalled(Instant::now().saturating_duration_since(due))?
                || self.vehicles_hold(false)?
            {
                return Ok(Next::Stop);
            }
            let up = self.flying.iter().all(|&i| {
                self.fleet
                    .pose_at(i)
                    .is_some_and(|p| p.position.z > altitude - 0.1)
            });
            if up {
                return Ok(Next::Go);
            }
            if let Some(lost) = self.link_lost() {
                self.reason = Some(format!(
                    "link to {} lost during takeoff",
                    self.members[lost].name
                ));
                return Ok(Next::Stop);
            }
            if Instant::now() > deadline {
                self.reason = Some("takeoff timed out".into());
                return Ok(Next::Stop);
            }
            due = Instant::now() + Duration::from_millis(20);
            self.wait_or_signal(Duration::from_millis(20)).await;
        }
    }

    /// Positioning: every commanded drone flies to its mission start (see
    /// [`crate::control::positioning`]): planned once from the measured poses, flown stage by stage
    /// with every setpoint through the safety filter, until every pose is within
    /// [`positioning::TOLERANCE_M`] of its start for [`SETTLE`]. Skipped for `start =
    /// current`. Past `positioning_timeout_s`, or without a plan, the mission fails (the
    /// supervisor hovers and lands the fleet); an abort, an emergency stop, a lost link or
    /// stale mocap stop it as in the pursuit.
    async fn position(&mut self) -> Result<Next, MissionError> {
        let starts = match super::starts::resolve_starts(&self.arena, &self.cfg) {
            Ok(None) => return Ok(Next::Go),
            Ok(Some(s)) => s,
            Err(e) => return Err(MissionError::Positioning(e.to_string())),
        };
        self.handle
            .set_phase(Phase::Positioning, &self.cfg.mission.start.to_string());
        for m in self.members.iter_mut() {
            m.status = "positioning".into();
        }
        let n = self.members.len();
        let fleet = self.fleet.clone();
        let plane = |i: usize| fleet.pose_at(i).map(|p| [p.position.x, p.position.y]);
        // The drones positioned: commanded ones with a start.
        let movers: Vec<usize> = self
            .flying
            .iter()
            .copied()
            .filter(|&i| starts.get(i).copied().flatten().is_some())
            .collect();
        let from: Vec<positioning::P2> = movers
            .iter()
            .map(|&i| plane(i).unwrap_or([f64::NAN; 2]))
            .collect();
        let to: Vec<positioning::P2> = movers
            .iter()
            .filter_map(|&i| starts.get(i).copied().flatten())
            .collect();
        let name = |k: usize| {
            movers
                .get(k)
                .map_or("?".to_string(), |&i| self.members[i].name.clone())
        };
        let clear = positioning::Clearances::from_safety(&self.rules.safety);
        let plan = positioning::plan(&self.arena, &clear, &from, &to).map_err(|e| {
            MissionError::Positioning(match e {
                positioning::PlanError::Stuck(v) => format!(
                    "no conflict-free way to bring {} to their starts",
                    v.iter().map(|&k| name(k)).collect::<Vec<_>>().join(", ")
                ),
                positioning::PlanError::BadInput(m) => m,
            })
        })?;
        let stages: Vec<serde_json::Value> = plan
            .stages
            .iter()
            .map(|s| {
                json!(s
                    .moves
                    .iter()
                    .map(|m| json!({"drone": name(m.drone), "parking": m.parking,
                    "path": m.path}))
                    .collect::<Vec<_>>())
            })
            .collect();
        let named: Vec<_> = movers
            .iter()
            .zip(&to)
            .map(|(&i, t)| json!({"name": self.members[i].name, "start": t}))
            .collect();
        self.event(
            "positioning",
            json!({"start": self.cfg.mission.start.to_string(), "episode": self.cfg.mission.episode,
                   "seed": self.cfg.seed, "starts": named, "stages": stages}),
        )?;
        // Members and the rules' roles follow the config's order.
        let speeds: Vec<f64> = movers
            .iter()
            .map(|&i| self.rules.max_speed(i).unwrap_or(0.0))
            .collect();
        let mut exec = positioning::Executor::new(plan, &from, &to, &speeds);
        // Positioning flies its own planned paths: the plain filter.
        let mut lag = lag::Lag::plain(&self.rules);
        let stale = Duration::from_millis(self.cfg.mocap.stale_ms);
        let period = self.cfg.period();
        let began = Instant::now();
        let deadline = began + Duration::from_secs_f64(self.cfg.safety.positioning_timeout_s);
        let mut settled: Option<Instant> = None;
        let mut stale_since: Vec<Option<Instant>> = vec![None; n];
        let mut next_tick = Instant::now();
        loop {
            let due = next_tick.max(Instant::now());
            self.wait_until_or_signal(next_tick).await;
            if self.interrupted() {
                return Ok(Next::Stop);
            }
            next_tick += period;
            if next_tick < Instant::now() {
                next_tick = Instant::now() + period;
            }
            let now = Instant::now();
            if self.stalled(now.saturating_duration_since(due))? || self.vehicles_hold(false)? {
                return Ok(Next::Stop);
            }
            if let Some(i) = self.link_lost() {
                self.reason = Some(format!(
                    "link to {} lost while positioning",
                    self.members[i].name
                ));
                return Ok(Next::Stop);
            }
            let mut hover = vec![false; n];
            if let Some(i) = self.stale_hover(stale, now, &mut stale_since, &mut hover) {
                self.reason = Some(format!(
                    "mocap of {} stale for {} s while positioning",
                    self.members[i].name, self.cfg.safety.stale_land_s
                ));
                return Ok(Next::Stop);
            }
            let samples: Vec<_> = (0..n).map(|i| fleet.pose_at(i)).collect();
            let positions: Vec<Option<Arena3>> = samples
                .iter()
                .map(|s| s.as_ref().map(|p| p.position))
                .collect();
            let here: Vec<positioning::P2> = movers
                .iter()
                .map(|&i| positions[i].map_or([f64::NAN; 2], |p| [p.x, p.y]))
                .collect();
            let arrived = exec.finished() && exec.arrived(&here, positioning::TOLERANCE_M);
            if arrived {
                let since = *settled.get_or_insert(now);
                if now.duration_since(since) >= SETTLE {
                    let at: Vec<_> = movers
                        .iter()
                        .zip(&here)
                        .map(|(&i, p)| json!({"name": self.members[i].name, "position": p}))
                        .collect();
                    self.event(
                        "positioned",
                        json!({"duration_s": began.elapsed().as_secs_f64(), "positions": at}),
                    )?;
                    return Ok(Next::Go);
                }
            } else {
                settled = None;
            }
            if now > deadline {
                let off: Vec<String> = movers
                    .iter()
                    .zip(here.iter().zip(&to))
                    .filter(|(_, (p, t))| {
                        !matches!(
                            positioning::dist(**p, **t).partial_cmp(&positioning::TOLERANCE_M),
                            Some(std::cmp::Ordering::Less | std::cmp::Ordering::Equal)
                        )
                    })
                    .map(|(&i, (p, t))| {
                        format!(
                            "{} {:.2} m from its start",
                            self.members[i].name,
                            positioning::dist(*p, *t)
                        )
                    })
                    .collect();
                return Err(MissionError::Positioning(format!(
                    "not at the starts after {} s (positioning_timeout_s): {}",
                    self.cfg.safety.positioning_timeout_s,
                    if off.is_empty() {
                        "still settling".to_string()
                    } else {
                        off.join(", ")
                    }
                )));
            }
            let vel = exec.tick(&here);
            let mut setpoints = vec![Arena3::default(); n];
            for (k, &i) in movers.iter().enumerate() {
                if let Some(v) = vel.get(k) {
                    setpoints[i] = Arena3::new(v[0], v[1], 0.0);
                }
            }
            self.send_filtered(&mut lag, &positions, &mut setpoints, &mut hover);
            let (stage, stages) = exec.stage();
            self.handle.live.send_replace(Some(Arc::new(LiveTick {
                step: 0,
                starts: starts.clone(),
                stage: Some([stage, stages]),
                setpoints: (0..n)
                    .map(|i| {
                        self.flying
                            .contains(&i)
                            .then(|| [setpoints[i].x, setpoints[i].y])
                    })
                    .collect(),
                commands: (0..n)
                    .map(|i| {
                        self.flying.contains(&i).then_some(if hover[i] {
                            "hover"
                        } else {
                            "velocity"
                        })
                    })
                    .collect(),
                pursuers: Vec::new(),
            })));
            let line_at = Instant::now();
            let drones: Vec<_> = (0..n)
                .map(|i| {
                    let p = positions[i].unwrap_or_default();
                    let age = samples[i].as_ref().map(|s| age_ms(line_at, s.received));
                    json!({"name": self.members[i].name, "position": [p.x, p.y, p.z], "pose_age_ms": age,
                           "start": starts.get(i).copied().flatten(),
                           "setpoint": [setpoints[i].x, setpoints[i].y],
                           "command": if hover[i] { "hover" } else { "velocity" }})
                })
                .collect();
            let line = json!({"kind": "positioning", "t_s": self.since_t0(line_at), "stage": stage,
                              "stages": stages, "drones": drones});
            self.record(line)?;
        }
    }

    /// Pursuing: a tick per control period until an outcome, an abort, a lost link or
    /// stale mocap.
    /// `headings`: the policy's actions are headings (ME, D3QN-att, MAAC), flown as the
    /// validator flies them.
    async fn pursue(
        &mut self,
        runner: Box<dyn Runner>,
        headings: bool,
    ) -> Result<(), MissionError> {
        self.handle.set_phase(Phase::Pursuing, "all airborne");
        self.handle.live.send_replace(None);
        for m in self.members.iter_mut() {
            m.status = if m.role == Role::Pursuer {
                "active"
            } else {
                "evading"
            }
            .into();
        }
        self.event("pursuing", json!({}))?;
        let n = self.members.len();
        let pursuers = self.pursuers();
        let Some(evader) = (0..n).find(|&i| self.members[i].role != Role::Pursuer) else {
            return Err(MissionError::Setup("no evader in the fleet".into()));
        };
        let fleet = self.fleet.clone();
        let pos_mm = |i: usize| {
            fleet
                .pose_at(i)
                .map(|p| p.position.plane_mm())
                .unwrap_or_default()
        };
        let mut pursuit = control::Pursuit::new(
            self.arena.clone(),
            self.env.clone(),
            runner,
            &pursuers.iter().map(|&i| pos_mm(i)).collect::<Vec<_>>(),
            pos_mm(evader),
            self.cfg.seed,
        )
        .with_headings(headings);
        // From a `reset` start, the evader draws what `validate --seed S` episode k draws
        // after its reset: the trial is that episode, as far as the vehicles let it be.
        if self.cfg.mission.start == super::config::Start::Reset {
            let mut rng =
                crate::pursuit::episode_rng(self.cfg.seed, self.cfg.mission.episode as usize);
            crate::pursuit::World::reset(&self.arena, pursuers.len(), &mut rng);
            pursuit = pursuit.with_rng(rng);
        }
        let mut pursuit = Some(pursuit);
        let stale = Duration::from_millis(self.cfg.mocap.stale_ms);
        let period = self.cfg.period();
        let pursuit_start = Instant::now();
        let mut next_tick = Instant::now();
        let mut stale_since: Vec<Option<Instant>> = vec![None; n];
        let mut frames = fleet.board.frame_events();
        let mut lag = Some(lag::Lag::new(&self.rules));
        // The end-game's path planning is CPU work too: it runs with the tick.
        let rules = self.rules.clone();
        let decider = Decider::start()?;
        let deadline = self.cfg.decision_deadline();
        loop {
            // Tick on the first mocap frame after the deadline, or at the deadline plus a
            // period if mocap is silent (so that safety still runs).
            let due = next_tick.max(Instant::now()) + period;
            self.wait_until_or_signal(next_tick).await;
            if self.interrupted() {
                return Ok(());
            }
            frames.borrow_and_update();
            tokio::select! {
                _ = tokio::time::timeout(period, frames.changed()) => {}
                _ = self.handle.estop.notified() => {}
            }
            if self.handle.is_estopped() {
                return Ok(());
            }
            next_tick += period;
            if next_tick < Instant::now() {
                next_tick = Instant::now() + period;
            }
            let (_, frame_at, _) = fleet.board.frames();
            let now = Instant::now();
            // Nothing from before a stall is sent; the vehicles' word comes before the
            // policy's.
            if self.stalled(now.saturating_duration_since(due))? || self.vehicles_hold(true)? {
                return Ok(());
            }
            if let Some(i) = self.link_lost() {
                self.reason = Some(format!("link to {} lost", self.members[i].name));
                return Ok(());
            }
            // Stale mocap: hover; land (abort) after stale_land_s.
            let mut hover = vec![false; n];
            if let Some(i) = self.stale_hover(stale, now, &mut stale_since, &mut hover) {
                self.reason = Some(format!(
                    "mocap of {} stale for {} s",
                    self.members[i].name, self.cfg.safety.stale_land_s
                ));
                return Ok(());
            }
            // Inference is CPU work: off the async workers, so that however long it takes
            // the links, mocap and the setpoint watchdog go on.
            let (ps, ev) = (
                pursuers.iter().map(|&i| pos_mm(i)).collect::<Vec<_>>(),
                pos_mm(evader),
            );
            let Some(mut p) = pursuit.take() else {
                return Err(MissionError::Setup("the pursuit state is missing".into()));
            };
            let Some(mut l) = lag.take() else {
                return Err(MissionError::Setup("the lag state is missing".into()));
            };
            let (arena, tick_rules) = (self.arena.clone(), rules.clone());
            let mut decision = decider.run(move || {
                let out = p.tick(&ps, ev).map(|out| {
                    let mut v = out.pursuer_velocity.clone();
                    l.endgame(&arena, &tick_rules, p.world(), &mut v);
                    (out, v)
                });
                (p, l, out)
            });
            // The decision has a deadline, and a stop never waits for it: either way the
            // late decision is dropped when it comes (its thread then ends).
            let handle = self.handle.clone();
            let asked = Instant::now();
            let (p, mut l, out) = tokio::select! {
                // A decision that is there wins over a deadline that is there too: after a
                // freeze of the whole gateway both are, and the freeze is the fault.
                biased;
                r = &mut decision => match r {
                    Ok(Ok(v)) => v,
                    Ok(Err(panic)) => return Err(MissionError::Panic(panic_message(panic))),
                    Err(_) => return Err(MissionError::Setup("the decision thread ended".into())),
                },
                _ = tokio::time::sleep(deadline) => {
                    // A timer that fires a stall late: the gateway froze, the decision too.
                    if self.stalled(asked.elapsed().saturating_sub(deadline))? {
                        return Ok(());
                    }
                    self.fleet.hover_airborne();
                    let late = format!(
                        "no decision within {:.0} ms ({} control periods, [safety] \
                         decision_deadline_periods) at step {}: every drone hovers and lands",
                        deadline.as_secs_f64() * 1000.0,
                        self.cfg.safety.decision_deadline_periods,
                        self.steps + 1
                    );
                    // The drones hover already. A decision that is only slow to fail (a
                    // panic whose backtrace is being written) says why within a moment.
                    let failed = tokio::select! {
                        r = &mut decision => match r {
                            Ok(Err(panic)) => Some(panic_message(panic)),
                            _ => None,
                        },
                        _ = tokio::time::sleep(PANIC_GRACE) => None,
                        _ = handle.stop_requested() => None,
                    };
                    return Err(match failed {
                        Some(panic) => MissionError::Panic(panic),
                        None => MissionError::Deadline(late),
                    });
                }
                _ = handle.stop_requested() => return Ok(()),
            };
            // Only a freeze makes a decision come this far past the deadline (whose timer
            // was not served meanwhile): a slow decision within it is no stall.
            if self.stalled(asked.elapsed().saturating_sub(deadline))? {
                return Ok(());
            }
            let (out, pursuer_velocity) = out?;
            let world = p.world().evader_distance.clone();
            // The poses the tick decided on (mm), for a replay to decide on them again.
            let decided = (p.world().positions.clone(), p.world().evader);
            pursuit = Some(p);
            self.steps = out.t;
            // Setpoints, through the safety filter.
            let mut setpoints = vec![Arena3::default(); n];
            for (k, &i) in pursuers.iter().enumerate() {
                setpoints[i] = pursuer_velocity[k];
            }
            if self.members[evader].role == Role::Evader {
                setpoints[evader] = out.evader_velocity;
            }
            let samples: Vec<_> = (0..n).map(|i| fleet.pose_at(i)).collect();
            let positions: Vec<Option<Arena3>> = samples
                .iter()
                .map(|s| s.as_ref().map(|p| p.position))
                .collect();
            self.send_filtered(&mut l, &positions, &mut setpoints, &mut hover);
            lag = Some(l);
            if let Some(at) = frame_at {
                self.latencies
                    .push(Instant::now().duration_since(at).as_secs_f64() * 1000.0);
            }
            self.handle.live.send_replace(Some(Arc::new(live_tick(
                &out,
                &self.members,
                &pursuers,
                &setpoints,
                &hover,
                &self.flying,
            ))));
            self.count(&positions);
            for (k, &i) in pursuers.iter().enumerate() {
                let d = world[k] / 1000.0;
                self.members[i].min_evader = self.members[i].min_evader.min(d);
            }
            let line_at = Instant::now();
            let received: Vec<Option<Instant>> = samples
                .iter()
                .map(|s| s.as_ref().map(|p| p.received))
                .collect();
            let line = tick_line(
                (self.since_t0(line_at), line_at),
                &out,
                &self.members,
                &positions,
                &setpoints,
                &hover,
                &received,
                &decided,
            );
            self.record(line)?;
            if let Some(o) = out.outcome {
                let name = match o {
                    Outcome::Captured => "captured",
                    Outcome::Collision => "collision",
                    Outcome::Timeout => "timeout",
                };
                if o == Outcome::Captured {
                    self.capture_time = Some(pursuit_start.elapsed().as_secs_f64());
                }
                for (k, &i) in pursuers.iter().enumerate() {
                    self.members[i].status = super::serde_name(out.status[k]);
                }
                self.members[evader].status = if o == Outcome::Captured {
                    "caught"
                } else {
                    "free"
                }
                .into();
                self.outcome = Some(name.into());
                self.handle.set_phase(Phase::from_outcome(o), name);
                return Ok(());
            }
        }
    }

    /// Distance flown and pose updates, per member.
    fn count(&mut self, positions: &[Option<Arena3>]) {
        for (i, m) in self.members.iter_mut().enumerate() {
            if let Some(p) = positions[i] {
                if let Some(last) = m.last_pos {
                    m.distance += ((p.x - last.x).powi(2) + (p.y - last.y).powi(2)).sqrt();
                }
                m.last_pos = Some(p);
            }
            if let Some(s) = self.fleet.pose_at(i) {
                if m.last_seen != Some(s.received) {
                    if let Some(prev) = m.last_seen {
                        m.max_gap = m.max_gap.max(s.received.duration_since(prev));
                    }
                    m.last_seen = Some(s.received);
                    m.updates += 1;
                }
            }
        }
    }

    /// Landing: after an emergency stop, motors stay off; otherwise hover for a second,
    /// land, and wait until every drone confirms it is down. A campaign trial that ended
    /// with an outcome hovers instead, for the next trial.
    async fn land(&mut self) -> Result<(), MissionError> {
        if self.handle.is_estopped() {
            return self.emergency_stopped().await;
        }
        let early = self
            .outcome
            .as_deref()
            .is_some_and(|o| vigil::EARLY_ENDS.contains(&o));
        if !self.legs.land && self.outcome.is_some() && !early && !self.handle.is_aborted() {
            self.fleet.hover_airborne();
            self.ending = Some((Phase::Hovering, "next trial".into()));
            self.event("hovering", json!({}))?;
            return Ok(());
        }
        if self.outcome.is_none() {
            self.outcome = Some("aborted".into());
            let reason = self
                .reason
                .get_or_insert_with(|| "aborted by the operator".into())
                .clone();
            self.handle.set_phase(Phase::Aborted, &reason);
            self.event("aborted", json!({"reason": reason}))?;
        }
        self.fleet.hover_airborne();
        self.wait_or_estop(Duration::from_secs(1)).await;
        if self.handle.is_estopped() {
            return self.emergency_stopped().await;
        }
        self.handle.set_phase(Phase::Landing, "land");
        self.event("landing", json!({}))?;
        let handle = self.handle.clone();
        match self.fleet.land_and_wait(|| handle.is_estopped()).await {
            Landing::Landed => {
                self.ending = Some((Phase::Landed, "landed".into()));
                self.event("landed", json!({}))?;
            }
            Landing::TimedOut(up) => {
                let why = format!("not confirmed down: {}", up.join(", "));
                self.ending = Some((Phase::LandingTimeout, why));
                self.event("landing_timeout", json!({"drones": up}))?;
            }
            Landing::EmergencyStopped => return self.emergency_stopped().await,
        }
        Ok(())
    }

    async fn emergency_stopped(&mut self) -> Result<(), MissionError> {
        self.fleet.emergency_stop();
        self.ending = Some((Phase::EmergencyStopped, "emergency stop".into()));
        self.reason = Some("emergency stop".into());
        self.outcome = Some("aborted".into());
        self.event("emergency_stop", json!({}))?;
        // Keep sending it for a moment: radio links may drop packets.
        tokio::time::sleep(Duration::from_millis(300)).await;
        self.fleet.send_all(Command::EmergencyStop);
        Ok(())
    }

    /// The summary, also written as the recording's last line, then published with the
    /// terminal phase in one update (the recording is whole by the time anyone sees the
    /// mission over).
    fn finish(mut self) -> Result<MissionSummary, MissionError> {
        let Some((phase, why)) = self.ending.take() else {
            return Err(MissionError::Setup(
                "the flight ended without landing or hovering".into(),
            ));
        };
        self.latencies.sort_by(|a, b| a.total_cmp(b));
        let drones = self
            .members
            .iter()
            .enumerate()
            .map(|(i, m)| DroneStats {
                name: m.name.clone(),
                role: m.role,
                link: self.fleet.link_at(i).map(|l| l.telemetry()),
                distance_m: m.distance,
                min_evader_distance_m: (m.role == Role::Pursuer && m.min_evader.is_finite())
                    .then_some(m.min_evader),
                pose_updates: m.updates,
                max_pose_gap_ms: m.max_gap.as_secs_f64() * 1000.0,
                final_status: m.status.clone(),
            })
            .collect();
        let mut summary = MissionSummary {
            outcome: self.outcome.clone().unwrap_or_else(|| "aborted".into()),
            reason: self.reason.clone(),
            duration_s: self.started.elapsed().as_secs_f64(),
            capture_time_s: self.capture_time,
            pursuit_steps: self.steps,
            emergency_stopped: self.handle.is_estopped(),
            drones,
            mocap: self.fleet.board.frames().2,
            recording: Some(self.rec.path().to_path_buf()),
            loop_latency_p50_ms: quantile(&self.latencies, 0.5),
            loop_latency_p99_ms: quantile(&self.latencies, 0.99),
            phases: Vec::new(),
            error: None,
        };
        let ended = self.handle.state().ended(phase, &why, &mut summary);
        let line = json!({"kind": "summary", "t_s": self.ts(), "summary": summary});
        self.record(line)?;
        self.rec.flush()?;
        self.handle.publish_end(ended);
        Ok(summary)
    }

    async fn wait_or_signal(&self, d: Duration) {
        tokio::select! {
            _ = tokio::time::sleep(d) => {}
            _ = self.handle.estop.notified() => {}
            _ = self.handle.abort.notified() => {}
        }
    }

    async fn wait_until_or_signal(&self, at: Instant) {
        let deadline = tokio::time::Instant::from_std(at);
        tokio::select! {
            _ = tokio::time::sleep_until(deadline) => {}
            _ = self.handle.estop.notified() => {}
            _ = self.handle.abort.notified() => {}
        }
    }

    async fn wait_or_estop(&self, d: Duration) {
        tokio::select! {
            _ = tokio::time::sleep(d) => {}
            _ = self.handle.estop.notified() => {}
        }
    }
}

/// What a task that did not finish said: its panic's message, or why it was cancelled.
pub(crate) fn join_message(e: tokio::task::JoinError) -> String {
    match e.try_into_panic() {
        Ok(p) => panic_message(p),
        Err(e) => e.to_string(),
    }
}

/// A panic's message.
fn panic_message(p: Box<dyn std::any::Any + Send>) -> String {
    p.downcast_ref::<&str>()
        .map(|s| s.to_string())
        .or_else(|| p.downcast_ref::<String>().cloned())
        .unwrap_or_else(|| "a panic without a message".into())
}

fn quantile(sorted: &[f64], q: f64) -> Option<f64> {
    if sorted.is_empty() {
        return None;
    }
    let i = ((sorted.len() - 1) as f64 * q).round() as usize;
    sorted.get(i).copied()
}

fn live_tick(
    out: &control::TickOutput,
    members: &[Member],
    pursuers: &[usize],
    setpoints: &[Arena3],
    hover: &[bool],
    flying: &[usize],
) -> LiveTick {
    let v2 = |v: crate::geom::Vec2| [v.x, v.y];
    let names: Vec<&str> = pursuers.iter().map(|&i| members[i].name.as_str()).collect();
    LiveTick {
        step: out.t,
        starts: Vec::new(),
        stage: None,
        setpoints: (0..members.len())
            .map(|i| {
                flying
                    .contains(&i)
                    .then(|| [setpoints[i].x, setpoints[i].y])
            })
            .collect(),
        commands: (0..members.len())
            .map(|i| {
                flying
                    .contains(&i)
                    .then_some(if hover[i] { "hover" } else { "velocity" })
            })
            .collect(),
        pursuers: (0..pursuers.len())
            .map(|k| {
                let a = &out.apf[k];
                let mates = names.iter().enumerate().filter(|(j, _)| *j != k);
                LivePursuer {
                    name: names[k].to_string(),
                    heading: v2(a.heading),
                    status: out.status[k],
                    lambda: out.lambda[k],
                    eta: out.eta[k],
                    action: out.actions[k],
                    attention: mates
                        .zip(&out.attention[k])
                        .map(|((_, n), s)| AttentionScore {
                            to: n.to_string(),
                            score: *s,
                        })
                        .collect(),
                    f_inter: v2(a.inter),
                    f_inter_plain: v2(out.plain_inter[k]),
                    f_attract: v2(a.attract),
                    f_repulse: v2(a.repulse),
                }
            })
            .collect(),
    }
}

/// The age (ms) at `now` of a pose received at `received`.
fn age_ms(now: Instant, received: Instant) -> f64 {
    now.saturating_duration_since(received).as_secs_f64() * 1000.0
}

/// A tick's line at `(t_s, the instant of t_s)`; the poses' ages are at that instant, of the
/// samples the positions are (received at `received`), so that `t_s − pose_age_ms` is
/// each sample's receive time.
#[allow(clippy::too_many_arguments)]
fn tick_line(
    (t, now): (f64, Instant),
    out: &control::TickOutput,
    members: &[Member],
    positions: &[Option<Arena3>],
    setpoints: &[Arena3],
    hover: &[bool],
    received: &[Option<Instant>],
    decided: &(Vec<crate::geom::Vec2>, crate::geom::Vec2),
) -> serde_json::Value {
    let drones: Vec<_> = members
        .iter()
        .enumerate()
        .map(|(i, m)| {
            let p = positions[i].unwrap_or_default();
            let age = received[i].map(|r| age_ms(now, r));
            json!({"name": m.name, "position": [p.x, p.y, p.z], "pose_age_ms": age,
                   "setpoint": [setpoints[i].x, setpoints[i].y], "command": if hover[i] { "hover" } else { "velocity" }})
        })
        .collect();
    let ps: Vec<_> = (0..out.apf.len())
        .map(|k| {
            let a = &out.apf[k];
            json!({"action": out.actions[k], "lambda": out.lambda[k], "eta": out.eta[k], "attention": out.attention[k],
                   "observation": out.observations[k], "status": out.status[k],
                   "heading": [a.heading.x, a.heading.y], "f_attract": [a.attract.x, a.attract.y], "f_repulse": [a.repulse.x, a.repulse.y],
                   "f_inter": [a.inter.x, a.inter.y], "f_inter_plain": [out.plain_inter[k].x, out.plain_inter[k].y],
                   "wall_following": a.wall_following})
        })
        .collect();
    let m = |v: &crate::geom::Vec2| [v.x / 1000.0, v.y / 1000.0];
    json!({"kind": "tick", "t_s": t, "step": out.t, "drones": drones, "pursuers": ps,
           "decided_on": {"pursuers": decided.0.iter().map(m).collect::<Vec<_>>(),
                          "evader": m(&decided.1)}})
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn quantiles_pick_from_sorted_samples() {
        let v: Vec<f64> = (1..=100).map(|x| x as f64).collect();
        assert_eq!(quantile(&v, 0.5), Some(51.0));
        assert_eq!(quantile(&v, 0.99), Some(99.0));
        assert_eq!(quantile(&[], 0.5), None);
    }
}
