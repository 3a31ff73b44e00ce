//! The gyro thread on the chip model in real time: polling fallback, an
//! absent chip, a bus that appears late, a consumer that falls behind.

use piflow::drivers::gyro_buffer::{GyroBuffer, Incomplete};
use piflow::drivers::l3gd20h::ADDRESS_SA0_HIGH;
use piflow::estimation::GyroSample;
use piflow::platform::rt::ThreadRt;
use piflow::sensors::gyro_source::{spawn_gyro, spawn_gyro_opening, BiasSource, GyroSourceConfig};
use piflow::sensors::health::Health;
use piflow::sim::chips::l3gd20h::{L3gd20hModel, ModelInt2, MonotonicClock};
use std::sync::atomic::Ordering;
use std::sync::Arc;
use std::time::{Duration, Instant};

fn rotating_model(dps: [f32; 3]) -> L3gd20hModel {
    let model = L3gd20hModel::new(ADDRESS_SA0_HIGH, Arc::new(MonotonicClock));
    model.set_angular_rate(move |_| dps);
    model
}

fn stored_bias() -> GyroSourceConfig {
    GyroSourceConfig {
        bias: BiasSource::Stored([0.0; 3]),
        redetect_interval: Duration::from_millis(50),
        // As on the device; where SCHED_FIFO is refused it runs as a normal thread.
        rt: ThreadRt {
            core: None,
            fifo_priority: Some(60),
        },
        ..GyroSourceConfig::default()
    }
}

#[test]
fn without_an_interrupt_line_the_fifo_is_polled() {
    let model = rotating_model([30.0, 0.0, 0.0]);
    let mut gyro = spawn_gyro(model, None::<ModelInt2>, stored_bias()).unwrap();
    std::thread::sleep(Duration::from_millis(400));
    let mut buffer = GyroBuffer::new(4_000);
    gyro.drain_into(&mut buffer);
    let t1 = buffer.newest_us().unwrap() - 5_000;
    let t0 = t1 - 200_000;
    let mut out = [GyroSample::default(); 256];
    let window = buffer.window(t0, t1, &mut out);
    let status = gyro.status();
    println!(
        "polling: outliers {} restarts {} gaps {}",
        status.clock_outliers.load(Ordering::Relaxed),
        status.clock_restarts.load(Ordering::Relaxed),
        status.gaps.load(Ordering::Relaxed)
    );
    assert_eq!(window.incomplete, None);
    let angle = window.integrate(t0, t1).expect("complete");
    let expected = 30f32.to_radians() * 0.2;
    assert!((angle[0] - expected).abs() < 0.01 * expected, "{angle:?}");
    // The rate fitted from polls alone is within 0.5 % of the truth.
    assert!(
        (gyro.status().odr_hz() - 800.0).abs() < 4.0,
        "{}",
        gyro.status().odr_hz()
    );
}

#[test]
fn an_absent_chip_is_reported_and_retried() {
    let model = rotating_model([0.0; 3]);
    model.set_disconnected(true);
    let gyro = spawn_gyro(model.clone(), Some(model.int2(0)), stored_bias()).unwrap();
    std::thread::sleep(Duration::from_millis(150));
    assert_eq!(gyro.status().health.get(), Health::Absent);
    let error = gyro.status().last_error().unwrap_or_default();
    assert!(error.contains("gyro detection"), "{error}");
    model.set_disconnected(false);
    let deadline = Instant::now() + Duration::from_secs(2);
    while gyro.status().health.get() != Health::Ok && Instant::now() < deadline {
        std::thread::sleep(Duration::from_millis(10));
    }
    assert_eq!(gyro.status().health.get(), Health::Ok);
    // Dropping the handle stops the thread promptly.
    let before = Instant::now();
    drop(gyro);
    assert!(before.elapsed() < Duration::from_secs(1));
}

#[test]
fn a_bus_that_is_missing_is_opened_again_until_it_appears() {
    let model = rotating_model([0.0; 3]);
    let bus = model.clone();
    let mut attempts = 0;
    let open = move || {
        attempts += 1;
        if attempts < 4 {
            Err(std::io::Error::other(format!(
                "/dev/i2c-9: missing ({attempts})"
            )))
        } else {
            Ok((bus.clone(), Some(bus.int2(0))))
        }
    };
    let gyro = spawn_gyro_opening(open, stored_bias()).unwrap();
    std::thread::sleep(Duration::from_millis(60));
    assert_eq!(gyro.status().health.get(), Health::Absent);
    let error = gyro.status().last_error().unwrap_or_default();
    assert!(error.starts_with("/dev/i2c-9: missing"), "{error}");
    // Every 50 ms: open on the 4th attempt, then detected and streaming.
    let deadline = Instant::now() + Duration::from_secs(2);
    while gyro.status().health.get() != Health::Ok && Instant::now() < deadline {
        std::thread::sleep(Duration::from_millis(10));
    }
    assert_eq!(gyro.status().health.get(), Health::Ok);
    std::thread::sleep(Duration::from_millis(100));
    assert!(gyro.status().samples.load(Ordering::Relaxed) > 0);
}

#[test]
fn a_consumer_that_falls_behind_sees_a_gap_not_a_silent_hole() {
    let model = rotating_model([10.0, 0.0, 0.0]);
    let mut gyro = spawn_gyro(model.clone(), Some(model.int2(0)), stored_bias()).unwrap();
    // 1.2 s without draining: the 512-event queue (0.64 s) overflows.
    std::thread::sleep(Duration::from_millis(1200));
    let mut buffer = GyroBuffer::new(4_000);
    gyro.drain_into(&mut buffer);
    let end_of_queued = buffer.newest_us().unwrap();
    std::thread::sleep(Duration::from_millis(100));
    gyro.drain_into(&mut buffer);
    assert!(gyro.status().queue_full.load(Ordering::Relaxed) > 0);
    assert!(gyro.status().gaps.load(Ordering::Relaxed) >= 1);
    let mut out = [GyroSample::default(); 512];
    let newest = buffer.newest_us().unwrap();
    let window = buffer.window(end_of_queued - 20_000, newest - 10_000, &mut out);
    assert_eq!(window.incomplete, Some(Incomplete::Gap));
    // After the gap, intervals are complete again.
    let window = buffer.window(newest - 60_000, newest - 10_000, &mut out);
    assert!(window.is_complete());
}
