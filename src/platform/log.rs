//! The system log, backend of the `log` facade: every line goes to the
//! console (stderr) and, once the data partition is mounted, to a
//! size-bounded, rotated file on it. [`install`] makes it the backend;
//! `piflowd` does so first thing, as PID 1 and as an ordinary process.
//!
//! Lines logged before a file is attached are kept (up to a bound) and
//! written to the file when it is attached, so the boot is on record too.
//! A line reads `[   12.345] piflowd warn: message` (seconds since boot,
//! level `info`, `warn` or `error`); debug and trace records are dropped.
//!
//! Every warning and error reaches the ground station as one STATUSTEXT
//! (within the links' STATUSTEXT rate limit), by exactly one of two paths:
//! - what the daemon tells the operator itself (sensor and camera state,
//!   configuration problems, failed saves) it sends as STATUSTEXT at once,
//!   with its severity, and logs under the target [`REPORTED`]; the log
//!   keeps no notice of those;
//! - every other warning or error (PID 1, links, sensor threads, real-time
//!   set-up) is kept as a [`Notice`] (at most 32 pending), which the
//!   running daemon takes with [`take_notices`] and sends; notices logged
//!   while no daemon runs (the boot, a restart) wait for the next one.

use std::fs::{File, OpenOptions};
use std::io::Write;
use std::path::{Path, PathBuf};
use std::sync::Mutex;

use log::{Level, LevelFilter, Metadata, Record};

/// Target of the records the daemon has already sent as STATUSTEXT:
/// logged like any other, never kept as a [`Notice`].
pub const REPORTED: &str = "piflowd::reported";

/// A log file that is renamed to `NAME.1` (`NAME.1` → `NAME.2`, …) when it
/// would grow past `max_bytes`, keeping `keep` old files: the log never
/// takes more than `(keep + 1) · max_bytes` of the data partition.
#[derive(Debug)]
pub struct RotatingFile {
    path: PathBuf,
    max_bytes: u64,
    keep: u32,
    file: File,
    size: u64,
}

impl RotatingFile {
    /// Opens (appends to) `path`.
    pub fn open(path: &Path, max_bytes: u64, keep: u32) -> std::io::Result<Self> {
        let file = OpenOptions::new().create(true).append(true).open(path)?;
        let size = file.metadata()?.len();
        Ok(Self {
            path: path.to_path_buf(),
            max_bytes,
            keep,
            file,
            size,
        })
    }

    /// Appends one line (a newline is added), rotating first if needed.
    pub fn write_line(&mut self, line: &str) -> std::io::Result<()> {
        let length = line.len() as u64 + 1;
        if self.size > 0 && self.size + length > self.max_bytes {
            self.rotate()?;
        }
        self.file.write_all(line.as_bytes())?;
        self.file.write_all(b"\n")?;
        self.size += length;
        Ok(())
    }

    /// Flushes the file to the storage device.
    pub fn sync(&self) -> std::io::Result<()> {
        self.file.sync_data()
    }

    fn numbered(&self, n: u32) -> PathBuf {
        let mut name = self.path.as_os_str().to_owned();
        name.push(format!(".{n}"));
        PathBuf::from(name)
    }

    fn rotate(&mut self) -> std::io::Result<()> {
        self.file.sync_data()?;
        if self.keep == 0 {
            self.file.set_len(0)?;
        } else {
            for n in (1..self.keep).rev() {
                let from = self.numbered(n);
                if from.exists() {
                    std::fs::rename(&from, self.numbered(n + 1))?;
                }
            }
            std::fs::rename(&self.path, self.numbered(1))?;
            self.file = OpenOptions::new()
                .create(true)
                .append(true)
                .open(&self.path)?;
        }
        self.size = 0;
        Ok(())
    }
}

/// Lines kept in memory until a file is attached.
const EARLY_LINES: usize = 512;

struct Sink {
    file: Option<RotatingFile>,
    /// Lines written to the file since the last [`sync`].
    unsynced: bool,
    early: Vec<String>,
    file_errors: u64,
}

static SINK: Mutex<Sink> = Mutex::new(Sink {
    file: None,
    unsynced: false,
    early: Vec::new(),
    file_errors: 0,
});

fn with_sink<R>(f: impl FnOnce(&mut Sink) -> R) -> R {
    let mut guard = SINK.lock().unwrap_or_else(|poisoned| poisoned.into_inner());
    f(&mut guard)
}

/// Seconds since boot (CLOCK_MONOTONIC), the time stamp of every line.
fn uptime_seconds() -> f64 {
    crate::platform::clock::monotonic_s()
}

/// A warning or error waiting to be sent as STATUSTEXT.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct Notice {
    /// [`Level::Warn`] or [`Level::Error`].
    pub level: Level,
    /// The message, without time stamp or prefix.
    pub text: String,
}

/// Notices not yet taken by [`take_notices`].
const NOTICES: usize = 32;

static PENDING_NOTICES: Mutex<Vec<Notice>> = Mutex::new(Vec::new());

/// The `log` backend.
struct SystemLog;

static SYSTEM_LOG: SystemLog = SystemLog;

impl log::Log for SystemLog {
    fn enabled(&self, metadata: &Metadata) -> bool {
        metadata.level() <= Level::Info
    }

    fn log(&self, record: &Record) {
        if self.enabled(record.metadata()) {
            write(record.level(), record.target(), &record.args().to_string());
        }
    }

    /// Lines are written unbuffered; [`sync`] flushes the file to storage.
    fn flush(&self) {}
}

/// Makes the system log the backend of the `log` facade, at level info.
/// Does nothing if a backend is already installed (this one or another).
pub fn install() {
    if log::set_logger(&SYSTEM_LOG).is_ok() {
        log::set_max_level(LevelFilter::Info);
    }
}

fn write(level: Level, target: &str, message: &str) {
    let name = match level {
        Level::Error => "error",
        Level::Warn => "warn",
        _ => "info",
    };
    let line = format!("[{:10.3}] piflowd {name}: {message}", uptime_seconds());
    if level <= Level::Warn && target != REPORTED {
        let mut notices = PENDING_NOTICES
            .lock()
            .unwrap_or_else(|poisoned| poisoned.into_inner());
        if notices.len() < NOTICES {
            notices.push(Notice {
                level,
                text: message.to_string(),
            });
        }
    }
    // Under the lock, so lines from different threads are not interleaved.
    with_sink(|sink| {
        // A console that cannot be written to must not stop the logging.
        let _ = writeln!(std::io::stderr().lock(), "{line}");
        to_file(sink, line);
    });
}

fn to_file(sink: &mut Sink, line: String) {
    let written = match sink.file.as_mut() {
        Some(file) => {
            sink.unsynced = true;
            file.write_line(&line).is_ok()
        }
        None => {
            if sink.early.len() < EARLY_LINES {
                sink.early.push(line);
            }
            true
        }
    };
    if !written {
        sink.file_errors += 1;
    }
}

/// From now on, lines also go to `file`; the lines logged so far are
/// written to it first.
pub fn attach_file(mut file: RotatingFile) {
    with_sink(|sink| {
        for line in sink.early.drain(..) {
            if file.write_line(&line).is_err() {
                sink.file_errors += 1;
            }
        }
        sink.file = Some(file);
        sink.unsynced = true;
    });
}

/// Flushes the log file to storage if lines were written since the last
/// call (PID 1 calls this periodically and before a reboot, so a power cut
/// loses at most the last few seconds of log).
pub fn sync() {
    with_sink(|sink| {
        if !std::mem::take(&mut sink.unsynced) {
            return;
        }
        if let Some(file) = sink.file.as_ref() {
            if file.sync().is_err() {
                sink.file_errors += 1;
            }
        }
    });
}

/// Takes the notices logged since the last call (oldest first).
pub fn take_notices() -> Vec<Notice> {
    std::mem::take(
        &mut *PENDING_NOTICES
            .lock()
            .unwrap_or_else(|poisoned| poisoned.into_inner()),
    )
}

/// Lines that could not be written to the log file.
pub fn file_errors() -> u64 {
    with_sink(|sink| sink.file_errors)
}

#[cfg(test)]
mod tests {
    use super::*;
    use log::Log;

    fn record(level: Level, target: &str, message: &str) {
        SYSTEM_LOG.log(
            &Record::builder()
                .level(level)
                .target(target)
                .args(format_args!("{message}"))
                .build(),
        );
    }

    /// One test: the notices and the sink are process-wide.
    #[test]
    fn warnings_become_notices_unless_reported_and_reach_the_file() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("piflowd.log");
        take_notices();
        record(Level::Info, "piflow::x", "early line");
        attach_file(RotatingFile::open(&path, 1 << 20, 1).unwrap());
        record(Level::Warn, "piflow::x", "sonar wobbly");
        record(Level::Error, "piflow::x", "link broken");
        record(Level::Warn, REPORTED, "sonar lost");
        record(Level::Debug, "piflow::x", "not logged");
        let notices = take_notices();
        assert_eq!(
            notices,
            [
                Notice {
                    level: Level::Warn,
                    text: "sonar wobbly".into()
                },
                Notice {
                    level: Level::Error,
                    text: "link broken".into()
                }
            ]
        );
        assert!(take_notices().is_empty());
        let text = std::fs::read_to_string(&path).unwrap();
        let lines: Vec<&str> = text.lines().collect();
        assert_eq!(lines.len(), 4, "{text}");
        for (line, tail) in lines.iter().zip([
            "piflowd info: early line",
            "piflowd warn: sonar wobbly",
            "piflowd error: link broken",
            "piflowd warn: sonar lost",
        ]) {
            assert!(line.starts_with('[') && line.ends_with(tail), "{line}");
        }
    }

    #[test]
    fn rotation_bounds_the_total_size_and_keeps_the_newest_lines() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("piflowd.log");
        let mut log = RotatingFile::open(&path, 100, 2).unwrap();
        for i in 0..100 {
            log.write_line(&format!("line {i:04}")).unwrap();
        }
        let size = |p: &Path| std::fs::metadata(p).map(|m| m.len()).unwrap_or(0);
        for p in [path.clone(), log.numbered(1), log.numbered(2)] {
            assert!(size(&p) <= 100, "{} is {} bytes", p.display(), size(&p));
        }
        assert!(!log.numbered(3).exists());
        let newest = std::fs::read_to_string(&path).unwrap();
        assert!(newest.ends_with("line 0099\n"), "{newest:?}");
        let older = std::fs::read_to_string(log.numbered(1)).unwrap();
        let first_of_newest = newest.lines().next().unwrap();
        let last_of_older = older.lines().last().unwrap();
        assert!(
            last_of_older < first_of_newest,
            "{last_of_older} / {first_of_newest}"
        );
    }

    #[test]
    fn reopening_appends_and_counts_existing_bytes() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("log");
        RotatingFile::open(&path, 30, 1)
            .unwrap()
            .write_line("0123456789")
            .unwrap();
        let mut again = RotatingFile::open(&path, 30, 1).unwrap();
        again.write_line("abcdefghij").unwrap();
        assert_eq!(
            std::fs::read_to_string(&path).unwrap(),
            "0123456789\nabcdefghij\n"
        );
        again.write_line("klmnopqrst").unwrap();
        assert_eq!(std::fs::read_to_string(&path).unwrap(), "klmnopqrst\n");
        assert_eq!(
            std::fs::read_to_string(again.numbered(1)).unwrap(),
            "0123456789\nabcdefghij\n"
        );
    }

    #[test]
    fn keep_zero_truncates_in_place() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("log");
        let mut log = RotatingFile::open(&path, 12, 0).unwrap();
        log.write_line("aaaaaaaaaa").unwrap();
        log.write_line("bbbbbbbbbb").unwrap();
        assert_eq!(std::fs::read_to_string(&path).unwrap(), "bbbbbbbbbb\n");
        assert!(!log.numbered(1).exists());
    }
}
