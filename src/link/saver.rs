//! Parameter persistence off the service thread, and the echoes that wait
//! for it.
//!
//! A save fsyncs twice, which can take tens of milliseconds on an SD card;
//! the service thread also paces the flow messages, so accepted PARAM_SETs
//! hand the stored values to a saver thread instead (the latest snapshot
//! wins: sets that arrive while a write is under way share the next one).
//! The PARAM_VALUE that confirms a set ([`Echo`]) leaves only once the
//! write holding its value is fsync'd, sent by the saver thread, so an
//! acknowledged value survives a crash or power cut at any later instant.
//! Commands that must report the outcome (PREFLIGHT_STORAGE) wait for it.

use std::sync::{Arc, Condvar, Mutex, MutexGuard};
use std::thread::{self, JoinHandle};

use mavlink::dialects::common::MavMessage;

use super::hub::Sink;
use crate::params::{ParamLayer, Store, COUNT};

/// Echoes held per write at most; beyond, the oldest echo of a parameter
/// echoed again later is left out (the later one reports the newer value).
const MAX_ECHOES: usize = 4 * COUNT;

/// A PARAM_VALUE answering a PARAM_SET, held until every value set before
/// it is on storage.
#[derive(Clone, Debug)]
pub struct Echo {
    /// Index of the parameter it reports.
    pub index: usize,
    /// The link to answer, or `None` for every link.
    pub link: Option<usize>,
    /// The PARAM_VALUE.
    pub message: MavMessage,
}

impl Echo {
    /// Sends it now.
    pub fn send(&self, sink: &mut dyn Sink) {
        match self.link {
            Some(link) => sink.send(link, &self.message),
            None => sink.broadcast(&self.message),
        }
    }
}

/// How the parameter service persists.
pub enum Persistence {
    /// Save on the calling thread (tests, tools).
    Sync(Store),
    /// Save on a [`Saver`] thread.
    Async(Saver),
}

impl Persistence {
    /// Saves `stored` after an accepted set, then sends `echo`; with a
    /// saver, returns before the write (the saver sends the echo).
    pub fn autosave(
        &self,
        stored: &ParamLayer,
        echo: Echo,
        sink: &mut dyn Sink,
    ) -> Result<(), String> {
        match self {
            Self::Sync(store) => {
                let saved = store.save(stored).map_err(|e| e.to_string());
                echo.send(sink);
                saved
            }
            Self::Async(saver) => {
                saver.request(stored, Some(echo));
                Ok(())
            }
        }
    }

    /// Sends `echo` once every save requested so far is written; at once
    /// when none is pending.
    pub fn after_saves(&self, echo: Echo, sink: &mut dyn Sink) {
        match self {
            Self::Sync(_) => echo.send(sink),
            Self::Async(saver) => saver.after_saves(echo, sink),
        }
    }

    /// Saves and reports the outcome.
    pub fn save(&self, stored: &ParamLayer) -> Result<(), String> {
        match self {
            Self::Sync(store) => store.save(stored).map_err(|e| e.to_string()),
            Self::Async(saver) => saver.wait(saver.request(stored, None)),
        }
    }

    /// Loads the stored values after any pending save has landed.
    pub fn load(&self) -> Result<Option<(ParamLayer, Vec<String>)>, String> {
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
    /// Values to write next.
    pending: Option<ParamLayer>,
    /// Echoes to send once `pending` is written.
    pending_echoes: Vec<Echo>,
    /// A write is under way.
    writing: bool,
    /// Echoes to send once the write under way is done.
    writing_echoes: Vec<Echo>,
    requested: u64,
    done: u64,
    writes: u64,
    last_error: Option<String>,
    closed: bool,
}

#[derive(Default)]
struct Shared {
    state: Mutex<State>,
    changed: Condvar,
}

impl Shared {
    fn lock(&self) -> Result<MutexGuard<'_, State>, String> {
        self.state.lock().map_err(|_| "saver failed".to_string())
    }
}

/// A thread that writes the latest requested values and then sends the
/// echoes waiting for them.
pub struct Saver {
    store: Store,
    shared: Arc<Shared>,
    thread: Option<JoinHandle<()>>,
}

impl Saver {
    /// Starts the thread; `report` is called with the reason of each failed
    /// save, `sink` carries the echoes.
    pub fn start(
        store: Store,
        mut report: impl FnMut(&str) + Send + 'static,
        mut sink: impl Sink + Send + 'static,
    ) -> Self {
        let shared = Arc::new(Shared::default());
        let worker = Arc::clone(&shared);
        let thread_store = store.clone();
        let thread = thread::spawn(move || {
            while let Some((stored, generation)) = next_job(&worker) {
                let result = thread_store.save(&stored).map_err(|e| e.to_string());
                if let Err(e) = &result {
                    report(&format!("save failed: {e}"));
                }
                if let Ok(mut s) = worker.state.lock() {
                    s.done = generation;
                    s.writes += 1;
                    s.last_error = result.err();
                    s.writing = false;
                    // Under the lock: an echo handed over meanwhile waits for these.
                    for echo in std::mem::take(&mut s.writing_echoes) {
                        echo.send(&mut sink);
                    }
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

    /// Queues `stored` for saving, and `echo` to follow it; returns its
    /// generation number.
    pub fn request(&self, stored: &ParamLayer, echo: Option<Echo>) -> u64 {
        let Ok(mut s) = self.shared.lock() else {
            return 0;
        };
        s.pending = Some(stored.clone());
        if let Some(echo) = echo {
            push_bounded(&mut s.pending_echoes, echo);
        }
        s.requested += 1;
        let generation = s.requested;
        drop(s);
        self.shared.changed.notify_all();
        generation
    }

    /// Sends `echo` with `sink` now if nothing is being saved, otherwise
    /// after the last requested save.
    pub fn after_saves(&self, echo: Echo, sink: &mut dyn Sink) {
        let Ok(mut s) = self.shared.lock() else {
            return;
        };
        if s.pending.is_some() {
            push_bounded(&mut s.pending_echoes, echo);
        } else if s.writing {
            push_bounded(&mut s.writing_echoes, echo);
        } else {
            echo.send(sink);
        }
    }

    /// Waits until generation `generation` (or a later one) is written.
    pub fn wait(&self, generation: u64) -> Result<(), String> {
        let mut s = self.shared.lock()?;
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
        let generation = self.shared.lock()?.requested;
        self.wait(generation)
    }

    /// Writes done so far (fewer than the requests when sets came in bursts).
    pub fn writes(&self) -> u64 {
        self.shared.lock().map(|s| s.writes).unwrap_or(0)
    }
}

/// Appends `echo`; when `list` is full, first leaves out the oldest echo
/// whose parameter is echoed again later (there is one: the list holds
/// more echoes than there are parameters).
fn push_bounded(list: &mut Vec<Echo>, echo: Echo) {
    if list.len() >= MAX_ECHOES {
        let repeated = (0..list.len()).find(|&i| {
            let index = list[i].index;
            index == echo.index || list[i + 1..].iter().any(|e| e.index == index)
        });
        list.remove(repeated.unwrap_or(0));
    }
    list.push(echo);
}

/// The next values to write, or `None` once closed and drained.
fn next_job(shared: &Shared) -> Option<(ParamLayer, u64)> {
    let mut s = shared.state.lock().ok()?;
    loop {
        if let Some(stored) = s.pending.take() {
            s.writing = true;
            s.writing_echoes = std::mem::take(&mut s.pending_echoes);
            return Some((stored, s.requested));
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
        if let Ok(s) = self.shared.state.lock() {
            log::info!(
                "parameter store: {} writes for {} saves requested",
                s.writes,
                s.requested
            );
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::link::messages;
    use crate::link::raw::RawCommandAck;
    use crate::params::{ParamId, Params};

    /// Records what is sent, shared with the test.
    #[derive(Clone, Default)]
    struct Recorder(Arc<Mutex<Vec<MavMessage>>>);

    impl Sink for Recorder {
        fn broadcast(&mut self, m: &MavMessage) {
            self.0.lock().unwrap().push(m.clone());
        }
        fn send(&mut self, _link: usize, m: &MavMessage) {
            self.0.lock().unwrap().push(m.clone());
        }
        fn send_command_ack(&mut self, _link: usize, _ack: &RawCommandAck) {}
    }

    fn echo_of(stored: &ParamLayer, id: ParamId) -> Echo {
        let mut params = Params::default();
        stored.apply_to(&mut params);
        Echo {
            index: id as usize,
            link: None,
            message: messages::param_value(&params, id as usize).unwrap(),
        }
    }

    fn echoed_rates(sent: &Recorder) -> Vec<f32> {
        sent.0
            .lock()
            .unwrap()
            .iter()
            .filter_map(|m| match m {
                MavMessage::PARAM_VALUE(v) => Some(v.param_value),
                _ => None,
            })
            .collect()
    }

    #[test]
    fn a_burst_shares_writes_and_every_echo_follows_its_value_to_storage() {
        let dir = tempfile::tempdir().unwrap();
        let store = Store::new(dir.path());
        let sent = Recorder::default();
        let saver = Saver::start(store.clone(), |e| panic!("{e}"), sent.clone());
        let mut stored = ParamLayer::default();
        let rates: Vec<f32> = (11..=60).map(|r| r as f32).collect();
        for &rate in &rates {
            stored
                .set(ParamId::BflowRate as usize, rate as f64)
                .unwrap();
            saver.request(&stored, Some(echo_of(&stored, ParamId::BflowRate)));
            // Whatever was echoed so far is on storage.
            let echoed = echoed_rates(&sent);
            if let Some(&last) = echoed.last() {
                let (on_disk, _) = store.load().unwrap().unwrap();
                assert!(on_disk.get(ParamId::BflowRate as usize).unwrap() as f32 >= last);
            }
        }
        saver.flush().unwrap();
        assert_eq!(echoed_rates(&sent), rates, "each set echoed, in order");
        let writes = saver.writes();
        assert!(
            writes < rates.len() as u64,
            "{writes} writes for a burst of 50"
        );
        drop(saver);
        let (on_disk, _) = store.load().unwrap().unwrap();
        assert_eq!(on_disk.get(ParamId::BflowRate as usize), Some(60.0));
    }

    #[test]
    fn an_echo_without_a_save_waits_for_the_pending_one() {
        let dir = tempfile::tempdir().unwrap();
        let sent = Recorder::default();
        let saver = Saver::start(Store::new(dir.path()), |e| panic!("{e}"), sent.clone());
        let idle = Recorder::default();
        let mut stored = ParamLayer::default();
        saver.after_saves(echo_of(&stored, ParamId::BflowRate), &mut idle.clone());
        assert_eq!(echoed_rates(&idle), vec![20.0], "nothing pending: at once");
        stored.set(ParamId::BflowRate as usize, 30.0).unwrap();
        saver.request(&stored, Some(echo_of(&stored, ParamId::BflowRate)));
        saver.after_saves(echo_of(&stored, ParamId::BflowRate), &mut idle.clone());
        saver.flush().unwrap();
        assert_eq!(echoed_rates(&idle), vec![20.0], "later ones by the saver");
        assert_eq!(echoed_rates(&sent), vec![30.0, 30.0]);
    }

    #[test]
    fn held_echoes_are_bounded_and_keep_the_last_of_each_parameter() {
        let mut stored = ParamLayer::default();
        let mut list = vec![echo_of(&stored, ParamId::SysId)];
        for i in 0..MAX_ECHOES + 10 {
            stored
                .set(ParamId::BflowRate as usize, (1 + i % 100) as f64)
                .unwrap();
            push_bounded(&mut list, echo_of(&stored, ParamId::BflowRate));
        }
        assert_eq!(list.len(), MAX_ECHOES);
        assert_eq!(list[0].index, ParamId::SysId as usize, "its only echo kept");
        let newest = (MAX_ECHOES + 9) % 100 + 1;
        let last = match &list.last().unwrap().message {
            MavMessage::PARAM_VALUE(v) => v.param_value,
            _ => 0.0,
        };
        assert_eq!(last, newest as f32);
    }

    #[test]
    fn waited_save_reports_failure() {
        let dir = tempfile::tempdir().unwrap();
        // A file where the directory should be: every save fails.
        let blocked = dir.path().join("data");
        std::fs::write(&blocked, b"").unwrap();
        let failures = Arc::new(Mutex::new(0));
        let count = Arc::clone(&failures);
        let saver = Saver::start(
            Store::new(&blocked),
            move |_| *count.lock().unwrap() += 1,
            Recorder::default(),
        );
        let persistence = Persistence::Async(saver);
        assert!(persistence.save(&ParamLayer::default()).is_err());
        assert!(persistence.load().is_err());
        drop(persistence);
        assert_eq!(*failures.lock().unwrap(), 1);
    }
}
