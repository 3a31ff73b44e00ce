//! The set of open links: one reader and one writer thread per link,
//! fixed-capacity queues between them and the rest of the daemon, and the
//! counters of what came in and what was dropped.
//!
//! Senders never block: a full queue drops the message and counts it.
//!
//! Incoming bytes go through [`super::frame`]: per datagram on UDP, as a
//! stream on serial links. Each CRC-valid frame is then checked against the
//! signing key (when there is one), admitted as a `udpin` peer, decoded and
//! queued for the service.

use std::io::{self, Read, Write};
use std::sync::atomic::{AtomicBool, AtomicU64, AtomicU8, Ordering};
use std::sync::mpsc::{self, Receiver, RecvTimeoutError, SyncSender};
use std::sync::{Arc, Condvar, Mutex};
use std::thread::JoinHandle;
use std::time::Duration;

use mavlink::dialects::common::{MavMessage, MavSeverity};
use mavlink::{MAVLinkV2MessageRaw, MavHeader, Message};

use super::frame::{scan_datagram, Frame, StreamParser, IFLAG_SIGNED};
use super::messages;
use super::raw::{RawCommand, RawCommandAck};
use super::signing::{LinkSigning, Refusal, SigningKey};
use super::statustext::StatusLimiter;
use super::transport::{
    self, ByteSink, ByteSource, DatagramSource, LinkUrl, OpenError, MAX_DATAGRAM,
};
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
    /// Frames refused because signing is on and they carry no signature.
    pub rx_unsigned: AtomicU64,
    /// Frames refused for a wrong signature or a replayed timestamp.
    pub rx_bad_signature: AtomicU64,
    /// Valid frames from a new `udpin` address while the peer table was full.
    pub rx_peer_refused: AtomicU64,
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

/// What a frame held.
// Not boxed: that would allocate per message.
#[allow(clippy::large_enum_variant)]
#[derive(Debug)]
pub enum Received {
    /// A message of the dialect.
    Message(MavMessage),
    /// COMMAND_LONG / COMMAND_INT with a command id the dialect lacks.
    UnknownCommand(RawCommand),
}

/// A received message and the link it arrived on.
#[derive(Debug)]
pub struct Inbound {
    /// Index of the link (order of `--link` options).
    pub link: usize,
    /// Header of the frame.
    pub header: MavHeader,
    /// The message.
    pub message: Received,
}

impl Inbound {
    /// The decoded message, unless it is an unknown command.
    pub fn decoded(&self) -> Option<&MavMessage> {
        match &self.message {
            Received::Message(m) => Some(m),
            Received::UnknownCommand(_) => None,
        }
    }
}

/// Where outgoing messages go; implemented by [`Outbox`] and by test doubles.
pub trait Sink {
    /// Sends to every link, ahead of replies (telemetry, parameter echoes).
    fn broadcast(&mut self, message: &MavMessage);
    /// Sends to one link (replies go back where the request came from).
    fn send(&mut self, link: usize, message: &MavMessage);
    /// Sends a COMMAND_ACK for a command id the dialect lacks to one link.
    fn send_command_ack(&mut self, link: usize, ack: &RawCommandAck);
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

/// One queued outgoing message.
// Not boxed: that would allocate per message; queue slots are
// `MavMessage`-sized either way.
#[allow(clippy::large_enum_variant)]
#[derive(Clone, Debug)]
enum Outgoing {
    Message(MavMessage),
    CommandAck(RawCommandAck),
}

/// Capacity of each link's telemetry queue (messages).
pub const TX_PRIORITY_QUEUE: usize = 32;

#[derive(Default)]
struct Queues {
    priority: heapless::Deque<Outgoing, TX_PRIORITY_QUEUE>,
    replies: heapless::Deque<Outgoing, TX_QUEUE>,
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
    fn push(&self, message: Outgoing, priority: bool) -> bool {
        let Ok(mut q) = self.queues.lock() else {
            return false;
        };
        let pushed = if priority {
            q.priority.push_back(message).is_ok()
        } else {
            q.replies.push_back(message).is_ok()
        };
        drop(q);
        self.ready.notify_one();
        pushed
    }

    /// The next message, waiting up to `timeout`; `Err` once closed and empty.
    fn pop(&self, timeout: Duration) -> Result<Option<Outgoing>, ()> {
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
    fn push(&self, link: usize, message: Outgoing, priority: bool) {
        if let (Some(queue), Some(stats)) = (self.queues.get(link), self.stats.get(link)) {
            if !queue.push(message, priority) {
                stats.tx_dropped.fetch_add(1, Ordering::Relaxed);
            }
        }
    }

    /// Number of links.
    pub fn links(&self) -> usize {
        self.queues.len()
    }

    /// Sends telemetry to one link (ahead of replies, like
    /// [`Sink::broadcast`]).
    pub fn telemetry(&mut self, link: usize, message: &MavMessage) {
        self.push(link, Outgoing::Message(message.clone()), true);
    }

    /// Sends a message of low priority to every link: it waits with the
    /// replies, behind telemetry, so that a burst of periodic statistics
    /// cannot fill the telemetry queue and crowd out flow messages.
    pub fn broadcast_background(&mut self, message: &MavMessage) {
        for link in 0..self.queues.len() {
            self.push(link, Outgoing::Message(message.clone()), false);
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
            self.push(link, Outgoing::Message(message.clone()), true);
        }
    }

    fn send(&mut self, link: usize, message: &MavMessage) {
        self.push(link, Outgoing::Message(message.clone()), false);
    }

    fn send_command_ack(&mut self, link: usize, ack: &RawCommandAck) {
        self.push(link, Outgoing::CommandAck(*ack), false);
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
    /// Opens every link and starts its threads, without signing.
    pub fn open(
        urls: &[LinkUrl],
        default_baud: u32,
        identity: Arc<Identity>,
        rt: ThreadRt,
    ) -> Result<Self, OpenError> {
        Self::open_signed(urls, default_baud, identity, rt, None)
    }

    /// Opens every link and starts its threads; with a `key`, every link
    /// signs what it sends and refuses what is not signed with it.
    pub fn open_signed(
        urls: &[LinkUrl],
        default_baud: u32,
        identity: Arc<Identity>,
        rt: ThreadRt,
        key: Option<&SigningKey>,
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
            let link_id = u8::try_from(index).unwrap_or(u8::MAX);
            let signing = key.map(|k| Arc::new(LinkSigning::new(k, link_id)));
            let intake = Intake {
                link: index,
                stats: Arc::clone(&stats),
                inbound: in_tx.clone(),
                signing: signing.clone(),
            };
            let writer = Writer {
                sink,
                queue,
                identity: Arc::clone(&identity),
                stats,
                signing,
            };
            let threads = spawn_reader(index, source, intake, rt).and_then(|reader| {
                hub.threads.push(reader);
                spawn_writer(index, writer, rt)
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

/// What a reader thread does with each CRC-valid frame.
struct Intake {
    link: usize,
    stats: Arc<LinkStats>,
    inbound: SyncSender<Inbound>,
    signing: Option<Arc<LinkSigning>>,
}

impl Intake {
    /// Counts `frame`, checks its signature, lets `admit` decide whether
    /// its sender is served, then decodes and queues it.
    fn take(&self, frame: Frame<'_>, admit: impl FnOnce() -> bool) {
        let stats = &self.stats;
        stats.rx_frames.fetch_add(1, Ordering::Relaxed);
        stats
            .rx_frame_bytes
            .fetch_add(frame.bytes().len() as u64, Ordering::Relaxed);
        if let Some(signing) = &self.signing {
            match signing.verify(&frame) {
                Ok(()) => {}
                Err(Refusal::Unsigned) => {
                    stats.rx_unsigned.fetch_add(1, Ordering::Relaxed);
                    return;
                }
                Err(Refusal::BadSignature) => {
                    stats.rx_bad_signature.fetch_add(1, Ordering::Relaxed);
                    return;
                }
            }
        }
        if !admit() {
            stats.rx_peer_refused.fetch_add(1, Ordering::Relaxed);
            return;
        }
        let Some(message) = decode(&frame) else {
            stats.rx_undecodable.fetch_add(1, Ordering::Relaxed);
            return;
        };
        let item = Inbound {
            link: self.link,
            header: MavHeader {
                system_id: u32::from(frame.system_id()),
                component_id: frame.component_id(),
                sequence: frame.sequence(),
            },
            message,
        };
        if self.inbound.try_send(item).is_err() {
            stats.rx_dropped.fetch_add(1, Ordering::Relaxed);
        }
    }
}

/// The message of a frame: a dialect message, or an unknown command.
/// The message of a CRC-valid frame, as the link readers decode it: a
/// message of the dialect, or a command with an id the dialect lacks;
/// `None` when it does not decode.
pub fn decode(frame: &Frame<'_>) -> Option<Received> {
    let (id, payload) = (frame.message_id(), frame.payload());
    match MavMessage::parse(frame.version(), id, payload) {
        Ok(message) => Some(Received::Message(message)),
        Err(e) => RawCommand::unknown(id, payload, &e).map(Received::UnknownCommand),
    }
}

fn spawn_reader(
    link: usize,
    source: transport::Receiver,
    intake: Intake,
    rt: ThreadRt,
) -> io::Result<JoinHandle<()>> {
    rt::spawn(&format!("link{link}-rx"), rt, move || match source {
        transport::Receiver::Stream(stream) => read_stream(link, stream, &intake),
        transport::Receiver::Datagrams(datagrams) => read_datagrams(link, datagrams, &intake),
    })
}

/// Reports a read error once per failure streak and backs off.
fn read_failed(link: usize, failing: &mut bool, e: &io::Error) {
    if !*failing {
        log::warn!("link {link}: read error: {e}");
        *failing = true;
    }
    std::thread::sleep(Duration::from_millis(100));
}

/// A serial link: one byte stream, frames may span reads.
fn read_stream(link: usize, mut stream: ByteSource, intake: &Intake) {
    let mut parser = StreamParser::new();
    let mut buf = [0u8; 1024];
    let mut failing = false;
    loop {
        let n = match stream.read(&mut buf) {
            Ok(0) => return,
            Ok(n) => n,
            Err(e) if e.kind() == io::ErrorKind::Interrupted => continue,
            Err(e) => {
                read_failed(link, &mut failing, &e);
                continue;
            }
        };
        failing = false;
        intake.stats.rx_bytes.fetch_add(n as u64, Ordering::Relaxed);
        parser.push(&buf[..n], |frame| intake.take(frame, || true));
    }
}

/// A UDP link: each datagram parsed on its own; valid frames make their
/// sender a peer.
fn read_datagrams(link: usize, datagrams: DatagramSource, intake: &Intake) {
    let mut buf = vec![0u8; MAX_DATAGRAM];
    let mut failing = false;
    loop {
        let (bytes, from) = match datagrams.recv(&mut buf) {
            Ok(Some((n, from))) => (&buf[..n], from),
            Ok(None) => return,
            Err(e) => {
                read_failed(link, &mut failing, &e);
                continue;
            }
        };
        failing = false;
        intake
            .stats
            .rx_bytes
            .fetch_add(bytes.len() as u64, Ordering::Relaxed);
        let mut admitted = None;
        scan_datagram(bytes, |frame| {
            intake.take(frame, || {
                *admitted.get_or_insert_with(|| datagrams.admit(from))
            })
        });
    }
}

/// A writer thread's state.
struct Writer {
    sink: ByteSink,
    queue: Arc<TxQueue>,
    identity: Arc<Identity>,
    stats: Arc<LinkStats>,
    signing: Option<Arc<LinkSigning>>,
}

impl Writer {
    /// Serialises one message as a MAVLink 2 frame, signed when signing is on.
    fn frame(&self, message: &Outgoing, sequence: u8) -> MAVLinkV2MessageRaw {
        let (system_id, component_id) = self.identity.get();
        let header = MavHeader {
            system_id: u32::from(system_id),
            component_id,
            sequence,
        };
        let mut raw = MAVLinkV2MessageRaw::new();
        if self.signing.is_some() {
            // Part of the header, so set before the CRC is computed.
            *raw.incompatibility_flags_mut() = IFLAG_SIGNED;
        }
        match message {
            Outgoing::Message(m) => raw.serialize_message(header, m),
            Outgoing::CommandAck(a) => raw.serialize_message_data(header, a),
        }
        if let Some(signing) = &self.signing {
            signing.sign(&mut raw);
        }
        raw
    }

    fn run(mut self) {
        let mut sequence: u8 = 0;
        loop {
            let message = match self.queue.pop(Duration::from_millis(100)) {
                Ok(Some(m)) => m,
                Ok(None) => continue,
                Err(()) => return,
            };
            let raw = self.frame(&message, sequence);
            sequence = sequence.wrapping_add(1);
            match self.sink.write_all(raw.raw_bytes()) {
                Ok(()) => {
                    self.stats.tx_frames.fetch_add(1, Ordering::Relaxed);
                }
                Err(_) => {
                    self.stats.tx_errors.fetch_add(1, Ordering::Relaxed);
                }
            }
        }
    }
}

fn spawn_writer(link: usize, writer: Writer, rt: ThreadRt) -> io::Result<JoinHandle<()>> {
    rt::spawn(&format!("link{link}-tx"), rt, move || writer.run())
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::link::messages;

    fn one_link() -> (Outbox, Arc<TxQueue>) {
        let queue = Arc::new(TxQueue::default());
        let outbox = Outbox {
            queues: vec![Arc::clone(&queue)],
            stats: vec![Arc::new(LinkStats::default())],
            status: Arc::default(),
        };
        (outbox, queue)
    }

    #[test]
    fn a_burst_of_background_messages_leaves_room_for_telemetry() {
        let (mut outbox, queue) = one_link();
        let stat = messages::named_int(0, "TX_FRAMES", 1);
        for _ in 0..2 * TX_PRIORITY_QUEUE {
            outbox.broadcast_background(&stat);
        }
        let flow = messages::named_int(0, "FLOW", 2);
        outbox.telemetry(0, &flow);
        assert_eq!(outbox.stats[0].tx_dropped.load(Ordering::Relaxed), 0);
        // Telemetry leaves first, then every background message.
        let first = queue.pop(Duration::ZERO).ok().flatten();
        assert!(matches!(first, Some(Outgoing::Message(m)) if m == flow));
        let mut rest = 0;
        while let Ok(Some(_)) = queue.pop(Duration::ZERO) {
            rest += 1;
        }
        assert_eq!(rest, 2 * TX_PRIORITY_QUEUE);
        // The same burst as telemetry fills its queue: the flow is lost.
        let (mut outbox, _queue) = one_link();
        for _ in 0..2 * TX_PRIORITY_QUEUE {
            outbox.broadcast(&stat);
        }
        outbox.telemetry(0, &flow);
        let dropped = outbox.stats[0].tx_dropped.load(Ordering::Relaxed);
        assert_eq!(dropped, TX_PRIORITY_QUEUE as u64 + 1);
    }
}
