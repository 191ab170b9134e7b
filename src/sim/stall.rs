//! A policy that stalls on purpose, for `serve --sim`'s fault injection: it decides as the
//! policy it wraps until its switch is on, then every decision blocks until the switch is
//! off again, as a hung inference or a starved CPU would. What it tests is the gateway's
//! own handling of a decision that does not come (its deadline, and every command while
//! one is late); the policy inside is the real one.

use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::time::Duration;

use crate::policy::{Decisions, Policy, PolicyError, Runner};

/// The switch: on, every decision of every [`Stallable`] sharing it blocks.
#[derive(Debug, Default)]
pub struct Stall(AtomicBool);

impl Stall {
    pub fn new() -> Arc<Stall> {
        Arc::new(Stall::default())
    }
    pub fn set(&self, on: bool) {
        self.0.store(on, Ordering::SeqCst);
    }
    pub fn is_on(&self) -> bool {
        self.0.load(Ordering::SeqCst)
    }
}

/// `inner`, stalled while `stall` is on.
pub struct Stallable {
    pub inner: Arc<dyn Policy>,
    pub stall: Arc<Stall>,
}

impl Policy for Stallable {
    fn describe(&self) -> String {
        self.inner.describe()
    }
    fn picks_headings(&self) -> bool {
        self.inner.picks_headings()
    }
    fn runner(&self, k: usize) -> Result<Box<dyn Runner>, PolicyError> {
        Ok(Box::new(StallableRunner {
            inner: self.inner.runner(k)?,
            stall: self.stall.clone(),
        }))
    }
}

struct StallableRunner {
    inner: Box<dyn Runner>,
    stall: Arc<Stall>,
}

impl Runner for StallableRunner {
    fn decide(&mut self, obs: &[f32], out: &mut Decisions) -> Result<(), PolicyError> {
        while self.stall.is_on() {
            std::thread::sleep(Duration::from_millis(10));
        }
        self.inner.decide(obs, out)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_stalled_decision_waits_for_the_switch_and_then_decides_as_the_inner_policy() {
        let inner = crate::policy::from_spec("apf", 4000.0 / 7.0, 1e7, false).unwrap();
        let stall = Stall::new();
        let p = Stallable {
            inner: inner.clone(),
            stall: stall.clone(),
        };
        let obs = vec![0.5f32; 5 + 2 * 2];
        let mut want = Decisions::default();
        inner.runner(2).unwrap().decide(&obs, &mut want).unwrap();
        stall.set(true);
        let mut r = p.runner(2).unwrap();
        let (tx, rx) = std::sync::mpsc::channel();
        let t = std::thread::spawn(move || {
            let mut got = Decisions::default();
            r.decide(&obs, &mut got).unwrap();
            tx.send(got).unwrap();
        });
        assert!(
            rx.recv_timeout(Duration::from_millis(200)).is_err(),
            "no decision while stalled"
        );
        stall.set(false);
        let got = rx
            .recv_timeout(Duration::from_secs(5))
            .expect("decided once released");
        t.join().unwrap();
        assert_eq!(format!("{got:?}"), format!("{want:?}"));
    }
}
