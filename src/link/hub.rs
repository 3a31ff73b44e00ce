//! The set of open links: one reader and one writer thread per link,
//! fixed-capacity queues between them and the rest of the daemon, and the
//! counters of what came in and what was dropped.
//!
//! Senders never block: a full queue drops the message and counts it.

use std::io;
use std::sync::atomic::{AtomicBool, AtomicU64, AtomicU8, Ordering};
use std::sync::mpsc::{self, Receiver, RecvTimeoutError, SyncSender};
use std::sync::{Arc, Condvar, Mutex};
use std::thread::JoinHandle;
use std::time::Duration;

use mavlink::dialects::common::{MavMessage, MavSeverity};
use mavlink::error::MessageReadError;
use mavlink::{MAVLinkMessageRaw, MavHeader, MavlinkReader, Message};

use super::messages;
use super::statustext::StatusLimiter;
use super::transport::{self, ByteSink, ByteSource, LinkUrl, OpenError};
use crate::platform::clock::monotonic_us;
use crate::platform::rt::{self, ThreadRt};

/// Capacity of each link's reply queue (messages).
pub const TX_QUEUE: usize = 128;
/// Capacity of the shared incoming queue (messages).
pub const RX_QUEUE: usize = 64;

/// Counters of one link, readable while the link runs.
#[derive(Debug, Default)]
pub struct LinkStats {
    /// Bytes received.
    pub rx_bytes: AtomicU64,
    /// Bytes that were part of CRC-valid frames.
    pub rx_frame_bytes: AtomicU64,
    /// CRC-valid frames received.
    pub rx_frames: AtomicU64,
    /// Valid frames whose payload did not decode (unknown id, bad enum, size).
    pub rx_undecodable: AtomicU64,
    /// Decoded messages dropped because the request queue was full.
    pub rx_dropped: AtomicU64,
    /// Frames sent.
    pub tx_frames: AtomicU64,
    /// Messages dropped because the link's queue was full.
    pub tx_dropped: AtomicU64,
    /// Transport errors while sending.
    pub tx_errors: AtomicU64,
}

impl LinkStats {
    /// Received bytes that were not part of any valid frame (garbage, bad
    /// CRC, truncated frames); may include up to one frame still buffered.
    pub fn rx_junk_bytes(&self) -> u64 {
        self.rx_bytes
            .load(Ordering::Relaxed)
            .saturating_sub(self.rx_frame_bytes.load(Ordering::Relaxed))
    }
}

/// The system and component id stamped on every outgoing frame; changed
/// live when SYS_ID / SYS_COMP_ID are set.
#[derive(Debug)]
pub struct Identity {
    /// MAVLink system id.
    pub system_id: AtomicU8,
    /// MAVLink component id.
    pub component_id: AtomicU8,
}

impl Identity {
    /// An identity with the given ids.
    pub fn new(system_id: u8, component_id: u8) -> Self {
        Self {
            system_id: AtomicU8::new(system_id),
            component_id: AtomicU8::new(component_id),
        }
    }

    /// The current (system id, component id).
    pub fn get(&self) -> (u8, u8) {
        (
            self.system_id.load(Ordering::Relaxed),
            self.component_id.load(Ordering::Relaxed),
        )
    }
}

/// A decoded message and the link it arrived on.
#[derive(Debug)]
pub struct Inbound {
    /// Index of the link (order of `--link` options).
    pub link: usize,
    /// Header of the frame.
    pub header: MavHeader,
    /// The message.
    pub message: MavMessage,
}

/// Where outgoing messages go; implemented by [`Outbox`] and by test doubles.
pub trait Sink {
    /// Sends to every link, ahead of replies (telemetry, parameter echoes).
    fn broadcast(&mut self, message: &MavMessage);
    /// Sends to one link (replies go back where the request came from).
    fn send(&mut self, link: usize, message: &MavMessage);
    /// Sends `text` as STATUSTEXT to `link`, or to every link when `None`.
    /// An [`Outbox`] passes it through the links' one rate limit
    /// ([`super::statustext`]); this default sends it as is.
    fn statustext(&mut self, link: Option<usize>, severity: MavSeverity, text: &str) {
        send_statustext(self, link, severity, text);
    }
}

/// `text` as STATUSTEXT chunks to `link` (every link when `None`).
fn send_statustext<S: Sink + ?Sized>(
    sink: &mut S,
    link: Option<usize>,
    severity: MavSeverity,
    text: &str,
) {
    for m in messages::statustext_chunks(severity, text) {
        match link {
            Some(link) => sink.send(link, &m),
            None => sink.broadcast(&m),
        }
    }
}

/// Capacity of each link's telemetry queue (messages).
pub const TX_PRIORITY_QUEUE: usize = 32;

#[derive(Default)]
struct Queues {
    priority: heapless::Deque<MavMessage, TX_PRIORITY_QUEUE>,
    replies: heapless::Deque<MavMessage, TX_QUEUE>,
    closed: bool,
}

/// One link's outgoing messages: telemetry goes before replies, so that a
/// flood of requests on a slow link cannot starve the flow messages.
#[derive(Default)]
struct TxQueue {
    queues: Mutex<Queues>,
    ready: Condvar,
}

impl TxQueue {
    /// Queues without blocking; false if the queue is full.
    fn push(&self, message: &MavMessage, priority: bool) -> bool {
        let Ok(mut q) = self.queues.lock() else {
            return false;
        };
        let pushed = if priority {
            q.priority.push_back(message.clone()).is_ok()
        } else {
            q.replies.push_back(message.clone()).is_ok()
        };
        drop(q);
        self.ready.notify_one();
        pushed
    }

    /// The next message, waiting up to `timeout`; `Err` once closed and empty.
    fn pop(&self, timeout: Duration) -> Result<Option<MavMessage>, ()> {
        let Ok(mut q) = self.queues.lock() else {
            return Err(());
        };
        if q.priority.is_empty() && q.replies.is_empty() {
            if q.closed {
                return Err(());
            }
            q = match self.ready.wait_timeout(q, timeout) {
                Ok((q, _)) => q,
                Err(_) => return Err(()),
            };
        }
        Ok(q.priority.pop_front().or_else(|| q.replies.pop_front()))
    }

    fn close(&self) {
        if let Ok(mut q) = self.queues.lock() {
            q.closed = true;
        }
        self.ready.notify_all();
    }
}

/// Non-blocking handle to the links' outgoing queues; every handle of a
/// hub shares its STATUSTEXT rate limit.
#[derive(Clone)]
pub struct Outbox {
    queues: Vec<Arc<TxQueue>>,
    stats: Vec<Arc<LinkStats>>,
    status: Arc<Mutex<StatusLimiter>>,
}

impl Outbox {
    fn push(&self, link: usize, message: &MavMessage, priority: bool) {
        if let (Some(queue), Some(stats)) = (self.queues.get(link), self.stats.get(link)) {
            if !queue.push(message, priority) {
                stats.tx_dropped.fetch_add(1, Ordering::Relaxed);
            }
        }
    }

    /// Sends the STATUSTEXT summaries that have come due (repeats, texts
    /// dropped by the rate limit); call it often.
    pub fn poll_statustext(&mut self) {
        let status = Arc::clone(&self.status);
        let Ok(mut limiter) = status.lock() else {
            return;
        };
        limiter.poll(monotonic_us(), &mut |to, sev, t| {
            send_statustext(self, to, sev, t)
        });
    }

    /// STATUSTEXTs dropped by the rate limit so far.
    pub fn statustext_dropped(&self) -> u64 {
        self.status.lock().map(|l| l.dropped()).unwrap_or(0)
    }
}

impl Sink for Outbox {
    fn broadcast(&mut self, message: &MavMessage) {
        for link in 0..self.queues.len() {
            self.push(link, message, true);
        }
    }

    fn send(&mut self, link: usize, message: &MavMessage) {
        self.push(link, message, false);
    }

    fn statustext(&mut self, link: Option<usize>, severity: MavSeverity, text: &str) {
        let status = Arc::clone(&self.status);
        let Ok(mut limiter) = status.lock() else {
            return;
        };
        limiter.offer(monotonic_us(), link, severity, text, &mut |to, sev, t| {
            send_statustext(self, to, sev, t)
        });
    }
}

/// All open links and their threads.
pub struct Hub {
    urls: Vec<LinkUrl>,
    stats: Vec<Arc<LinkStats>>,
    outbox: Outbox,
    inbound: Receiver<Inbound>,
    stop: Arc<AtomicBool>,
    threads: Vec<JoinHandle<()>>,
}

impl Hub {
    /// Opens every link and starts its threads.
    pub fn open(
        urls: &[LinkUrl],
        default_baud: u32,
        identity: Arc<Identity>,
        rt: ThreadRt,
    ) -> Result<Self, OpenError> {
        let stop = Arc::new(AtomicBool::new(false));
        let (in_tx, in_rx) = mpsc::sync_channel(RX_QUEUE);
        let mut hub = Self {
            urls: urls.to_vec(),
            stats: Vec::new(),
            outbox: Outbox {
                queues: Vec::new(),
                stats: Vec::new(),
                status: Arc::default(),
            },
            inbound: in_rx,
            stop: Arc::clone(&stop),
            threads: Vec::new(),
        };
        for (index, url) in urls.iter().enumerate() {
            let (source, sink) = match transport::open(url, default_baud, Arc::clone(&stop)) {
                Ok(pair) => pair,
                Err(e) => {
                    hub.shutdown();
                    return Err(e);
                }
            };
            let stats = Arc::new(LinkStats::default());
            let queue = Arc::new(TxQueue::default());
            hub.stats.push(Arc::clone(&stats));
            hub.outbox.queues.push(Arc::clone(&queue));
            hub.outbox.stats.push(Arc::clone(&stats));
            let threads = spawn_reader(index, source, in_tx.clone(), Arc::clone(&stats), rt)
                .and_then(|reader| {
                    let writer = spawn_writer(index, sink, queue, Arc::clone(&identity), stats, rt);
                    hub.threads.push(reader);
                    writer
                });
            match threads {
                Ok(writer) => hub.threads.push(writer),
                Err(source) => {
                    hub.shutdown();
                    return Err(OpenError {
                        url: url.to_string(),
                        source,
                    });
                }
            }
        }
        Ok(hub)
    }

    /// A handle for sending.
    pub fn outbox(&self) -> Outbox {
        self.outbox.clone()
    }

    /// Waits up to `timeout` for the next request from any link.
    pub fn recv(&self, timeout: Duration) -> Option<Inbound> {
        match self.inbound.recv_timeout(timeout) {
            Ok(m) => Some(m),
            Err(RecvTimeoutError::Timeout) | Err(RecvTimeoutError::Disconnected) => None,
        }
    }

    /// The links, in `--link` order.
    pub fn urls(&self) -> &[LinkUrl] {
        &self.urls
    }

    /// Counters of each link.
    pub fn stats(&self) -> &[Arc<LinkStats>] {
        &self.stats
    }

    /// Stops the threads after they have sent what is queued.
    pub fn shutdown(&mut self) {
        self.stop.store(true, Ordering::Relaxed);
        for q in &self.outbox.queues {
            q.close();
        }
        for t in self.threads.drain(..) {
            // A panicked link thread has nothing left to clean up.
            let _ = t.join();
        }
    }
}

impl Drop for Hub {
    fn drop(&mut self) {
        self.shutdown();
    }
}

/// Counts the bytes a transport delivers.
struct Counting {
    inner: ByteSource,
    stats: Arc<LinkStats>,
}

impl std::io::Read for Counting {
    fn read(&mut self, buf: &mut [u8]) -> std::io::Result<usize> {
        let n = self.inner.read(buf)?;
        self.stats.rx_bytes.fetch_add(n as u64, Ordering::Relaxed);
        Ok(n)
    }
}

fn spawn_reader(
    link: usize,
    source: ByteSource,
    inbound: SyncSender<Inbound>,
    stats: Arc<LinkStats>,
    rt: ThreadRt,
) -> io::Result<JoinHandle<()>> {
    rt::spawn(&format!("link{link}-rx"), rt, move || {
        let counting = Counting {
            inner: source,
            stats: Arc::clone(&stats),
        };
        let mut reader = MavlinkReader::new(counting);
        let mut failing = false;
        loop {
            let raw = match reader.read_any_raw_message::<MavMessage>() {
                Ok(raw) => raw,
                Err(MessageReadError::Io(e)) if e.kind() == std::io::ErrorKind::UnexpectedEof => {
                    return;
                }
                Err(MessageReadError::Io(e)) => {
                    // Reported once per failure streak; retried until stopped.
                    if !failing {
                        log::warn!("link {link}: read error: {e}");
                        failing = true;
                    }
                    std::thread::sleep(Duration::from_millis(100));
                    continue;
                }
                Err(MessageReadError::Parse(_)) => {
                    stats.rx_undecodable.fetch_add(1, Ordering::Relaxed);
                    continue;
                }
            };
            failing = false;
            stats.rx_frames.fetch_add(1, Ordering::Relaxed);
            stats
                .rx_frame_bytes
                .fetch_add(frame_len(&raw) as u64, Ordering::Relaxed);
            let header = MavHeader {
                system_id: raw.system_id(),
                component_id: raw.component_id(),
                sequence: raw.sequence(),
            };
            match MavMessage::parse(raw.version(), raw.message_id(), raw.payload()) {
                Ok(message) => {
                    let item = Inbound {
                        link,
                        header,
                        message,
                    };
                    if inbound.try_send(item).is_err() {
                        stats.rx_dropped.fetch_add(1, Ordering::Relaxed);
                    }
                }
                Err(_) => {
                    stats.rx_undecodable.fetch_add(1, Ordering::Relaxed);
                }
            }
        }
    })
}

/// Bytes of a received frame on the wire.
fn frame_len(raw: &MAVLinkMessageRaw) -> usize {
    match raw {
        MAVLinkMessageRaw::V1(m) => m.raw_bytes().len(),
        MAVLinkMessageRaw::V2(m) => m.raw_bytes().len(),
    }
}

fn spawn_writer(
    link: usize,
    mut sink: ByteSink,
    queue: Arc<TxQueue>,
    identity: Arc<Identity>,
    stats: Arc<LinkStats>,
    rt: ThreadRt,
) -> io::Result<JoinHandle<()>> {
    rt::spawn(&format!("link{link}-tx"), rt, move || {
        let mut sequence: u8 = 0;
        loop {
            let message = match queue.pop(Duration::from_millis(100)) {
                Ok(Some(m)) => m,
                Ok(None) => continue,
                Err(()) => return,
            };
            let (system_id, component_id) = identity.get();
            let header = MavHeader {
                system_id: system_id as u32,
                component_id,
                sequence,
            };
            sequence = sequence.wrapping_add(1);
            match mavlink::write_v2_msg(&mut sink, header, &message) {
                Ok(_) => {
                    stats.tx_frames.fetch_add(1, Ordering::Relaxed);
                }
                Err(_) => {
                    stats.tx_errors.fetch_add(1, Ordering::Relaxed);
                }
            }
        }
    })
}
