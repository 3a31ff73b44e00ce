//! Worker threads that PID 1 keeps alive: a worker that panics or returns is
//! restarted after a growing delay; one that keeps failing is given up on,
//! which PID 1 treats as an unrecoverable state (log, then reboot).

use std::collections::VecDeque;
use std::sync::Arc;
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

/// How often a worker may fail before the supervisor gives up.
#[derive(Clone, Copy, Debug)]
pub struct RestartPolicy {
    /// Failures allowed within `window`; one more means give up.
    pub max_failures: usize,
    /// The period over which failures are counted.
    pub window: Duration,
    /// Delay before the first restart; doubled for every further failure in the window.
    pub first_delay: Duration,
    /// Upper bound of the delay.
    pub max_delay: Duration,
}

impl Default for RestartPolicy {
    fn default() -> Self {
        Self {
            max_failures: 5,
            window: Duration::from_secs(60),
            first_delay: Duration::from_millis(500),
            max_delay: Duration::from_secs(8),
        }
    }
}

/// What to do after a failure.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Verdict {
    /// Start the worker again after this delay.
    RestartAfter(Duration),
    /// Too many failures: the state is unrecoverable.
    GiveUp,
}

/// The recent failures of one worker.
#[derive(Debug, Default)]
pub struct FailureHistory {
    failures: VecDeque<Instant>,
}

impl FailureHistory {
    /// Records a failure at `now` and decides what to do.
    pub fn record(&mut self, now: Instant, policy: &RestartPolicy) -> Verdict {
        while self
            .failures
            .front()
            .is_some_and(|&t| now.duration_since(t) > policy.window)
        {
            self.failures.pop_front();
        }
        self.failures.push_back(now);
        let count = self.failures.len();
        if count > policy.max_failures {
            return Verdict::GiveUp;
        }
        let doublings = u32::try_from(count - 1).unwrap_or(u32::MAX).min(16);
        let delay = policy.first_delay.saturating_mul(1 << doublings);
        Verdict::RestartAfter(delay.min(policy.max_delay))
    }
}

/// A worker's body: runs until it fails (`Err`), panics, or is told to stop.
pub type WorkerBody = Arc<dyn Fn() -> Result<(), String> + Send + Sync>;

/// Something that happened to a worker, for the log.
#[derive(Debug, PartialEq, Eq)]
pub enum Event {
    /// The worker ended; `reason` says how (error text, panic message, or "returned").
    Ended {
        worker: String,
        reason: String,
        verdict: Verdict,
    },
    /// The worker was started again.
    Restarted { worker: String },
}

struct Worker {
    name: String,
    body: WorkerBody,
    thread: Option<JoinHandle<Result<(), String>>>,
    history: FailureHistory,
    restart_at: Option<Instant>,
    given_up: bool,
}

/// Keeps a set of worker threads running.
pub struct Supervisor {
    policy: RestartPolicy,
    workers: Vec<Worker>,
}

/// The message of a panic payload.
fn panic_message(payload: &(dyn std::any::Any + Send)) -> String {
    if let Some(text) = payload.downcast_ref::<&str>() {
        format!("panicked: {text}")
    } else if let Some(text) = payload.downcast_ref::<String>() {
        format!("panicked: {text}")
    } else {
        "panicked".to_string()
    }
}

impl Supervisor {
    /// A supervisor with no workers yet.
    pub fn new(policy: RestartPolicy) -> Self {
        Self {
            policy,
            workers: Vec::new(),
        }
    }

    /// Starts `body` in a thread named `name`.
    pub fn spawn(&mut self, name: &str, body: WorkerBody) -> std::io::Result<()> {
        let thread = start(name, &body)?;
        self.workers.push(Worker {
            name: name.to_string(),
            body,
            thread: Some(thread),
            history: FailureHistory::default(),
            restart_at: None,
            given_up: false,
        });
        Ok(())
    }

    /// Checks every worker: collects ended ones and restarts those whose delay has passed.
    pub fn poll(&mut self, now: Instant) -> Vec<Event> {
        let mut events = Vec::new();
        for worker in &mut self.workers {
            if worker.thread.as_ref().is_some_and(JoinHandle::is_finished) {
                let reason = match worker.thread.take().map(JoinHandle::join) {
                    Some(Ok(Ok(()))) => "returned".to_string(),
                    Some(Ok(Err(error))) => error,
                    Some(Err(payload)) => panic_message(payload.as_ref()),
                    None => "lost".to_string(),
                };
                let verdict = worker.history.record(now, &self.policy);
                match verdict {
                    Verdict::RestartAfter(delay) => worker.restart_at = Some(now + delay),
                    Verdict::GiveUp => worker.given_up = true,
                }
                events.push(Event::Ended {
                    worker: worker.name.clone(),
                    reason,
                    verdict,
                });
            }
            if worker.restart_at.is_some_and(|at| now >= at) {
                match start(&worker.name, &worker.body) {
                    Ok(thread) => {
                        worker.thread = Some(thread);
                        worker.restart_at = None;
                        events.push(Event::Restarted {
                            worker: worker.name.clone(),
                        });
                    }
                    Err(error) => {
                        let verdict = worker.history.record(now, &self.policy);
                        match verdict {
                            Verdict::RestartAfter(delay) => worker.restart_at = Some(now + delay),
                            Verdict::GiveUp => {
                                worker.restart_at = None;
                                worker.given_up = true;
                            }
                        }
                        let reason = format!("could not start thread: {error}");
                        events.push(Event::Ended {
                            worker: worker.name.clone(),
                            reason,
                            verdict,
                        });
                    }
                }
            }
        }
        events
    }

    /// Whether some worker has failed too often.
    pub fn gave_up(&self) -> bool {
        self.workers.iter().any(|w| w.given_up)
    }

    /// Waits up to `timeout` for every running worker to end (after they were told to stop).
    pub fn join_all(&mut self, timeout: Duration) -> bool {
        let deadline = Instant::now() + timeout;
        loop {
            let running = self
                .workers
                .iter()
                .filter(|w| w.thread.as_ref().is_some_and(|t| !t.is_finished()))
                .count();
            if running == 0 {
                return true;
            }
            if Instant::now() >= deadline {
                return false;
            }
            std::thread::sleep(Duration::from_millis(20));
        }
    }
}

fn start(name: &str, body: &WorkerBody) -> std::io::Result<JoinHandle<Result<(), String>>> {
    let body = Arc::clone(body);
    std::thread::Builder::new()
        .name(name.to_string())
        .spawn(move || body())
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::sync::atomic::{AtomicUsize, Ordering};

    fn quick_policy() -> RestartPolicy {
        RestartPolicy {
            max_failures: 3,
            window: Duration::from_secs(10),
            first_delay: Duration::from_millis(1),
            max_delay: Duration::from_millis(4),
        }
    }

    #[test]
    fn delays_double_up_to_the_bound_then_give_up() {
        let policy = quick_policy();
        let mut history = FailureHistory::default();
        let t0 = Instant::now();
        let verdicts: Vec<_> = (0..4)
            .map(|i| history.record(t0 + Duration::from_millis(i), &policy))
            .collect();
        let ms = Duration::from_millis;
        assert_eq!(
            verdicts,
            [
                Verdict::RestartAfter(ms(1)),
                Verdict::RestartAfter(ms(2)),
                Verdict::RestartAfter(ms(4)),
                Verdict::GiveUp
            ]
        );
    }

    #[test]
    fn old_failures_fall_out_of_the_window() {
        let policy = quick_policy();
        let mut history = FailureHistory::default();
        let t0 = Instant::now();
        for i in 0..3 {
            history.record(t0 + Duration::from_millis(i), &policy);
        }
        let later = t0 + Duration::from_secs(11);
        assert_eq!(
            history.record(later, &policy),
            Verdict::RestartAfter(Duration::from_millis(1))
        );
    }

    fn poll_until(supervisor: &mut Supervisor, done: impl Fn(&[Event]) -> bool) -> Vec<Event> {
        let mut all = Vec::new();
        let deadline = Instant::now() + Duration::from_secs(5);
        while Instant::now() < deadline && !done(&all) {
            all.extend(supervisor.poll(Instant::now()));
            std::thread::sleep(Duration::from_millis(2));
        }
        all
    }

    #[test]
    fn a_panicking_worker_is_restarted_until_it_runs() {
        let runs = Arc::new(AtomicUsize::new(0));
        let counter = Arc::clone(&runs);
        let body: WorkerBody = Arc::new(move || {
            let n = counter.fetch_add(1, Ordering::SeqCst);
            if n < 2 {
                panic!("sensor gone {n}");
            }
            std::thread::sleep(Duration::from_millis(200));
            Ok(())
        });
        let mut supervisor = Supervisor::new(quick_policy());
        supervisor.spawn("flow", body).unwrap();
        // The third run has started once its thread counted itself.
        let events = poll_until(&mut supervisor, |e| {
            e.iter()
                .filter(|e| matches!(e, Event::Restarted { .. }))
                .count()
                == 2
                && runs.load(Ordering::SeqCst) == 3
        });
        let reasons: Vec<_> = events
            .iter()
            .filter_map(|e| match e {
                Event::Ended { reason, .. } => Some(reason.as_str()),
                _ => None,
            })
            .collect();
        assert_eq!(
            reasons,
            ["panicked: sensor gone 0", "panicked: sensor gone 1"]
        );
        assert_eq!(runs.load(Ordering::SeqCst), 3);
        assert!(!supervisor.gave_up());
    }

    #[test]
    fn a_worker_that_keeps_failing_is_given_up() {
        let body: WorkerBody = Arc::new(|| Err("no camera".to_string()));
        let mut supervisor = Supervisor::new(quick_policy());
        supervisor.spawn("camera", body).unwrap();
        let events = poll_until(&mut supervisor, |e| {
            e.iter().any(|e| {
                matches!(
                    e,
                    Event::Ended {
                        verdict: Verdict::GiveUp,
                        ..
                    }
                )
            })
        });
        assert!(supervisor.gave_up());
        let ended = events
            .iter()
            .filter(|e| matches!(e, Event::Ended { .. }))
            .count();
        assert_eq!(ended, 4, "{events:?}");
        assert!(supervisor.join_all(Duration::from_secs(1)));
    }
}
