//! The daemon's main loop.
//!
//! Threads:
//! - the frame thread paces the frame source in real time, runs the
//!   estimation pipeline and sends the flow messages frame-synchronously
//!   ([`FlowOutput`]): every message covers the same whole number of
//!   frames and leaves as soon as its last frame is processed;
//! - the service thread (the caller's) sends HEARTBEAT at 1 Hz whatever the
//!   camera does (and quality-0 flow at BFLOW_RATE while there is no
//!   camera), answers parameter requests and commands, tells the autopilot
//!   from its HEARTBEAT, hands the live output settings to the frame
//!   thread ([`LiveOutput`]) and reports link statistics;
//! - each link has its own reader and writer thread ([`Hub`]).
//!
//! Nothing in the frame path allocates or waits for I/O: settings and
//! latencies cross under short locks, messages go into fixed-capacity
//! queues.
//! The one exception is a change of a sensor's or the camera's state, which
//! is logged (and sent as STATUSTEXT) once.
//!
//! What the daemon tells the operator it logs and sends as STATUSTEXT
//! itself ([`report`]); other warnings and errors logged anywhere in the
//! process are forwarded as STATUSTEXT by the service thread (see
//! [`crate::platform::log`] for the rule).

use std::fmt;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::{Arc, Mutex};
use std::thread;
use std::time::Duration;

use crate::platform::clock::monotonic_us;
use crate::platform::log::{take_notices, REPORTED};
use mavlink::dialects::common::{MavMessage, MavSeverity};

use super::config::DaemonConfig;
use crate::app::inputs::{GyroDevice, SensorInputs, SensorMonitor};
use crate::app::output::{FlowOutput, Latencies, LatencySummary, LiveOutput};
use crate::app::record::{RecordHook, RecordStats};
use crate::app::settings::{camera_controls, OutputPlan, OutputSettings, Settings};
use crate::app::source::{self, FrameSource, SensorFrame};
use crate::camera::v4l2m2m::M2mCounters;
use crate::camera::{CameraControls, CameraCounters, CameraSpec, StreamStats};
use crate::estimation::flow::h264::H264Stats;
use crate::estimation::frame::{FrameProcessor, ProcessorConfig};
use crate::estimation::time::Micros;
use crate::link::autopilot::AutopilotDetector;
use crate::link::flow_window::FlowWindow;
use crate::link::hub::{Hub, Identity, Inbound, Outbox, Received, Sink};
use crate::link::messages::{self, DistanceCadence};
use crate::link::saver::{Persistence, Saver};
use crate::link::service::{ExitRequest, Service};
use crate::link::signing;
use crate::link::transport::LinkUrl;
use crate::params::{ParamId, Store};
use crate::platform::rt;

/// Interval between two parameters of a streamed list.
const PARAM_STREAM_INTERVAL_US: Micros = 10_000;
/// Longest the service loop waits for a request.
const MAX_WAIT_US: Micros = 20_000;
/// Time given to the writers to flush a reply before a reboot/shutdown.
const EXIT_FLUSH: Duration = Duration::from_millis(200);

/// Why the daemon returned.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Exit {
    /// The stop flag was set (SIGINT/SIGTERM).
    Stopped,
    /// `--duration` elapsed.
    Elapsed,
    /// MAV_CMD_PREFLIGHT_REBOOT_SHUTDOWN asked for a restart.
    Reboot,
    /// MAV_CMD_PREFLIGHT_REBOOT_SHUTDOWN asked for a shutdown.
    Shutdown,
}

/// The daemon could not start.
#[derive(Debug)]
pub struct DaemonError(pub String);

impl fmt::Display for DaemonError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(&self.0)
    }
}

impl std::error::Error for DaemonError {}

/// Runs the daemon until stopped, `config.duration` elapses or a reboot /
/// shutdown is commanded (`stop` is polled, so a signal handler may set
/// it). `notices` (configuration problems) are sent as
/// STATUSTEXT once the links are open.
pub fn run_daemon(
    config: &DaemonConfig,
    notices: &[String],
    stop: &AtomicBool,
) -> Result<Exit, DaemonError> {
    let mut notices = notices.to_vec();
    let mut settings = Settings::from_params(&config.params());
    settings.camera.focal_set =
        config.sources.is_set(ParamId::CamFx) || config.sources.is_set(ParamId::CamFy);
    settings.camera.centre_set =
        config.sources.is_set(ParamId::CamCx) || config.sources.is_set(ParamId::CamCy);
    let source = match &config.source {
        Some(spec) => match source::open(spec, config.flow, &settings.camera) {
            Ok(s) => Some(Box::new(s) as Box<dyn FrameSource>),
            Err(e) => {
                notices.push(format!("camera: {e}"));
                None
            }
        },
        None => None,
    };
    run_with_source(config, source, None, &notices, stop)
}

/// Like [`run_daemon`] with an already opened frame source (or none) and,
/// when given, a gyro in place of `config.sensors.gyro`: the entry point for
/// camera and sensor back-ends that the configuration cannot name.
pub fn run_with_source(
    config: &DaemonConfig,
    source: Option<Box<dyn FrameSource>>,
    gyro: Option<GyroDevice>,
    notices: &[String],
    stop: &AtomicBool,
) -> Result<Exit, DaemonError> {
    let params = &config.params();
    let settings = Settings::from_params(params);
    let identity = Arc::new(Identity::new(
        settings.identity.system,
        settings.identity.component,
    ));
    let (key, key_notice) = signing::startup_key(config.data_dir.as_deref());
    let mut hub = Hub::open_signed(
        &config.links,
        settings.link_baud,
        Arc::clone(&identity),
        settings.threads.link,
        key.as_ref(),
    )
    .map_err(|e| DaemonError(e.to_string()))?;
    let mut outbox = hub.outbox();
    if key.is_some() {
        log::info!("MAVLink signing on: unsigned frames are refused");
    }
    if let Some(n) = key_notice {
        report(&mut outbox, MavSeverity::MAV_SEVERITY_ERROR, &n);
    }
    for n in notices {
        log::warn!(target: REPORTED, "{n}");
    }
    for n in start_notices(notices) {
        notify(&mut outbox, MavSeverity::MAV_SEVERITY_WARNING, &n);
    }
    let persistence = config.data_dir.as_ref().map(|dir| {
        let mut reports = hub.outbox();
        let report_failure = move |text: &str| {
            report(&mut reports, MavSeverity::MAV_SEVERITY_WARNING, text);
        };
        Persistence::Async(Saver::start(Store::new(dir), report_failure, hub.outbox()))
    });
    let mut service = Service::from_sources(config.sources.clone(), persistence, identity);
    let camera_found: Arc<Mutex<Option<&'static CameraSpec>>> = Arc::new(Mutex::new(None));
    let found = Arc::clone(&camera_found);
    service.set_check(Box::new(move |index, p| {
        match found.lock().ok().and_then(|f| *f) {
            Some(spec) => source::camera_check(spec, index, p),
            None => Ok(()),
        }
    }));
    let heard = vec![AutopilotDetector::default(); config.links.len()];
    let live = LiveOutput {
        settings: settings.output,
        plans: heard.iter().map(|h| settings.output.plan(h)).collect(),
        camera: settings.camera.controls,
    };
    let shared_live = Arc::new(Mutex::new(live.clone()));
    let latencies = Arc::new(Mutex::new(Latencies::default()));
    let record_stats = Arc::new(RecordStats::default());
    let frames_stop = Arc::new(AtomicBool::new(false));
    let camera_alive = Arc::new(AtomicBool::new(source.is_some()));
    let camera_counters = Arc::new(Mutex::new(None));
    let stream_stats = Arc::new(Mutex::new(StreamStats::default()));
    // Real sensors report their own state changes; the data watch covers
    // the sensors that come with the frame source.
    let data_watch = (
        gyro.is_none() && config.sensors.gyro.is_none(),
        config.sensors.sonar.is_none(),
    );
    let (sensors, sensor_notices) = SensorInputs::open(&config.sensors, gyro, &settings);
    for n in &sensor_notices {
        report(&mut outbox, MavSeverity::MAV_SEVERITY_WARNING, n);
    }
    let sensor_monitor = sensors.monitor();
    // Without a camera nothing reads the sensors, but they are still watched.
    let mut unread_sensors = None;
    let frame_thread = match source {
        Some(source) => {
            let processor = settings.processor_for(source.camera());
            let outbox = Mutex::new(hub.outbox());
            let tell = move |text: &str| {
                if let Ok(mut outbox) = outbox.lock() {
                    report(&mut outbox, MavSeverity::MAV_SEVERITY_INFO, text);
                }
            };
            let record = RecordHook::new(
                config.record.clone(),
                settings.camera.fps,
                processor.pipeline.camera,
                Arc::new(tell),
                Arc::clone(&record_stats),
            );
            let worker = FrameWorker {
                sensors,
                record,
                data_watch,
                processor,
                range_timeout_us: settings.output.range_timeout.as_micros() as Micros,
                source,
                output: FlowOutput::new(settings.output.min_quality, config.links.len()),
                live: Arc::clone(&shared_live),
                current: live.clone(),
                latencies: Arc::clone(&latencies),
                outbox: hub.outbox(),
                stop: Arc::clone(&frames_stop),
                alive: Arc::clone(&camera_alive),
                counters: Arc::clone(&camera_counters),
                stream_stats: Arc::clone(&stream_stats),
                found: Arc::clone(&camera_found),
                camera_focal: None,
                applied: live.camera,
            };
            let thread = rt::spawn("frame", settings.threads.frame, move || worker.run())
                .map_err(|e| DaemonError(format!("cannot start the frame thread: {e}")))?;
            Some(thread)
        }
        None => {
            unread_sensors = Some(sensors);
            None
        }
    };
    if frame_thread.is_none() {
        report(
            &mut outbox,
            MavSeverity::MAV_SEVERITY_WARNING,
            "no camera: sending HEARTBEAT and parameters only",
        );
    }
    let mut service_loop = ServiceLoop {
        start_us: monotonic_us(),
        deadline_us: config
            .duration
            .map(|d| monotonic_us() + d.as_micros() as Micros),
        camera_alive,
        camera_counters,
        stream_stats,
        sensors: sensor_monitor,
        live,
        shared_live,
        heard,
        latencies,
        record_stats,
        distance: DistanceCadence::default(),
    };
    let exit = service_loop.run(&mut hub, &mut service, &mut outbox, stop);
    drop(unread_sensors);
    frames_stop.store(true, Ordering::Relaxed);
    if let Some(t) = frame_thread {
        // A panicked frame thread has already reported through the camera flag.
        let _ = t.join();
    }
    // Dropping the service writes any pending save before returning.
    drop(service);
    if matches!(exit, Exit::Reboot | Exit::Shutdown) {
        thread::sleep(EXIT_FLUSH);
    }
    hub.shutdown();
    if let Ok(l) = service_loop.latencies.lock() {
        let t = l.total.summary();
        log::info!(
            "frame-to-message latency: p50 {} us, p99 {} us, mean {} us, max {} us over {} messages",
            t.p50_us,
            t.p99_us,
            t.mean_us,
            t.max_us,
            t.count
        );
    }
    Ok(exit)
}

/// State of the service thread.
struct ServiceLoop {
    start_us: Micros,
    deadline_us: Option<Micros>,
    camera_alive: Arc<AtomicBool>,
    /// A live camera's counters, as the frame thread last saw them.
    camera_counters: Arc<Mutex<Option<CameraCounters>>>,
    /// The bitstream estimator's and the encoder's counters, as the frame
    /// thread last saw them.
    stream_stats: Arc<Mutex<StreamStats>>,
    /// The real sensors: their changes are reported, a missing one makes
    /// HEARTBEAT CRITICAL.
    sensors: SensorMonitor,
    /// The output settings last handed to the frame thread.
    live: LiveOutput,
    shared_live: Arc<Mutex<LiveOutput>>,
    /// The autopilots heard, per link.
    heard: Vec<AutopilotDetector>,
    latencies: Arc<Mutex<Latencies>>,
    /// The frame thread's recording counts.
    record_stats: Arc<RecordStats>,
    /// DISTANCE_SENSOR while there is no camera.
    distance: DistanceCadence,
}

impl ServiceLoop {
    fn run(
        &mut self,
        hub: &mut Hub,
        service: &mut Service,
        outbox: &mut Outbox,
        stop: &AtomicBool,
    ) -> Exit {
        let mut now = monotonic_us();
        let mut next_flow = now;
        let mut next_heartbeat = now;
        let mut next_stats = now + 1_000_000;
        let mut next_stream = now;
        loop {
            if stop.load(Ordering::Relaxed) {
                return Exit::Stopped;
            }
            if self.deadline_us.is_some_and(|d| now >= d) {
                return Exit::Elapsed;
            }
            match service.exit_request() {
                Some(ExitRequest::Reboot) => return Exit::Reboot,
                Some(ExitRequest::Shutdown) => return Exit::Shutdown,
                None => {}
            }
            for notice in take_notices() {
                let severity = match notice.level {
                    log::Level::Error => MavSeverity::MAV_SEVERITY_ERROR,
                    _ => MavSeverity::MAV_SEVERITY_WARNING,
                };
                notify(outbox, severity, &notice.text);
            }
            outbox.poll_statustext();
            self.sensors.check(now, |text| {
                report(outbox, MavSeverity::MAV_SEVERITY_WARNING, text);
            });
            let output = OutputSettings::from_params(service.params());
            self.publish(output, camera_controls(service.params()), hub.urls());
            if now >= next_heartbeat {
                let healthy = self.camera_alive.load(Ordering::Relaxed) && self.sensors.healthy();
                outbox.broadcast(&messages::heartbeat(healthy));
                next_heartbeat += 1_000_000;
            }
            if now >= next_flow {
                if !self.camera_alive.load(Ordering::Relaxed) {
                    self.send_no_flow(&output, now, outbox);
                }
                let period = output.flow_period.as_micros() as Micros;
                next_flow += period;
                if next_flow <= now {
                    next_flow = now + period;
                }
            }
            if let Some(period) = output.stats_period {
                if now >= next_stats {
                    self.send_stats(hub, service, now, outbox);
                    next_stats = now + period.as_micros() as Micros;
                }
            }
            if service.streaming() && now >= next_stream {
                service.poll_stream(outbox);
                next_stream = now + PARAM_STREAM_INTERVAL_US;
            }
            let mut wake = next_flow.min(next_heartbeat).min(now + MAX_WAIT_US);
            if service.streaming() {
                wake = wake.min(next_stream);
            }
            let wait = Duration::from_micros(wake.saturating_sub(monotonic_us()));
            if let Some(request) = hub.recv(wait) {
                self.listen(&request, hub.urls(), outbox);
                service.handle(&request, outbox);
            }
            now = monotonic_us();
        }
    }

    /// Hands changed output settings (or a changed plan) to the frame
    /// thread; logs each link's plan when it changes.
    fn publish(&mut self, settings: OutputSettings, camera: CameraControls, urls: &[LinkUrl]) {
        let mut changed = settings != self.live.settings || camera != self.live.camera;
        self.live.camera = camera;
        for (link, heard) in self.heard.iter().enumerate() {
            let plan = settings.plan(heard);
            if self.live.plans.get(link) == Some(&plan) {
                continue;
            }
            changed = true;
            log_plan(urls.get(link), &plan);
            if let Some(p) = self.live.plans.get_mut(link) {
                *p = plan;
            }
        }
        self.live.settings = settings;
        if changed {
            if let Ok(mut shared) = self.shared_live.lock() {
                shared.clone_from(&self.live);
            }
        }
    }

    /// Tells each link's autopilot from the HEARTBEATs it sends.
    fn listen(&mut self, request: &Inbound, urls: &[LinkUrl], outbox: &mut Outbox) {
        let Received::Message(MavMessage::HEARTBEAT(h)) = &request.message else {
            return;
        };
        let Some(heard) = self.heard.get_mut(request.link) else {
            return;
        };
        if let Some(verdict) = heard.heartbeat(h) {
            let link = urls
                .get(request.link)
                .map(|u| u.to_string())
                .unwrap_or_default();
            let text = format!(
                "autopilot: {} (system {}) on {link}",
                verdict.name(),
                request.header.system_id
            );
            report(outbox, MavSeverity::MAV_SEVERITY_INFO, &text);
        }
    }

    /// Flow of quality 0 while there is no camera, so the autopilot sees a
    /// sensor without an image rather than none.
    fn send_no_flow(&mut self, output: &OutputSettings, now: Micros, outbox: &mut Outbox) {
        let window = FlowWindow::default();
        let ctx = super::output::context(output, None, None, now);
        let distance_due = self.distance.due(None);
        for (link, plan) in self.live.plans.iter().enumerate() {
            if plan.messages.optical_flow_rad {
                outbox.telemetry(link, &messages::optical_flow_rad(&window, &ctx));
            }
            if plan.messages.optical_flow {
                outbox.telemetry(link, &messages::optical_flow(&window, &ctx, [0; 2]));
            }
            if plan.messages.distance_sensor && distance_due {
                outbox.telemetry(link, &messages::distance_sensor(&ctx));
            }
        }
    }

    /// Link counters as NAMED_VALUE_INT (names ≤ 10 characters), summed
    /// over all links.
    fn send_stats(&mut self, hub: &Hub, service: &Service, now: Micros, outbox: &mut Outbox) {
        let ms = ((now - self.start_us) / 1000) as u32;
        let latency: LatencySummary = match self.latencies.lock() {
            Ok(mut l) => l.take_period(),
            Err(_) => LatencySummary::default(),
        };
        let load = |counter: &AtomicU64| counter.load(Ordering::Relaxed) as i64;
        let sum = |f: &dyn Fn(&crate::link::hub::LinkStats) -> u64| -> i64 {
            hub.stats().iter().map(|s| f(s)).sum::<u64>() as i64
        };
        let counters = [
            ("RX_FRAMES", sum(&|s| s.rx_frames.load(Ordering::Relaxed))),
            ("RX_JUNK_B", sum(&|s| s.rx_junk_bytes())),
            (
                "RX_UNDEC",
                sum(&|s| s.rx_undecodable.load(Ordering::Relaxed)),
            ),
            ("RX_DROP", sum(&|s| s.rx_dropped.load(Ordering::Relaxed))),
            ("RX_NOSIG", sum(&|s| s.rx_unsigned.load(Ordering::Relaxed))),
            (
                "RX_BADSIG",
                sum(&|s| s.rx_bad_signature.load(Ordering::Relaxed)),
            ),
            (
                "RX_PEERREF",
                sum(&|s| s.rx_peer_refused.load(Ordering::Relaxed)),
            ),
            ("RX_IGNORE", service.ignored_requests() as i64),
            ("TX_FRAMES", sum(&|s| s.tx_frames.load(Ordering::Relaxed))),
            ("TX_DROP", sum(&|s| s.tx_dropped.load(Ordering::Relaxed))),
            ("TX_ST_DROP", outbox.statustext_dropped() as i64),
            ("LAT_US", latency.mean_us as i64),
            ("LAT_MAX_US", latency.max_us as i64),
            ("LAT_P50_US", latency.p50_us as i64),
            ("LAT_P99_US", latency.p99_us as i64),
            ("REC_FRAMES", load(&self.record_stats.queued)),
            ("REC_DROP", load(&self.record_stats.dropped)),
        ];
        for (name, value) in counters {
            outbox.broadcast_background(&messages::named_int(ms, name, value));
        }
        let camera = self.camera_counters.lock().ok().and_then(|c| *c);
        for (name, value) in camera.iter().flat_map(camera_counters) {
            outbox.broadcast_background(&messages::named_int(ms, name, value));
        }
        let stream = self.stream_stats.lock().map(|s| *s).unwrap_or_default();
        let h264 = stream.h264.iter().flat_map(h264_counters);
        for (name, value) in h264.chain(stream.m2m.iter().flat_map(m2m_counters)) {
            outbox.broadcast_background(&messages::named_int(ms, name, value));
        }
    }
}

/// The H.264 decoder's counters as NAMED_VALUE_INT names and values.
fn h264_counters(s: &H264Stats) -> [(&'static str, i64); 4] {
    let n = |v: u64| i64::try_from(v).unwrap_or(i64::MAX);
    [
        ("H264_AU", n(s.access_units)),
        ("H264_INTER", n(s.inter)),
        ("H264_INTRA", n(s.intra)),
        ("H264_ERR", n(s.errors)),
    ]
}

/// A hardware encoder's counters as NAMED_VALUE_INT names and values.
fn m2m_counters(c: &M2mCounters) -> [(&'static str, i64); 10] {
    let n = |v: u64| i64::try_from(v).unwrap_or(i64::MAX);
    [
        ("M2M_OPENS", n(c.opens)),
        ("M2M_IN", n(c.frames_in)),
        ("M2M_OUT", n(c.frames_out)),
        ("M2M_LOST", n(c.lost)),
        ("M2M_NOPTS", n(c.unpaired)),
        ("M2M_BUFERR", n(c.buffer_errors)),
        ("M2M_BIG", n(c.oversize)),
        ("M2M_HDR", n(c.headers)),
        ("M2M_STALL", n(c.stalls)),
        ("M2M_FAIL", n(c.failures)),
    ]
}

/// A live camera's counters as NAMED_VALUE_INT names (≤ 10 characters)
/// and values.
fn camera_counters(c: &CameraCounters) -> [(&'static str, i64); 9] {
    [
        ("CAM_NOVEC", c.missing_vectors.into()),
        ("CAM_UNPAIR", c.unpaired_vectors.into()),
        ("CAM_INTRA", c.intra.into()),
        ("CAM_NOPTS", c.unknown_pts.into()),
        ("CAM_OVERFL", c.overflows.into()),
        ("CAM_RESTRT", c.restarts.into()),
        ("CAM_STALL", c.stalls.into()),
        ("CAM_ERROR", c.errors.into()),
        ("CAM_DROP", c.dropped.into()),
    ]
}

/// The frame thread: source → frame processor → flow output, in real time.
struct FrameWorker {
    source: Box<dyn FrameSource>,
    sensors: SensorInputs,
    /// Records what the sensors produced (REC_ENABLE).
    record: RecordHook,
    /// Whether the frame data's gyro / range are watched for gaps.
    data_watch: (bool, bool),
    processor: ProcessorConfig,
    range_timeout_us: Micros,
    output: FlowOutput,
    live: Arc<Mutex<LiveOutput>>,
    /// The output settings of the frame being sent.
    current: LiveOutput,
    latencies: Arc<Mutex<Latencies>>,
    outbox: Outbox,
    stop: Arc<AtomicBool>,
    alive: Arc<AtomicBool>,
    /// Where the camera's counters go for the service thread.
    counters: Arc<Mutex<Option<CameraCounters>>>,
    /// Where the bitstream estimator's and encoder's counters go.
    stream_stats: Arc<Mutex<StreamStats>>,
    /// The camera found, for the service thread's PARAM_SET check.
    found: Arc<Mutex<Option<&'static CameraSpec>>>,
    /// A live camera's own focal lengths (px), which OPTICAL_FLOW's
    /// deci-pixels then use instead of CAM_FX/CAM_FY.
    camera_focal: Option<[f32; 2]>,
    /// The camera controls last handed to the source.
    applied: CameraControls,
}

/// A source more than this far behind real time is re-anchored.
const MAX_LAG_US: i64 = 1_000_000;

impl FrameWorker {
    fn run(mut self) {
        let mut processor = Box::new(FrameProcessor::new(self.processor));
        let mut frame = SensorFrame::boxed();
        let mut offset: Option<i64> = None;
        let (watch_gyro, watch_sonar) = self.data_watch;
        let mut watch = SensorWatch::new(
            self.processor.use_gyro && watch_gyro,
            self.processor.use_range && watch_sonar,
            self.range_timeout_us,
        );
        let mut backoff = source::Backoff::CAMERA;
        while !self.stop.load(Ordering::Relaxed) {
            self.source.expect(processor.expected_motion());
            let next = self.source.next_frame(&mut frame);
            self.camera_news(&mut processor);
            self.publish_stream_stats();
            match next {
                Ok(true) => self.back(&mut backoff),
                Ok(false) => {
                    self.lost("camera: source ended");
                    return;
                }
                Err(e) => {
                    self.lost(&format!("camera lost: {e}"));
                    let retry = monotonic_us() + backoff.failed().as_micros() as Micros;
                    if self.source.live() && sleep_until(retry, &self.stop) {
                        continue;
                    }
                    return;
                }
            }
            let source_t = frame.t_us as i64;
            let now = monotonic_us() as i64;
            let off = match offset {
                // A live camera's times are CLOCK_MONOTONIC already.
                _ if self.source.live() => 0,
                Some(o) if now - (source_t + o) <= MAX_LAG_US => o,
                _ => {
                    let o = now - source_t;
                    log::info!("source time {source_t} us = monotonic {now} us");
                    processor.restart_interval();
                    self.output.restart();
                    o
                }
            };
            offset = Some(off);
            frame.shift_time(off);
            if !sleep_until(frame.t_us, &self.stop) {
                return;
            }
            self.sensors.fill(&mut frame, &self.stop);
            if let Ok(live) = self.live.lock() {
                self.current.clone_from(&live);
            }
            if let Some(f) = self.camera_focal {
                self.current.settings.focal_px = f;
            }
            self.apply_controls();
            let recording = self.current.settings.record;
            self.record.frame(recording, self.source.video(), &frame);
            let estimate = processor.process(&frame);
            let range_fresh = processor.range_used().is_some();
            watch.update(&frame, range_fresh, &mut self.outbox);
            let change = self.output.frame(
                frame.t_us,
                estimate.as_ref(),
                processor.range_used(),
                frame.temperature_c,
                &self.current,
                monotonic_us(),
                &mut self.outbox,
                &self.latencies,
            );
            if let Some(c) = change {
                let text = format!(
                    "flow: 1 message per {} frames, {:.1} Hz at {:.1} fps",
                    c.frames_per_message, c.rate_hz, c.fps
                );
                report(&mut self.outbox, MavSeverity::MAV_SEVERITY_INFO, &text);
            }
        }
    }

    /// What a live camera has to say after a frame or a failure: its
    /// notices (reported), its camera model (the camera found sets the
    /// focal length, also of OPTICAL_FLOW's deci-pixels), its counters and
    /// what it can do.
    fn camera_news(&mut self, processor: &mut Box<FrameProcessor>) {
        if !self.source.live() {
            return;
        }
        while let Some(n) = self.source.take_notice() {
            let severity = if n.warning {
                MavSeverity::MAV_SEVERITY_WARNING
            } else {
                MavSeverity::MAV_SEVERITY_INFO
            };
            report(&mut self.outbox, severity, &n.text);
        }
        if let Some(model) = self.source.camera() {
            let i = model.intrinsics;
            self.camera_focal = Some([i.fx, i.fy]);
            if model != self.processor.pipeline.camera {
                log::info!(
                    "camera model: fx {} fy {} cx {} cy {} px",
                    i.fx,
                    i.fy,
                    i.cx,
                    i.cy
                );
                self.processor.pipeline.camera = model;
                self.record.set_camera(model);
                **processor = FrameProcessor::new(self.processor);
                self.output.restart();
            }
        }
        if let (Some(c), Ok(mut shared)) = (self.source.counters(), self.counters.lock()) {
            *shared = Some(c);
        }
        if let (Some(spec), Ok(mut found)) = (self.source.spec(), self.found.lock()) {
            *found = Some(spec);
        }
    }

    /// Hands the source's stream counters to the service thread, when it
    /// has any.
    fn publish_stream_stats(&mut self) {
        let stats = self.source.stream_stats();
        if stats == StreamStats::default() {
            return;
        }
        if let Ok(mut shared) = self.stream_stats.lock() {
            *shared = stats;
        }
    }

    /// Sets changed camera controls on the camera (one set of MMAL calls
    /// per change, like a state change's report).
    fn apply_controls(&mut self) {
        let wanted = self.current.camera;
        if wanted == self.applied {
            return;
        }
        self.applied = wanted;
        if let Err(e) = self.source.set_controls(&wanted) {
            report(
                &mut self.outbox,
                MavSeverity::MAV_SEVERITY_WARNING,
                &format!("camera: controls not set: {e}"),
            );
        }
    }

    fn lost(&mut self, text: &str) {
        self.alive.store(false, Ordering::Relaxed);
        report(&mut self.outbox, MavSeverity::MAV_SEVERITY_CRITICAL, text);
    }

    /// A frame came: a camera that was lost is back.
    fn back(&mut self, backoff: &mut source::Backoff) {
        backoff.succeeded();
        if !self.alive.swap(true, Ordering::Relaxed) {
            report(
                &mut self.outbox,
                MavSeverity::MAV_SEVERITY_INFO,
                "camera back",
            );
        }
    }
}

/// Frames in a row without gyro samples before the gyro counts as lost.
const GYRO_LOST_FRAMES: u32 = 3;

/// Reports the gyro and the sonar going silent and coming back, once per
/// change, logged and as STATUSTEXT (fixed texts).
struct SensorWatch {
    use_gyro: bool,
    use_sonar: bool,
    range_timeout_us: Micros,
    first_frame_us: Option<Micros>,
    gyro_gap: u32,
    gyro_lost: bool,
    sonar_lost: bool,
}

impl SensorWatch {
    fn new(use_gyro: bool, use_sonar: bool, range_timeout_us: Micros) -> Self {
        Self {
            use_gyro,
            use_sonar,
            range_timeout_us,
            first_frame_us: None,
            gyro_gap: 0,
            gyro_lost: false,
            sonar_lost: false,
        }
    }

    fn update(&mut self, frame: &SensorFrame, range_fresh: bool, outbox: &mut Outbox) {
        let first = *self.first_frame_us.get_or_insert(frame.t_us);
        if self.use_gyro && frame.gyro_present {
            self.gyro_gap = if frame.gyro.is_empty() {
                self.gyro_gap + 1
            } else {
                0
            };
            let lost = self.gyro_gap >= GYRO_LOST_FRAMES;
            if lost != self.gyro_lost {
                self.gyro_lost = lost;
                let text = if lost {
                    "gyro lost: gyro integrals sent as NaN"
                } else {
                    "gyro back"
                };
                report(outbox, MavSeverity::MAV_SEVERITY_WARNING, text);
            }
        }
        let settled = frame.t_us.saturating_sub(first) > self.range_timeout_us;
        if self.use_sonar && settled && range_fresh == self.sonar_lost {
            self.sonar_lost = !range_fresh;
            let text = if self.sonar_lost {
                "sonar lost: distance unknown (-1)"
            } else {
                "sonar back"
            };
            report(outbox, MavSeverity::MAV_SEVERITY_WARNING, text);
        }
    }
}

/// Start-up problems sent as STATUSTEXT: a ground station shows a few
/// lines, not thousands (a config file with a million bad keys); all of
/// them are in the log.
const MAX_START_NOTICES: usize = 8;

/// The start-up notices to send: the first few, then how many more the
/// log holds.
fn start_notices(notices: &[String]) -> Vec<String> {
    if notices.len() <= MAX_START_NOTICES {
        return notices.to_vec();
    }
    let shown = MAX_START_NOTICES - 1;
    let mut sent = notices[..shown].to_vec();
    sent.push(format!(
        "{} more start-up problems: see the log",
        notices.len() - shown
    ));
    sent
}

/// Tells the operator: logs `text` (error for ERROR and worse, warning
/// otherwise) as already reported and sends it as STATUSTEXT.
fn report(outbox: &mut Outbox, severity: MavSeverity, text: &str) {
    use MavSeverity::*;
    let level = match severity {
        MAV_SEVERITY_EMERGENCY
        | MAV_SEVERITY_ALERT
        | MAV_SEVERITY_CRITICAL
        | MAV_SEVERITY_ERROR => log::Level::Error,
        MAV_SEVERITY_WARNING => log::Level::Warn,
        _ => log::Level::Info,
    };
    log::log!(target: REPORTED, level, "{text}");
    notify(outbox, severity, text);
}

/// Sends `text` as STATUSTEXT on every link, through the links' rate limit.
fn notify(outbox: &mut Outbox, severity: MavSeverity, text: &str) {
    outbox.statustext(None, severity, text);
}

/// Logs what a link gets now.
fn log_plan(url: Option<&LinkUrl>, plan: &OutputPlan) {
    let link = url.map(|u| u.to_string()).unwrap_or_default();
    log::info!(
        "{link}: serving {}: OPTICAL_FLOW_RAD {}, OPTICAL_FLOW {} (flow_x/y {}), DISTANCE_SENSOR {}",
        plan.autopilot.name(),
        on_off(plan.messages.optical_flow_rad),
        on_off(plan.messages.optical_flow),
        if plan.ardupilot_flow_xy {
            "for ArduPilot"
        } else {
            "in deci-pixels"
        },
        on_off(plan.messages.distance_sensor),
    );
}

fn on_off(on: bool) -> &'static str {
    if on {
        "on"
    } else {
        "off"
    }
}

/// Sleeps until CLOCK_MONOTONIC reaches `t_us`; false if stopped meanwhile.
fn sleep_until(t_us: Micros, stop: &AtomicBool) -> bool {
    loop {
        if stop.load(Ordering::Relaxed) {
            return false;
        }
        let now = monotonic_us();
        if now >= t_us {
            return true;
        }
        thread::sleep(Duration::from_micros((t_us - now).min(100_000)));
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn camera_counters_have_short_distinct_names_and_their_values() {
        let c = CameraCounters {
            missing_vectors: 1,
            unpaired_vectors: 2,
            intra: 3,
            unknown_pts: 4,
            overflows: 5,
            restarts: 6,
            stalls: 7,
            errors: 8,
            dropped: 9,
        };
        let named = camera_counters(&c);
        let values: Vec<i64> = named.iter().map(|&(_, v)| v).collect();
        assert_eq!(values, [1, 2, 3, 4, 5, 6, 7, 8, 9]);
        for (i, (name, _)) in named.iter().enumerate() {
            assert!(name.len() <= 10, "{name}");
            assert!(named[..i].iter().all(|(n, _)| n != name), "{name} twice");
        }
    }

    #[test]
    fn stream_counters_have_short_names_distinct_from_the_others() {
        let h = H264Stats {
            access_units: 1,
            inter: 2,
            intra: 3,
            errors: 4,
        };
        let m = M2mCounters {
            opens: 5,
            frames_in: 6,
            frames_out: 7,
            lost: 8,
            unpaired: 9,
            buffer_errors: 10,
            oversize: 11,
            headers: 12,
            stalls: 13,
            failures: 14,
        };
        let mut named: Vec<(&str, i64)> = h264_counters(&h).to_vec();
        named.extend(m2m_counters(&m));
        let values: Vec<i64> = named.iter().map(|&(_, v)| v).collect();
        assert_eq!(values, (1..=14).collect::<Vec<i64>>());
        named.extend(camera_counters(&CameraCounters::default()));
        for (i, (name, _)) in named.iter().enumerate() {
            assert!(name.len() <= 10, "{name}");
            assert!(named[..i].iter().all(|(n, _)| n != name), "{name} twice");
        }
        let huge = H264Stats {
            access_units: u64::MAX,
            ..H264Stats::default()
        };
        assert_eq!(h264_counters(&huge)[0].1, i64::MAX);
    }

    #[test]
    fn many_start_up_problems_are_summarised() {
        let few: Vec<String> = (0..3).map(|i| format!("problem {i}")).collect();
        assert_eq!(start_notices(&few), few);
        let many: Vec<String> = (0..1_000_000).map(|i| format!("problem {i}")).collect();
        let sent = start_notices(&many);
        assert_eq!(sent.len(), MAX_START_NOTICES);
        assert_eq!(sent[0], "problem 0");
        assert_eq!(
            sent[MAX_START_NOTICES - 1],
            "999993 more start-up problems: see the log"
        );
    }
}
