//! The gateway: one mission at a time, from connecting to landing.
//!
//! Owns: the mission state machine, the control loop (mocap in, the pursuit core, one
//! batched policy call, setpoints out), the safety layer (geofence, separation, stale mocap,
//! link loss, emergency stop) and the mission recording. Must not touch: wire formats (the
//! `mocap` and `link` modules), the pursuit maths (`pursuit`).

pub mod config;
pub mod control;
pub mod limits;
pub mod mission;

use std::collections::HashMap;
use std::path::PathBuf;
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use serde::Serialize;
use serde_json::json;
use tokio::sync::watch;

use crate::arena::Arena;
use crate::frames::{Arena3, AxisConvention};
use crate::link::{self, Command, DroneLink, LinkOptions, Telemetry};
use crate::mocap::{MocapClient, MocapStats};
use crate::policy::Policy;
use crate::pursuit::{EnvConfig, Outcome};
use crate::record::Recorder;
use config::{GatewayConfig, Role};
pub use mission::{serde_name, MissionState, Phase};

/// Why a mission could not run at all (as opposed to ending aborted).
#[derive(Debug, thiserror::Error)]
pub enum GatewayError {
    #[error(transparent)]
    Policy(#[from] crate::policy::PolicyError),
    #[error(transparent)]
    Record(#[from] crate::record::RecordError),
    #[error("{0}")]
    Setup(String),
}

/// The latest pose of one body, in the arena frame.
#[derive(Debug, Clone, Copy)]
pub struct PoseSample {
    pub position: Arena3,
    pub orientation: [f64; 4],
    pub received: Instant,
    /// Updates of this body so far (for rates).
    pub seq: u64,
}

/// Latest poses by body name, shared between the mocap task and the control loop.
#[derive(Debug, Clone)]
pub struct PoseBoard {
    inner: Arc<Mutex<HashMap<String, PoseSample>>>,
    frames: Arc<Mutex<(u64, Option<Instant>, MocapStats)>>,
    /// Bumped on every frame; the control loop waits on it.
    seq: Arc<watch::Sender<u64>>,
}

impl Default for PoseBoard {
    fn default() -> Self {
        PoseBoard {
            inner: Arc::default(),
            frames: Arc::default(),
            seq: Arc::new(watch::channel(0).0),
        }
    }
}

impl PoseBoard {
    /// A receiver that sees every new frame.
    pub fn frame_events(&self) -> watch::Receiver<u64> {
        self.seq.subscribe()
    }
    pub fn get(&self, body: &str) -> Option<PoseSample> {
        self.inner
            .lock()
            .unwrap_or_else(|p| p.into_inner())
            .get(body)
            .copied()
    }
    fn set_all(&self, samples: impl IntoIterator<Item = (String, PoseSample)>) {
        let mut m = self.inner.lock().unwrap_or_else(|p| p.into_inner());
        for (name, mut s) in samples {
            s.seq = m.get(&name).map_or(1, |p| p.seq + 1);
            m.insert(name, s);
        }
    }
    /// Frames received, when the last one arrived, and the source's counters.
    pub fn frames(&self) -> (u64, Option<Instant>, MocapStats) {
        *self.frames.lock().unwrap_or_else(|p| p.into_inner())
    }
}

/// What the last control tick decided, for live displays.
#[derive(Debug, Clone, Serialize)]
pub struct LiveTick {
    /// Pursuit step.
    pub step: u32,
    /// Per fleet member (config order): velocity setpoint (m/s) and the command sent.
    pub setpoints: Vec<Option<[f64; 2]>>,
    pub commands: Vec<Option<&'static str>>,
    /// Per pursuer (fleet order among pursuers).
    pub pursuers: Vec<LivePursuer>,
}

/// One pursuer's decision in a tick.
#[derive(Debug, Clone, Serialize)]
pub struct LivePursuer {
    pub name: String,
    pub heading: [f64; 2],
    pub status: crate::pursuit::PursuerStatus,
    pub lambda: f64,
    pub eta: f64,
    pub action: Option<u8>,
    /// Attention score per teammate, by name.
    pub attention: Vec<AttentionScore>,
    pub f_inter: [f64; 2],
    pub f_inter_plain: [f64; 2],
    pub f_attract: [f64; 2],
    pub f_repulse: [f64; 2],
}

/// A pursuer's attention on one teammate.
#[derive(Debug, Clone, Serialize)]
pub struct AttentionScore {
    pub to: String,
    pub score: f64,
}

/// Commands from outside (the API, a signal handler, a test) to a running mission.
#[derive(Clone)]
pub struct MissionHandle {
    id: Option<String>,
    live: Arc<watch::Sender<Option<Arc<LiveTick>>>>,
    state: watch::Sender<MissionState>,
    estop: Arc<tokio::sync::Notify>,
    estopped: Arc<std::sync::atomic::AtomicBool>,
    abort: Arc<tokio::sync::Notify>,
    aborted: Arc<std::sync::atomic::AtomicBool>,
}

impl Default for MissionHandle {
    fn default() -> Self {
        MissionHandle {
            id: None,
            live: Arc::new(watch::channel(None).0),
            state: watch::channel(MissionState::default()).0,
            estop: Arc::default(),
            estopped: Arc::default(),
            abort: Arc::default(),
            aborted: Arc::default(),
        }
    }
}

impl MissionHandle {
    pub fn new() -> MissionHandle {
        MissionHandle::default()
    }
    /// A handle whose mission (and recording) gets this id.
    pub fn with_id(id: &str) -> MissionHandle {
        MissionHandle {
            id: Some(id.to_string()),
            ..MissionHandle::default()
        }
    }
    /// The last tick's decisions, while pursuing (None before the first tick).
    pub fn live(&self) -> watch::Receiver<Option<Arc<LiveTick>>> {
        self.live.subscribe()
    }
    /// Wakes everyone subscribed to the state (e.g. once the mission's task has ended).
    pub fn touch(&self) {
        self.state.send_modify(|_| {});
    }
    /// Emergency stop: every drone's motors off, from any state.
    pub fn emergency_stop(&self) {
        self.estopped
            .store(true, std::sync::atomic::Ordering::SeqCst);
        self.estop.notify_waiters();
    }
    /// Ends the pursuit; the fleet lands.
    pub fn abort(&self) {
        self.aborted
            .store(true, std::sync::atomic::Ordering::SeqCst);
        self.abort.notify_waiters();
    }
    /// The mission's state, updated as it changes.
    pub fn subscribe(&self) -> watch::Receiver<MissionState> {
        self.state.subscribe()
    }
    pub fn state(&self) -> MissionState {
        self.state.borrow().clone()
    }
    fn set_phase(&self, phase: Phase, why: &str) {
        self.state.send_modify(|s| s.enter(phase, why));
    }
    fn is_estopped(&self) -> bool {
        self.estopped.load(std::sync::atomic::Ordering::SeqCst)
    }
    fn is_aborted(&self) -> bool {
        self.aborted.load(std::sync::atomic::Ordering::SeqCst)
    }
}

/// Each fleet member's mocap body name and link (None for a tracked evader).
type FleetLinks = Arc<Vec<(String, Option<Arc<dyn DroneLink>>)>>;

/// The connected fleet: a link per drone and the mocap stream, kept open across missions.
pub struct Fleet {
    pub board: PoseBoard,
    links: FleetLinks,
    names: Vec<String>,
    mocap_task: tokio::task::JoinHandle<()>,
}

impl Fleet {
    /// Opens every drone's link and starts reading mocap (reconnecting on errors). Links
    /// report `connected` once the drone is heard.
    pub async fn connect(cfg: &GatewayConfig) -> Result<Fleet, GatewayError> {
        let link_opts = LinkOptions {
            rate_hz: cfg.rate_hz,
            loss_timeout: Duration::from_secs_f64(cfg.safety.link_loss_s),
            ..LinkOptions::default()
        };
        let mut links = Vec::new();
        for d in &cfg.drones {
            let link = match (&d.link, d.role) {
                (Some(uri), Role::Pursuer | Role::Evader) => Some(Arc::<dyn DroneLink>::from(
                    link::connect(uri, &link_opts)
                        .await
                        .map_err(|e| GatewayError::Setup(format!("{}: {e}", d.name)))?,
                )),
                _ => None,
            };
            links.push((d.body().to_string(), link));
        }
        let links: FleetLinks = Arc::new(links);
        let board = PoseBoard::default();
        let mocap_task = tokio::spawn(mocap_loop(
            cfg.mocap.uri.clone(),
            cfg.axes(),
            board.clone(),
            links.clone(),
        ));
        Ok(Fleet {
            board,
            links,
            names: cfg.drones.iter().map(|d| d.name.clone()).collect(),
            mocap_task,
        })
    }

    /// Drone names, in config order.
    pub fn names(&self) -> &[String] {
        &self.names
    }
    fn index(&self, name: &str) -> Option<usize> {
        self.names.iter().position(|n| n == name)
    }
    /// The drone's link, if it has one (a tracked evader has none).
    pub fn link(&self, name: &str) -> Option<&Arc<dyn DroneLink>> {
        self.links[self.index(name)?].1.as_ref()
    }
    /// The latest mocap pose of a drone's body.
    pub fn pose(&self, name: &str) -> Option<PoseSample> {
        self.board.get(&self.links[self.index(name)?].0)
    }
    /// Gives every drone with a link this command.
    pub fn command_all(&self, c: Command) {
        for l in self.links.iter().filter_map(|(_, l)| l.as_ref()) {
            l.command(c);
        }
    }
    /// Motors off on every drone, now.
    pub fn emergency_stop(&self) {
        self.command_all(Command::EmergencyStop);
    }
    /// Closes the links and stops reading mocap.
    pub fn close(&self) {
        self.mocap_task.abort();
        for l in self.links.iter().filter_map(|(_, l)| l.as_ref()) {
            l.close();
        }
    }
}

impl Drop for Fleet {
    fn drop(&mut self) {
        self.mocap_task.abort();
    }
}

/// Per-drone statistics in the summary.
#[derive(Debug, Clone, Serialize)]
pub struct DroneStats {
    pub name: String,
    pub role: Role,
    pub link: Option<Telemetry>,
    /// Distance flown during the pursuit (m).
    pub distance_m: f64,
    /// Closest approach to the evader (m); pursuers only.
    pub min_evader_distance_m: Option<f64>,
    /// Pose updates seen and the largest gap between them (ms).
    pub pose_updates: u64,
    pub max_pose_gap_ms: f64,
    /// How it ended: "captured", "active", "landed", ...
    pub final_status: String,
}

/// What `dacoop run` prints.
#[derive(Debug, Clone, Serialize)]
pub struct MissionSummary {
    /// `captured`, `timeout`, `collision` or `aborted`.
    pub outcome: String,
    /// Why it was aborted, if it was.
    pub reason: Option<String>,
    /// From the start of connecting to landed (s).
    pub duration_s: f64,
    /// Pursuit time to capture (s), when captured.
    pub capture_time_s: Option<f64>,
    pub pursuit_steps: u32,
    pub emergency_stopped: bool,
    pub drones: Vec<DroneStats>,
    pub mocap: MocapStats,
    pub recording: Option<PathBuf>,
    /// Control-loop latency, mocap frame received → every setpoint handed to the links (ms).
    pub loop_latency_p50_ms: Option<f64>,
    pub loop_latency_p99_ms: Option<f64>,
    pub phases: Vec<(String, f64)>,
}

struct Member {
    name: String,
    body: String,
    role: Role,
    last_pos: Option<Arena3>,
    distance: f64,
    min_evader: f64,
    updates: u64,
    max_gap: Duration,
    last_seen: Option<Instant>,
    status: String,
}

fn quantile(sorted: &[f64], q: f64) -> Option<f64> {
    if sorted.is_empty() {
        return None;
    }
    let i = ((sorted.len() - 1) as f64 * q).round() as usize;
    sorted.get(i).copied()
}

/// Runs one mission on a fleet of its own: connect, take off, pursue, land, close.
/// Returns the summary; the recording is written as it goes.
pub async fn run_mission(
    cfg: &GatewayConfig,
    arena: Arc<Arena>,
    policy: Arc<dyn Policy>,
    handle: MissionHandle,
) -> Result<MissionSummary, GatewayError> {
    let started = Instant::now();
    let fleet = match Fleet::connect(cfg).await {
        Ok(f) => f,
        Err(GatewayError::Setup(why)) => {
            let id = handle
                .id
                .clone()
                .unwrap_or_else(|| format!("mission-{}", chrono_like_stamp()));
            let mut rec = Recorder::create(&cfg.recordings_dir, &id)?;
            let t0 = Instant::now();
            return finish_early(&handle, &mut rec, started, why, &move || {
                t0.elapsed().as_secs_f64()
            });
        }
        Err(e) => return Err(e),
    };
    let summary = fly_mission(&fleet, cfg, arena, policy, handle).await;
    fleet.close();
    summary
}

/// Flies one mission with a connected fleet: wait for links and mocap, take off, pursue,
/// land. The fleet stays connected. `cfg` must name the same drones as the fleet's.
pub async fn fly_mission(
    fleet: &Fleet,
    cfg: &GatewayConfig,
    arena: Arc<Arena>,
    policy: Arc<dyn Policy>,
    handle: MissionHandle,
) -> Result<MissionSummary, GatewayError> {
    let started = Instant::now();
    let id = handle
        .id
        .clone()
        .unwrap_or_else(|| format!("mission-{}", chrono_like_stamp()));
    let mut rec = Recorder::create(&cfg.recordings_dir, &id)?;
    let t0 = Instant::now();
    let ts = move || t0.elapsed().as_secs_f64();
    rec.write(&json!({"kind": "header", "t_s": 0.0, "id": id, "arena": arena.name, "policy": policy.describe(),
        "rate_hz": cfg.rate_hz, "altitude_m": cfg.altitude_m,
        "drones": cfg.drones.iter().map(|d| json!({"name": d.name, "role": d.role, "link": d.link, "body": d.body()})).collect::<Vec<_>>() }))?;
    if fleet.names.len() != cfg.drones.len()
        || fleet
            .names
            .iter()
            .zip(&cfg.drones)
            .any(|(n, d)| *n != d.name)
    {
        return Err(GatewayError::Setup(
            "the mission's drones differ from the connected fleet's".into(),
        ));
    }

    let n_p = cfg
        .drones
        .iter()
        .filter(|d| d.role == Role::Pursuer)
        .count();
    let mut runner = Some(policy.runner(n_p - 1)?);
    let env = EnvConfig {
        pursuer_speed: cfg.pursuer_speed_mps * 1000.0,
        evader_speed: cfg.evader_speed_mps * 1000.0,
        dt: 1.0 / cfg.rate_hz,
        max_steps: (cfg.max_duration_s * cfg.rate_hz).round() as u32,
        ..EnvConfig::default()
    };

    // Connecting: wait for every link and every body.
    handle.set_phase(Phase::Connecting, "start");
    rec.write(&json!({"kind": "event", "t_s": ts(), "event": "connecting", "detail": {}}))?;
    let board = fleet.board.clone();
    let links = fleet.links.clone();
    let mut members: Vec<Member> = cfg
        .drones
        .iter()
        .map(|d| Member {
            name: d.name.clone(),
            body: d.body().to_string(),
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
    let flying: Vec<usize> = (0..members.len())
        .filter(|&i| links[i].1.is_some())
        .collect();
    let all = |f: &dyn Fn(&Arc<dyn DroneLink>)| {
        for (_, l) in links.iter() {
            if let Some(l) = l {
                f(l);
            }
        }
    };
    let setup_deadline = Instant::now() + Duration::from_secs_f64(cfg.safety.setup_timeout_s);
    let stale = Duration::from_millis(cfg.mocap.stale_ms);
    let period = cfg.period();

    let mut outcome: Option<String> = None;
    let mut reason: Option<String> = None;
    // Wait for links and mocap.
    loop {
        if handle.is_estopped() || handle.is_aborted() {
            break;
        }
        let links_up = flying
            .iter()
            .all(|&i| links[i].1.as_ref().is_some_and(|l| l.telemetry().connected));
        let seen = members.iter().all(|m| {
            board
                .get(&m.body)
                .is_some_and(|p| p.received.elapsed() < stale)
        });
        if links_up && seen {
            break;
        }
        if Instant::now() > setup_deadline {
            let missing: Vec<String> = members
                .iter()
                .enumerate()
                .filter(|(i, m)| {
                    board
                        .get(&m.body)
                        .is_none_or(|p| p.received.elapsed() >= stale)
                        || links[*i]
                            .1
                            .as_ref()
                            .is_some_and(|l| !l.telemetry().connected)
                })
                .map(|(_, m)| m.name.clone())
                .collect();
            reason = Some(format!(
                "setup timed out: no link or no mocap for {}",
                missing.join(", ")
            ));
            break;
        }
        wait_or_signal(&handle, Duration::from_millis(20)).await;
    }

    // Take off.
    if reason.is_none() && !handle.is_estopped() && !handle.is_aborted() {
        handle.set_phase(Phase::Ready, "links and mocap up");
        handle.set_phase(Phase::TakingOff, "takeoff");
        rec.write(&json!({"kind": "event", "t_s": ts(), "event": "takeoff", "detail": {"altitude_m": cfg.altitude_m}}))?;
        all(&|l| {
            l.command(Command::Takeoff {
                altitude: cfg.altitude_m,
            })
        });
        loop {
            if handle.is_estopped() || handle.is_aborted() {
                break;
            }
            let up = flying.iter().all(|&i| {
                board
                    .get(&members[i].body)
                    .is_some_and(|p| p.position.z > cfg.altitude_m - 0.1)
            });
            if up {
                break;
            }
            if let Some(lost) = flying.iter().find(|&&i| {
                links[i]
                    .1
                    .as_ref()
                    .is_some_and(|l| !l.telemetry().connected)
            }) {
                reason = Some(format!(
                    "link to {} lost during takeoff",
                    members[*lost].name
                ));
                break;
            }
            if Instant::now() > setup_deadline {
                reason = Some("takeoff timed out".into());
                break;
            }
            wait_or_signal(&handle, Duration::from_millis(20)).await;
        }
    }

    // Pursue.
    let mut latencies = Vec::new();
    let mut capture_time = None;
    let mut steps = 0;
    if reason.is_none() && !handle.is_estopped() && !handle.is_aborted() {
        handle.set_phase(Phase::Pursuing, "all airborne");
        for m in members.iter_mut() {
            m.status = if m.role == Role::Pursuer {
                "active"
            } else {
                "evading"
            }
            .into();
        }
        rec.write(&json!({"kind": "event", "t_s": ts(), "event": "pursuing", "detail": {}}))?;
        let pursuers: Vec<usize> = (0..members.len())
            .filter(|&i| members[i].role == Role::Pursuer)
            .collect();
        let Some(evader) = (0..members.len()).find(|&i| members[i].role != Role::Pursuer) else {
            return Err(GatewayError::Setup("no evader in the fleet".into()));
        };
        let bodies: Vec<String> = members.iter().map(|m| m.body.clone()).collect();
        let pos_mm = |i: usize| {
            board
                .get(&bodies[i])
                .map(|p| p.position.plane_mm())
                .unwrap_or_default()
        };
        let Some(runner) = runner.take() else {
            return Err(GatewayError::Setup("policy runner missing".into()));
        };
        let mut pursuit = control::Pursuit::new(
            arena.clone(),
            env.clone(),
            runner,
            &pursuers.iter().map(|&i| pos_mm(i)).collect::<Vec<_>>(),
            pos_mm(evader),
            cfg.seed,
        );
        let pursuit_start = Instant::now();
        let mut next_tick = Instant::now();
        let mut stale_since: Vec<Option<Instant>> = vec![None; members.len()];
        let mut frames = board.frame_events();
        loop {
            // Tick on the first mocap frame after the deadline, or at the deadline plus a
            // period if mocap is silent (so that safety still runs).
            let deadline = tokio::time::Instant::from_std(next_tick);
            tokio::select! {
                _ = tokio::time::sleep_until(deadline) => {}
                _ = handle.estop.notified() => {}
                _ = handle.abort.notified() => {}
            }
            if handle.is_estopped() || handle.is_aborted() {
                break;
            }
            frames.borrow_and_update();
            tokio::select! {
                _ = tokio::time::timeout(period, frames.changed()) => {}
                _ = handle.estop.notified() => {}
            }
            if handle.is_estopped() {
                break;
            }
            next_tick += period;
            if next_tick < Instant::now() {
                next_tick = Instant::now() + period;
            }
            let (_, frame_at, _) = board.frames();
            let now = Instant::now();
            // Link loss aborts.
            if let Some(i) = flying.iter().find(|&&i| {
                links[i]
                    .1
                    .as_ref()
                    .is_some_and(|l| !l.telemetry().connected)
            }) {
                reason = Some(format!("link to {} lost", members[*i].name));
                break;
            }
            // Stale mocap: hover; land (abort) after stale_land_s.
            let mut hover = vec![false; members.len()];
            let mut stale_abort = None;
            for (i, m) in members.iter().enumerate() {
                let fresh = board
                    .get(&m.body)
                    .is_some_and(|p| now.duration_since(p.received) < stale);
                if fresh {
                    stale_since[i] = None;
                } else {
                    let since = *stale_since[i].get_or_insert(now);
                    hover[i] = true;
                    if now.duration_since(since).as_secs_f64() >= cfg.safety.stale_land_s {
                        stale_abort = Some(m.name.clone());
                    }
                }
            }
            if let Some(name) = stale_abort {
                reason = Some(format!(
                    "mocap of {name} stale for {} s",
                    cfg.safety.stale_land_s
                ));
                break;
            }
            let out = pursuit.tick(
                &pursuers.iter().map(|&i| pos_mm(i)).collect::<Vec<_>>(),
                pos_mm(evader),
            )?;
            steps = out.t;
            // Setpoints, through the safety filter.
            let mut setpoints = vec![Arena3::default(); members.len()];
            for (k, &i) in pursuers.iter().enumerate() {
                setpoints[i] = out.pursuer_velocity[k];
            }
            if members[evader].role == Role::Evader {
                setpoints[evader] = out.evader_velocity;
            }
            let positions: Vec<Option<Arena3>> = members
                .iter()
                .map(|m| board.get(&m.body).map(|p| p.position))
                .collect();
            safety_filter(&arena, cfg, &positions, &mut setpoints, &mut hover);
            for &i in &flying {
                if let Some(l) = &links[i].1 {
                    if hover[i] {
                        l.command(Command::Hover);
                    } else {
                        l.command(Command::Velocity {
                            velocity: setpoints[i],
                            altitude: cfg.altitude_m,
                        });
                    }
                }
            }
            if let Some(at) = frame_at {
                latencies.push(Instant::now().duration_since(at).as_secs_f64() * 1000.0);
            }
            handle.live.send_replace(Some(Arc::new(live_tick(
                &out, &members, &pursuers, &setpoints, &hover, &flying,
            ))));
            // Statistics and the recording.
            for (i, m) in members.iter_mut().enumerate() {
                if let Some(p) = positions[i] {
                    if let Some(last) = m.last_pos {
                        m.distance += ((p.x - last.x).powi(2) + (p.y - last.y).powi(2)).sqrt();
                    }
                    m.last_pos = Some(p);
                }
                if let Some(s) = board.get(&m.body) {
                    if m.last_seen != Some(s.received) {
                        if let Some(prev) = m.last_seen {
                            m.max_gap = m.max_gap.max(s.received.duration_since(prev));
                        }
                        m.last_seen = Some(s.received);
                        m.updates += 1;
                    }
                }
            }
            for (k, &i) in pursuers.iter().enumerate() {
                let d = pursuit.world().evader_distance[k] / 1000.0;
                members[i].min_evader = members[i].min_evader.min(d);
            }
            rec.write(&tick_line(
                ts(),
                &out,
                &members,
                &positions,
                &setpoints,
                &hover,
                &board,
                &pursuers,
            ))?;
            if let Some(o) = out.outcome {
                let name = match o {
                    Outcome::Captured => "captured",
                    Outcome::Collision => "collision",
                    Outcome::Timeout => "timeout",
                };
                if o == Outcome::Captured {
                    capture_time = Some(pursuit_start.elapsed().as_secs_f64());
                }
                for (k, &i) in pursuers.iter().enumerate() {
                    members[i].status = mission::serde_name(out.status[k]);
                }
                members[evader].status = if o == Outcome::Captured {
                    "caught"
                } else {
                    "free"
                }
                .into();
                outcome = Some(name.into());
                handle.set_phase(Phase::from_outcome(o), name);
                break;
            }
        }
    }

    // Emergency stop beats everything.
    if handle.is_estopped() {
        all(&|l| l.command(Command::EmergencyStop));
        handle.set_phase(Phase::EmergencyStopped, "emergency stop");
        rec.write(&json!({"kind": "event", "t_s": ts(), "event": "emergency_stop", "detail": {}}))?;
        reason = Some("emergency stop".into());
        outcome = Some("aborted".into());
        // Keep sending it for a moment: radio links may drop packets.
        tokio::time::sleep(Duration::from_millis(300)).await;
        all(&|l| l.command(Command::EmergencyStop));
    } else {
        if outcome.is_none() {
            outcome = Some("aborted".into());
            if reason.is_none() {
                reason = Some("aborted by the operator".into());
            }
            handle.set_phase(Phase::Aborted, reason.as_deref().unwrap_or("aborted"));
            rec.write(&json!({"kind": "event", "t_s": ts(), "event": "aborted", "detail": {"reason": reason}}))?;
        }
        // Hover for a second, then land.
        all(&|l| l.command(Command::Hover));
        wait_or_estop(&handle, Duration::from_secs(1)).await;
        if !handle.is_estopped() {
            handle.set_phase(Phase::Landing, "land");
            rec.write(&json!({"kind": "event", "t_s": ts(), "event": "landing", "detail": {}}))?;
            all(&|l| l.command(Command::Land));
            let land_deadline = Instant::now() + Duration::from_secs(20);
            while Instant::now() < land_deadline && !handle.is_estopped() {
                let down = flying.iter().all(|&i| {
                    let dead = links[i]
                        .1
                        .as_ref()
                        .is_some_and(|l| !l.telemetry().connected);
                    dead || board
                        .get(&members[i].body)
                        .is_some_and(|p| p.position.z < 0.05)
                });
                if down {
                    break;
                }
                tokio::time::sleep(Duration::from_millis(20)).await;
            }
            if handle.is_estopped() {
                all(&|l| l.command(Command::EmergencyStop));
                handle.set_phase(Phase::EmergencyStopped, "emergency stop");
            } else {
                handle.set_phase(Phase::Landed, "landed");
            }
        }
    }
    let mocap = board.frames().2;
    latencies.sort_by(|a, b| a.total_cmp(b));
    let drones = members
        .iter()
        .enumerate()
        .map(|(i, m)| DroneStats {
            name: m.name.clone(),
            role: m.role,
            link: links[i].1.as_ref().map(|l| l.telemetry()),
            distance_m: m.distance,
            min_evader_distance_m: (m.role == Role::Pursuer && m.min_evader.is_finite())
                .then_some(m.min_evader),
            pose_updates: m.updates,
            max_pose_gap_ms: m.max_gap.as_secs_f64() * 1000.0,
            final_status: m.status.clone(),
        })
        .collect();
    let summary = MissionSummary {
        outcome: outcome.unwrap_or_else(|| "aborted".into()),
        reason,
        duration_s: started.elapsed().as_secs_f64(),
        capture_time_s: capture_time,
        pursuit_steps: steps,
        emergency_stopped: handle.is_estopped(),
        drones,
        mocap,
        recording: Some(rec.path().to_path_buf()),
        loop_latency_p50_ms: quantile(&latencies, 0.5),
        loop_latency_p99_ms: quantile(&latencies, 0.99),
        phases: handle.state().history.clone(),
    };
    rec.write(&json!({"kind": "summary", "t_s": ts(), "summary": summary}))?;
    rec.flush()?;
    Ok(summary)
}

fn finish_early(
    handle: &MissionHandle,
    rec: &mut Recorder,
    started: Instant,
    why: String,
    ts: &dyn Fn() -> f64,
) -> Result<MissionSummary, GatewayError> {
    handle.set_phase(Phase::Aborted, &why);
    rec.write(
        &json!({"kind": "event", "t_s": ts(), "event": "aborted", "detail": {"reason": why}}),
    )?;
    rec.flush()?;
    Ok(MissionSummary {
        outcome: "aborted".into(),
        reason: Some(why),
        duration_s: started.elapsed().as_secs_f64(),
        capture_time_s: None,
        pursuit_steps: 0,
        emergency_stopped: false,
        drones: Vec::new(),
        mocap: MocapStats::default(),
        recording: Some(rec.path().to_path_buf()),
        loop_latency_p50_ms: None,
        loop_latency_p99_ms: None,
        phases: handle.state().history.clone(),
    })
}

async fn wait_or_signal(handle: &MissionHandle, d: Duration) {
    tokio::select! {
        _ = tokio::time::sleep(d) => {}
        _ = handle.estop.notified() => {}
        _ = handle.abort.notified() => {}
    }
}

async fn wait_or_estop(handle: &MissionHandle, d: Duration) {
    tokio::select! {
        _ = tokio::time::sleep(d) => {}
        _ = handle.estop.notified() => {}
    }
}

/// Never lead a drone out of the geofence (the boundary shrunk by the margin): the outward
/// component is removed near it, and a drone already outside hovers. Never lead a drone
/// towards an obstacle inside the obstacle margin. Never let two airborne drones close in
/// on each other inside their minimum separation (pursuers among themselves, and a pursuer
/// and the evader); inside half of it, the pursuer hovers. `positions` and `setpoints`
/// follow `cfg.drones`.
pub fn safety_filter(
    arena: &Arena,
    cfg: &GatewayConfig,
    positions: &[Option<Arena3>],
    setpoints: &mut [Arena3],
    hover: &mut [bool],
) {
    let s = &cfg.safety;
    let m = s.geofence_margin_m;
    let (lo, hi) = (arena.boundary.min / 1000.0, arena.boundary.max / 1000.0);
    for (i, p) in positions.iter().enumerate() {
        let Some(p) = p else { continue };
        let v = &mut setpoints[i];
        if p.x < lo.x + m && v.x < 0.0 || p.x > hi.x - m && v.x > 0.0 {
            v.x = 0.0;
        }
        if p.y < lo.y + m && v.y < 0.0 || p.y > hi.y - m && v.y > 0.0 {
            v.y = 0.0;
        }
        if p.x < lo.x || p.x > hi.x || p.y < lo.y || p.y > hi.y {
            hover[i] = true;
        }
        if s.obstacle_margin_m > 0.0 && !arena.samples().is_empty() {
            let (k, d) = arena.nearest_sample(p.plane_mm());
            if d < s.obstacle_margin_m * 1000.0 {
                let q = arena.samples()[k] / 1000.0;
                remove_approach(v, q.x - p.x, q.y - p.y);
            }
        }
    }
    let role = |i: usize| cfg.drones.get(i).map(|d| d.role);
    let horizon = cfg.period().as_secs_f64();
    for i in 0..positions.len() {
        for j in 0..positions.len() {
            let (Some(a), Some(b)) = (positions[i], positions[j]) else {
                continue;
            };
            if i == j || a.z <= 0.05 || b.z <= 0.05 {
                continue;
            }
            let chase = (role(i) == Some(Role::Pursuer)) != (role(j) == Some(Role::Pursuer));
            let sep = if chase {
                s.evader_separation_m
            } else {
                s.min_separation_m
            };
            let (dx, dy) = (b.x - a.x, b.y - a.y);
            let d = (dx * dx + dy * dy).sqrt();
            if d == 0.0 {
                continue;
            }
            // Between pursuer and evader the separation is small and the closing speed
            // high: look ahead by a control period (a setpoint acts until the next tick).
            let (vi, vj) = (setpoints[i], setpoints[j]);
            let closing = ((vi.x - vj.x) * dx + (vi.y - vj.y) * dy) / d;
            let ahead = if chase {
                closing.max(0.0) * horizon
            } else {
                0.0
            };
            if d - ahead >= sep {
                continue;
            }
            if d < sep / 2.0 && role(i) == Some(Role::Pursuer) {
                hover[i] = true;
                continue;
            }
            remove_approach(&mut setpoints[i], dx, dy);
        }
    }
}

/// Removes the component of `v` along (dx, dy), if it points that way.
fn remove_approach(v: &mut Arena3, dx: f64, dy: f64) {
    let d = (dx * dx + dy * dy).sqrt();
    if d == 0.0 {
        return;
    }
    let (ux, uy) = (dx / d, dy / d);
    let towards = v.x * ux + v.y * uy;
    if towards > 0.0 {
        v.x -= towards * ux;
        v.y -= towards * uy;
    }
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

#[allow(clippy::too_many_arguments)]
fn tick_line(
    t: f64,
    out: &control::TickOutput,
    members: &[Member],
    positions: &[Option<Arena3>],
    setpoints: &[Arena3],
    hover: &[bool],
    board: &PoseBoard,
    pursuers: &[usize],
) -> serde_json::Value {
    let now = Instant::now();
    let drones: Vec<_> = members
        .iter()
        .enumerate()
        .map(|(i, m)| {
            let p = positions[i].unwrap_or_default();
            let age = board.get(&m.body).map(|s| now.duration_since(s.received).as_secs_f64() * 1000.0);
            json!({"name": m.name, "position": [p.x, p.y, p.z], "pose_age_ms": age,
                   "setpoint": [setpoints[i].x, setpoints[i].y], "command": if hover[i] { "hover" } else { "velocity" }})
        })
        .collect();
    let ps: Vec<_> = pursuers
        .iter()
        .enumerate()
        .map(|(k, _)| {
            let a = &out.apf[k];
            json!({"action": out.actions[k], "lambda": out.lambda[k], "eta": out.eta[k], "attention": out.attention[k],
                   "observation": out.observations[k], "status": out.status[k],
                   "heading": [a.heading.x, a.heading.y], "f_attract": [a.attract.x, a.attract.y], "f_repulse": [a.repulse.x, a.repulse.y],
                   "f_inter": [a.inter.x, a.inter.y], "f_inter_plain": [out.plain_inter[k].x, out.plain_inter[k].y],
                   "wall_following": a.wall_following})
        })
        .collect();
    json!({"kind": "tick", "t_s": t, "step": out.t, "drones": drones, "pursuers": ps})
}

/// Reads mocap into the board and forwards each drone's pose over its link (at most
/// 50 Hz per drone). Reconnects after errors.
async fn mocap_loop(uri: String, axes: AxisConvention, board: PoseBoard, links: FleetLinks) {
    let mut last_forward: HashMap<String, Instant> = HashMap::new();
    loop {
        let mut client = match MocapClient::connect(&uri).await {
            Ok(c) => c,
            Err(e) => {
                tracing::warn!(%uri, error = %e, "mocap connect failed; retrying");
                tokio::time::sleep(Duration::from_millis(200)).await;
                continue;
            }
        };
        loop {
            match client.next_frame().await {
                Ok(frame) => {
                    let samples: Vec<(String, PoseSample)> = frame
                        .bodies
                        .iter()
                        .map(|b| {
                            (
                                b.name.clone(),
                                PoseSample {
                                    position: axes.to_arena(b.position),
                                    orientation: b.orientation,
                                    received: frame.received,
                                    seq: 0,
                                },
                            )
                        })
                        .collect();
                    for (body, s) in &samples {
                        if let Some((_, Some(link))) = links.iter().find(|(b, _)| b == body) {
                            let due = last_forward.get(body).is_none_or(|t| {
                                frame.received.duration_since(*t) >= Duration::from_millis(20)
                            });
                            if due {
                                link.forward_pose(s.position, s.orientation, s.received);
                                last_forward.insert(body.clone(), frame.received);
                            }
                        }
                    }
                    board.set_all(samples);
                    {
                        let mut f = board.frames.lock().unwrap_or_else(|p| p.into_inner());
                        *f = (f.0 + 1, Some(frame.received), client.stats());
                    }
                    board.seq.send_modify(|s| *s += 1);
                }
                Err(e) => {
                    tracing::warn!(%uri, error = %e, "mocap read failed; reconnecting");
                    break;
                }
            }
        }
    }
}

/// A sortable UTC time stamp for file names (no date crate needed).
fn chrono_like_stamp() -> String {
    let now = std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .unwrap_or_default();
    format!("{}-{:03}", now.as_secs(), now.subsec_millis())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_geofence_removes_outward_motion_and_close_drones_hover() {
        let arena = Arena::training();
        let cfg = GatewayConfig::builtin();
        let positions = [
            Some(Arena3::new(0.05, 2.0, 0.5)), // inside the margin at the west wall
            Some(Arena3::new(1.8, 2.0, 0.5)),
            Some(Arena3::new(1.9, 2.0, 0.5)), // 0.1 m from the previous one
            Some(Arena3::new(4.0, 2.0, 0.5)), // outside the arena
        ];
        let mut sp = [
            Arena3::new(-0.3, 0.1, 0.0),
            Arena3::new(0.3, 0.0, 0.0),
            Arena3::new(0.0, 0.3, 0.0),
            Arena3::new(0.3, 0.0, 0.0),
        ];
        let mut hover = [false; 4];
        safety_filter(&arena, &cfg, &positions, &mut sp, &mut hover);
        assert_eq!(
            sp[0],
            Arena3::new(0.0, 0.1, 0.0),
            "westward component removed, northward kept"
        );
        assert_eq!(hover, [false, true, true, true]);
        assert_eq!(sp[3].x, 0.0);
    }

    #[test]
    fn no_setpoint_leads_towards_an_obstacle_inside_the_margin() {
        let arena = Arena::training();
        let cfg = GatewayConfig::builtin();
        // Beside an obstacle sample, well inside the arena.
        let q = arena.samples()[arena.samples().len() - 1] / 1000.0;
        let p = Arena3::new(q.x + 0.06, q.y + 0.05, 0.5);
        let (k, d) = arena.nearest_sample(p.plane_mm());
        assert!(d < cfg.safety.obstacle_margin_m * 1000.0);
        let near = arena.samples()[k] / 1000.0;
        let (tx, ty) = (near.x - p.x, near.y - p.y);
        let far = [None, None, None, None];
        let mut positions = far;
        positions[0] = Some(p);
        // Straight at it: stopped. Away from it: untouched.
        let mut sp = [
            Arena3::new(tx * 3.0, ty * 3.0, 0.0),
            Arena3::default(),
            Arena3::default(),
            Arena3::default(),
        ];
        safety_filter(&arena, &cfg, &positions, &mut sp, &mut [false; 4]);
        assert!(sp[0].x * tx + sp[0].y * ty <= 1e-12, "{:?}", sp[0]);
        let away = Arena3::new(-tx * 3.0, -ty * 3.0, 0.0);
        sp[0] = away;
        safety_filter(&arena, &cfg, &positions, &mut sp, &mut [false; 4]);
        assert_eq!(sp[0], away);
    }

    #[test]
    fn a_pursuer_may_close_to_capture_range_but_not_onto_the_evader_or_a_teammate() {
        let arena = Arena::training();
        let cfg = GatewayConfig::builtin(); // p1, p2, p3 pursuers; the evader last
                                            // Somewhere clear of obstacles, so that only the drones matter.
        let (ox, oy) = (0..40)
            .flat_map(|i| (0..50).map(move |j| (0.1 * i as f64, 0.1 * j as f64)))
            .find(|&(x, y)| {
                (0..=3).all(|k| {
                    let p = Arena3::new(x + 0.1 * k as f64, y, 0.5).plane_mm();
                    arena.is_free(p) && arena.nearest_sample(p).1 > 500.0
                })
            })
            .expect("a clear spot");
        let at = |x: f64, y: f64| Some(Arena3::new(ox + x - 1.5, oy + y - 2.5, 0.5));
        let east = Arena3::new(0.3, 0.0, 0.0);
        // 0.18 m from a hovering evader: inside the 0.2 m capture radius is allowed.
        let positions = [at(1.62, 2.5), None, None, at(1.8, 2.5)];
        let mut sp = [east, east, east, Arena3::default()];
        let mut hover = [false; 4];
        safety_filter(&arena, &cfg, &positions, &mut sp, &mut hover);
        assert_eq!(sp[0], east);
        // 0.1 m away: no further.
        let positions = [at(1.7, 2.5), None, None, at(1.8, 2.5)];
        safety_filter(&arena, &cfg, &positions, &mut sp, &mut hover);
        assert!(sp[0].x.abs() < 1e-12, "{:?}", sp[0]);
        // 0.18 m away but closing at 0.9 m/s: the next period would end inside 0.12 m.
        let positions = [at(1.62, 2.5), None, None, at(1.8, 2.5)];
        let mut sp = [east, east, east, Arena3::new(-0.6, 0.0, 0.0)];
        safety_filter(&arena, &cfg, &positions, &mut sp, &mut hover);
        assert!(sp[0].x.abs() < 1e-12, "{sp:?}");
        // Two pursuers 0.2 m apart may not close in, but may part.
        let positions = [at(1.6, 2.5), at(1.8, 2.5), None, None];
        let mut sp = [east, east, east, Arena3::default()];
        safety_filter(&arena, &cfg, &positions, &mut sp, &mut hover);
        assert!(sp[0].x.abs() < 1e-12, "{:?}", sp[0]);
        assert_eq!(sp[1], east);
        assert_eq!(hover, [false; 4]);
    }

    #[test]
    fn quantiles_pick_from_sorted_samples() {
        let v: Vec<f64> = (1..=100).map(|x| x as f64).collect();
        assert_eq!(quantile(&v, 0.5), Some(51.0));
        assert_eq!(quantile(&v, 0.99), Some(99.0));
        assert_eq!(quantile(&[], 0.5), None);
    }
}
