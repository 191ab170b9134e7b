//! Heavy work asked for over HTTP (a counterfactual replay runs a policy over a whole
//! recording, for seconds): one worker thread of its own, at a low OS priority (nice
//! [`NICE`]), with a bounded queue. It never takes the tokio runtime's blocking threads
//! that the control loop's inference runs on, the scheduler gives the CPU to the control
//! loop first, and a flood of requests is answered 503 rather than queued without end.
//!
//! Owns: that thread and its queue. Must not touch: what the work is (the handlers say).

use std::panic::AssertUnwindSafe;
use std::sync::{mpsc, Arc};

use tokio::sync::{OwnedSemaphorePermit, Semaphore};

/// Requests that may wait while one runs; more get [`HeavyError::Busy`].
pub const QUEUE: usize = 2;

/// The worker thread's nice value (the control loop runs at the process's own, 0 usually).
pub const NICE: i32 = crate::priority::BACKGROUND_NICE;

type Job = Box<dyn FnOnce() + Send>;

/// The queue in front of the worker thread, and the tickets of the requests it serves.
pub struct Pool {
    tx: mpsc::SyncSender<Job>,
    /// One per request being served: the one running and those waiting.
    tickets: Arc<Semaphore>,
}

/// A request's place at the pool: its jobs run one after another on the worker thread.
/// The place is given back when the ticket and every job it queued are done (a request
/// whose client went away still holds it until its job has run).
pub struct Ticket {
    tx: mpsc::SyncSender<Job>,
    held: Arc<OwnedSemaphorePermit>,
}

/// Why heavy work was not done.
#[derive(Debug, thiserror::Error)]
pub enum HeavyError {
    #[error(
        "busy: heavy requests (counterfactual replays) run one at a time and {0} are waiting \
         already; try again when one has finished"
    )]
    Busy(usize),
    #[error("the heavy-work thread is not running")]
    Stopped,
    #[error("the heavy work failed (it panicked)")]
    Panicked,
}

impl From<HeavyError> for super::ApiError {
    fn from(e: HeavyError) -> super::ApiError {
        use axum::http::StatusCode;
        match e {
            HeavyError::Busy(_) => {
                super::ApiError::with_code(StatusCode::SERVICE_UNAVAILABLE, "busy", e.to_string())
            }
            HeavyError::Stopped => {
                super::ApiError::new(StatusCode::SERVICE_UNAVAILABLE, e.to_string())
            }
            HeavyError::Panicked => {
                super::ApiError::new(StatusCode::INTERNAL_SERVER_ERROR, e.to_string())
            }
        }
    }
}

impl Pool {
    /// Starts the worker thread, serving one request and `queue` waiting ones.
    pub fn new(queue: usize) -> Pool {
        // Each request has one job queued or running at a time, so the channel holds them
        // all; a ticket's job that outlives its request (the client went away) may make it
        // full, and then the next is refused as busy.
        let (tx, rx) = mpsc::sync_channel::<Job>(queue + 1);
        let spawned = std::thread::Builder::new()
            .name("dacoop-heavy".into())
            .spawn(move || {
                crate::priority::lower(NICE, "the heavy-work thread");
                // Ends when the pool (the sender) is dropped.
                for job in rx {
                    job();
                }
            });
        if let Err(e) = spawned {
            // Every request will get `Stopped` (a 503): the server still serves the rest.
            tracing::error!(error = %e, "cannot start the heavy-work thread");
        }
        Pool {
            tx,
            tickets: Arc::new(Semaphore::new(queue + 1)),
        }
    }

    /// A place for one request, or [`HeavyError::Busy`] at once when one runs and
    /// `queue` wait already.
    pub fn ticket(&self) -> Result<Ticket, HeavyError> {
        let held = self
            .tickets
            .clone()
            .try_acquire_owned()
            .map_err(|_| HeavyError::Busy(QUEUE))?;
        Ok(Ticket {
            tx: self.tx.clone(),
            held: Arc::new(held),
        })
    }
}

impl Ticket {
    /// Queues `f` on the worker thread; the returned future resolves to its result.
    pub fn run<T: Send + 'static>(
        &self,
        f: impl FnOnce() -> T + Send + 'static,
    ) -> Result<impl std::future::Future<Output = Result<T, HeavyError>>, HeavyError> {
        let (tx, rx) = tokio::sync::oneshot::channel();
        let held = self.held.clone();
        let job: Job = Box::new(move || {
            let _ = tx.send(std::panic::catch_unwind(AssertUnwindSafe(f)));
            drop(held);
        });
        self.tx.try_send(job).map_err(|e| match e {
            mpsc::TrySendError::Full(_) => HeavyError::Busy(QUEUE),
            mpsc::TrySendError::Disconnected(_) => HeavyError::Stopped,
        })?;
        Ok(async move {
            match rx.await {
                Ok(Ok(v)) => Ok(v),
                Ok(Err(_)) => Err(HeavyError::Panicked),
                Err(_) => Err(HeavyError::Stopped),
            }
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::time::Duration;

    #[tokio::test]
    async fn one_runs_the_queue_waits_and_beyond_it_the_answer_is_busy() {
        let pool = Pool::new(1);
        let (started_tx, started) = mpsc::channel();
        let (gate_tx, gate) = mpsc::channel::<()>();
        let a = pool.ticket().expect("a place for the first");
        let first = a
            .run(move || {
                started_tx.send(()).unwrap();
                let _ = gate.recv_timeout(Duration::from_secs(30));
                1
            })
            .unwrap();
        started
            .recv_timeout(Duration::from_secs(30))
            .expect("the first job runs");
        // The worker is busy: one more waits, the next is refused at once.
        let b = pool.ticket().expect("room for one waiting");
        let second = b.run(|| 2).unwrap();
        let Err(busy) = pool.ticket() else {
            panic!("the queue is bounded, and a third was given a place");
        };
        let e = super::super::ApiError::from(busy);
        assert_eq!((e.status.as_u16(), e.code), (503, "busy"));
        assert!(e.message.contains("one at a time"), "{}", e.message);
        gate_tx.send(()).unwrap();
        assert_eq!(first.await.unwrap(), 1);
        // A ticket's second job (a request's next step) still fits.
        assert_eq!(a.run(|| 11).unwrap().await.unwrap(), 11);
        assert_eq!(second.await.unwrap(), 2);
        assert!(pool.ticket().is_err(), "both places are held until dropped");
        drop((a, b));
        // Room again.
        let c = pool.ticket().expect("places are given back");
        assert_eq!(c.run(|| 4).unwrap().await.unwrap(), 4);
    }

    #[tokio::test]
    async fn a_place_is_held_until_its_job_has_run_even_if_the_request_went_away() {
        let pool = Pool::new(0);
        let (gate_tx, gate) = mpsc::channel::<()>();
        let t = pool.ticket().unwrap();
        let job = t
            .run(move || {
                let _ = gate.recv_timeout(Duration::from_secs(30));
            })
            .unwrap();
        drop((t, job));
        assert!(pool.ticket().is_err(), "its job still runs");
        gate_tx.send(()).unwrap();
        let end = std::time::Instant::now() + Duration::from_secs(30);
        while pool.ticket().is_err() {
            assert!(
                std::time::Instant::now() < end,
                "the place was never given back"
            );
            tokio::time::sleep(Duration::from_millis(5)).await;
        }
    }

    #[tokio::test]
    async fn the_worker_runs_at_a_low_priority_and_survives_a_panic() {
        let pool = Pool::new(1);
        let t = pool.ticket().unwrap();
        let nice = t.run(crate::priority::thread_nice).unwrap().await.unwrap();
        assert!(nice >= NICE, "the worker runs at nice {nice}");
        assert!(
            crate::priority::thread_nice() < NICE || nice == crate::priority::thread_nice(),
            "only the worker is lowered"
        );
        let boom = t.run(|| panic!("a bad recording")).unwrap().await;
        assert!(matches!(boom, Err(HeavyError::Panicked)));
        assert_eq!(t.run(|| 5).unwrap().await.unwrap(), 5);
    }
}
