//! Fault test at the sensor-source level, in real time: the gyro thread runs
//! on the L3GD20H model (real CLOCK_MONOTONIC, INT2 edges), the sonar thread
//! on a pseudo-terminal. Mid-run the gyro stops answering on the bus and
//! comes back power-cycled (2.0–2.6 s); the sonar goes silent and comes back (2.0–3.0 s). A 20 Hz
//! consumer, like the daemon's output loop, must see complete, accurate gyro
//! intervals before and after, flagged-incomplete ones during the fault,
//! unknown distance while the sonar is silent, and each loss reported once.

#[path = "common/pty.rs"]
mod pty;
use piflow::drivers::gyro_buffer::GyroBuffer;
use piflow::drivers::l3gd20h::ADDRESS_SA0_HIGH;
use piflow::estimation::GyroSample;
use piflow::platform::clock::monotonic_us;
use piflow::platform::rt::ThreadRt;
use piflow::sensors::gyro_source::{spawn_gyro, BiasSource, GyroSourceConfig};
use piflow::sensors::health::{Health, HealthWatch};
use piflow::sensors::sonar_source::{spawn_sonar, SonarSourceConfig};
use piflow::sim::chips::l3gd20h::{L3gd20hModel, MonotonicClock};
use pty::Pty;
use std::io::Write;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::time::Duration;

const RATE_DPS: [f32; 3] = [20.0, -10.0, 5.0];
const ZERO_RATE_DPS: [f32; 3] = [1.5, -0.8, 0.4];

/// What the consumer saw in one 50 ms tick.
struct Tick {
    t_s: f64,
    gyro_angle: Option<[f32; 3]>,
    dt_s: f64,
    distance: Option<f32>,
}

#[test]
fn gyro_and_sonar_faults_are_flagged_and_recovered() {
    let start = monotonic_us();
    let since = move |t_us: u64| (t_us.saturating_sub(start)) as f64 * 1e-6;

    // Gyro: at rest for the first second (bias estimation), then rotating.
    let model = L3gd20hModel::new(ADDRESS_SA0_HIGH, Arc::new(MonotonicClock));
    model.set_rate_factor(1.012);
    model.set_zero_rate_level(ZERO_RATE_DPS);
    model.set_noise(0.05);
    let start_s = start as f64 * 1e-6;
    model.set_angular_rate(move |t| {
        if t - start_s < 1.0 {
            [0.0; 3]
        } else {
            RATE_DPS
        }
    });
    let config = GyroSourceConfig {
        bias: BiasSource::AtRest {
            samples: 400,
            max_std_rad_s: 0.5f32.to_radians(),
            fallback: [0.0; 3],
        },
        redetect_interval: Duration::from_millis(100),
        // As on the device; where SCHED_FIFO is refused it runs as a normal thread.
        rt: ThreadRt {
            core: None,
            fifo_priority: Some(60),
        },
        ..GyroSourceConfig::default()
    };
    let mut gyro = spawn_gyro(model.clone(), Some(model.int2(40)), config).unwrap();

    // Sonar on a pty: frames every 100 ms except between 2.0 and 3.0 s.
    let pty = Pty::open();
    let path = pty.path.clone();
    let mut sonar = spawn_sonar(SonarSourceConfig::new(&path)).unwrap();
    while sonar.status().opens.load(Ordering::Relaxed) == 0 {
        std::thread::sleep(Duration::from_millis(2));
    }
    let running = Arc::new(AtomicBool::new(true));
    let writer = {
        let running = running.clone();
        let mut master = pty.master;
        std::thread::spawn(move || {
            while running.load(Ordering::Relaxed) {
                let t = since(monotonic_us());
                if !(2.0..3.0).contains(&t) {
                    master.write_all(b"R1500\r").unwrap();
                }
                std::thread::sleep(Duration::from_millis(100));
            }
        })
    };

    let mut buffer = GyroBuffer::new(4_000);
    let mut out = [GyroSample::default(); 256];
    let mut ticks = Vec::new();
    let mut gyro_watch = HealthWatch::new("gyro");
    let mut sonar_watch = HealthWatch::new("sonar");
    let mut messages = Vec::new();
    let mut saw_gyro_lost = false;
    let mut t_prev: Option<u64> = None;
    let mut faulted = false;
    let mut restored = false;
    while since(monotonic_us()) < 4.6 {
        std::thread::sleep(Duration::from_millis(50));
        let now = monotonic_us();
        let t = since(now);
        if t > 2.0 && !faulted {
            model.set_disconnected(true);
            faulted = true;
        }
        if t > 2.6 && !restored {
            model.power_cycle();
            model.set_disconnected(false);
            restored = true;
        }
        // The interval ends 40 ms back: samples arrive in 20 ms FIFO batches.
        // A loaded machine may delay the gyro thread: wait (bounded) for it.
        let t_cur = now - 40_000;
        gyro.drain_into(&mut buffer);
        while gyro.status().health.get() == Health::Ok
            && buffer.newest_us().is_none_or(|t| t < t_cur)
            && monotonic_us() < now + 200_000
        {
            std::thread::sleep(Duration::from_millis(2));
            gyro.drain_into(&mut buffer);
        }
        let gyro_angle =
            t_prev.and_then(|t0| buffer.window(t0, t_cur, &mut out).integrate(t0, t_cur));
        let health = gyro.status().health.get();
        saw_gyro_lost |= health == Health::Lost;
        messages.extend(gyro_watch.check(health));
        messages.extend(sonar_watch.check(sonar.status().health.get()));
        ticks.push(Tick {
            t_s: since(t_cur),
            gyro_angle,
            dt_s: t_prev.map_or(0.0, |t0| (t_cur - t0) as f64 * 1e-6),
            distance: sonar.current(now).map(|s| s.distance_m),
        });
        t_prev = Some(t_cur);
    }
    running.store(false, Ordering::Relaxed);
    writer.join().unwrap();

    // Gyro: complete and accurate while rotating, before and after the fault.
    let status = gyro.status();
    let bias = status.bias();
    for k in 0..3 {
        assert!(
            (bias[k].to_degrees() - ZERO_RATE_DPS[k]).abs() < 0.1,
            "bias {:?}",
            bias.map(f32::to_degrees)
        );
    }
    let check_accurate = |from: f64, to: f64| {
        let phase: Vec<&Tick> = ticks
            .iter()
            .filter(|t| t.t_s > from && t.t_s < to)
            .collect();
        assert!(phase.len() >= 5, "{from}–{to}: {} ticks", phase.len());
        for tick in phase {
            let angle = tick
                .gyro_angle
                .unwrap_or_else(|| panic!("incomplete at {:.2} s", tick.t_s));
            for k in 0..3 {
                let expected = RATE_DPS[k].to_radians() * tick.dt_s as f32;
                assert!(
                    (angle[k] - expected).abs()
                        < 0.03 * RATE_DPS[0].to_radians() * tick.dt_s as f32,
                    "at {:.2} s axis {k}: {} vs {expected}",
                    tick.t_s,
                    angle[k]
                );
            }
        }
    };
    check_accurate(1.2, 1.9);
    check_accurate(3.1, 4.5);
    // During the fault every interval is flagged, none is integrated over the hole.
    let during: Vec<&Tick> = ticks
        .iter()
        .filter(|t| t.t_s > 2.1 && t.t_s < 2.55)
        .collect();
    assert!(!during.is_empty() && during.iter().all(|t| t.gyro_angle.is_none()));
    assert!(saw_gyro_lost);
    assert_eq!(status.losses.load(Ordering::Relaxed), 1);
    assert_eq!(gyro.status().health.get(), Health::Ok);

    // Sonar: known, unknown after the timeout while silent, known again.
    let distances = |from: f64, to: f64| -> Vec<Option<f32>> {
        ticks
            .iter()
            .filter(|t| t.t_s > from && t.t_s < to)
            .map(|t| t.distance)
            .collect()
    };
    assert!(distances(0.5, 1.9).iter().all(|d| *d == Some(1.5)));
    let silent = distances(2.45, 2.9);
    assert!(
        silent.len() >= 4 && silent.iter().all(|d| d.is_none()),
        "{silent:?}"
    );
    assert!(distances(3.4, 4.5).iter().all(|d| *d == Some(1.5)));

    // Each change told once.
    assert_eq!(
        messages,
        [
            "sonar ok",
            "gyro ok",
            "gyro lost",
            "sonar lost",
            "gyro back",
            "sonar back"
        ]
        .map(String::from)
        .to_vec(),
        "{messages:?}"
    );
}
