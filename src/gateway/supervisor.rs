//! The mission supervisor: runs a mission's flight as a task of its own and, whatever it
//! does — returns an error (recording, policy, setup) or panics — lands the fleet.
//!
//! Owns: the fail-safe path (hover, land, wait for every drone to confirm) and the
//! `failed` summary. Must not touch: the mission's phases (`runner`), HTTP.

use std::io::Write;
use std::sync::Arc;
use std::time::{Duration, Instant};

use serde_json::json;

use super::config::GatewayConfig;
use super::fleet::{Fleet, Landing, MissionSlot};
use super::runner::{self, Legs, MissionError};
use super::{DroneStats, GatewayError, MissionHandle, MissionSummary, Phase};
use crate::arena::Arena;
use crate::policy::Policy;

/// How much longer than its hover and the land timeout a stopped flight may take to end
/// before the supervisor takes over.
const STOPPED_GRACE: Duration = Duration::from_secs(2);

/// Flies one mission with a connected fleet: claims it (refused while an emergency stop or
/// a landing hold is latched, or another mission flies), then [`supervise`]s the flight.
/// `cfg` must name the same drones as the fleet's. Errors only when the mission could not
/// start; a mission that started always returns its summary (`failed` if it failed).
pub async fn fly_mission(
    fleet: &Arc<Fleet>,
    cfg: &GatewayConfig,
    arena: Arc<Arena>,
    policy: Arc<dyn Policy>,
    handle: MissionHandle,
) -> Result<MissionSummary, GatewayError> {
    let handle = match handle.id() {
        Some(_) => handle,
        None => MissionHandle {
            id: Some(format!("mission-{}", stamp())),
            ..handle
        },
    };
    let id = handle.id().unwrap_or_default().to_string();
    let slot = fleet.begin_mission(&id, &handle)?;
    Ok(supervise(slot, cfg.clone(), arena, policy).await)
}

/// [`supervise`]s the mission, then releases the claim.
pub async fn supervise(
    slot: MissionSlot,
    cfg: GatewayConfig,
    arena: Arc<Arena>,
    policy: Arc<dyn Policy>,
) -> MissionSummary {
    let summary = supervise_legs(&slot, cfg, arena, policy, Legs::MISSION).await;
    drop(slot);
    summary
}

/// Flies the claimed mission (its `legs`: whether it takes off, whether it lands after an
/// outcome) and lands the fleet whatever goes wrong in it: an error or a panic in the
/// flight makes every airborne drone hover, then land, and the mission ends `failed` (or
/// `landing_timeout` if the landing is not confirmed), with the error in its summary, its
/// recording and the log. The claim stays held.
pub async fn supervise_legs(
    slot: &MissionSlot,
    cfg: GatewayConfig,
    arena: Arc<Arena>,
    policy: Arc<dyn Policy>,
    legs: Legs,
) -> MissionSummary {
    let started = Instant::now();
    let (fleet, handle, id) = (slot.fleet.clone(), slot.handle.clone(), slot.id.clone());
    let flight = tokio::spawn(runner::fly(
        fleet.clone(),
        cfg.clone(),
        arena,
        policy,
        handle.clone(),
        id.clone(),
        legs,
    ));
    // A stopped flight (abort, land, shutdown, emergency stop) lands within its hover
    // second and the land timeout; one that has not ended well after that is stuck
    // somewhere no deadline reached, and the supervisor lands the fleet itself.
    let bound =
        Duration::from_secs(1) + Duration::from_secs_f64(cfg.safety.land_timeout_s) + STOPPED_GRACE;
    let stuck = async {
        handle.stop_requested().await;
        tokio::time::sleep(bound).await;
    };
    let abort = flight.abort_handle();
    let result = tokio::select! {
        r = flight => match r {
            Ok(r) => r,
            Err(e) => Err(MissionError::Panic(runner::join_message(e))),
        },
        _ = stuck => {
            abort.abort();
            Err(MissionError::Setup(format!(
                "the flight did not end within {:.0} s of the stop: the supervisor lands the fleet",
                bound.as_secs_f64()
            )))
        }
    };
    match result {
        Ok(s) => s,
        Err(e) => fail_safe(&fleet, &cfg, &handle, &id, e, started).await,
    }
}

/// The fail-safe: whatever the flight left, every airborne drone hovers, then lands.
async fn fail_safe(
    fleet: &Fleet,
    cfg: &GatewayConfig,
    handle: &MissionHandle,
    id: &str,
    error: MissionError,
    started: Instant,
) -> MissionSummary {
    let error = error.to_string();
    tracing::error!(mission = id, %error, "mission failed: the fleet hovers, then lands");
    let stopped = || handle.is_estopped() || fleet.emergency_stop_latched();
    // The terminal phase is published with the summary, below.
    let (phase, why) = if stopped() {
        fleet.emergency_stop();
        (Phase::EmergencyStopped, "emergency stop".to_string())
    } else {
        handle.set_phase(Phase::Landing, &format!("failed: {error}"));
        fleet.hover_airborne();
        let until = Instant::now() + Duration::from_secs(1);
        while Instant::now() < until && !stopped() {
            tokio::time::sleep(Duration::from_millis(20)).await;
        }
        match fleet.land_and_wait(stopped).await {
            Landing::Landed => (Phase::Failed, error.clone()),
            Landing::TimedOut(up) => (
                Phase::LandingTimeout,
                format!("{error}; not confirmed down: {}", up.join(", ")),
            ),
            Landing::EmergencyStopped => {
                fleet.emergency_stop();
                (Phase::EmergencyStopped, "emergency stop".to_string())
            }
        }
    };
    let recording = cfg.recordings_dir.join(format!("{id}.jsonl"));
    let mut summary = MissionSummary {
        outcome: "failed".into(),
        reason: Some(error.clone()),
        duration_s: started.elapsed().as_secs_f64(),
        capture_time_s: None,
        pursuit_steps: 0,
        emergency_stopped: handle.is_estopped() || fleet.emergency_stop_latched(),
        drones: (0..fleet.names().len())
            .map(|i| DroneStats {
                name: fleet.names()[i].clone(),
                role: fleet.role(i).unwrap_or(super::config::Role::Pursuer),
                link: fleet.link_at(i).map(|l| l.telemetry()),
                distance_m: 0.0,
                min_evader_distance_m: None,
                pose_updates: 0,
                max_pose_gap_ms: 0.0,
                final_status: if fleet.landed(i) {
                    "landed"
                } else {
                    "airborne"
                }
                .into(),
            })
            .collect(),
        mocap: fleet.board.frames().2,
        recording: recording.is_file().then(|| recording.clone()),
        loop_latency_p50_ms: None,
        loop_latency_p99_ms: None,
        phases: Vec::new(),
        error: Some(error),
    };
    let ended = handle.state().ended(phase, &why, &mut summary);
    // The recording may be what failed: try once to close it with the failure, and say so
    // in the log if that fails too.
    if let Err(e) = append(&recording, &summary) {
        tracing::warn!(path = %recording.display(), error = %e, "the recording is broken");
    }
    handle.publish_end(ended);
    summary
}

fn append(path: &std::path::Path, summary: &MissionSummary) -> std::io::Result<()> {
    // Only a regular file: opening anything else (a FIFO) may block.
    if !path.is_file() {
        return Err(std::io::Error::other("not a regular file"));
    }
    let mut f = std::fs::OpenOptions::new().append(true).open(path)?;
    let event = json!({"kind": "event", "event": "failed", "detail": {"error": summary.error}});
    let last = json!({"kind": "summary", "summary": summary});
    writeln!(f, "\n{event}\n{last}")?;
    f.flush()
}

/// A sortable UTC time stamp for ids (no date crate needed).
fn stamp() -> String {
    let now = std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .unwrap_or_default();
    format!("{}-{:03}", now.as_secs(), now.subsec_millis())
}
