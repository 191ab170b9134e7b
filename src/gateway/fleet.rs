//! The connected fleet: a link per drone and the mocap stream, kept open across missions,
//! and the one path every command to a drone takes.
//!
//! Owns: the links, the pose board the mocap task fills, the fleet's holds (a latched
//! emergency stop; a landing nobody confirmed) and which mission flies now, all under one
//! lock so that a start, a takeoff and an emergency stop are ordered; the setpoint
//! watchdog; "landed" as the drones confirm it. Must not touch: the pursuit, the mission's
//! phases (`runner`), HTTP.

use std::collections::HashMap;
use std::sync::{Arc, Mutex, MutexGuard, Weak};
use std::time::{Duration, Instant};

use tokio::sync::watch;

use super::config::{BatteryVolts, GatewayConfig, Role};
use super::{preflight, GatewayError, MissionHandle};
use crate::frames::{Arena3, AxisConvention};
use crate::link::{self, Command, DroneLink, LinkOptions, Takeover, TakeoverKind, Telemetry};
use crate::mocap::{MocapClient, MocapStats};

/// Below this height (m) mocap counts a drone as on the ground.
pub const GROUND_Z_M: f64 = 0.05;

/// How long a drone must stay down before a landing counts it as landed.
const LAND_SETTLE: Duration = Duration::from_secs(1);

/// A velocity setpoint older than this many control periods is replaced by a hover: if
/// whatever streams setpoints stalls, the drones stop instead of flying on.
const STALE_SETPOINT_PERIODS: u32 = 3;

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
        lock(&self.inner).get(body).copied()
    }
    fn set_all(&self, samples: impl IntoIterator<Item = (String, PoseSample)>) {
        let mut m = lock(&self.inner);
        for (name, mut s) in samples {
            s.seq = m.get(&name).map_or(1, |p| p.seq + 1);
            m.insert(name, s);
        }
    }
    /// Frames received, when the last one arrived, and the source's counters.
    pub fn frames(&self) -> (u64, Option<Instant>, MocapStats) {
        *lock(&self.frames)
    }
}

pub(crate) fn lock<T>(m: &Mutex<T>) -> MutexGuard<'_, T> {
    m.lock().unwrap_or_else(|p| p.into_inner())
}

/// Why the fleet refused a command or a mission start.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum Refusal {
    #[error(
        "an emergency stop is latched: check every drone (a Crazyflie must be restarted after \
         one), then release it (DELETE /api/v1/emergency-stop)"
    )]
    EmergencyStopLatched,
    #[error(
        "the last landing was not confirmed ({0}): check every drone is down, then release it \
         (DELETE /api/v1/landing-timeout)"
    )]
    LandingUnconfirmed(String),
    #[error("{}", running(.0))]
    MissionRunning(String),
    #[error("mission '{0}' is still ending; try again when it has")]
    MissionEnding(String),
    #[error("no drone '{0}'")]
    NoDrone(String),
    #[error("'{0}' is tracked only: it has no link to command")]
    NoLink(String),
    #[error("the gateway is shutting down: it lands the fleet and takes no new flight")]
    ShuttingDown,
    #[error(
        "lost to the mission: {0}. The gateway sends it nothing and takes off nothing with \
         it; check it, then take it off on its own (POST /api/v1/fleet/{{name}}/takeoff)"
    )]
    VehicleLost(String),
    #[error("pre-flight check failed: {0} (GET /api/v1/preflight has every check)")]
    PreflightFailed(String),
}

/// Who holds the fleet, as a refusal says it: a campaign's claim (its trials' ids are
/// `<campaign>-trial-NNN`) is the campaign's, also while it predicts and no trial flies.
fn running(id: &str) -> String {
    match id.rsplit_once("-trial-") {
        Some((campaign, _)) if campaign.starts_with("campaign-") => format!(
            "campaign '{campaign}' holds the fleet (predicting, or flying its trial '{id}'); \
             abort the campaign first (POST /api/v1/campaigns/{campaign}/abort)"
        ),
        _ => format!("mission '{id}' is flying; abort it first"),
    }
}

/// One member of the fleet, in config order.
struct Member {
    name: String,
    body: String,
    role: Role,
    link: Option<Arc<dyn DroneLink>>,
    kind: preflight::Kind,
}

/// What the one lock guards.
#[derive(Default)]
struct Control {
    estop_latched: bool,
    /// Why the last landing was not confirmed, until an operator releases it.
    landing_hold: Option<String>,
    /// The mission flying now.
    mission: Option<(String, MissionHandle)>,
    /// The last command given to each member, and when (for the setpoint watchdog).
    sent: Vec<Option<(Command, Instant)>>,
    /// Bumped by every takeoff and every mission start, so that a landing's watcher knows
    /// it was overtaken.
    takeoffs: u64,
    /// Members told to land: until a takeoff or a mission start, nothing but `Land` and
    /// `EmergencyStop` reaches them (a mission's hover, the watchdog's, a stale setpoint),
    /// so that "land" lands whoever else is commanding.
    landing: Vec<bool>,
    /// From the first shutdown signal on: no takeoff, no start (see [`Fleet::shutdown`]).
    shutting_down: bool,
    /// Members lost to the mission: their vehicle's word (a failsafe, a disarm, a landing
    /// of its own, its safety pilot's takeover) that they are no longer the gateway's.
    /// Until an operator's takeoff of that drone alone, nothing but `EmergencyStop`
    /// reaches them, no landing waits for them, and no takeoff of all or mission start
    /// is taken.
    lost: Vec<Option<Takeover>>,
    /// The drones that were not down when a latched emergency stop cut their motors
    /// (they fell), until the latch is released.
    stopped_in_air: Vec<String>,
}

/// How a landing ended.
#[derive(Debug, Clone, PartialEq)]
pub enum Landing {
    /// Every drone with a link confirmed it is down.
    Landed,
    /// These drones did not confirm within the land timeout; the fleet now holds
    /// takeoffs and starts until an operator releases it.
    TimedOut(Vec<String>),
    /// An emergency stop came first.
    EmergencyStopped,
}

/// The connected fleet: a link per drone and the mocap stream, kept open across missions.
pub struct Fleet {
    pub board: PoseBoard,
    members: Vec<Member>,
    names: Vec<String>,
    control: Mutex<Control>,
    period: Duration,
    land_timeout: Duration,
    tasks: Vec<tokio::task::JoinHandle<()>>,
    /// What the pre-flight checks hold drones to.
    limits: preflight::Limits,
    /// The link-loss timeout (s), for link quality.
    loss_s: f64,
    /// `[safety] land_battery_v`: below it in flight, a drone is landed.
    land_battery_v: BatteryVolts,
}

impl Fleet {
    /// Opens every drone's link and starts reading mocap (reconnecting on errors) and the
    /// setpoint watchdog. Links report `connected` once the drone is heard.
    pub async fn connect(cfg: &GatewayConfig) -> Result<Arc<Fleet>, GatewayError> {
        let link_opts = LinkOptions {
            rate_hz: cfg.rate_hz,
            loss_timeout: Duration::from_secs_f64(cfg.safety.link_loss_s),
            ..LinkOptions::default()
        };
        let mut members = Vec::new();
        for d in &cfg.drones {
            let link = match (&d.link, d.role) {
                (Some(uri), Role::Pursuer | Role::Evader) => Some(Arc::<dyn DroneLink>::from(
                    link::connect(uri, &link_opts)
                        .await
                        .map_err(|e| GatewayError::Setup(format!("{}: {e}", d.name)))?,
                )),
                _ => None,
            };
            let kind = match d.link.as_deref() {
                Some(u) if u.starts_with("radio://") || u.starts_with("udp://") => {
                    preflight::Kind::Crazyflie
                }
                _ => preflight::Kind::Mavlink,
            };
            members.push(Member {
                name: d.name.clone(),
                body: d.body().to_string(),
                role: d.role,
                link,
                kind,
            });
        }
        let forward: Vec<(String, Arc<dyn DroneLink>)> = members
            .iter()
            .filter_map(|m| Some((m.body.clone(), m.link.clone()?)))
            .collect();
        let board = PoseBoard::default();
        let n = members.len();
        let period = cfg.period();
        let arena = crate::arena::Arena::load(&cfg.arena)
            .map_err(|e| GatewayError::Setup(format!("arena {}: {e}", cfg.arena)))?;
        let b = &arena.boundary;
        let limits = preflight::Limits {
            stale: Duration::from_millis(cfg.mocap.stale_ms),
            min: [b.min.x, b.min.y],
            max: [b.max.x, b.max.y],
            min_link_quality: cfg.safety.min_link_quality,
            min_battery_v_crazyflie: cfg.safety.min_battery_v.crazyflie,
            min_battery_v_mavlink: cfg.safety.min_battery_v.mavlink,
        };
        let loss_s = cfg.safety.link_loss_s;
        Ok(Arc::new_cyclic(|weak: &Weak<Fleet>| Fleet {
            tasks: vec![
                tokio::spawn(mocap_loop(
                    cfg.mocap.uri.clone(),
                    cfg.axes(),
                    board.clone(),
                    forward,
                )),
                tokio::spawn(setpoint_watchdog(weak.clone(), period)),
            ],
            board,
            names: members.iter().map(|m| m.name.clone()).collect(),
            members,
            control: Mutex::new(Control {
                sent: vec![None; n],
                landing: vec![false; n],
                lost: vec![None; n],
                ..Control::default()
            }),
            period,
            land_timeout: Duration::from_secs_f64(cfg.safety.land_timeout_s),
            limits,
            loss_s,
            land_battery_v: cfg.safety.land_battery_v,
        }))
    }

    /// The pre-flight checks of drones `which` (indices), as they stand now.
    pub(crate) fn preflight_of(&self, which: &[usize]) -> Vec<preflight::DroneChecks> {
        let now = Instant::now();
        which
            .iter()
            .filter_map(|&i| {
                let m = self.members.get(i)?;
                let link = m.link.as_ref()?;
                let telemetry = link.telemetry();
                let input = preflight::Input {
                    name: m.name.clone(),
                    kind: m.kind,
                    pose: self
                        .board
                        .get(&m.body)
                        .map(|p| (p.position, now.saturating_duration_since(p.received))),
                    link_quality: telemetry.quality(self.loss_s),
                    telemetry,
                };
                Some(preflight::check(&input, &self.limits))
            })
            .collect()
    }

    /// The pre-flight checks of every drone with a link (`GET /api/v1/preflight`).
    pub fn preflight(&self) -> Vec<preflight::DroneChecks> {
        let all: Vec<usize> = self.commanded().collect();
        self.preflight_of(&all)
    }

    /// Refuses a mission's or campaign's start while a check of any drone fails
    /// definitely (a flat battery, a locked supervisor, a drone outside the arena); the
    /// runner checks everything again before its takeoff.
    pub fn check_preflight(&self) -> Result<(), Refusal> {
        // A latch, a hold or a flying mission is the refusal that names what to do first.
        Self::may_fly(&self.control())?;
        let all: Vec<usize> = self.commanded().collect();
        self.preflight_ok(&all)
    }

    /// Refuses a takeoff of `which` while a check fails definitely.
    fn preflight_ok(&self, which: &[usize]) -> Result<(), Refusal> {
        match preflight::failures(&self.preflight_of(which), true) {
            Some(why) => Err(Refusal::PreflightFailed(why)),
            None => Ok(()),
        }
    }

    /// Drone names, in config order.
    pub fn names(&self) -> &[String] {
        &self.names
    }
    /// The index of a drone by name.
    pub fn index(&self, name: &str) -> Option<usize> {
        self.names.iter().position(|n| n == name)
    }
    /// The drone's link, if it has one (a tracked evader has none).
    pub fn link(&self, name: &str) -> Option<&Arc<dyn DroneLink>> {
        self.members[self.index(name)?].link.as_ref()
    }
    /// The link of member `i`.
    pub(crate) fn link_at(&self, i: usize) -> Option<&Arc<dyn DroneLink>> {
        self.members.get(i)?.link.as_ref()
    }
    /// The latest mocap pose of a drone's body.
    pub fn pose(&self, name: &str) -> Option<PoseSample> {
        self.pose_at(self.index(name)?)
    }
    pub(crate) fn pose_at(&self, i: usize) -> Option<PoseSample> {
        self.board.get(&self.members.get(i)?.body)
    }
    /// Members with a link, by index.
    pub(crate) fn commanded(&self) -> impl Iterator<Item = usize> + '_ {
        (0..self.members.len()).filter(|&i| self.members[i].link.is_some())
    }
    /// Names of the drones with a link (those commands go to).
    pub fn commanded_names(&self) -> Vec<String> {
        self.commanded().map(|i| self.names[i].clone()).collect()
    }

    fn control(&self) -> MutexGuard<'_, Control> {
        lock(&self.control)
    }

    /// Gives member `i` this command, unless an emergency stop is latched (then only
    /// `EmergencyStop` and `Land` pass). Returns whether it was given.
    pub(crate) fn send(&self, i: usize, cmd: Command) -> bool {
        let mut c = self.control();
        self.send_locked(&mut c, i, cmd)
    }

    fn send_locked(&self, c: &mut Control, i: usize, cmd: Command) -> bool {
        if cmd != Command::EmergencyStop && self.latch_lost(c, i).is_some() {
            return false;
        }
        self.send_held(c, i, cmd)
    }

    /// [`Self::send_locked`] but for the lost-to-the-mission check (an operator's takeoff
    /// of that drone).
    fn send_held(&self, c: &mut Control, i: usize, cmd: Command) -> bool {
        let Some(link) = self.link_at(i) else {
            return false;
        };
        let held = c.estop_latched || c.landing.get(i).copied().unwrap_or(false);
        if held && !matches!(cmd, Command::EmergencyStop | Command::Land) {
            return false;
        }
        if let Some(slot) = c.sent.get_mut(i) {
            *slot = Some((cmd, Instant::now()));
        }
        link.command(cmd);
        true
    }

    /// Whether member `i` is lost to the mission, and why: latched from its link's
    /// telemetry the first time the vehicle said so.
    fn latch_lost(&self, c: &mut Control, i: usize) -> Option<Takeover> {
        if let Some(t) = c.lost.get(i).cloned().flatten() {
            return Some(t);
        }
        let telemetry = self.link_at(i)?.telemetry();
        let t = match telemetry.takeover {
            Some(t) => {
                tracing::error!(drone = %self.names[i], reason = %t.reason, words = %t.words,
                    "lost to the mission: the gateway sends it nothing more");
                t
            }
            None => {
                let t = self.flat_in_flight(c, i, &telemetry)?;
                tracing::error!(drone = %self.names[i], words = %t.words,
                    "battery low in flight: landing it; lost to the mission");
                // Its Land goes before the loss is latched (which stops everything else).
                if let Some(l) = c.landing.get_mut(i) {
                    *l = true;
                }
                self.send_held(c, i, Command::Land);
                t
            }
        };
        if let Some(slot) = c.lost.get_mut(i) {
            *slot = Some(t.clone());
        }
        Some(t)
    }

    /// A drone in the air, not already told to land, whose battery is below `[safety]
    /// land_battery_v` for its kind: its loss (reason `battery`).
    fn flat_in_flight(&self, c: &Control, i: usize, t: &Telemetry) -> Option<Takeover> {
        let m = self.members.get(i)?;
        let limit = match m.kind {
            preflight::Kind::Crazyflie => self.land_battery_v.crazyflie,
            preflight::Kind::Mavlink => self.land_battery_v.mavlink,
        };
        let v = t.battery_v?;
        let landing = c.landing.get(i).copied().unwrap_or(false);
        (limit > 0.0 && v < limit && t.airborne && !landing && !c.estop_latched).then(|| Takeover {
            kind: TakeoverKind::Battery,
            reason: "battery".into(),
            words: format!(
                "battery {v:.2} V in flight, below [safety] land_battery_v {limit:.2} V: \
                     the gateway landed it"
            ),
        })
    }

    /// Member `i`'s loss to the mission, if it is lost (see [`Control::lost`]).
    pub(crate) fn lost_at(&self, i: usize) -> Option<Takeover> {
        let mut c = self.control();
        self.latch_lost(&mut c, i)
    }

    /// A drone's loss to the mission, by name.
    pub fn lost(&self, name: &str) -> Option<Takeover> {
        self.lost_at(self.index(name)?)
    }

    /// The lost drones, as "p1: pilot_takeover (mode POSCTL)", for a refusal.
    fn lost_list(&self, c: &mut Control) -> Option<String> {
        let lost: Vec<String> = (0..self.members.len())
            .filter_map(|i| {
                let t = self.latch_lost(c, i)?;
                Some(format!("{}: {} ({})", self.names[i], t.reason, t.words))
            })
            .collect();
        (!lost.is_empty()).then(|| lost.join("; "))
    }

    /// Gives every drone with a link this command (subject to the latch, as [`Self::send`]).
    pub(crate) fn send_all(&self, cmd: Command) {
        let mut c = self.control();
        for i in 0..self.members.len() {
            self.send_locked(&mut c, i, cmd);
        }
    }

    /// Motors off on every drone, now, and the flying mission (if any) ends. Latches:
    /// nothing takes off until [`Self::release_emergency_stop`].
    pub fn emergency_stop(&self) {
        let mission = {
            let mut c = self.control();
            c.estop_latched = true;
            for i in 0..self.members.len() {
                if self.link_at(i).is_some()
                    && !self.landed(i)
                    && !c.stopped_in_air.contains(&self.names[i])
                {
                    c.stopped_in_air.push(self.names[i].clone());
                }
                self.send_locked(&mut c, i, Command::EmergencyStop);
            }
            c.mission.as_ref().map(|(_, h)| h.clone())
        };
        if let Some(h) = mission {
            h.emergency_stop();
        }
    }

    /// Whether an emergency stop is latched.
    pub fn emergency_stop_latched(&self) -> bool {
        self.control().estop_latched
    }

    /// The drones whose motors a latched emergency stop cut while they were not down
    /// (`serve` then exits 4).
    pub fn emergency_stopped_in_air(&self) -> Vec<String> {
        self.control().stopped_in_air.clone()
    }

    /// Releases a latched emergency stop (the operator has checked the drones). Refused
    /// while the stopped mission is still ending.
    pub fn release_emergency_stop(&self) -> Result<(), Refusal> {
        let mut c = self.control();
        if let Some((id, _)) = &c.mission {
            return Err(Refusal::MissionEnding(id.clone()));
        }
        c.estop_latched = false;
        c.stopped_in_air.clear();
        Ok(())
    }

    /// Why the last landing was not confirmed, while that holds the fleet.
    pub fn landing_hold(&self) -> Option<String> {
        self.control().landing_hold.clone()
    }

    /// Releases a landing hold (the operator has seen every drone down).
    pub fn release_landing_hold(&self) -> Result<(), Refusal> {
        let mut c = self.control();
        if let Some((id, _)) = &c.mission {
            return Err(Refusal::MissionEnding(id.clone()));
        }
        c.landing_hold = None;
        Ok(())
    }

    /// The mission flying now.
    pub fn running(&self) -> Option<(String, MissionHandle)> {
        self.control().mission.clone()
    }

    fn may_fly(c: &Control) -> Result<(), Refusal> {
        if c.shutting_down {
            return Err(Refusal::ShuttingDown);
        }
        if c.estop_latched {
            return Err(Refusal::EmergencyStopLatched);
        }
        if let Some(why) = &c.landing_hold {
            return Err(Refusal::LandingUnconfirmed(why.clone()));
        }
        if let Some((id, _)) = &c.mission {
            return Err(Refusal::MissionRunning(id.clone()));
        }
        Ok(())
    }

    /// Makes `handle` the flying mission, unless a hold or another mission forbids it.
    /// The check and the claim are one step under the fleet's lock, so an emergency stop
    /// either comes before (and the start is refused) or after (and stops the mission).
    pub fn begin_mission(
        self: &Arc<Self>,
        id: &str,
        handle: &MissionHandle,
    ) -> Result<MissionSlot, Refusal> {
        let mut c = self.control();
        Self::may_fly(&c)?;
        if let Some(lost) = self.lost_list(&mut c) {
            return Err(Refusal::VehicleLost(lost));
        }
        c.mission = Some((id.to_string(), handle.clone()));
        c.takeoffs += 1;
        c.landing.iter_mut().for_each(|l| *l = false);
        Ok(MissionSlot {
            fleet: self.clone(),
            id: id.to_string(),
            handle: handle.clone(),
        })
    }

    fn end_mission(&self, id: &str) {
        let mut c = self.control();
        if c.mission.as_ref().is_some_and(|(m, _)| m == id) {
            c.mission = None;
        }
    }

    /// The drones `only` names (one drone, or every drone with a link).
    fn select(&self, only: Option<&str>) -> Result<Vec<usize>, Refusal> {
        match only {
            None => Ok(self.commanded().collect()),
            Some(name) => {
                let i = self
                    .index(name)
                    .ok_or_else(|| Refusal::NoDrone(name.to_string()))?;
                if self.members[i].link.is_none() {
                    return Err(Refusal::NoLink(name.to_string()));
                }
                Ok(vec![i])
            }
        }
    }

    /// Manual takeoff of one drone or of all, outside a mission. Refused while a hold or a
    /// mission is on. Returns the names commanded.
    pub fn takeoff(&self, only: Option<&str>, altitude: f64) -> Result<Vec<String>, Refusal> {
        let which = self.select(only)?;
        let mut c = self.control();
        Self::may_fly(&c)?;
        // A takeoff of all is refused while a drone is lost to the mission (the refusal
        // that says what to do), before the pre-flight checks; a takeoff of one drone
        // passes its checks before it forgives the drone's loss.
        if only.is_none() {
            if let Some(lost) = self.lost_list(&mut c) {
                return Err(Refusal::VehicleLost(lost));
            }
        }
        self.preflight_ok(&which)?;
        if only.is_some() {
            // An operator's takeoff of this one drone: it is the gateway's again.
            for &i in &which {
                if let Some(t) = self.latch_lost(&mut c, i) {
                    tracing::warn!(drone = %self.names[i], was = %t.reason,
                            "takeoff of a drone lost to the mission: the gateway flies it again");
                }
                if let Some(slot) = c.lost.get_mut(i) {
                    *slot = None;
                }
            }
        }
        c.takeoffs += 1;
        for &i in &which {
            if let Some(l) = c.landing.get_mut(i) {
                *l = false;
            }
            // Any loss was forgiven above (one drone), or refused (all): the takeoff goes.
            self.send_held(&mut c, i, Command::Takeoff { altitude });
        }
        Ok(which.iter().map(|&i| self.names[i].clone()).collect())
    }

    /// "Land" in every phase: the drones named (one, or every drone with a link) land now,
    /// whoever claims the fleet. During a mission or a campaign (in any phase, predicting
    /// included) it is aborted too and every drone lands, since the mission lands the
    /// whole fleet. Until the next takeoff or start, the drones told to land take no
    /// command but `Land` and `EmergencyStop`. A watcher confirms the landing and holds
    /// the fleet if it is not confirmed within the land timeout. Returns the names told.
    pub fn land(self: &Arc<Self>, only: Option<&str>) -> Result<Vec<String>, Refusal> {
        let mut which = self.select(only)?;
        let mut c = self.control();
        if let Some((_, h)) = &c.mission {
            h.abort();
            which = self.commanded().collect();
        }
        for &i in &which {
            if let Some(l) = c.landing.get_mut(i) {
                *l = true;
            }
            self.send_locked(&mut c, i, Command::Land);
        }
        let generation = c.takeoffs;
        drop(c);
        let fleet = Arc::downgrade(self);
        let deadline = Instant::now() + self.land_timeout;
        let names = which.iter().map(|&i| self.names[i].clone()).collect();
        tokio::spawn(async move {
            let mut resent = Instant::now();
            loop {
                // Done (overtaken, or down), time to hold, or look again.
                let done = {
                    let Some(f) = fleet.upgrade() else { return };
                    let c = f.control();
                    let overtaken = c.takeoffs != generation || c.estop_latched;
                    drop(c);
                    let up = f.not_landed(&which);
                    if !overtaken && !up.is_empty() && Instant::now() >= deadline {
                        f.hold_landing(&up);
                    }
                    // A lossy radio may have dropped the land command: repeat it now and then.
                    if !overtaken && resent.elapsed() >= Duration::from_secs(1) {
                        for n in &up {
                            if let Some(i) = f.index(n) {
                                f.send(i, Command::Land);
                            }
                        }
                        resent = Instant::now();
                    }
                    overtaken || up.is_empty() || Instant::now() >= deadline
                };
                if done {
                    return;
                }
                tokio::time::sleep(Duration::from_millis(50)).await;
            }
        });
        Ok(names)
    }

    /// Whether member `i` has confirmed it is down: it reports being on the ground and
    /// disarmed, or fresh mocap has it below 5 cm and its link last said disarmed.
    pub fn landed(&self, i: usize) -> bool {
        let Some(link) = self.link_at(i) else {
            return true;
        };
        let t = link.telemetry();
        let reports = t.connected && !t.airborne && !t.armed;
        let stale = self.period * 2 + Duration::from_millis(100);
        let seen_down = self
            .pose_at(i)
            .is_some_and(|p| p.received.elapsed() < stale && p.position.z < GROUND_Z_M);
        reports || seen_down && !t.armed
    }

    /// Names of those of `which` that have not confirmed they are down (a drone lost to
    /// the mission is not waited for: it is its own, or its pilot's, to land).
    fn not_landed(&self, which: &[usize]) -> Vec<String> {
        which
            .iter()
            .filter(|&&i| self.lost_at(i).is_none() && !self.landed(i))
            .map(|&i| self.names[i].clone())
            .collect()
    }

    fn hold_landing(&self, up: &[String]) {
        let why = format!(
            "{} not confirmed down after {:.0} s",
            up.join(", "),
            self.land_timeout.as_secs_f64()
        );
        tracing::error!(%why, "landing not confirmed: takeoffs and missions held");
        self.control().landing_hold = Some(why);
    }

    /// Every drone with a link that is not down hovers (zero velocity).
    pub(crate) fn hover_airborne(&self) {
        let mut c = self.control();
        for i in 0..self.members.len() {
            if self.members[i].link.is_some() && !self.landed(i) {
                self.send_locked(&mut c, i, Command::Hover);
            }
        }
    }

    /// Every drone with a link lands; waits until each confirms it (see [`Self::landed`])
    /// or the land timeout passes (then the fleet holds takeoffs and starts until released),
    /// or an emergency stop comes (latched, or `stop` says so).
    pub async fn land_and_wait(&self, stop: impl Fn() -> bool) -> Landing {
        let which: Vec<usize> = self.commanded().collect();
        self.send_all(Command::Land);
        let deadline = Instant::now() + self.land_timeout;
        let mut resent = Instant::now();
        // A drone counts as down once it has stayed down for LAND_SETTLE: a Crazyflie's
        // descent ends slowly below the 5 cm mocap says "down" at.
        let mut down_since: Vec<Option<Instant>> = vec![None; self.members.len()];
        loop {
            if self.emergency_stop_latched() || stop() {
                return Landing::EmergencyStopped;
            }
            let now = Instant::now();
            let mut up = Vec::new();
            for &i in &which {
                // A drone lost to the mission (before or during the landing) is its own,
                // or its pilot's, to land: not waited for.
                if self.lost_at(i).is_some() {
                    continue;
                }
                if self.landed(i) {
                    let since = *down_since[i].get_or_insert(now);
                    if now.duration_since(since) < LAND_SETTLE {
                        up.push(i);
                    }
                } else {
                    down_since[i] = None;
                    up.push(i);
                }
            }
            if up.is_empty() {
                return Landing::Landed;
            }
            let names = || {
                up.iter()
                    .map(|&i| self.names[i].clone())
                    .collect::<Vec<_>>()
            };
            if now >= deadline {
                self.hold_landing(&names());
                return Landing::TimedOut(names());
            }
            // A lossy radio may have dropped the land command: repeat it now and then.
            if resent.elapsed() >= Duration::from_secs(1) {
                for &i in &up {
                    self.send(i, Command::Land);
                }
                resent = Instant::now();
            }
            tokio::time::sleep(Duration::from_millis(20)).await;
        }
    }

    /// Aborts the flying mission, if any, and waits until it has ended (it lands the fleet).
    pub async fn abort_mission(&self) {
        if let Some((_, h)) = self.running() {
            h.abort();
            let mut rx = h.subscribe();
            while self.running().is_some() {
                // The mission's end touches its state; the timeout only bounds a missed wake.
                let _ = tokio::time::timeout(Duration::from_millis(100), rx.changed()).await;
            }
        }
    }

    /// Shutting down is a state: from now on every takeoff and start is refused
    /// ([`Refusal::ShuttingDown`]).
    pub fn begin_shutdown(&self) {
        self.control().shutting_down = true;
    }

    /// Whether [`Self::begin_shutdown`] was called.
    pub fn shutting_down(&self) -> bool {
        self.control().shutting_down
    }

    /// For a process that is going away (SIGINT, SIGTERM), in a bounded time: refuses new
    /// flights, aborts whatever flies (mission or campaign, in any phase) and lands every
    /// drone at once ([`Self::land`]), then waits until each has confirmed it is down (or
    /// the land timeout) and the mission has ended (at most 3 s longer: a mission that
    /// does not end by then is left behind, its drones already landing).
    pub async fn shutdown(self: &Arc<Self>) -> Landing {
        self.begin_shutdown();
        let _ = self.land(None);
        let bound = Instant::now() + self.land_timeout + Duration::from_secs(3);
        let landing = self.land_and_wait(|| false).await;
        let mut rx = self.running().map(|(_, h)| h.subscribe());
        while self.running().is_some() && Instant::now() < bound {
            match rx.as_mut() {
                // The mission's end touches its state; the timeout only bounds a missed wake.
                Some(rx) => {
                    let _ = tokio::time::timeout(Duration::from_millis(100), rx.changed()).await;
                }
                None => tokio::time::sleep(Duration::from_millis(100)).await,
            }
        }
        if let Some((id, _)) = self.running() {
            tracing::error!(mission = %id, "the mission did not end in time; exiting without it");
        }
        landing
    }

    /// Closes the links and stops reading mocap.
    pub fn close(&self) {
        for t in &self.tasks {
            t.abort();
        }
        for l in self.members.iter().filter_map(|m| m.link.as_ref()) {
            l.close();
        }
    }

    /// Member roles, in config order.
    pub(crate) fn role(&self, i: usize) -> Option<Role> {
        self.members.get(i).map(|m| m.role)
    }
}

impl Drop for Fleet {
    fn drop(&mut self) {
        for t in &self.tasks {
            t.abort();
        }
    }
}

/// The claim of the flying mission on the fleet; released when dropped.
pub struct MissionSlot {
    pub(crate) fleet: Arc<Fleet>,
    pub(crate) id: String,
    pub(crate) handle: MissionHandle,
}

impl MissionSlot {
    /// Hands the claim on to the next mission of a series (a campaign's next trial)
    /// without letting go of the fleet: nothing else can start in between. Refused while
    /// an emergency stop is latched.
    pub fn hand_over(&mut self, id: &str, handle: &MissionHandle) -> Result<(), Refusal> {
        let mut c = self.fleet.control();
        if c.shutting_down {
            return Err(Refusal::ShuttingDown);
        }
        if c.estop_latched {
            return Err(Refusal::EmergencyStopLatched);
        }
        c.mission = Some((id.to_string(), handle.clone()));
        drop(c);
        self.handle.touch();
        self.id = id.to_string();
        self.handle = handle.clone();
        Ok(())
    }
}

impl Drop for MissionSlot {
    fn drop(&mut self) {
        self.fleet.end_mission(&self.id);
        // Wake anyone waiting on the mission's state: its phase no longer changes.
        self.handle.touch();
    }
}

/// Replaces velocity setpoints that nobody refreshed for a few control periods with a
/// hover, so that a stalled mission cannot leave the drones flying on.
async fn setpoint_watchdog(fleet: Weak<Fleet>, period: Duration) {
    let limit = period * STALE_SETPOINT_PERIODS;
    let mut tick = tokio::time::interval(period);
    tick.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Delay);
    loop {
        tick.tick().await;
        let Some(f) = fleet.upgrade() else { return };
        let mut c = f.control();
        let now = Instant::now();
        for i in 0..f.members.len() {
            // A vehicle's word that it left the gateway's hands is latched here too, for
            // the manual flights no mission watches.
            f.latch_lost(&mut c, i);
            let stale = matches!(c.sent.get(i), Some(Some((Command::Velocity { .. }, at)))
                if now.duration_since(*at) > limit);
            if stale {
                tracing::warn!(drone = %f.names[i], "setpoints stopped: hovering");
                f.send_locked(&mut c, i, Command::Hover);
            }
        }
    }
}

/// Reads mocap into the board and forwards each drone's pose over its link (at most
/// 50 Hz per drone). Reconnects after errors.
async fn mocap_loop(
    uri: String,
    axes: AxisConvention,
    board: PoseBoard,
    links: Vec<(String, Arc<dyn DroneLink>)>,
) {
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
                        .filter(|(_, s)| sane(s))
                        .collect();
                    for (body, s) in &samples {
                        if let Some((_, link)) = links.iter().find(|(b, _)| b == body) {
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
                        let mut f = lock(&board.frames);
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

/// Whether a pose (after the axis conversion and offset) is finite and within range;
/// others never reach the board.
fn sane(s: &PoseSample) -> bool {
    let p = s.position;
    crate::mocap::check_pose([p.x, p.y, p.z], s.orientation).is_ok()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_refusal_names_the_campaign_that_holds_the_fleet() {
        let c = Refusal::MissionRunning("campaign-17-042-3-trial-000".into()).to_string();
        assert!(
            c.starts_with("campaign 'campaign-17-042-3' holds the fleet"),
            "{c}"
        );
        assert!(
            c.contains("/api/v1/campaigns/campaign-17-042-3/abort"),
            "{c}"
        );
        let m = Refusal::MissionRunning("m-12".into()).to_string();
        assert_eq!(m, "mission 'm-12' is flying; abort it first");
    }

    #[test]
    fn poses_that_are_not_finite_or_out_of_range_are_not_sane() {
        let at = |x: f64, q: f64| PoseSample {
            position: Arena3::new(x, 1.0, 0.5),
            orientation: [0.0, 0.0, q, (1.0 - q * q).sqrt()],
            received: Instant::now(),
            seq: 0,
        };
        assert!(sane(&at(1.0, 0.0)));
        assert!(!sane(&at(f64::NAN, 0.0)));
        assert!(!sane(&at(f64::INFINITY, 0.0)));
        assert!(!sane(&at(2.0e3, 0.0)));
        assert!(!sane(&at(1.0, f64::NAN)));
    }
}
