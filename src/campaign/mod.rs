//! Campaigns: a series of trials flown back to back on one fleet. Trial k flies from the
//! start of `dacoop validate --seed S` episode k: position, pursue, hover, next; the fleet
//! lands after the last. Before anyone flies, the validator flies the same starts with
//! ideal vehicles and with the vehicle model, so the report sets every trial beside its
//! two predictions: the sim-to-real gap, trial by trial.
//!
//! Owns: the series (one claim of the fleet for all trials, one mission and one recording
//! per trial, the landing at the end), the report and its file. Must not touch: a trial's
//! phases (`gateway::runner`), HTTP.

pub mod predict;
pub mod report;

use std::path::{Path, PathBuf};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use tokio::sync::watch;

use crate::arena::Arena;
use crate::gateway::config::{GatewayConfig, Start};
use crate::gateway::{
    starts, supervise_legs, Fleet, Landing, Legs, MissionHandle, MissionSlot, Refusal,
};
use crate::policy::{Policy, PolicyError};
use crate::validate::VehicleModel;

pub use predict::{predict, predict_until, Prediction};
pub use report::{EndedBy, Predicted, Rates, Report, Status, Trial};

/// The most trials one campaign flies.
pub const MAX_TRIALS: u32 = 1000;

/// What a campaign flies.
#[derive(Debug, Clone)]
pub struct Spec {
    pub trials: u32,
    /// Trial k flies from the start of `validate --seed seed` episode k.
    pub seed: u64,
    /// The vehicle model of the `lagged` prediction.
    pub vehicle: VehicleModel,
}

/// Why a campaign could not start.
#[derive(Debug, thiserror::Error)]
pub enum CampaignError {
    #[error("{0}")]
    Invalid(String),
    #[error(transparent)]
    Refused(#[from] Refusal),
    #[error("prediction failed: {0}")]
    Predict(#[from] PolicyError),
}

/// Checks a campaign before anything flies: the trial count, and that every trial's
/// start is a start this arena and fleet can fly (`cfg` with `start = reset`).
pub fn check(arena: &Arena, cfg: &GatewayConfig, spec: &Spec) -> Result<(), CampaignError> {
    if spec.trials == 0 || spec.trials > MAX_TRIALS {
        return Err(CampaignError::Invalid(format!(
            "trials = {} is outside 1..={MAX_TRIALS}",
            spec.trials
        )));
    }
    if predict::pursuers(cfg) == 0 {
        return Err(CampaignError::Invalid(
            "a campaign needs at least one pursuer".into(),
        ));
    }
    for k in 0..spec.trials {
        starts::resolve_starts(arena, &trial_config(cfg, spec, k))
            .map_err(|e| CampaignError::Invalid(format!("trial {k} (seed {}): {e}", spec.seed)))?;
    }
    Ok(())
}

/// Trial k's mission config: the campaign's, from the reset start of episode k.
pub fn trial_config(cfg: &GatewayConfig, spec: &Spec, k: u32) -> GatewayConfig {
    let mut c = cfg.clone();
    c.seed = spec.seed;
    c.mission.start = Start::Reset;
    c.mission.episode = k as u64;
    c
}

/// Commands to a campaign and its report as it goes.
#[derive(Clone)]
pub struct CampaignHandle {
    id: String,
    /// Trial 0's handle; every trial's shares its abort and emergency stop.
    root: MissionHandle,
    report: Arc<watch::Sender<Report>>,
    current: Arc<Mutex<MissionHandle>>,
    /// Every trial started so far, in order: their states (and summaries) stay readable
    /// after the next trial has begun.
    started: Arc<Mutex<Vec<MissionHandle>>>,
}

impl CampaignHandle {
    /// This handle, its trials' recording lines also sent to `tx` (see
    /// [`MissionHandle::with_lines`]).
    pub fn with_lines(
        mut self,
        tx: tokio::sync::broadcast::Sender<Arc<serde_json::Value>>,
    ) -> CampaignHandle {
        self.root = self.root.with_lines(tx);
        self.current = Arc::new(Mutex::new(self.root.clone()));
        self.started = Arc::default();
        self
    }

    /// A handle for campaign `id`, its report not yet predicted.
    pub fn new(id: &str, policy: &str, spec: &Spec) -> CampaignHandle {
        let root = MissionHandle::with_id(&report::trial_id(id, 0));
        CampaignHandle {
            id: id.to_string(),
            current: Arc::new(Mutex::new(root.clone())),
            started: Arc::default(),
            root,
            report: Arc::new(
                watch::channel(Report::new(
                    id,
                    policy,
                    spec.seed,
                    spec.vehicle.clone(),
                    spec.trials,
                ))
                .0,
            ),
        }
    }
    pub fn id(&self) -> &str {
        &self.id
    }
    /// The first trial's mission handle: claim the fleet with it
    /// ([`Fleet::begin_mission`]) before [`run`].
    pub fn first_trial(&self) -> &MissionHandle {
        &self.root
    }
    /// The trial flying now (or the last one flown).
    pub fn current_trial(&self) -> MissionHandle {
        self.current
            .lock()
            .unwrap_or_else(|e| e.into_inner())
            .clone()
    }
    /// Every trial started so far (flown, or flying), in trial order.
    pub fn started_trials(&self) -> Vec<MissionHandle> {
        self.started
            .lock()
            .unwrap_or_else(|e| e.into_inner())
            .clone()
    }
    /// Ends the campaign: the trial flying now is aborted (the fleet lands) and no other
    /// starts.
    pub fn abort(&self) {
        self.root.abort();
    }
    pub fn report(&self) -> Report {
        self.report.borrow().clone()
    }
    /// Where the campaign is, without copying its report.
    pub fn status(&self) -> Status {
        self.report.borrow().status
    }
    /// `f` of the report as it is now, without copying it.
    pub fn with_report<T>(&self, f: impl FnOnce(&Report) -> T) -> T {
        f(&self.report.borrow())
    }
    pub fn subscribe(&self) -> watch::Receiver<Report> {
        self.report.subscribe()
    }
    fn update(&self, f: impl FnOnce(&mut Report)) {
        self.report.send_modify(|r| {
            f(r);
            r.recount();
        });
    }
}

/// A pool of its own for one campaign's predictions: a thread per core, each at the
/// background priority, ending when the pool is dropped (with the predictions' job).
fn predictions_pool() -> Result<rayon::ThreadPool, rayon::ThreadPoolBuildError> {
    rayon::ThreadPoolBuilder::new()
        .thread_name(|i| format!("predict-{i}"))
        .start_handler(|_| {
            crate::priority::lower(crate::priority::BACKGROUND_NICE, "a prediction thread")
        })
        .build()
}

/// Flies a campaign on the fleet `slot` claims (with `handle.first_trial()`), after
/// [`check`]. Returns the final report; it never leaves a drone flying: an aborted,
/// failed or emergency-stopped trial ends the campaign, and the fleet lands after the
/// last trial. `on_trial` sees the report after the predictions and after every trial.
pub async fn run(
    mut slot: MissionSlot,
    cfg: GatewayConfig,
    arena: Arc<Arena>,
    policy: Arc<dyn Policy>,
    spec: Spec,
    handle: CampaignHandle,
    on_trial: impl Fn(&Report),
) -> Report {
    let started = Instant::now();
    let fleet: Arc<Fleet> = slot.fleet.clone();
    let path = cfg.recordings_dir.join(format!("{}.json", handle.id));
    handle.update(|r| r.report_path = Some(path.clone()));
    let save = |r: &Report| {
        if let Err(e) = write_report(&path, r) {
            tracing::warn!(path = %path.display(), error = %e, "cannot write the campaign report");
        }
    };
    // The predictions: CPU work, on threads of their own at a low OS priority (a std
    // thread and a pool of its own, not the runtime's: the control loop's inference runs
    // on those, and the runtime's shutdown does not wait for these). An abort, a land, an
    // emergency stop or `[campaign] predict_timeout_s` cancels them (each trial asks
    // before it flies) and never waits for them; the pool's threads end with the job.
    let cancel = Arc::new(std::sync::atomic::AtomicBool::new(false));
    let timeout = Duration::from_secs_f64(cfg.campaign.predict_timeout_s);
    let (tx, predicted) = tokio::sync::oneshot::channel();
    {
        let (policy, arena, cfg, spec) = (policy.clone(), arena.clone(), cfg.clone(), spec.clone());
        let cancel = cancel.clone();
        let job = move || {
            let stop = || cancel.load(std::sync::atomic::Ordering::Relaxed);
            let predict = |model: &VehicleModel| {
                predict_until(
                    policy.as_ref(),
                    &arena,
                    &cfg,
                    spec.seed,
                    spec.trials,
                    model,
                    &stop,
                )
            };
            // The ideal vehicles, then the campaign's model; None once cancelled.
            let both = predict(&VehicleModel::ideal()).and_then(|ideal| {
                Ok::<_, PolicyError>(match ideal {
                    Some(i) => predict(&spec.vehicle)?.map(|l| (i, l)),
                    None => None,
                })
            });
            let _ = tx.send(both);
        };
        let job = move || match predictions_pool() {
            Ok(pool) => pool.install(job),
            Err(e) => {
                tracing::warn!(error = %e, "no pool of its own for the predictions: they run on the shared one");
                crate::priority::lower(crate::priority::BACKGROUND_NICE, "the predictions' thread");
                job()
            }
        };
        if let Err(e) = std::thread::Builder::new()
            .name("predictions".into())
            .spawn(job)
        {
            return finish(
                &handle,
                &fleet,
                started,
                Status::Failed,
                format!("cannot start the predictions: {e}"),
                &save,
            )
            .await;
        }
    }
    let root = handle.root.clone();
    let predicted = tokio::select! {
        p = predicted => p,
        _ = root.stop_requested() => {
            cancel.store(true, std::sync::atomic::Ordering::Relaxed);
            Ok(Ok(None))
        }
        _ = tokio::time::sleep(timeout) => {
            cancel.store(true, std::sync::atomic::Ordering::Relaxed);
            return finish(
                &handle,
                &fleet,
                started,
                Status::Failed,
                format!(
                    "the predictions took longer than [campaign] predict_timeout_s = {} s \
                     (cancelled; nothing flew): a policy that stalls, or too many trials \
                     for this machine",
                    cfg.campaign.predict_timeout_s
                ),
                &save,
            )
            .await;
        }
    };
    match predicted {
        Ok(Ok(Some((ideal, lagged)))) => handle.update(|r| {
            for ((t, i), l) in r.trials.iter_mut().zip(ideal).zip(lagged) {
                t.predicted = Some(Predicted {
                    ideal: i,
                    lagged: l,
                });
            }
            r.status = Status::Flying;
        }),
        // Stopped while predicting: nothing has flown, but whatever is up lands.
        Ok(Ok(None)) => {
            let status = if root.is_estop_requested() {
                Status::EmergencyStopped
            } else {
                Status::Aborted
            };
            return finish(
                &handle,
                &fleet,
                started,
                status,
                "stopped while predicting".into(),
                &save,
            )
            .await;
        }
        // Nothing has flown: the campaign ends here, and says why.
        Ok(Err(e)) => {
            return finish(
                &handle,
                &fleet,
                started,
                Status::Failed,
                format!("{e}"),
                &save,
            )
            .await
        }
        Err(_) => {
            return finish(
                &handle,
                &fleet,
                started,
                Status::Failed,
                "the predictions' thread ended without an answer".into(),
                &save,
            )
            .await
        }
    }
    let report = handle.report();
    save(&report);
    on_trial(&report);
    let mut airborne = false;
    let mut flew = false;
    let mut ended: Option<(Status, EndedBy)> = None;
    for k in 0..spec.trials {
        let trial = if k == 0 {
            handle.root.clone()
        } else {
            handle.root.in_series(&report::trial_id(&handle.id, k))
        };
        if handle.root.is_estop_requested() || handle.root.is_abort_requested() {
            let status = if handle.root.is_estop_requested() {
                Status::EmergencyStopped
            } else {
                Status::Aborted
            };
            ended = Some((
                status,
                EndedBy {
                    trial: k,
                    outcome: "aborted".into(),
                    reason: Some("stopped before the trial".into()),
                },
            ));
            break;
        }
        if k > 0 {
            if let Err(e) = slot.hand_over(&report::trial_id(&handle.id, k), &trial) {
                ended = Some((
                    Status::EmergencyStopped,
                    EndedBy {
                        trial: k,
                        outcome: "aborted".into(),
                        reason: Some(e.to_string()),
                    },
                ));
                break;
            }
        }
        *handle.current.lock().unwrap_or_else(|e| e.into_inner()) = trial.clone();
        handle
            .started
            .lock()
            .unwrap_or_else(|e| e.into_inner())
            .push(trial.clone());
        flew = true;
        let legs = Legs {
            take_off: !airborne,
            land: false,
        };
        let summary = supervise_legs(
            &slot,
            trial_config(&cfg, &spec, k),
            arena.clone(),
            policy.clone(),
            legs,
        )
        .await;
        let state = trial.state();
        airborne = state.phase == crate::gateway::Phase::Hovering;
        let positioning_s = phase_time(&summary.phases, "positioning", "pursuing");
        handle.update(|r| {
            if let Some(t) = r.trials.get_mut(k as usize) {
                t.outcome = Some(summary.outcome.clone());
                t.reason = summary.reason.clone().or(summary.error.clone());
                t.capture_time_s = summary.capture_time_s;
                t.pursuit_steps = Some(summary.pursuit_steps);
                t.positioning_s = positioning_s;
                t.recording = summary.recording.clone();
            }
        });
        let report = handle.report();
        save(&report);
        on_trial(&report);
        if !airborne {
            let status = if summary.emergency_stopped {
                Status::EmergencyStopped
            } else if summary.outcome == "failed" {
                Status::Failed
            } else {
                Status::Aborted
            };
            ended = Some((
                status,
                EndedBy {
                    trial: k,
                    outcome: summary.outcome.clone(),
                    reason: summary.reason.clone().or(summary.error.clone()),
                },
            ));
            break;
        }
    }
    // Whatever is still up lands; after an emergency stop nothing is commanded again.
    let landing = if flew && !airborne {
        // The ending trial landed the fleet itself; its phase says how.
        match handle.current_trial().state().phase {
            crate::gateway::Phase::LandingTimeout => Some("landing_timeout"),
            crate::gateway::Phase::EmergencyStopped => Some("emergency_stopped"),
            _ => land_what_is_up(&handle, &fleet).await.or(Some("landed")),
        }
    } else {
        land_what_is_up(&handle, &fleet).await
    };
    drop(slot);
    let status = match (&ended, landing) {
        (_, Some("emergency_stopped")) => Status::EmergencyStopped,
        (Some((s, _)), _) => *s,
        (None, Some("landing_timeout")) => Status::Failed,
        (None, _) => Status::Completed,
    };
    handle.update(|r| {
        r.status = status;
        r.ended_by = ended.map(|(_, e)| e);
        r.landing = landing.map(String::from);
        r.duration_s = started.elapsed().as_secs_f64();
    });
    let report = handle.report();
    save(&report);
    on_trial(&report);
    report
}

/// Ends a campaign that never flew. Whatever is up (a manual takeoff before it) lands:
/// a campaign never leaves a drone flying.
async fn finish(
    handle: &CampaignHandle,
    fleet: &Fleet,
    started: Instant,
    status: Status,
    why: String,
    save: &impl Fn(&Report),
) -> Report {
    tracing::error!(campaign = handle.id, error = %why, "campaign ended before its first trial");
    let landing = land_what_is_up(handle, fleet).await;
    let status = if landing == Some("emergency_stopped") {
        Status::EmergencyStopped
    } else {
        status
    };
    handle.update(|r| {
        r.status = status;
        r.ended_by = Some(EndedBy {
            trial: 0,
            outcome: if status == Status::Failed {
                "failed"
            } else {
                "aborted"
            }
            .into(),
            reason: Some(why),
        });
        r.landing = landing.map(String::from);
        r.duration_s = started.elapsed().as_secs_f64();
    });
    let r = handle.report();
    save(&r);
    r
}

/// Lands every drone not confirmed down, and says how that ended (`None`: all were down).
/// After an emergency stop nothing is commanded again.
async fn land_what_is_up(handle: &CampaignHandle, fleet: &Fleet) -> Option<&'static str> {
    let estopped = || handle.root.is_estop_requested() || fleet.emergency_stop_latched();
    if estopped() {
        fleet.emergency_stop();
        return Some("emergency_stopped");
    }
    if fleet.commanded().all(|i| fleet.landed(i)) {
        return None;
    }
    handle.update(|r| r.status = Status::Landing);
    fleet.hover_airborne();
    Some(match fleet.land_and_wait(estopped).await {
        Landing::Landed => "landed",
        Landing::TimedOut(_) => "landing_timeout",
        Landing::EmergencyStopped => {
            fleet.emergency_stop();
            "emergency_stopped"
        }
    })
}

/// Seconds from entering phase `from` to entering `to`, if both were entered.
fn phase_time(phases: &[(String, f64)], from: &str, to: &str) -> Option<f64> {
    let at = |name: &str| phases.iter().find(|(p, _)| p == name).map(|(_, t)| *t);
    Some(at(to)? - at(from)?)
}

/// Writes the report whole or not at all (a temporary file renamed over the old one).
fn write_report(path: &Path, report: &Report) -> std::io::Result<()> {
    if let Some(dir) = path.parent() {
        std::fs::create_dir_all(dir)?;
    }
    let tmp: PathBuf = path.with_extension("json.tmp");
    let text = serde_json::to_string_pretty(report).map_err(std::io::Error::other)?;
    std::fs::write(&tmp, text)?;
    std::fs::rename(&tmp, path)
}
