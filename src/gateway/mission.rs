//! The mission state machine: idle → connecting → ready → taking off → [positioning, when
//! the mission has a start other than `current`] → pursuing →
//! captured | timeout | collision | aborted → landing → landed. A mission that fails (an
//! error or a panic anywhere in it) goes from wherever it is to landing and ends `failed`;
//! a landing the drones do not confirm in time ends `landing_timeout`; emergency stop from
//! every state. A campaign's trials start in the air (ready → positioning, no takeoff) and
//! end with the fleet hovering (captured | timeout | collision → hovering) for the next
//! trial; an aborted or failed trial lands as a mission does. The terminal phases are
//! `landed`, `hovering`, `failed`, `landing_timeout` and `emergency_stopped`.

use std::sync::Arc;

use serde::Serialize;

use super::MissionSummary;
use crate::pursuit::Outcome;

/// Where a mission is.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Default)]
#[serde(rename_all = "snake_case")]
pub enum Phase {
    #[default]
    Idle,
    Connecting,
    Ready,
    TakingOff,
    /// Flying every drone to its mission start (`[mission] start`), before the pursuit.
    Positioning,
    Pursuing,
    Captured,
    Timeout,
    Collision,
    Aborted,
    Landing,
    Landed,
    /// A campaign trial is over and the fleet hovers, ready for the next trial.
    Hovering,
    /// The mission failed (its error is in the summary) and the fleet has landed.
    Failed,
    /// The fleet was told to land and did not confirm it in time: the operator must check.
    LandingTimeout,
    EmergencyStopped,
}

impl Phase {
    /// The phase a pursuit outcome leads to.
    pub fn from_outcome(o: Outcome) -> Phase {
        match o {
            Outcome::Captured => Phase::Captured,
            Outcome::Timeout => Phase::Timeout,
            Outcome::Collision => Phase::Collision,
        }
    }

    /// Whether the mission is over in this phase (nothing follows it).
    pub fn is_terminal(self) -> bool {
        matches!(
            self,
            Phase::Landed
                | Phase::Hovering
                | Phase::Failed
                | Phase::LandingTimeout
                | Phase::EmergencyStopped
        )
    }

    /// Whether `self → next` is a transition of the machine.
    pub fn allows(self, next: Phase) -> bool {
        use Phase::*;
        if next == EmergencyStopped {
            return self != EmergencyStopped;
        }
        matches!(
            (self, next),
            (Idle, Connecting)
                | (Connecting, Ready | Aborted)
                | (Ready, TakingOff | Aborted)
                // A campaign trial after the first: the fleet is already in the air.
                | (Ready, Positioning)
                | (TakingOff, Positioning | Pursuing | Aborted)
                | (Positioning, Pursuing | Aborted)
                | (Pursuing, Captured | Timeout | Collision | Aborted)
                // A failure lands the fleet from wherever the mission is.
                | (Connecting | Ready | TakingOff | Positioning | Pursuing, Landing)
                | (Captured | Timeout | Collision | Aborted, Landing)
                | (Captured | Timeout | Collision, Hovering)
                | (Landing, Landed | Failed | LandingTimeout)
        )
    }
}

/// The phase and its history (phase name, seconds since the mission started).
/// The name serde gives a unit variant (`Phase::TakingOff` → `taking_off`), as the API and
/// the recordings spell it.
pub fn serde_name<T: Serialize>(v: T) -> String {
    serde_json::to_value(v)
        .ok()
        .and_then(|v| v.as_str().map(String::from))
        .unwrap_or_default()
}

/// Where a mission is, and once it is over, how it ended: a terminal phase is only ever
/// entered together with the mission's summary ([`MissionState::ended`]), so that whoever
/// reads the state (the API, a campaign) never sees a mission over without its outcome.
#[derive(Debug, Clone, Serialize, Default)]
pub struct MissionState {
    pub phase: Phase,
    pub reason: String,
    pub history: Vec<(String, f64)>,
    /// The summary, from the update that entered the terminal phase on.
    #[serde(skip)]
    pub summary: Option<Arc<MissionSummary>>,
    #[serde(skip)]
    started: Option<std::time::Instant>,
}

impl MissionState {
    /// Moves to `phase` if the machine allows it (ignored otherwise, and logged). A
    /// terminal phase is refused here: it comes with the summary, by [`Self::ended`].
    pub fn enter(&mut self, phase: Phase, why: &str) {
        if phase.is_terminal() {
            tracing::error!(to = ?phase, "a terminal phase entered without its summary: refused");
            return;
        }
        self.step(phase, why);
    }

    fn step(&mut self, phase: Phase, why: &str) -> bool {
        if !self.phase.allows(phase) {
            tracing::warn!(from = ?self.phase, to = ?phase, "mission transition refused");
            return false;
        }
        let t0 = *self.started.get_or_insert_with(std::time::Instant::now);
        self.phase = phase;
        self.reason = why.to_string();
        self.history
            .push((serde_name(phase), t0.elapsed().as_secs_f64()));
        true
    }

    /// The state once the mission has ended in the terminal `phase` with `summary`: the
    /// phase entered (if the machine allows it; a mission already over keeps its phase)
    /// and the summary set together, the summary's `phases` made the history with that
    /// last entry.
    pub fn ended(&self, phase: Phase, why: &str, summary: &mut MissionSummary) -> MissionState {
        let mut next = self.clone();
        if phase.is_terminal() {
            next.step(phase, why);
        } else {
            tracing::error!(to = ?phase, "a mission cannot end in a phase that is not terminal");
        }
        summary.phases = next.history.clone();
        next.summary = Some(Arc::new(summary.clone()));
        next
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn summary(outcome: &str) -> MissionSummary {
        MissionSummary {
            outcome: outcome.into(),
            ..MissionSummary::default()
        }
    }

    #[test]
    fn a_terminal_phase_is_entered_only_with_its_summary() {
        let mut s = MissionState::default();
        for p in [
            Phase::Connecting,
            Phase::Ready,
            Phase::TakingOff,
            Phase::Pursuing,
        ] {
            s.enter(p, "");
        }
        s.enter(Phase::Captured, "captured");
        s.enter(Phase::Landing, "land");
        // The runner cannot publish `landed` on its own: its summary is not there yet.
        s.enter(Phase::Landed, "landed");
        assert_eq!(s.phase, Phase::Landing);
        assert!(s.summary.is_none());
        let mut sum = summary("captured");
        let ended = s.ended(Phase::Landed, "landed", &mut sum);
        assert_eq!(ended.phase, Phase::Landed);
        let stored = ended
            .summary
            .as_deref()
            .expect("the summary comes with the phase");
        assert_eq!(stored.outcome, "captured");
        // The summary's history is the state's, its last entry the terminal phase.
        assert_eq!(stored.phases, ended.history);
        assert_eq!(sum.phases, ended.history);
        assert_eq!(ended.history.last().map(|h| h.0.as_str()), Some("landed"));
        // The state it was made from is untouched until it is published.
        assert_eq!(s.phase, Phase::Landing);
        // A phase that is not terminal does not end a mission.
        let mut sum = summary("aborted");
        let not = s.ended(Phase::Pursuing, "x", &mut sum);
        assert_eq!(not.phase, Phase::Landing);
    }

    #[test]
    fn every_state_a_watcher_sees_has_its_outcome_once_terminal() {
        // What the API reads: the published states, in order, as a subscriber sees them.
        let h = crate::gateway::MissionHandle::new();
        let mut rx = h.subscribe();
        let mut seen = Vec::new();
        for p in [
            Phase::Connecting,
            Phase::Ready,
            Phase::TakingOff,
            Phase::Pursuing,
            Phase::Timeout,
            Phase::Landing,
        ] {
            h.set_phase(p, "");
            seen.push(rx.borrow_and_update().clone());
        }
        let mut sum = summary("timeout");
        h.publish_end(h.state().ended(Phase::Landed, "landed", &mut sum));
        seen.push(rx.borrow_and_update().clone());
        for st in &seen {
            assert_eq!(
                st.phase.is_terminal(),
                st.summary.is_some(),
                "{:?}",
                st.phase
            );
        }
        assert_eq!(seen.last().unwrap().phase, Phase::Landed);
    }

    #[test]
    fn the_happy_path_and_emergency_stop_from_everywhere() {
        let mut s = MissionState::default();
        for p in [
            Phase::Connecting,
            Phase::Ready,
            Phase::TakingOff,
            Phase::Pursuing,
            Phase::Captured,
            Phase::Landing,
        ] {
            s.enter(p, "");
            assert_eq!(s.phase, p);
        }
        s = s.ended(Phase::Landed, "", &mut summary("captured"));
        assert_eq!(s.phase, Phase::Landed);
        use Phase::*;
        for p in [
            Idle,
            Connecting,
            Ready,
            TakingOff,
            Positioning,
            Pursuing,
            Captured,
            Timeout,
            Collision,
            Aborted,
            Landing,
            Landed,
            Hovering,
            Failed,
            LandingTimeout,
        ] {
            assert!(p.allows(EmergencyStopped), "{p:?}");
        }
        for p in [Landed, Hovering, Failed, LandingTimeout, EmergencyStopped] {
            assert!(p.is_terminal());
            assert!(!p.allows(Landing), "{p:?} is terminal");
        }
        for p in [Connecting, Ready, TakingOff, Positioning, Pursuing] {
            assert!(p.allows(Landing), "a failure in {p:?} lands the fleet");
        }
        assert!(
            !EmergencyStopped.allows(Landing),
            "nothing leaves an emergency stop"
        );
        assert!(!Idle.allows(Pursuing));
        assert!(TakingOff.allows(Positioning) && Positioning.allows(Pursuing));
        assert!(
            Positioning.allows(Aborted),
            "an abort while positioning lands the fleet"
        );
        assert!(
            !Positioning.allows(Captured),
            "no outcome before the pursuit"
        );
        assert!(!Pursuing.allows(Landed), "landing comes first");
        // A campaign trial: from the air to the air.
        assert!(Ready.allows(Positioning) && !Ready.allows(Pursuing));
        for p in [Captured, Timeout, Collision] {
            assert!(p.allows(Hovering), "{p:?}");
        }
        assert!(
            !Aborted.allows(Hovering) && !Pursuing.allows(Hovering),
            "only an outcome hovers for the next trial; an abort lands"
        );
        let mut s = MissionState::default();
        s.enter(Phase::Pursuing, "skip");
        assert_eq!(
            s.phase,
            Phase::Idle,
            "refused transitions leave the state alone"
        );
    }
}
