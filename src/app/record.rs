//! Recording on the sensor: what the real sensors produced (the camera's
//! CME buffers, the frame times, the gyro samples and the range readings,
//! all on CLOCK_MONOTONIC) written as a dataset that `piflow replay` reads
//! (see [`crate::dataset`]; a recording has no `truth.csv`).
//!
//! REC_ENABLE switches recording on and off while the sensor runs
//! ([`RecordHook`]); `--record DIR` (or `record` in the config file) names
//! the directory and starts recording at boot, and without one the data
//! directory's `rec/` is used.
//!
//! The frame thread hands each frame to [`Recorder::push`], which copies it
//! into one of a fixed number of preallocated slots and queues it for the
//! writer thread without waiting: when no slot is free the frame is dropped
//! and counted, and the next recorded frame is marked as carrying no motion
//! (`frames.csv`'s `motion` 0), as is a frame the camera delivered without
//! motion information and the first frame of each recording: a replay never
//! pairs vectors with the wrong interval. Each recording has its own writer
//! thread, which opens, writes and closes the files; starting and closing a
//! recording never wait for them.
//!
//! Every recording goes into a new numbered directory under the recording
//! directory (`DIR/0001`, `DIR/0002`, …), so a restart never overwrites a
//! flight. The whole recording directory is bounded: before a frame would
//! take it over the limit the recording is closed and the operator told.
//!
//! Durability: `meta.json` is written first, marked [`live`](Meta::live);
//! the files are flushed and `fdatasync`ed every [`SYNC_INTERVAL`], so a
//! power cut loses at most that plus the queue (about one second at
//! 30 fps). The reader takes a live dataset's frames as far as both
//! `vectors.imv` and `frames.csv` hold them whole and ignores a torn last
//! line. A clean stop rewrites `meta.json` (atomically) with the frame
//! count.

use std::fmt::Write as _;
use std::fs::{self, File};
use std::io::{BufWriter, Write};
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::mpsc::{self, Receiver, RecvTimeoutError, SyncSender, TrySendError};
use std::sync::Arc;
use std::thread::{self, JoinHandle};
use std::time::{Duration, Instant};

use crate::camera::{PayloadKind, VideoFrame};
use crate::dataset::{self, Meta, FORMAT_VERSION};
use crate::estimation::flow::cme;
use crate::estimation::frame::{SensorFrame, MAX_GYRO_PER_FRAME, MAX_RANGE_PER_FRAME};
use crate::estimation::motion::camera::CameraModel;
use crate::estimation::time::Micros;
use crate::estimation::{GyroSample, RangeSample};

/// Default bound of the recording directory, MiB (about half an hour at
/// 480×480, 30 fps, gyro at 800 Hz).
pub const DEFAULT_LIMIT_MIB: u64 = 256;
/// Space left free on the file system for the parameters and the log.
pub const KEEP_FREE_BYTES: u64 = 4 << 20;
/// Largest bound accepted, MiB.
pub const MAX_LIMIT_MIB: u64 = 1 << 20;
/// The recording directory inside the data directory, when no other is
/// given.
pub const RECORD_SUBDIR: &str = "rec";
/// Frames the queue between the frame thread and the writer holds.
pub const QUEUE_FRAMES: usize = 16;
/// Interval between two flush + fdatasync of the files.
pub const SYNC_INTERVAL: Duration = Duration::from_millis(500);

/// Where and how much to record.
#[derive(Clone, Debug, PartialEq)]
pub struct RecordConfig {
    /// The recording directory (each recording in a numbered directory).
    pub dir: PathBuf,
    /// Most bytes the recording directory may hold, all recordings.
    pub limit_bytes: u64,
}

/// What the recording is of: the frame size, rate and camera model.
#[derive(Clone, Copy, Debug)]
pub struct RecordFormat {
    /// Frame width, px.
    pub width: u32,
    /// Frame height, px.
    pub height: u32,
    /// Nominal frame rate, Hz.
    pub fps: f32,
    /// The camera model the frames are processed with.
    pub camera: CameraModel,
    /// Bytes of the largest CME buffer.
    pub max_frame_bytes: usize,
}

/// One queued frame.
struct Slot {
    t_us: Micros,
    /// Whether the frame carries motion information; `cme` is all zeros
    /// when it does not.
    motion: bool,
    cme: Vec<u8>,
    gyro: heapless::Vec<GyroSample, MAX_GYRO_PER_FRAME>,
    range: heapless::Vec<RangeSample, MAX_RANGE_PER_FRAME>,
}

/// State shared between the frame thread and the writer of one recording.
#[derive(Default)]
struct Shared {
    /// The writer stopped (limit reached, write error, could not open).
    ended: AtomicBool,
    /// Frames dropped because no slot was free (or the buffer too big).
    dropped: AtomicU64,
}

/// Counts over every recording of a run, for the link statistics.
#[derive(Debug, Default)]
pub struct RecordStats {
    /// Frames queued for writing.
    pub queued: AtomicU64,
    /// Frames dropped because the writer was behind.
    pub dropped: AtomicU64,
}

/// The frame thread's end of a recording; dropping it closes the
/// recording and waits for the writer ([`Recorder::finish`] does not wait).
pub struct Recorder {
    free: Receiver<Box<Slot>>,
    full: Option<SyncSender<Box<Slot>>>,
    shared: Arc<Shared>,
    stats: Arc<RecordStats>,
    writer: Option<JoinHandle<()>>,
    /// Frame size of the recording.
    size: (u32, u32),
    /// Bytes of each frame's CME buffer.
    frame_bytes: usize,
    /// The frame before the next one was not recorded (dropped, or the
    /// recording starts): the next is marked as without motion.
    gap: bool,
}

/// Tells the operator (log and STATUSTEXT); called from the frame thread
/// and from the writer threads.
pub type Report = Arc<dyn Fn(&str) + Send + Sync>;

/// The frame thread's recording, switched on and off by REC_ENABLE: a
/// recording starts at the first frame with it on (when the frame size is
/// known) and closes when it goes off. Neither waits for the files.
pub struct RecordHook {
    config: Option<RecordConfig>,
    fps: f32,
    camera: CameraModel,
    report: Report,
    stats: Arc<RecordStats>,
    recorder: Option<Recorder>,
    /// A start was refused (no directory, no CME buffers): none is tried
    /// again until REC_ENABLE has been off.
    refused: bool,
    /// Writers still closing their recordings.
    closing: Vec<JoinHandle<()>>,
}

impl RecordHook {
    /// Recordings into `config` (`None`: there is nowhere to record) of
    /// frames processed with `camera` at a nominal `fps`, counted in
    /// `stats`; `report` tells the operator.
    pub fn new(
        config: Option<RecordConfig>,
        fps: f32,
        camera: CameraModel,
        report: Report,
        stats: Arc<RecordStats>,
    ) -> Self {
        Self {
            config,
            fps,
            camera,
            report,
            stats,
            recorder: None,
            refused: false,
            closing: Vec::new(),
        }
    }

    /// Records `frame` with its camera payload `video` while `enabled`
    /// (REC_ENABLE); none: the source has no camera payload, nothing is
    /// recorded. Starts and closes recordings as `enabled` changes, and
    /// starts a new one when the frame size changes; never blocks.
    pub fn frame(&mut self, enabled: bool, video: Option<&VideoFrame>, frame: &SensorFrame) {
        if !enabled {
            self.refused = false;
            self.finish();
            return;
        }
        let Some(video) = video else { return };
        if self
            .recorder
            .as_ref()
            .is_some_and(|r| r.size != (video.width, video.height))
        {
            (self.report)(&format!(
                "record: the frame size changed to {}x{}: a new recording",
                video.width, video.height
            ));
            self.finish();
        }
        if self.recorder.is_none() && !self.refused {
            self.start(video);
        }
        if let Some(r) = &mut self.recorder {
            r.push(video, frame);
        }
    }

    /// Starts a recording of frames like `video`, or says why not.
    fn start(&mut self, video: &VideoFrame) {
        self.reap();
        let refusal = match (&self.config, video.kind) {
            (None, _) => Some(
                "record: nowhere to record (no --record directory or data directory): not recording"
                    .to_string(),
            ),
            (Some(_), kind) if kind != PayloadKind::Cme => {
                Some("record: the camera delivers no CME buffers: not recording".to_string())
            }
            (Some(config), _) => {
                let format = RecordFormat {
                    width: video.width,
                    height: video.height,
                    fps: self.fps,
                    camera: self.camera,
                    max_frame_bytes: cme::frame_bytes(video.width, video.height),
                };
                let report = Arc::clone(&self.report);
                let stats = Arc::clone(&self.stats);
                match Recorder::start(config, &format, report, stats) {
                    Ok(r) => {
                        self.recorder = Some(r);
                        None
                    }
                    Err(e) => Some(e),
                }
            }
        };
        if let Some(text) = refusal {
            (self.report)(&text);
            self.refused = true;
        }
    }

    /// Closes the recording without waiting for its writer.
    fn finish(&mut self) {
        if let Some(writer) = self.recorder.take().and_then(Recorder::finish) {
            self.closing.push(writer);
        }
    }

    /// Joins the writers that have closed their recordings.
    fn reap(&mut self) {
        let (done, open): (Vec<_>, Vec<_>) =
            self.closing.drain(..).partition(JoinHandle::is_finished);
        self.closing = open;
        for writer in done {
            // A panicked writer has nothing left to close.
            let _ = writer.join();
        }
    }
}

impl Drop for RecordHook {
    fn drop(&mut self) {
        self.finish();
        for writer in self.closing.drain(..) {
            let _ = writer.join();
        }
    }
}

impl Recorder {
    /// Starts the writer of a new recording under `config.dir`; the writer
    /// opens the files and tells through `report` where it records, why it
    /// cannot, and when it ends. Frames pushed meanwhile wait in the queue.
    pub fn start(
        config: &RecordConfig,
        format: &RecordFormat,
        report: Report,
        stats: Arc<RecordStats>,
    ) -> Result<Self, String> {
        let (free_tx, free) = mpsc::sync_channel(QUEUE_FRAMES);
        let (full, full_rx) = mpsc::sync_channel(QUEUE_FRAMES);
        for _ in 0..QUEUE_FRAMES {
            let slot = Box::new(Slot {
                t_us: 0,
                motion: false,
                cme: Vec::with_capacity(format.max_frame_bytes),
                gyro: heapless::Vec::new(),
                range: heapless::Vec::new(),
            });
            // Cannot fail: the channel holds QUEUE_FRAMES and its receiver is alive.
            let _ = free_tx.try_send(slot);
        }
        let shared = Arc::new(Shared::default());
        let writer_shared = Arc::clone(&shared);
        let (config, writer_format) = (config.clone(), *format);
        let writer = thread::Builder::new()
            .name("record".into())
            .spawn(move || {
                match RecordingFiles::create(&config, &writer_format) {
                    Ok(files) => {
                        report(&format!("recording to {}", files.dir.display()));
                        write_loop(files, full_rx, free_tx, &writer_shared, &*report);
                    }
                    Err(e) => report(&e),
                }
                writer_shared.ended.store(true, Ordering::Relaxed);
            })
            .map_err(|e| format!("record: cannot start the writer thread: {e}"))?;
        Ok(Self {
            free,
            full: Some(full),
            shared,
            stats,
            writer: Some(writer),
            size: (format.width, format.height),
            frame_bytes: format.max_frame_bytes,
            gap: true,
        })
    }

    /// Queues one frame: its CME buffer and the samples `frame` carries.
    /// A frame without motion information, or after a frame that was not
    /// recorded, is written as such (zeros, `motion` 0). Never blocks, never
    /// allocates; drops (and counts) the frame when the writer is behind.
    pub fn push(&mut self, video: &VideoFrame, frame: &SensorFrame) {
        if self.shared.ended.load(Ordering::Relaxed) {
            return;
        }
        let motion = video.motion && !self.gap;
        // A buffer of another size is not this recording's.
        if video.motion && video.data.len() != self.frame_bytes {
            return self.drop_frame();
        }
        let Ok(mut slot) = self.free.try_recv() else {
            return self.drop_frame();
        };
        slot.t_us = frame.t_us;
        slot.motion = motion;
        slot.cme.clear();
        if motion {
            slot.cme.extend_from_slice(&video.data);
        } else {
            slot.cme.resize(self.frame_bytes, 0);
        }
        slot.gyro.clone_from(&frame.gyro);
        slot.range.clone_from(&frame.range);
        let Some(full) = &self.full else { return };
        match full.try_send(slot) {
            Ok(()) => {
                self.gap = false;
                self.stats.queued.fetch_add(1, Ordering::Relaxed);
            }
            Err(TrySendError::Full(_) | TrySendError::Disconnected(_)) => self.drop_frame(),
        }
    }

    fn drop_frame(&mut self) {
        self.gap = true;
        self.shared.dropped.fetch_add(1, Ordering::Relaxed);
        self.stats.dropped.fetch_add(1, Ordering::Relaxed);
    }

    /// Frames dropped so far.
    pub fn dropped(&self) -> u64 {
        self.shared.dropped.load(Ordering::Relaxed)
    }

    /// Whether the recording has ended (size limit, write error, could not
    /// open its files).
    pub fn ended(&self) -> bool {
        self.shared.ended.load(Ordering::Relaxed)
    }

    /// Closes the queue: the writer writes what is queued, closes the
    /// recording and ends. Its thread, to join.
    pub fn finish(mut self) -> Option<JoinHandle<()>> {
        self.full = None;
        self.writer.take()
    }
}

impl Drop for Recorder {
    fn drop(&mut self) {
        self.full = None;
        if let Some(writer) = self.writer.take() {
            // A panicked writer has nothing left to close.
            let _ = writer.join();
        }
    }
}

/// The writer thread: writes queued frames until the frame thread closes
/// the queue or the limit is reached, then closes the recording.
fn write_loop(
    mut files: RecordingFiles,
    full: Receiver<Box<Slot>>,
    free: SyncSender<Box<Slot>>,
    shared: &Shared,
    report: &dyn Fn(&str),
) {
    let mut outcome = Ok(Step::Written);
    let mut last_sync = Instant::now();
    loop {
        match full.recv_timeout(SYNC_INTERVAL) {
            Ok(slot) => {
                outcome = files.write(&slot);
                // Cannot block: the channel has room for every slot.
                let _ = free.try_send(slot);
                if !matches!(outcome, Ok(Step::Written)) {
                    break;
                }
            }
            Err(RecvTimeoutError::Timeout) => {}
            Err(RecvTimeoutError::Disconnected) => break,
        }
        if last_sync.elapsed() >= SYNC_INTERVAL {
            if let Err(e) = files.sync() {
                outcome = Err(e);
                break;
            }
            last_sync = Instant::now();
        }
    }
    shared.ended.store(true, Ordering::Relaxed);
    let dropped = shared.dropped.load(Ordering::Relaxed);
    let closed = files.close();
    let text = match (outcome, closed) {
        (Ok(Step::Written), Ok(frames)) => format!(
            "recording {} closed: {frames} frames, {dropped} dropped",
            files.dir.display()
        ),
        (Ok(Step::Limit), Ok(frames)) => format!(
            "recording stopped: size limit {} MiB reached ({}: {frames} frames, {dropped} dropped)",
            files.limit_bytes >> 20,
            files.dir.display()
        ),
        (Err(e), _) | (_, Err(e)) => format!("recording stopped: {e}"),
    };
    report(&text);
}

/// What became of a frame given to the writer.
#[derive(Clone, Copy, Debug, PartialEq)]
enum Step {
    /// Written.
    Written,
    /// Not written: it would take the directory over the limit.
    Limit,
}

/// The open files of one recording.
struct RecordingFiles {
    dir: PathBuf,
    meta: Meta,
    imv: BufWriter<File>,
    frames_csv: BufWriter<File>,
    gyro_csv: BufWriter<File>,
    range_csv: BufWriter<File>,
    frames: u32,
    first_last: Option<(Micros, Micros)>,
    /// Bytes of the recording directory (all recordings) so far.
    used_bytes: u64,
    limit_bytes: u64,
    /// Text of the frame being written (reused).
    frame_text: String,
    gyro_text: String,
    range_text: String,
}

impl RecordingFiles {
    /// Creates the next numbered directory and its files.
    fn create(config: &RecordConfig, format: &RecordFormat) -> Result<Self, String> {
        let io = |p: &Path, e: std::io::Error| format!("record: {}: {e}", p.display());
        fs::create_dir_all(&config.dir).map_err(|e| io(&config.dir, e))?;
        let used = tree_bytes(&config.dir);
        let limit_bytes = effective_limit(config, used);
        if used >= limit_bytes {
            return Err(format!(
                "record: {} holds {} MiB, limit {} MiB (file system free space included): not recording",
                config.dir.display(),
                used >> 20,
                limit_bytes >> 20
            ));
        }
        let dir = config.dir.join(format!("{:04}", next_number(&config.dir)));
        fs::create_dir(&dir).map_err(|e| io(&dir, e))?;
        let meta = meta_for(format);
        write_meta(&dir, &meta).map_err(|e| io(&dir.join("meta.json"), e))?;
        let open = |name: &str, header: &str| -> Result<BufWriter<File>, String> {
            let path = dir.join(name);
            let mut file = File::create(&path).map_err(|e| io(&path, e))?;
            if !header.is_empty() {
                writeln!(file, "{header}").map_err(|e| io(&path, e))?;
            }
            Ok(BufWriter::with_capacity(64 * 1024, file))
        };
        let mut files = Self {
            imv: open("vectors.imv", "")?,
            frames_csv: open("frames.csv", "frame,t_us,motion")?,
            gyro_csv: open("gyro.csv", "t_us,wx,wy,wz")?,
            range_csv: open("range.csv", "t_us,distance_m")?,
            meta,
            frames: 0,
            first_last: None,
            used_bytes: 0,
            limit_bytes,
            frame_text: String::new(),
            gyro_text: String::new(),
            range_text: String::new(),
            dir,
        };
        files.sync().map_err(|e| format!("record: {e}"))?;
        sync_dir(&config.dir).map_err(|e| io(&config.dir, e))?;
        files.used_bytes = tree_bytes(&config.dir);
        Ok(files)
    }

    /// Appends one frame, unless it would take the directory over the limit.
    fn write(&mut self, slot: &Slot) -> Result<Step, String> {
        self.frame_text.clear();
        self.gyro_text.clear();
        self.range_text.clear();
        // Writing into a String cannot fail.
        let motion = u8::from(slot.motion);
        let _ = writeln!(self.frame_text, "{},{},{motion}", self.frames, slot.t_us);
        for g in &slot.gyro {
            let [x, y, z] = g.rate;
            let _ = writeln!(self.gyro_text, "{},{x},{y},{z}", g.t_us);
        }
        for r in &slot.range {
            let _ = writeln!(self.range_text, "{},{}", r.t_us, r.distance_m);
        }
        let cost =
            (slot.cme.len() + self.frame_text.len()) + self.gyro_text.len() + self.range_text.len();
        // Room for the final meta.json, which may grow by a few digits.
        let reserve = 64;
        if self.used_bytes + cost as u64 + reserve > self.limit_bytes {
            return Ok(Step::Limit);
        }
        let io = |name: &str, e: std::io::Error| format!("{}/{name}: {e}", self.dir.display());
        self.imv
            .write_all(&slot.cme)
            .map_err(|e| io("vectors.imv", e))?;
        self.frames_csv
            .write_all(self.frame_text.as_bytes())
            .map_err(|e| io("frames.csv", e))?;
        self.gyro_csv
            .write_all(self.gyro_text.as_bytes())
            .map_err(|e| io("gyro.csv", e))?;
        self.range_csv
            .write_all(self.range_text.as_bytes())
            .map_err(|e| io("range.csv", e))?;
        self.used_bytes += cost as u64;
        self.frames += 1;
        let first = self.first_last.map_or(slot.t_us, |(f, _)| f);
        self.first_last = Some((first, slot.t_us));
        Ok(Step::Written)
    }

    /// Flushes every file to the card (data only: their sizes are the
    /// only metadata that matters and fdatasync covers it).
    fn sync(&mut self) -> Result<(), String> {
        let dir = &self.dir;
        for (name, w) in [
            ("vectors.imv", &mut self.imv),
            ("frames.csv", &mut self.frames_csv),
            ("gyro.csv", &mut self.gyro_csv),
            ("range.csv", &mut self.range_csv),
        ] {
            w.flush()
                .and_then(|()| w.get_ref().sync_data())
                .map_err(|e| format!("{}/{name}: {e}", dir.display()))?;
        }
        Ok(())
    }

    /// Syncs the files and replaces `meta.json` by the closed one; the
    /// frame count.
    fn close(&mut self) -> Result<u32, String> {
        self.sync()?;
        self.meta.frames = self.frames;
        self.meta.live = false;
        if let Some((first, last)) = self.first_last {
            if self.frames > 1 && last > first {
                let span_s = (last - first) as f64 * 1e-6;
                self.meta.fps = (f64::from(self.frames - 1) / span_s) as f32;
            }
        }
        write_meta(&self.dir, &self.meta)
            .map_err(|e| format!("{}/meta.json: {e}", self.dir.display()))?;
        Ok(self.frames)
    }
}

/// The `meta.json` of a recording just opened.
fn meta_for(format: &RecordFormat) -> Meta {
    let k = &format.camera.intrinsics;
    Meta {
        format_version: FORMAT_VERSION,
        width: format.width,
        height: format.height,
        fps: format.fps,
        frames: 0,
        intrinsics: dataset::Intrinsics {
            fx: f64::from(k.fx),
            fy: f64::from(k.fy),
            cx: f64::from(k.cx),
            cy: f64::from(k.cy),
        },
        distortion: format.camera.distortion.map(f64::from),
        scenario: None,
        live: true,
    }
}

/// Writes `meta.json` atomically (temporary file, fsync, rename, fsync of
/// the directory).
fn write_meta(dir: &Path, meta: &Meta) -> std::io::Result<()> {
    let json = serde_json::to_string_pretty(meta).map_err(std::io::Error::other)?;
    let tmp = dir.join("meta.json.tmp");
    let mut file = File::create(&tmp)?;
    file.write_all(json.as_bytes())?;
    file.write_all(b"\n")?;
    file.sync_all()?;
    fs::rename(&tmp, dir.join("meta.json"))?;
    sync_dir(dir)
}

fn sync_dir(dir: &Path) -> std::io::Result<()> {
    File::open(dir)?.sync_all()
}

/// The bound of the recording directory: the configured one, or less when
/// the file system has not that much room (keeping [`KEEP_FREE_BYTES`]).
fn effective_limit(config: &RecordConfig, used: u64) -> u64 {
    match free_bytes(&config.dir) {
        Ok(free) => {
            let room = used + free.saturating_sub(KEEP_FREE_BYTES);
            config.limit_bytes.min(room)
        }
        Err(e) => {
            log::warn!("record: {}: {e}", config.dir.display());
            config.limit_bytes
        }
    }
}

/// Bytes an unprivileged writer may still use on the file system of `dir`.
// The statvfs fields are 32-bit on armv7, 64-bit on the host.
#[allow(clippy::useless_conversion)]
fn free_bytes(dir: &Path) -> nix::Result<u64> {
    let fs = nix::sys::statvfs::statvfs(dir)?;
    Ok(u64::from(fs.blocks_available()).saturating_mul(u64::from(fs.fragment_size())))
}

/// One more than the largest numbered directory in `dir` (1 for none).
fn next_number(dir: &Path) -> u32 {
    let Ok(entries) = fs::read_dir(dir) else {
        return 1;
    };
    entries
        .filter_map(|e| e.ok()?.file_name().to_str()?.parse::<u32>().ok())
        .max()
        .map_or(1, |n| n.saturating_add(1))
}

/// Bytes of the regular files under `dir` (unreadable entries count 0).
fn tree_bytes(dir: &Path) -> u64 {
    let Ok(entries) = fs::read_dir(dir) else {
        return 0;
    };
    entries
        .filter_map(Result::ok)
        .map(|e| match e.file_type() {
            Ok(t) if t.is_dir() => tree_bytes(&e.path()),
            Ok(t) if t.is_file() => e.metadata().map_or(0, |m| m.len()),
            _ => 0,
        })
        .sum()
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::dataset::Dataset;
    use std::sync::Mutex;

    const W: u32 = 64;
    const H: u32 = 32;

    fn format() -> RecordFormat {
        RecordFormat {
            width: W,
            height: H,
            fps: 30.0,
            camera: CameraModel::camera_v2(W, H),
            max_frame_bytes: cme::frame_bytes(W, H),
        }
    }

    type Texts = Arc<Mutex<Vec<String>>>;

    /// A report that lands in the returned list.
    fn reports() -> (Report, Texts) {
        let texts = Arc::new(Mutex::new(Vec::new()));
        let sink = Arc::clone(&texts);
        let report: Report = Arc::new(move |t: &str| sink.lock().unwrap().push(t.to_string()));
        (report, texts)
    }

    fn config(dir: &Path, limit_bytes: u64) -> RecordConfig {
        RecordConfig {
            dir: dir.to_path_buf(),
            limit_bytes,
        }
    }

    /// A recorder whose reports land in the returned list, once its
    /// writer has opened the files (or failed to).
    fn start(dir: &Path, limit_bytes: u64) -> (Recorder, Texts) {
        let (report, texts) = reports();
        let stats = Arc::new(RecordStats::default());
        let config = config(dir, limit_bytes);
        let recorder = Recorder::start(&config, &format(), report, stats).unwrap();
        let waited = Instant::now();
        while texts.lock().unwrap().is_empty() && waited.elapsed() < Duration::from_secs(5) {
            thread::sleep(Duration::from_millis(2));
        }
        (recorder, texts)
    }

    /// Waits until the writer of `recorder` has ended.
    fn wait_ended(recorder: &Recorder) {
        let waited = Instant::now();
        while !recorder.ended() && waited.elapsed() < Duration::from_secs(5) {
            thread::sleep(Duration::from_millis(10));
        }
        assert!(recorder.ended());
    }

    /// Frame `i`: a CME buffer of byte `i`, 8 gyro samples, 1 range reading.
    fn frame(i: u64) -> (VideoFrame, Box<SensorFrame>) {
        let mut video = VideoFrame::with_capacity(PayloadKind::Cme, cme::frame_bytes(W, H));
        video.fill(
            1_000_000 + i * 33_333,
            W,
            H,
            &vec![i as u8; cme::frame_bytes(W, H)],
        );
        let mut f = SensorFrame::boxed();
        f.t_us = video.t_us;
        for k in 0..8 {
            let g = GyroSample {
                t_us: video.t_us - 33_333 + (k + 1) * 4_166,
                rate: [0.01 * k as f32, -0.5, 1.0 / 3.0],
            };
            f.gyro.push(g).unwrap();
        }
        f.range
            .push(RangeSample {
                t_us: video.t_us - 1,
                distance_m: 0.5 + i as f32 * 1e-3,
            })
            .unwrap();
        (video, f)
    }

    /// Pushes frames `from..to`, pausing so the writer keeps up.
    fn push(recorder: &mut Recorder, range: std::ops::Range<u64>) {
        for i in range {
            let (video, f) = frame(i);
            recorder.push(&video, &f);
            thread::sleep(Duration::from_millis(2));
        }
    }

    #[test]
    fn a_closed_recording_loads_with_every_value() {
        let dir = tempfile::tempdir().unwrap();
        let (mut recorder, texts) = start(dir.path(), 1 << 30);
        push(&mut recorder, 0..20);
        assert_eq!(recorder.dropped(), 0);
        drop(recorder);
        let d = Dataset::load(&dir.path().join("0001")).unwrap();
        assert!(!d.meta.live);
        assert_eq!(d.meta.frames, 20);
        assert!(d.truth.is_empty());
        assert_eq!(d.cme_frame(7).unwrap()[0], 7);
        // The first frame's vectors come from a frame not recorded.
        assert_eq!(d.cme_frame(0).unwrap(), vec![0; cme::frame_bytes(W, H)]);
        assert!(!d.motion[0] && d.motion[1..].iter().all(|&m| m));
        assert_eq!(d.gyro.len(), 160);
        let (_, f) = frame(19);
        assert_eq!(d.gyro[159], f.gyro[7]);
        assert_eq!(d.range[19], f.range[0]);
        assert_eq!(d.frame_times[19], f.t_us);
        let texts = texts.lock().unwrap();
        assert!(
            texts[1].ends_with("closed: 20 frames, 0 dropped"),
            "{texts:?}"
        );
    }

    #[test]
    fn each_recording_gets_a_new_directory() {
        let dir = tempfile::tempdir().unwrap();
        for _ in 0..2 {
            let (mut recorder, _) = start(dir.path(), 1 << 30);
            push(&mut recorder, 0..2);
        }
        assert_eq!(
            Dataset::load(&dir.path().join("0001")).unwrap().meta.frames,
            2
        );
        assert_eq!(
            Dataset::load(&dir.path().join("0002")).unwrap().meta.frames,
            2
        );
    }

    #[test]
    fn the_size_limit_stops_the_recording_cleanly() {
        let dir = tempfile::tempdir().unwrap();
        let limit = 8_000;
        let (mut recorder, texts) = start(dir.path(), limit);
        push(&mut recorder, 0..40);
        wait_ended(&recorder);
        drop(recorder);
        let used = tree_bytes(dir.path());
        assert!(used <= limit, "{used} bytes over the limit {limit}");
        let d = Dataset::load(&dir.path().join("0001")).unwrap();
        assert!((5..40).contains(&d.meta.frames), "{} frames", d.meta.frames);
        let texts = texts.lock().unwrap();
        assert!(
            texts
                .last()
                .unwrap()
                .starts_with("recording stopped: size limit"),
            "{texts:?}"
        );
        drop(texts);
        // A full directory refuses the next recording.
        let (mut refused, texts) = start(dir.path(), used);
        wait_ended(&refused);
        push(&mut refused, 0..2);
        assert_eq!(refused.dropped(), 0, "an ended recording takes nothing");
        let texts = texts.lock().unwrap();
        assert!(texts[0].ends_with("not recording"), "{texts:?}");
    }

    #[test]
    fn the_file_systems_free_space_bounds_the_limit() {
        let dir = tempfile::tempdir().unwrap();
        let config = RecordConfig {
            dir: dir.path().to_path_buf(),
            limit_bytes: u64::MAX,
        };
        let free = free_bytes(dir.path()).unwrap();
        let limit = effective_limit(&config, 1000);
        assert!(
            limit < u64::MAX && limit <= free + 1000,
            "{limit} of {free}"
        );
        let small = RecordConfig {
            limit_bytes: 5000,
            ..config
        };
        assert_eq!(effective_limit(&small, 1000), 5000);
    }

    #[test]
    fn a_full_queue_drops_and_counts_without_waiting() {
        let dir = tempfile::tempdir().unwrap();
        let (mut recorder, _) = start(dir.path(), 1 << 30);
        let frames: Vec<_> = (0..2000).map(frame).collect();
        // Faster than any writer: some frames find no free slot.
        for (video, f) in &frames {
            recorder.push(video, f);
        }
        let dropped = recorder.dropped();
        drop(recorder);
        let d = Dataset::load(&dir.path().join("0001")).unwrap();
        assert!(dropped > 0);
        assert_eq!(u64::from(d.meta.frames) + dropped, 2000);
        // A frame with motion follows the frame before it: its vectors are
        // paired with their own interval, never across a dropped frame.
        let marked = d.motion.iter().filter(|&&m| !m).count();
        assert!((1..=dropped as usize + 1).contains(&marked), "{marked}");
        for k in 1..d.frame_times.len() {
            if d.motion[k] {
                assert_eq!(d.frame_times[k] - d.frame_times[k - 1], 33_333, "frame {k}");
                let index = (d.frame_times[k] - 1_000_000) / 33_333;
                assert_eq!(d.cme_frame(k).unwrap()[0], index as u8, "frame {k}");
            }
        }
    }

    #[test]
    fn a_frame_without_motion_is_recorded_as_such_in_its_place() {
        let dir = tempfile::tempdir().unwrap();
        let (mut recorder, _) = start(dir.path(), 1 << 30);
        push(&mut recorder, 0..3);
        // An intra frame: the camera's buffer is empty.
        let (mut video, f) = frame(3);
        video.mark_no_motion(video.t_us, W, H);
        recorder.push(&video, &f);
        push(&mut recorder, 4..6);
        drop(recorder);
        let d = Dataset::load(&dir.path().join("0001")).unwrap();
        assert_eq!(d.meta.frames, 6);
        assert_eq!(d.motion, [false, true, true, false, true, true]);
        assert_eq!(d.cme_frame(4).unwrap()[0], 4);
        assert_eq!(d.frame_times[3], f.t_us);
    }

    /// A hook on `dir` (none: no directory) whose reports land in the list.
    fn hook(dir: Option<&Path>) -> (RecordHook, Texts, Arc<RecordStats>) {
        let (report, texts) = reports();
        let stats = Arc::new(RecordStats::default());
        let config = dir.map(|d| config(d, 1 << 30));
        let camera = CameraModel::camera_v2(W, H);
        let hook = RecordHook::new(config, 30.0, camera, report, Arc::clone(&stats));
        (hook, texts, stats)
    }

    /// Gives frames `range` to `hook` with REC_ENABLE `enabled`.
    fn feed(hook: &mut RecordHook, enabled: bool, range: std::ops::Range<u64>) {
        for i in range {
            let (video, f) = frame(i);
            hook.frame(enabled, Some(&video), &f);
            thread::sleep(Duration::from_millis(2));
        }
    }

    #[test]
    fn rec_enable_starts_and_closes_recordings() {
        let dir = tempfile::tempdir().unwrap();
        let rec = dir.path().join("rec");
        let (mut hook, texts, stats) = hook(Some(&rec));
        feed(&mut hook, false, 0..3);
        assert!(!rec.exists(), "nothing recorded while off");
        feed(&mut hook, true, 3..8);
        feed(&mut hook, false, 8..10);
        feed(&mut hook, true, 10..14);
        drop(hook);
        let first = Dataset::load(&rec.join("0001")).unwrap();
        let second = Dataset::load(&rec.join("0002")).unwrap();
        assert_eq!((first.meta.frames, second.meta.frames), (5, 4));
        assert_eq!(second.cme_frame(1).unwrap()[0], 11);
        assert_eq!(stats.queued.load(Ordering::Relaxed), 9);
        let texts = texts.lock().unwrap();
        assert_eq!(texts.len(), 4, "{texts:?}");
    }

    #[test]
    fn without_a_directory_rec_enable_is_refused_once_until_switched_off() {
        let (mut hook, texts, stats) = hook(None);
        feed(&mut hook, true, 0..3);
        feed(&mut hook, false, 3..4);
        feed(&mut hook, true, 4..5);
        assert_eq!(stats.queued.load(Ordering::Relaxed), 0);
        let texts = texts.lock().unwrap();
        assert_eq!(texts.len(), 2, "{texts:?}");
        assert!(texts[0].contains("nowhere to record"), "{texts:?}");
    }

    #[test]
    fn a_new_frame_size_starts_a_new_recording() {
        let dir = tempfile::tempdir().unwrap();
        let (mut hook, _, _) = hook(Some(dir.path()));
        feed(&mut hook, true, 0..3);
        let mut video = VideoFrame::with_capacity(PayloadKind::Cme, cme::frame_bytes(2 * W, H));
        for i in 3..5 {
            let (_, f) = frame(i);
            video.fill(f.t_us, 2 * W, H, &vec![9; cme::frame_bytes(2 * W, H)]);
            hook.frame(true, Some(&video), &f);
        }
        drop(hook);
        let first = Dataset::load(&dir.path().join("0001")).unwrap();
        let second = Dataset::load(&dir.path().join("0002")).unwrap();
        assert_eq!((first.meta.width, first.meta.frames), (W, 3));
        assert_eq!((second.meta.width, second.meta.frames), (2 * W, 2));
    }

    /// What a power cut leaves: the files of a live recording, each cut
    /// at an arbitrary byte.
    #[test]
    fn a_recording_cut_by_a_power_loss_still_loads() {
        let dir = tempfile::tempdir().unwrap();
        let (mut recorder, _) = start(dir.path(), 1 << 30);
        push(&mut recorder, 0..20);
        thread::sleep(SYNC_INTERVAL * 3);
        let live = dir.path().join("0001");
        let cut = dir.path().join("cut");
        fs::create_dir(&cut).unwrap();
        for name in [
            "meta.json",
            "vectors.imv",
            "frames.csv",
            "gyro.csv",
            "range.csv",
        ] {
            let bytes = fs::read(live.join(name)).unwrap();
            let keep = match name {
                "vectors.imv" => bytes.len() - cme::frame_bytes(W, H) / 2,
                "frames.csv" | "gyro.csv" | "range.csv" => bytes.len() - 3,
                _ => bytes.len(),
            };
            fs::write(cut.join(name), &bytes[..keep]).unwrap();
        }
        assert_eq!(recorder.dropped(), 0);
        drop(recorder);
        let d = Dataset::load(&cut).unwrap();
        assert!(d.meta.live);
        // Frame 19 is torn in vectors.imv and frames.csv.
        assert_eq!(d.meta.frames, 19);
        assert_eq!(d.frame_times.len(), 19);
        assert_eq!(d.imv.len(), 19 * cme::frame_bytes(W, H));
        // The torn last gyro and range lines are left out.
        assert_eq!(d.gyro.len(), 159);
        assert_eq!(d.range.len(), 19);
        // A closed dataset with a torn line is still refused.
        let mut meta: Meta =
            serde_json::from_str(&fs::read_to_string(live.join("meta.json")).unwrap()).unwrap();
        meta.live = false;
        meta.frames = 19;
        fs::write(cut.join("meta.json"), serde_json::to_string(&meta).unwrap()).unwrap();
        fs::write(cut.join("vectors.imv"), &d.imv).unwrap();
        let e = Dataset::load(&cut).unwrap_err();
        assert!(e.file.ends_with("frames.csv"), "{e}");
    }
}
