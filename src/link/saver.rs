//! Parameter persistence off the service thread.
//!
//! A save fsyncs twice, which can take tens of milliseconds on an SD card;
//! the service thread also paces the flow messages, so accepted PARAM_SETs
//! hand their snapshot to a saver thread instead (the latest snapshot wins).
//! Commands that must report the outcome (PREFLIGHT_STORAGE) wait for it.

use std::sync::{Arc, Condvar, Mutex};
use std::thread::{self, JoinHandle};

use crate::params::{Params, Store};

/// How the parameter service persists.
pub enum Persistence {
    /// Save on the calling thread (tests, tools).
    Sync(Store),
    /// Save on a [`Saver`] thread.
    Async(Saver),
}

impl Persistence {
    /// Saves after an accepted set; with a saver, returns before the write.
    pub fn autosave(&self, params: &Params) -> Result<(), String> {
        match self {
            Self::Sync(store) => store.save(params).map_err(|e| e.to_string()),
            Self::Async(saver) => {
                saver.request(params);
                Ok(())
            }
        }
    }

    /// Saves and reports the outcome.
    pub fn save(&self, params: &Params) -> Result<(), String> {
        match self {
            Self::Sync(store) => store.save(params).map_err(|e| e.to_string()),
            Self::Async(saver) => saver.wait(saver.request(params)),
        }
    }

    /// Loads the stored set after any pending save has landed.
    pub fn load(&self) -> Result<Option<(Params, Vec<String>)>, String> {
        let store = match self {
            Self::Sync(store) => store,
            Self::Async(saver) => {
                saver.flush()?;
                &saver.store
            }
        };
        store.load().map_err(|e| e.to_string())
    }
}

#[derive(Default)]
struct State {
    pending: Option<Params>,
    requested: u64,
    done: u64,
    last_error: Option<String>,
    closed: bool,
}

#[derive(Default)]
struct Shared {
    state: Mutex<State>,
    changed: Condvar,
}

/// A thread that writes the latest requested parameter snapshot.
pub struct Saver {
    store: Store,
    shared: Arc<Shared>,
    thread: Option<JoinHandle<()>>,
}

impl Saver {
    /// Starts the thread; `report` is called with the reason of each failed save.
    pub fn start(store: Store, mut report: impl FnMut(&str) + Send + 'static) -> Self {
        let shared = Arc::new(Shared::default());
        let worker = Arc::clone(&shared);
        let thread_store = store.clone();
        let thread = thread::spawn(move || {
            while let Some((params, generation)) = next_job(&worker) {
                let result = thread_store.save(&params).map_err(|e| e.to_string());
                if let Err(e) = &result {
                    report(&format!("save failed: {e}"));
                }
                if let Ok(mut s) = worker.state.lock() {
                    s.done = generation;
                    s.last_error = result.err();
                }
                worker.changed.notify_all();
            }
        });
        Self {
            store,
            shared,
            thread: Some(thread),
        }
    }

    /// Queues `params` for saving; returns its generation number.
    pub fn request(&self, params: &Params) -> u64 {
        let Ok(mut s) = self.shared.state.lock() else {
            return 0;
        };
        s.pending = Some(params.clone());
        s.requested += 1;
        let generation = s.requested;
        drop(s);
        self.shared.changed.notify_all();
        generation
    }

    /// Waits until generation `generation` (or a later one) is written.
    pub fn wait(&self, generation: u64) -> Result<(), String> {
        let mut s = self
            .shared
            .state
            .lock()
            .map_err(|_| "saver failed".to_string())?;
        while s.done < generation && !s.closed {
            s = self
                .shared
                .changed
                .wait(s)
                .map_err(|_| "saver failed".to_string())?;
        }
        match &s.last_error {
            Some(e) => Err(e.clone()),
            None => Ok(()),
        }
    }

    /// Waits for every requested save.
    pub fn flush(&self) -> Result<(), String> {
        let generation = self.shared.state.lock().map(|s| s.requested).unwrap_or(0);
        self.wait(generation)
    }
}

/// The next snapshot to write, or `None` once closed and drained.
fn next_job(shared: &Shared) -> Option<(Params, u64)> {
    let mut s = shared.state.lock().ok()?;
    loop {
        if let Some(p) = s.pending.take() {
            return Some((p, s.requested));
        }
        if s.closed {
            return None;
        }
        s = shared.changed.wait(s).ok()?;
    }
}

impl Drop for Saver {
    /// Writes what is pending, then stops the thread.
    fn drop(&mut self) {
        if let Ok(mut s) = self.shared.state.lock() {
            s.closed = true;
        }
        self.shared.changed.notify_all();
        if let Some(t) = self.thread.take() {
            // A panicked saver has nothing left to write.
            let _ = t.join();
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::params::ParamId;

    #[test]
    fn latest_snapshot_is_written_and_flushed_on_drop() {
        let dir = tempfile::tempdir().unwrap();
        let store = Store::new(dir.path());
        let saver = Saver::start(store.clone(), |e| panic!("{e}"));
        let mut p = Params::default();
        for rate in [11, 12, 13] {
            p.set_text("BFLOW_RATE", &rate.to_string()).unwrap();
            saver.request(&p);
        }
        drop(saver);
        let (stored, _) = store.load().unwrap().unwrap();
        assert_eq!(stored.f32(ParamId::BflowRate), 13.0);
    }

    #[test]
    fn waited_save_reports_failure() {
        let dir = tempfile::tempdir().unwrap();
        // A file where the directory should be: every save fails.
        let blocked = dir.path().join("data");
        std::fs::write(&blocked, b"").unwrap();
        let failures = Arc::new(Mutex::new(0));
        let count = Arc::clone(&failures);
        let persistence = Persistence::Async(Saver::start(Store::new(&blocked), move |_| {
            *count.lock().unwrap() += 1;
        }));
        assert!(persistence.save(&Params::default()).is_err());
        assert!(persistence.load().is_err());
        drop(persistence);
        assert_eq!(*failures.lock().unwrap(), 1);
    }
}
