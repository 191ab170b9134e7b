//! Each tick, before anything is sent: the vehicles' own word and the gateway's own clock.
//!
//! A drone the mission flies whose vehicle says it is no longer the gateway's (a
//! failsafe, a disarm, a landing of its own, its safety pilot's takeover: see
//! [`crate::link::Takeover`]) is lost to the mission: it leaves the flying set at once
//! (the fleet sends it nothing more), and the mission ends `vehicle_lost` and lands the
//! rest, or with `[safety] on_vehicle_lost = "continue"` flies on without it while a
//! pursuer is still the gateway's. A tick that runs more than `[safety] stall_periods`
//! control periods late (the gateway froze) ends the mission `gateway_stalled`: the links
//! read every vehicle afresh before they send anything (see [`crate::link::STALL`]), and
//! what is still the gateway's lands.

use std::time::Duration;

use serde_json::json;

use super::{Flight, MissionError};
use crate::gateway::config::{OnVehicleLost, Role};
use crate::gateway::Phase;

/// The outcomes that end a mission for the vehicles' or the gateway's own reasons: the
/// fleet lands, whatever the mission's legs (a campaign does not go on to its next trial).
pub(super) const EARLY_ENDS: [&str; 2] = ["vehicle_lost", "gateway_stalled"];

impl Flight {
    /// Takes every flying drone that is lost to the mission out of the flying set, with
    /// its event. Returns whether the mission stops: it does unless `may_continue` (the
    /// pursuit; a takeoff or a positioning without its whole team cannot start one) and
    /// `on_vehicle_lost = "continue"` and a pursuer is still the gateway's.
    pub(super) fn vehicles_hold(&mut self, may_continue: bool) -> Result<bool, MissionError> {
        let lost: Vec<_> = self
            .flying
            .iter()
            .filter_map(|&i| Some((i, self.fleet.lost_at(i)?)))
            .collect();
        if lost.is_empty() {
            return Ok(false);
        }
        for (i, t) in lost {
            self.flying.retain(|&j| j != i);
            let name = self.members[i].name.clone();
            self.members[i].status = format!("lost: {}", t.reason);
            tracing::error!(drone = %name, reason = %t.reason, words = %t.words,
                "lost to the mission");
            self.event(
                "vehicle_lost",
                json!({"drone": name, "kind": t.kind, "reason": t.reason, "words": t.words,
                       "on_vehicle_lost": self.cfg.safety.on_vehicle_lost}),
            )?;
            self.lost
                .push(format!("{name}: {} ({})", t.reason, t.words));
        }
        let pursuer_left = self
            .flying
            .iter()
            .any(|&i| self.members[i].role == Role::Pursuer);
        if may_continue
            && self.cfg.safety.on_vehicle_lost == OnVehicleLost::Continue
            && pursuer_left
        {
            tracing::warn!("on_vehicle_lost = \"continue\": the mission flies on without it");
            return Ok(false);
        }
        let reason = format!("lost to the mission: {}", self.lost.join("; "));
        self.end_early("vehicle_lost", reason);
        Ok(true)
    }

    /// Whether a tick `late` behind its time means the gateway stalled; if so the
    /// mission ends `gateway_stalled`.
    pub(super) fn stalled(&mut self, late: Duration) -> Result<bool, MissionError> {
        if late <= self.cfg.stall_limit() {
            return Ok(false);
        }
        let reason = format!(
            "the gateway stalled for {:.1} s (over [safety] stall_periods, {} control \
             periods): the vehicles may have acted on their own; landing what is still \
             the gateway's",
            late.as_secs_f64(),
            self.cfg.safety.stall_periods
        );
        tracing::error!(%reason);
        self.event("gateway_stalled", json!({"gap_s": late.as_secs_f64()}))?;
        self.end_early("gateway_stalled", reason);
        Ok(true)
    }

    fn end_early(&mut self, outcome: &str, reason: String) {
        self.outcome = Some(outcome.into());
        self.handle.set_phase(Phase::Aborted, &reason);
        self.reason = Some(reason);
    }
}
