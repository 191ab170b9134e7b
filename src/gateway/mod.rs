//! The gateway: the connected fleet, and one mission at a time on it, from connecting to
//! landing.
//!
//! Owns: the fleet and the one path every command takes ([`fleet`]), the mission state
//! machine ([`mission`]), the mission's phases (`runner`: connect, take off, position,
//! pursue, land), a mission's starts ([`starts`]), the supervisor that lands the fleet
//! whatever the mission does (`supervisor`), the config ([`config`]) and the mission
//! recording. Must not touch: wire formats (the `mocap` and `link` modules), the control
//! law (`control`: the tick, the safety filter, the planner), the pursuit maths
//! (`pursuit`), HTTP (`server`), the simulated fleet (`sim`: met only on the wire).

pub mod config;
pub mod fleet;
pub mod mission;
pub mod preflight;
mod runner;
pub mod starts;
mod supervisor;

use std::path::PathBuf;
use std::sync::Arc;

use serde::Serialize;
use tokio::sync::watch;

use crate::arena::Arena;
use crate::control::Role;
use crate::link::Telemetry;
use crate::mocap::MocapStats;
use crate::policy::Policy;
use config::GatewayConfig;
pub use fleet::{Fleet, Landing, MissionSlot, PoseBoard, PoseSample, Refusal};
pub use mission::{serde_name, MissionState, Phase};
pub use runner::Legs;
pub use supervisor::{fly_mission, supervise, supervise_legs};

/// Why the fleet could not be connected, or a mission could not start at all (as opposed
/// to a mission that flew and ended `aborted` or `failed`).
#[derive(Debug, thiserror::Error)]
pub enum GatewayError {
    #[error(transparent)]
    Policy(#[from] crate::policy::PolicyError),
    #[error(transparent)]
    Record(#[from] crate::record::RecordError),
    #[error("{0}")]
    Setup(String),
    #[error(transparent)]
    Refused(#[from] Refusal),
}

/// What the last control tick decided, for live displays.
#[derive(Debug, Clone, Serialize, Default)]
pub struct LiveTick {
    /// Pursuit step (0 while positioning).
    pub step: u32,
    /// While positioning: each member's start (config order; `None` for a tracked
    /// evader), and the stage flying now and how many there are.
    pub starts: Vec<Option<[f64; 2]>>,
    pub stage: Option<[usize; 2]>,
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
    /// Where the mission's recording lines are also sent as they are written (the
    /// Foxglove live view), when anyone listens.
    lines: Option<tokio::sync::broadcast::Sender<Arc<serde_json::Value>>>,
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
            lines: None,
        }
    }
}

impl MissionHandle {
    pub fn new() -> MissionHandle {
        MissionHandle::default()
    }
    /// The mission's id, when it was given one.
    pub fn id(&self) -> Option<&str> {
        self.id.as_deref()
    }
    /// A handle whose mission (and recording) gets this id.
    pub fn with_id(id: &str) -> MissionHandle {
        MissionHandle {
            id: Some(id.to_string()),
            ..MissionHandle::default()
        }
    }
    /// The handle of another mission of the same series (a campaign's trial): its own id,
    /// state and live ticks, but the same abort and emergency stop, so that an abort or an
    /// emergency stop that reaches any trial stops every trial after it too.
    pub fn in_series(&self, id: &str) -> MissionHandle {
        MissionHandle {
            id: Some(id.to_string()),
            live: Arc::new(watch::channel(None).0),
            state: watch::channel(MissionState::default()).0,
            ..self.clone()
        }
    }
    /// This handle, its mission's recording lines also sent to `tx` (and those of the
    /// missions [`in_series`](Self::in_series) with it).
    pub fn with_lines(
        mut self,
        tx: tokio::sync::broadcast::Sender<Arc<serde_json::Value>>,
    ) -> MissionHandle {
        self.lines = Some(tx);
        self
    }
    /// Sends a recording line to the listeners of [`with_lines`](Self::with_lines), if
    /// there are any (a slow listener misses lines; the mission never waits).
    pub(crate) fn tap(&self, line: serde_json::Value) {
        if let Some(tx) = self.lines.as_ref().filter(|tx| tx.receiver_count() > 0) {
            let _ = tx.send(Arc::new(line));
        }
    }
    /// Whether an abort has been asked for.
    pub fn is_abort_requested(&self) -> bool {
        self.is_aborted()
    }
    /// Whether an emergency stop has been asked for.
    pub fn is_estop_requested(&self) -> bool {
        self.is_estopped()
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
    /// Resolves once an abort or an emergency stop has been asked for (at once if one
    /// already was): what every bounded wait of a mission selects on, so that no wait
    /// outlives a stop.
    pub async fn stop_requested(&self) {
        loop {
            let (abort, estop) = (self.abort.notified(), self.estop.notified());
            tokio::pin!(abort, estop);
            // Registered before the flags are read: a stop between the two is not missed.
            abort.as_mut().enable();
            estop.as_mut().enable();
            if self.is_aborted() || self.is_estopped() {
                return;
            }
            tokio::select! {
                _ = abort => {}
                _ = estop => {}
            }
        }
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
    pub(crate) fn set_phase(&self, phase: Phase, why: &str) {
        self.state.send_modify(|s| s.enter(phase, why));
    }
    /// Publishes the mission's end (a state from [`MissionState::ended`]): its terminal
    /// phase, outcome and summary in one update.
    pub(crate) fn publish_end(&self, ended: MissionState) {
        self.state.send_modify(|s| *s = ended);
    }
    pub(crate) fn is_estopped(&self) -> bool {
        self.estopped.load(std::sync::atomic::Ordering::SeqCst)
    }
    pub(crate) fn is_aborted(&self) -> bool {
        self.aborted.load(std::sync::atomic::Ordering::SeqCst)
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
#[derive(Debug, Clone, Serialize, Default)]
pub struct MissionSummary {
    /// `captured`, `timeout`, `collision`, `aborted`, `failed`, `vehicle_lost` (a drone's
    /// vehicle took itself, or its pilot took it, out of the gateway's hands: `reason`
    /// names it, its link's `takeover` gives the vehicle's words) or `gateway_stalled`
    /// (the gateway froze for longer than `[safety] stall_periods`).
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
    /// What made the mission fail, when it did (`outcome` is then `failed`).
    pub error: Option<String>,
}

/// Runs one mission on a fleet of its own: connect, fly (see [`fly_mission`]), close.
pub async fn run_mission(
    cfg: &GatewayConfig,
    arena: Arc<Arena>,
    policy: Arc<dyn Policy>,
    handle: MissionHandle,
) -> Result<MissionSummary, GatewayError> {
    let fleet = Fleet::connect(cfg).await?;
    let summary = fly_mission(&fleet, cfg, arena, policy, handle).await;
    fleet.close();
    summary
}
