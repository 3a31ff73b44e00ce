//! The sonar thread reading HRLV-EZ4 frames from a real pseudo-terminal.

use piflow::drivers::hrlv::FilterMode;
use piflow::platform::clock::monotonic_us;
use piflow::sensors::health::Health;
use piflow::sensors::sonar_source::{spawn_sonar, SonarHandle, SonarSourceConfig};
use std::io::Write;
use std::sync::atomic::Ordering;
use std::time::{Duration, Instant};

#[path = "common/pty.rs"]
mod pty;
use pty::Pty;

fn pty() -> Pty {
    Pty::open()
}

/// Starts the reader and waits until it has the tty open and configured
/// (bytes written before that would go through the default line discipline).
fn start(pty: &Pty, filter: FilterMode) -> SonarHandle {
    let mut config = SonarSourceConfig::new(&pty.path);
    config.filter = filter;
    let sonar = spawn_sonar(config).expect("spawn");
    let deadline = Instant::now() + Duration::from_secs(2);
    while sonar.status().opens.load(Ordering::Relaxed) == 0 && Instant::now() < deadline {
        std::thread::sleep(Duration::from_millis(2));
    }
    assert_eq!(sonar.status().opens.load(Ordering::Relaxed), 1);
    sonar
}

/// Polls the handle until `accept` holds or two seconds pass.
fn wait_for(sonar: &mut SonarHandle, accept: impl Fn(Option<f32>) -> bool) -> Option<f32> {
    let deadline = Instant::now() + Duration::from_secs(2);
    loop {
        let d = sonar.current(monotonic_us()).map(|s| s.distance_m);
        if accept(d) || Instant::now() > deadline {
            return d;
        }
        std::thread::sleep(Duration::from_millis(5));
    }
}

#[test]
fn frames_written_to_the_pty_reach_the_consumer() {
    let mut pty = pty();
    let mut sonar = start(&pty, FilterMode::Raw);
    let sent = monotonic_us();
    pty.master.write_all(b"R1234\r").unwrap();
    assert_eq!(wait_for(&mut sonar, |d| d == Some(1.234)), Some(1.234));
    let sample = sonar.current(monotonic_us()).unwrap();
    assert!(sample.t_us >= sent && sample.t_us <= monotonic_us());
    pty.master.write_all(b"R0300\r").unwrap();
    assert_eq!(wait_for(&mut sonar, |d| d == Some(0.3)), Some(0.3));
    assert_eq!(sonar.status().health.get(), Health::Ok);
}

#[test]
fn garbage_is_skipped_and_counted() {
    let mut pty = pty();
    let mut sonar = start(&pty, FilterMode::Raw);
    pty.master
        .write_all(b"\x00\xfe junk R12R0777\rRxyz\rR9999\r")
        .unwrap();
    assert_eq!(wait_for(&mut sonar, |d| d == Some(0.777)), Some(0.777));
    std::thread::sleep(Duration::from_millis(100));
    let status = sonar.status();
    assert_eq!(status.frames.load(Ordering::Relaxed), 1);
    assert_eq!(status.bad_frames.load(Ordering::Relaxed), 2);
    assert_eq!(status.out_of_range.load(Ordering::Relaxed), 1);
    assert!(status.skipped_bytes.load(Ordering::Relaxed) >= 7);
}

#[test]
fn no_target_makes_the_distance_unknown() {
    let mut pty = pty();
    let mut sonar = start(&pty, FilterMode::Median3);
    pty.master.write_all(b"R2000\r").unwrap();
    assert_eq!(wait_for(&mut sonar, |d| d == Some(2.0)), Some(2.0));
    pty.master.write_all(b"R5000\r").unwrap();
    assert_eq!(wait_for(&mut sonar, |d| d.is_none()), None);
}

#[test]
fn silence_makes_the_distance_unknown_until_frames_return() {
    let mut pty = pty();
    let mut sonar = start(&pty, FilterMode::Median3AlphaBeta);
    for _ in 0..5 {
        pty.master.write_all(b"R1500\r").unwrap();
        std::thread::sleep(Duration::from_millis(100));
    }
    let d = sonar.current(monotonic_us()).map(|s| s.distance_m);
    assert!(d.is_some_and(|d| (d - 1.5).abs() < 1e-3), "{d:?}");
    // 300 ms timeout, then unknown and reported lost.
    std::thread::sleep(Duration::from_millis(450));
    assert_eq!(sonar.current(monotonic_us()), None);
    assert_eq!(sonar.status().health.get(), Health::Lost);
    pty.master.write_all(b"R1600\r").unwrap();
    let back = wait_for(&mut sonar, |d| d.is_some());
    // After a timeout the filter restarts from the new reading.
    assert_eq!(back, Some(1.6));
    assert_eq!(sonar.status().health.get(), Health::Ok);
}

#[test]
fn a_missing_device_is_retried_without_crashing() {
    let mut config = SonarSourceConfig::new("/dev/piflow-no-such-tty");
    config.reopen_interval = Duration::from_millis(20);
    let mut sonar = spawn_sonar(config).unwrap();
    std::thread::sleep(Duration::from_millis(100));
    assert_eq!(sonar.current(monotonic_us()), None);
    assert_eq!(sonar.status().health.get(), Health::Absent);
    let error = sonar.status().last_error().unwrap_or_default();
    assert!(error.contains("/dev/piflow-no-such-tty"), "{error}");
}

#[test]
fn the_filter_can_be_switched_while_running() {
    let mut pty = pty();
    let mut sonar = start(&pty, FilterMode::Raw);
    for frame in [b"R1000\r", b"R1000\r", b"R3000\r"] {
        pty.master.write_all(frame).unwrap();
        std::thread::sleep(Duration::from_millis(30));
    }
    assert_eq!(wait_for(&mut sonar, |d| d == Some(3.0)), Some(3.0));
    sonar.set_filter(FilterMode::Median3);
    for frame in [b"R1000\r", b"R1000\r", b"R3000\r"] {
        pty.master.write_all(frame).unwrap();
        std::thread::sleep(Duration::from_millis(30));
    }
    // Median of (1.0, 1.0, 3.0): the spike is gone.
    std::thread::sleep(Duration::from_millis(100));
    assert_eq!(
        sonar.current(monotonic_us()).map(|s| s.distance_m),
        Some(1.0)
    );
}
