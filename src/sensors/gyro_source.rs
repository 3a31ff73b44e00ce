//! The gyro thread: detects and configures the L3GD20H, estimates its bias,
//! drains the FIFO on every INT2 edge (or polls when no interrupt line is
//! configured), and hands timestamped samples to the pipeline through a
//! lock-free SPSC queue. Bus errors are retried; after too many in a row the
//! gyro is marked lost, a gap is reported, and the thread keeps trying to
//! re-detect it. Nothing here panics on bus or chip behaviour.

use crate::drivers::gyro::{AxisMap, BiasEstimator, GyroEvent, GyroReader, Wake};
use crate::drivers::gyro_buffer::GyroBuffer;
use crate::drivers::l3gd20h::{self, L3gd20h};
use crate::estimation::time::Micros;
use crate::platform::clock::monotonic_us;
#[cfg(any(feature = "rpi", feature = "linux-hal"))]
use crate::platform::hal::Edge;
use crate::platform::hal::{EdgeSource, StdDelay};
use crate::platform::rt::{self, ThreadRt};
use crate::sensors::health::{Health, HealthCell};
use embedded_hal::i2c::I2c;
use heapless::spsc::{Consumer, Producer, Queue};
use std::io;
use std::sync::atomic::{AtomicBool, AtomicI32, AtomicU32, AtomicU64, Ordering};
use std::sync::{Arc, Mutex};
use std::thread::JoinHandle;
use std::time::Duration;

/// Events the queue holds (0.6 s of samples at 800 Hz).
pub const QUEUE_CAPACITY: usize = 512;

/// Where the bias comes from.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum BiasSource {
    /// A calibrated bias (rad/s, camera axes), e.g. from a parameter.
    Stored([f32; 3]),
    /// Estimated from `samples` samples at start-up; if the sensor moves
    /// (per-axis standard deviation above `max_std_rad_s`) `fallback` is used.
    AtRest {
        /// Samples to average.
        samples: u32,
        /// Largest standard deviation accepted as "at rest".
        max_std_rad_s: f32,
        /// Bias used when the estimate is refused.
        fallback: [f32; 3],
    },
}

/// Settings of the gyro thread.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct GyroSourceConfig {
    /// Chip configuration.
    pub chip: l3gd20h::Config,
    /// Chip axes → camera axes.
    pub axes: AxisMap,
    /// Bias handling.
    pub bias: BiasSource,
    /// FIFO poll period when no interrupt line is configured.
    pub poll_interval: Duration,
    /// Failed FIFO services in a row before the gyro is declared lost.
    pub retries: u32,
    /// Time between detection attempts while absent or lost.
    pub redetect_interval: Duration,
    /// Time between temperature reads.
    pub temperature_interval: Duration,
    /// OUT_TEMP reading at 25 °C (part-specific offset; 0 if uncalibrated).
    pub raw_temp_at_25c: i8,
    /// Core and priority of the thread.
    pub rt: ThreadRt,
}

impl Default for GyroSourceConfig {
    fn default() -> Self {
        GyroSourceConfig {
            chip: l3gd20h::Config::default(),
            axes: AxisMap::IDENTITY,
            bias: BiasSource::AtRest {
                samples: 800,
                max_std_rad_s: 0.5f32.to_radians(),
                fallback: [0.0; 3],
            },
            poll_interval: Duration::from_millis(10),
            retries: 5,
            redetect_interval: Duration::from_millis(500),
            temperature_interval: Duration::from_secs(1),
            raw_temp_at_25c: 0,
            rt: ThreadRt::default(),
        }
    }
}

/// What the gyro thread reports, readable from any thread.
#[derive(Debug, Default)]
pub struct GyroStatus {
    /// Present / lost.
    pub health: HealthCell,
    /// Samples queued.
    pub samples: AtomicU64,
    /// FIFO overruns.
    pub overruns: AtomicU32,
    /// Gaps reported to the consumer.
    pub gaps: AtomicU32,
    /// Failed bus transactions (services, temperature reads).
    pub bus_errors: AtomicU32,
    /// Times the gyro was declared lost.
    pub losses: AtomicU32,
    /// Events dropped because the queue was full (each reported as a gap).
    pub queue_full: AtomicU32,
    /// Measured output data rate, mHz.
    pub odr_mhz: AtomicU32,
    /// Timing anchors rejected / timing re-anchored (diagnostics of the sample clock).
    pub clock_outliers: AtomicU32,
    /// Times the sample clock restarted.
    pub clock_restarts: AtomicU32,
    /// Temperature in 0.01 °C (i32::MIN until read).
    pub temperature_centi_c: AtomicI32,
    /// Bias in use, rad/s as f32 bits.
    bias_bits: [AtomicU32; 3],
    /// Last detection or bus error, for diagnostics.
    last_error: Mutex<Option<String>>,
}

impl GyroStatus {
    fn new() -> GyroStatus {
        GyroStatus {
            temperature_centi_c: AtomicI32::new(i32::MIN),
            ..GyroStatus::default()
        }
    }

    /// Bias in use (rad/s, camera axes).
    pub fn bias(&self) -> [f32; 3] {
        core::array::from_fn(|k| f32::from_bits(self.bias_bits[k].load(Ordering::Relaxed)))
    }

    /// Temperature in °C, once read.
    pub fn temperature_c(&self) -> Option<f32> {
        let v = self.temperature_centi_c.load(Ordering::Relaxed);
        (v != i32::MIN).then_some(v as f32 / 100.0)
    }

    /// Measured output data rate, Hz.
    pub fn odr_hz(&self) -> f32 {
        self.odr_mhz.load(Ordering::Relaxed) as f32 / 1000.0
    }

    /// The last error seen, if any.
    pub fn last_error(&self) -> Option<String> {
        self.last_error.lock().map(|e| e.clone()).unwrap_or(None)
    }

    fn set_error(&self, message: String) {
        if let Ok(mut e) = self.last_error.lock() {
            *e = Some(message);
        }
    }

    fn set_bias(&self, bias: [f32; 3]) {
        for (cell, v) in self.bias_bits.iter().zip(bias) {
            cell.store(v.to_bits(), Ordering::Relaxed);
        }
    }
}

/// The consumer's handle on a running gyro thread; stops it when dropped.
pub struct GyroHandle {
    consumer: Consumer<'static, GyroEvent>,
    status: Arc<GyroStatus>,
    stop: Arc<AtomicBool>,
    thread: Option<JoinHandle<()>>,
}

impl GyroHandle {
    /// Moves queued events into `buffer`; returns how many.
    pub fn drain_into(&mut self, buffer: &mut GyroBuffer) -> usize {
        buffer.fill_from(&mut self.consumer)
    }

    /// The thread's status.
    pub fn status(&self) -> &Arc<GyroStatus> {
        &self.status
    }
}

impl Drop for GyroHandle {
    fn drop(&mut self) {
        self.stop.store(true, Ordering::Relaxed);
        if let Some(thread) = self.thread.take() {
            let _ = thread.join();
        }
    }
}

/// Starts the gyro thread on `i2c`, woken by `edges` (INT2) or polling when None.
pub fn spawn_gyro<I2C, E>(
    i2c: I2C,
    edges: Option<E>,
    config: GyroSourceConfig,
) -> io::Result<GyroHandle>
where
    I2C: I2c + Send + 'static,
    E: EdgeSource + 'static,
{
    let mut device = Some((i2c, edges));
    let open = move || {
        device
            .take()
            .ok_or_else(|| io::Error::other("gyro bus already in use"))
    };
    spawn_gyro_opening(open, config)
}

/// Starts the gyro thread, which first opens its bus and INT2 line with
/// `open`, calling it again every `redetect_interval` while it fails (the
/// error is the status' last error): a bus that appears late is used once
/// it does.
pub fn spawn_gyro_opening<I2C, E>(
    mut open: impl FnMut() -> io::Result<(I2C, Option<E>)> + Send + 'static,
    config: GyroSourceConfig,
) -> io::Result<GyroHandle>
where
    I2C: I2c + 'static,
    E: EdgeSource + 'static,
{
    // One queue per gyro thread, alive for the rest of the process.
    let queue: &'static mut Queue<GyroEvent, QUEUE_CAPACITY> = Box::leak(Box::new(Queue::new()));
    let (producer, consumer) = queue.split();
    let status = Arc::new(GyroStatus::new());
    let stop = Arc::new(AtomicBool::new(false));
    let (thread_status, thread_stop) = (status.clone(), stop.clone());
    let thread = rt::spawn("gyro", config.rt, move || {
        let Some((i2c, edges)) =
            open_until_stopped(&mut open, &config, &thread_status, &thread_stop)
        else {
            return;
        };
        let worker = Worker {
            pump: Pump {
                config,
                edges,
                status: thread_status,
                stop: thread_stop,
                dither: 0x2545_F491,
            },
            sink: QueueSink::new(producer),
            bias: None,
            earlier_overruns: 0,
        };
        worker.run(i2c)
    })?;
    Ok(GyroHandle {
        consumer,
        status,
        stop,
        thread: Some(thread),
    })
}

/// Calls `open` until it succeeds (`None` if stopped first), every
/// `redetect_interval`, keeping its error as the last error.
fn open_until_stopped<T>(
    open: &mut impl FnMut() -> io::Result<T>,
    config: &GyroSourceConfig,
    status: &GyroStatus,
    stop: &AtomicBool,
) -> Option<T> {
    loop {
        if stop.load(Ordering::Relaxed) {
            return None;
        }
        match open() {
            Ok(device) => return Some(device),
            Err(e) => status.set_error(e.to_string()),
        }
        pause(config.redetect_interval, stop);
    }
}

/// Sleeps up to `duration`, waking early when `stop` is set.
fn pause(duration: Duration, stop: &AtomicBool) {
    let step = Duration::from_millis(10);
    let mut left = duration;
    while !left.is_zero() && !stop.load(Ordering::Relaxed) {
        let nap = left.min(step);
        std::thread::sleep(nap);
        left -= nap;
    }
}

/// Pushes events into the queue; a full queue or a reported gap becomes one
/// gap marker before the next sample that fits.
struct QueueSink {
    producer: Producer<'static, GyroEvent>,
    last_t: Option<Micros>,
    gap_pending: bool,
}

impl QueueSink {
    fn new(producer: Producer<'static, GyroEvent>) -> QueueSink {
        QueueSink {
            producer,
            last_t: None,
            gap_pending: false,
        }
    }

    fn mark_gap(&mut self) {
        self.gap_pending = self.last_t.is_some();
    }

    /// Returns false when an event was dropped for lack of space.
    fn push(&mut self, event: GyroEvent, status: &GyroStatus) -> bool {
        let sample = match event {
            GyroEvent::Gap { .. } => {
                self.mark_gap();
                return true;
            }
            GyroEvent::Sample(sample) => sample,
        };
        if self.gap_pending {
            let gap = GyroEvent::Gap {
                after_us: self.last_t.unwrap_or(0),
                before_us: sample.t_us,
            };
            if self.producer.enqueue(gap).is_err() {
                status.queue_full.fetch_add(1, Ordering::Relaxed);
                return false;
            }
            self.gap_pending = false;
            status.gaps.fetch_add(1, Ordering::Relaxed);
        }
        if self.producer.enqueue(GyroEvent::Sample(sample)).is_err() {
            status.queue_full.fetch_add(1, Ordering::Relaxed);
            self.mark_gap();
            return false;
        }
        self.last_t = Some(sample.t_us);
        status.samples.fetch_add(1, Ordering::Relaxed);
        true
    }
}

/// How a streaming phase ended.
enum StreamEnd {
    Stopped,
    Lost,
}

struct Worker<E> {
    pump: Pump<E>,
    sink: QueueSink,
    /// Bias settled at the first successful start, reused after re-detection.
    bias: Option<[f32; 3]>,
    /// Overruns counted by earlier readers (before a re-detection).
    earlier_overruns: u32,
}

impl<E: EdgeSource> Worker<E> {
    fn run<I2C: I2c>(mut self, i2c: I2C) {
        let config = self.pump.config;
        if self.pump.edges.is_none() {
            log::warn!(
                "no gyro interrupt line configured; polling the L3GD20H FIFO every {} ms (coarser timestamps)",
                config.poll_interval.as_millis()
            );
        }
        let status = self.pump.status.clone();
        let mut device = L3gd20h::new(i2c, config.chip);
        loop {
            if self.pump.stopping() {
                return;
            }
            if let Err(e) = device.init(&mut StdDelay) {
                status.set_error(format!("gyro detection: {e}"));
                self.pump.pause(config.redetect_interval);
                continue;
            }
            status.health.set(Health::Starting);
            let mut reader = GyroReader::new(device, config.axes);
            let end = match self.settle_bias(&mut reader) {
                Some(bias) => {
                    reader.set_bias(bias);
                    status.set_bias(bias);
                    status.health.set(Health::Ok);
                    self.stream(&mut reader)
                }
                None if self.pump.stopping() => StreamEnd::Stopped,
                None => StreamEnd::Lost,
            };
            self.earlier_overruns += reader.counters().overruns;
            device = reader.into_device();
            match end {
                StreamEnd::Stopped => return,
                StreamEnd::Lost => {
                    status.losses.fetch_add(1, Ordering::Relaxed);
                    status.health.set(Health::Lost);
                    self.sink.mark_gap();
                }
            }
        }
    }

    /// The bias to use: stored, previously settled, or estimated now.
    fn settle_bias<I2C: I2c>(&mut self, reader: &mut GyroReader<I2C>) -> Option<[f32; 3]> {
        if let Some(bias) = self.bias {
            return Some(bias);
        }
        let config = self.pump.config;
        let bias = match config.bias {
            BiasSource::Stored(bias) => bias,
            BiasSource::AtRest {
                samples,
                max_std_rad_s,
                fallback,
            } => {
                let mut estimator = BiasEstimator::default();
                let deadline = monotonic_us()
                    + (samples as f64 / config.chip.odr.hz() as f64 * 3e6) as Micros
                    + 1_000_000;
                while estimator.count() < samples && monotonic_us() < deadline {
                    let mut collect = |event: GyroEvent| {
                        if let GyroEvent::Sample(s) = event {
                            estimator.add(s.rate);
                        }
                    };
                    if !self.pump.pump(reader, &mut collect)? {
                        return None;
                    }
                }
                match estimator.finish(samples, max_std_rad_s) {
                    Ok(bias) => bias,
                    Err(e) => {
                        log::warn!("{e}; using the stored gyro bias");
                        self.pump.status.set_error(e.to_string());
                        fallback
                    }
                }
            }
        };
        self.bias = Some(bias);
        Some(bias)
    }

    /// Streams samples into the queue until lost or stopped.
    fn stream<I2C: I2c>(&mut self, reader: &mut GyroReader<I2C>) -> StreamEnd {
        let status = self.pump.status.clone();
        let config = self.pump.config;
        let mut next_temperature = monotonic_us();
        let silence_limit = (self.pump.expected_interval_us() * 10).max(200_000);
        let mut last_data = monotonic_us();
        loop {
            let mut delivered = 0usize;
            let sink = &mut self.sink;
            let mut deliver = |event: GyroEvent| {
                if sink.push(event, &status) {
                    delivered += 1;
                }
            };
            match self.pump.pump(reader, &mut deliver) {
                None => return StreamEnd::Stopped,
                Some(false) => return StreamEnd::Lost,
                Some(true) => {}
            }
            let now = monotonic_us();
            if delivered > 0 {
                last_data = now;
            } else if now.saturating_sub(last_data) > silence_limit {
                // Answers on the bus but produces nothing: reset or reconfigured behind our back.
                status.set_error("gyro stopped producing samples".into());
                return StreamEnd::Lost;
            }
            let counters = reader.counters();
            status
                .overruns
                .store(self.earlier_overruns + counters.overruns, Ordering::Relaxed);
            status.odr_mhz.store(
                (reader.measured_odr_hz() * 1000.0) as u32,
                Ordering::Relaxed,
            );
            if now >= next_temperature {
                next_temperature = now + config.temperature_interval.as_micros() as Micros;
                read_temperature(reader, &config, &status);
            }
        }
    }
}

fn read_temperature<I2C: I2c>(
    reader: &mut GyroReader<I2C>,
    config: &GyroSourceConfig,
    status: &GyroStatus,
) {
    match reader.device().read_temperature_raw() {
        Ok(raw) => {
            let c = l3gd20h::temperature_c(raw, config.raw_temp_at_25c);
            status
                .temperature_centi_c
                .store((c * 100.0) as i32, Ordering::Relaxed);
        }
        Err(e) => {
            status.bus_errors.fetch_add(1, Ordering::Relaxed);
            status.set_error(format!("gyro temperature: {e}"));
        }
    }
}

/// Waking up and servicing the FIFO, with retries.
struct Pump<E> {
    config: GyroSourceConfig,
    edges: Option<E>,
    status: Arc<GyroStatus>,
    stop: Arc<AtomicBool>,
    /// State of the poll-interval dither.
    dither: u32,
}

impl<E: EdgeSource> Pump<E> {
    fn stopping(&self) -> bool {
        self.stop.load(Ordering::Relaxed)
    }

    /// Sleeps up to `duration`, waking early when asked to stop.
    fn pause(&self, duration: Duration) {
        pause(duration, &self.stop);
    }

    /// One wake-up and FIFO service. Some(true): fine, Some(false): lost,
    /// None: asked to stop.
    fn pump<I2C: I2c>(
        &mut self,
        reader: &mut GyroReader<I2C>,
        sink: &mut impl FnMut(GyroEvent),
    ) -> Option<bool> {
        let mut failures = 0;
        loop {
            if self.stopping() {
                return None;
            }
            // Retries go straight back to the bus: the edge has already happened.
            let wake = if failures == 0 {
                self.wait()
            } else {
                Wake::Poll
            };
            match reader.service(wake, &mut monotonic_us, sink) {
                Ok(_) => return Some(true),
                Err(e) => {
                    failures += 1;
                    self.status.bus_errors.fetch_add(1, Ordering::Relaxed);
                    self.status.set_error(format!("gyro: {e}"));
                    if failures > self.config.retries {
                        return Some(false);
                    }
                    std::thread::sleep(Duration::from_millis(1));
                }
            }
        }
    }

    /// Waits for INT2 (bounded, so a missed edge only costs one interval) or
    /// sleeps one poll period.
    fn wait(&mut self) -> Wake {
        let timeout = Duration::from_micros(self.expected_interval_us() * 5 / 2);
        match self.edges.as_mut() {
            Some(edges) => match edges.wait_edge(timeout) {
                Ok(Some(t)) => Wake::Edge(t),
                Ok(None) => Wake::Poll,
                Err(e) => {
                    self.status.set_error(format!("gyro interrupt line: {e}"));
                    std::thread::sleep(self.config.poll_interval);
                    Wake::Poll
                }
            },
            None => {
                std::thread::sleep(self.config.poll_interval + self.dither_one_sample());
                Wake::Poll
            }
        }
    }

    /// A pseudo-random extra sleep of up to one sample period. A poll only
    /// says the newest sample is at most one period old; regular polls would
    /// sample that phase in a slow beat and bias the fitted rate, dithered
    /// polls average it out.
    fn dither_one_sample(&mut self) -> Duration {
        self.dither ^= self.dither << 13;
        self.dither ^= self.dither >> 17;
        self.dither ^= self.dither << 5;
        let period_us = 1e6 / self.config.chip.odr.hz() as f64;
        Duration::from_micros((self.dither as f64 / u32::MAX as f64 * period_us) as u64)
    }

    fn expected_interval_us(&self) -> Micros {
        self.config.chip.batch_interval_us()
    }
}

/// Starts the thread of the L3GD20H on `/dev/i2c-<bus>` with INT2 on
/// `int2` (polling when None or when the line cannot be opened); a bus
/// device that is missing is looked for again until it appears.
#[cfg(any(feature = "rpi", feature = "linux-hal"))]
pub fn spawn_hardware_gyro(
    bus: u8,
    int2: Option<&crate::platform::hal::GpioLine>,
    config: GyroSourceConfig,
) -> io::Result<GyroHandle> {
    let int2 = int2.cloned();
    let open = move || {
        let i2c = crate::platform::hal::open_i2c(bus)?;
        let edges = int2.as_ref().and_then(|line| {
            match crate::platform::hal::open_edges(line, Edge::Rising) {
                Ok(edges) => Some(edges),
                Err(e) => {
                    log::warn!("gyro interrupt line: {e}");
                    None
                }
            }
        });
        Ok((i2c, edges))
    };
    spawn_gyro_opening(open, config)
}
