//! The sonar thread: reads HRLV-EZ4 frames from a tty (raw 8N1 at SONAR_BAUD,
//! non-blocking with poll), filters them and hands readings to the pipeline
//! through a lock-free SPSC queue. The device is re-opened when it vanishes;
//! the distance becomes unknown when no frame arrived within the timeout.

use crate::drivers::hrlv::{AlphaBetaGains, FilterMode, HrlvParser, RangeFilter, RangeTracker};
use crate::estimation::time::Micros;
use crate::estimation::RangeSample;
use crate::platform::clock::monotonic_us;
use crate::platform::rt::{self, ThreadRt};
use crate::platform::tty;
use crate::sensors::health::{Health, HealthCell};
use heapless::spsc::{Consumer, Producer, Queue};
use nix::poll::{poll, PollFd, PollFlags, PollTimeout};
use std::io;
use std::os::fd::{AsFd, OwnedFd};
use std::path::Path;
use std::sync::atomic::{AtomicBool, AtomicU32, AtomicU8, Ordering};
use std::sync::{Arc, Mutex};
use std::thread::JoinHandle;
use std::time::Duration;

/// Readings the queue holds (6 s at the sensor's 10 Hz).
pub const QUEUE_CAPACITY: usize = 64;
/// Time one byte takes at 9600 8N1 (10 bits).
const BYTE_TIME_US: Micros = 1_042;

/// Settings of the sonar thread.
#[derive(Clone, Debug, PartialEq)]
pub struct SonarSourceConfig {
    /// Serial device, e.g. `/dev/ttyAMA0`.
    pub device: String,
    /// Serial speed (SONAR_BAUD; the HRLV-EZ4 sends at 9600).
    pub baud: u32,
    /// Filter applied to the readings.
    pub filter: FilterMode,
    /// α-β gains (SONAR_KAL_L1/L2).
    pub gains: AlphaBetaGains,
    /// No frame for this long: distance unknown.
    pub timeout: Duration,
    /// Time between attempts to open a missing device.
    pub reopen_interval: Duration,
    /// Core and priority of the thread.
    pub rt: ThreadRt,
}

impl SonarSourceConfig {
    /// Defaults for `device`.
    pub fn new(device: &str) -> SonarSourceConfig {
        SonarSourceConfig {
            device: device.to_string(),
            baud: 9600,
            filter: FilterMode::Median3,
            gains: AlphaBetaGains::default(),
            timeout: Duration::from_millis(300),
            reopen_interval: Duration::from_millis(500),
            rt: ThreadRt::default(),
        }
    }
}

/// One reading as queued: a distance, or "no target".
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct SonarReading {
    /// Frame arrival time, CLOCK_MONOTONIC µs.
    pub t_us: Micros,
    /// Filtered distance in m, None when the sensor saw no target.
    pub distance_m: Option<f32>,
}

/// What the sonar thread reports, readable from any thread.
#[derive(Debug, Default)]
pub struct SonarStatus {
    /// Present / silent.
    pub health: HealthCell,
    /// Valid frames.
    pub frames: AtomicU32,
    /// Malformed frames.
    pub bad_frames: AtomicU32,
    /// Frames with a value outside 300–5000 mm.
    pub out_of_range: AtomicU32,
    /// Bytes skipped while resynchronising.
    pub skipped_bytes: AtomicU32,
    /// Readings dropped because the queue was full.
    pub queue_full: AtomicU32,
    /// Times the device was (re)opened.
    pub opens: AtomicU32,
    filter: AtomicU8,
    last_error: Mutex<Option<String>>,
}

impl SonarStatus {
    /// The last error seen, if any.
    pub fn last_error(&self) -> Option<String> {
        self.last_error.lock().map(|e| e.clone()).unwrap_or(None)
    }

    fn set_error(&self, message: String) {
        if let Ok(mut e) = self.last_error.lock() {
            *e = Some(message);
        }
    }
}

/// The consumer's handle on a running sonar thread; stops it when dropped.
pub struct SonarHandle {
    consumer: Consumer<'static, SonarReading>,
    status: Arc<SonarStatus>,
    stop: Arc<AtomicBool>,
    thread: Option<JoinHandle<()>>,
    latest: Option<SonarReading>,
    timeout_us: Micros,
}

impl SonarHandle {
    /// Takes queued readings; returns the current distance, None when unknown
    /// (no target, or no frame within the timeout).
    pub fn current(&mut self, now_us: Micros) -> Option<RangeSample> {
        while let Some(reading) = self.consumer.dequeue() {
            self.latest = Some(reading);
        }
        let latest = self.latest?;
        if now_us.saturating_sub(latest.t_us) > self.timeout_us {
            return None;
        }
        latest.distance_m.map(|distance_m| RangeSample {
            t_us: latest.t_us,
            distance_m,
        })
    }

    /// Switches the filter (takes effect at the next frame).
    pub fn set_filter(&self, mode: FilterMode) {
        self.status.filter.store(mode.index(), Ordering::Relaxed);
    }

    /// The thread's status.
    pub fn status(&self) -> &Arc<SonarStatus> {
        &self.status
    }
}

impl Drop for SonarHandle {
    fn drop(&mut self) {
        self.stop.store(true, Ordering::Relaxed);
        if let Some(thread) = self.thread.take() {
            let _ = thread.join();
        }
    }
}

/// Starts the sonar thread.
pub fn spawn_sonar(config: SonarSourceConfig) -> io::Result<SonarHandle> {
    let queue: &'static mut Queue<SonarReading, QUEUE_CAPACITY> = Box::leak(Box::new(Queue::new()));
    let (producer, consumer) = queue.split();
    let status = Arc::new(SonarStatus::default());
    status
        .filter
        .store(config.filter.index(), Ordering::Relaxed);
    let stop = Arc::new(AtomicBool::new(false));
    let timeout_us = config.timeout.as_micros() as Micros;
    let worker = SonarWorker {
        tracker: RangeTracker::new(RangeFilter::new(config.filter, config.gains), timeout_us),
        parser: HrlvParser::new(),
        producer,
        status: status.clone(),
        stop: stop.clone(),
        last_frame_us: None,
        config: config.clone(),
    };
    let thread = rt::spawn("sonar", config.rt, move || worker.run())?;
    Ok(SonarHandle {
        consumer,
        status,
        stop,
        thread: Some(thread),
        latest: None,
        timeout_us,
    })
}

struct SonarWorker {
    config: SonarSourceConfig,
    tracker: RangeTracker,
    parser: HrlvParser,
    producer: Producer<'static, SonarReading>,
    status: Arc<SonarStatus>,
    stop: Arc<AtomicBool>,
    last_frame_us: Option<Micros>,
}

impl SonarWorker {
    fn run(mut self) {
        while !self.stop.load(Ordering::Relaxed) {
            match tty::open_raw(Path::new(&self.config.device), self.config.baud, true)
                .map(OwnedFd::from)
            {
                Ok(fd) => {
                    self.status.opens.fetch_add(1, Ordering::Relaxed);
                    if let Err(e) = self.read_until_error(&fd) {
                        self.status
                            .set_error(format!("{}: {e}", self.config.device));
                    }
                }
                Err(e) => {
                    // The error names the device.
                    self.status.set_error(e.to_string());
                    self.update_health(monotonic_us());
                    std::thread::sleep(self.config.reopen_interval);
                }
            }
        }
    }

    /// Reads frames until asked to stop (Ok) or the device fails (Err).
    fn read_until_error(&mut self, fd: &OwnedFd) -> io::Result<()> {
        let mut buf = [0u8; 64];
        while !self.stop.load(Ordering::Relaxed) {
            let mut fds = [PollFd::new(fd.as_fd(), PollFlags::POLLIN)];
            let ready = poll(&mut fds, PollTimeout::from(50u8)).map_err(io::Error::from)?;
            let revents = fds[0].revents().unwrap_or(PollFlags::empty());
            if ready > 0 && revents.intersects(PollFlags::POLLIN) {
                match nix::unistd::read(fd.as_fd(), &mut buf) {
                    Ok(0) => return Err(io::Error::other("end of file")),
                    Ok(n) => self.consume(&buf[..n], monotonic_us()),
                    Err(nix::errno::Errno::EAGAIN) => {}
                    Err(e) => return Err(io::Error::from(e)),
                }
            } else if revents.intersects(PollFlags::POLLHUP | PollFlags::POLLERR) {
                self.update_health(monotonic_us());
                // The other end went away; wait before asking again.
                std::thread::sleep(Duration::from_millis(20));
            }
            self.update_health(monotonic_us());
        }
        Ok(())
    }

    /// Parses bytes read at `t_read`; each frame is timed at its CR byte.
    fn consume(&mut self, bytes: &[u8], t_read: Micros) {
        let mode = FilterMode::from_index(self.status.filter.load(Ordering::Relaxed))
            .unwrap_or(self.config.filter);
        self.tracker.filter_mut().set_mode(mode);
        for (k, &byte) in bytes.iter().enumerate() {
            let Some(frame) = self.parser.push(byte) else {
                continue;
            };
            let after_cr = (bytes.len() - 1 - k) as Micros;
            let t = t_read.saturating_sub(after_cr * BYTE_TIME_US);
            self.last_frame_us = Some(t);
            let reading = SonarReading {
                t_us: t,
                distance_m: self.tracker.on_frame(t, frame).map(|s| s.distance_m),
            };
            if self.producer.enqueue(reading).is_err() {
                self.status.queue_full.fetch_add(1, Ordering::Relaxed);
            }
        }
        let counters = self.parser.counters();
        self.status.frames.store(counters.frames, Ordering::Relaxed);
        self.status
            .bad_frames
            .store(counters.bad_frames, Ordering::Relaxed);
        self.status
            .out_of_range
            .store(counters.out_of_range, Ordering::Relaxed);
        self.status
            .skipped_bytes
            .store(counters.skipped_bytes, Ordering::Relaxed);
    }

    fn update_health(&self, now: Micros) {
        let timeout = self.config.timeout.as_micros() as Micros;
        let health = match self.last_frame_us {
            None => Health::Absent,
            Some(t) if now.saturating_sub(t) <= timeout => Health::Ok,
            Some(_) => Health::Lost,
        };
        self.status.health.set(health);
    }
}
