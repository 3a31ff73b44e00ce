//! The daemon with real-sensor inputs, in real time: the simulated camera,
//! the L3GD20H chip model as the gyro (through the gyro thread, INT2 edges
//! and FIFO) and an HRLV-EZ4 on a pseudo-terminal. Mid-run the gyro stops
//! answering and comes back power-cycled, and the sonar goes silent and
//! comes back. The daemon must keep its output rate, send NaN gyro integrals
//! and an unknown distance while a sensor is missing, accurate values
//! otherwise, and one STATUSTEXT per change.

#[path = "common/pty.rs"]
mod pty;
#[path = "common/udp.rs"]
mod udp;
use mavlink::dialects::common::MavMessage;
use mavlink::{MavlinkReader, Message};
use piflow::app::inputs::GyroDevice;
use piflow::app::settings::Settings;
use piflow::app::source;
use piflow::app::{config, run_with_source, Overrides};
use piflow::drivers::l3gd20h::ADDRESS_SA0_HIGH;
use piflow::platform::clock::monotonic_us;
use piflow::sim::chips::l3gd20h::{L3gd20hModel, MonotonicClock};
use pty::Pty;
use std::io::Write;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::time::Duration;

const YAW_DPS: f32 = 20.0;

/// One OPTICAL_FLOW_RAD as received.
struct Flow {
    t_s: f64,
    zgyro_rate_dps: f32,
    integration_us: u32,
    distance: f32,
}

#[test]
fn daemon_keeps_its_rate_and_flags_missing_sensors() {
    let start = monotonic_us();
    let since = move |t: u64| t.saturating_sub(start) as f64 * 1e-6;
    let start_s = start as f64 * 1e-6;

    // Gyro at rest for bias estimation, then a steady yaw.
    let gyro = L3gd20hModel::new(ADDRESS_SA0_HIGH, Arc::new(MonotonicClock));
    gyro.set_zero_rate_level([0.6, -0.4, 0.9]);
    gyro.set_noise(0.05);
    gyro.set_rate_factor(0.99);
    gyro.set_angular_rate(move |t| {
        if t - start_s < 1.5 {
            [0.0; 3]
        } else {
            [0.0, 0.0, YAW_DPS]
        }
    });

    let pty = Pty::open();
    let tty = pty.path.clone();
    let running = Arc::new(AtomicBool::new(true));
    let sonar_writer = {
        let running = running.clone();
        let mut master = pty.master;
        std::thread::spawn(move || {
            // Give the daemon time to open and configure the tty.
            std::thread::sleep(Duration::from_millis(300));
            while running.load(Ordering::Relaxed) {
                if !(3.0..4.5).contains(&since(monotonic_us())) {
                    master.write_all(b"R1500\r").unwrap();
                }
                std::thread::sleep(Duration::from_millis(100));
            }
        })
    };

    let (socket, port) = udp::listener(Duration::from_millis(50));
    let overrides = Overrides {
        source: Some("sim:hover-yaw,size=160x160,fps=20".into()),
        links: vec![format!("udpout:127.0.0.1:{port}")],
        duration: Some(Duration::from_secs(7)),
        ..Overrides::default()
    };
    let (mut daemon_config, warnings) = config::resolve(None, &overrides);
    assert!(warnings.is_empty(), "{warnings:?}");
    daemon_config.sensors.sonar = Some(tty);
    let camera = Settings::from_params(&daemon_config.params()).camera;
    let frames = source::open(
        daemon_config.source.as_ref().unwrap(),
        piflow::estimation::flow::FlowKind::Cme,
        &camera,
    )
    .unwrap();
    let device = GyroDevice::new(gyro.clone(), Some(gyro.int2(30)));
    let stop = Arc::new(AtomicBool::new(false));
    let daemon = {
        let stop = stop.clone();
        std::thread::spawn(move || {
            run_with_source(
                &daemon_config,
                Some(Box::new(frames)),
                Some(device),
                &[],
                &stop,
            )
        })
    };

    let mut flows = Vec::new();
    let mut distances = Vec::new();
    let mut texts = Vec::new();
    let mut datagram = [0u8; 2048];
    let (mut faulted, mut restored) = (false, false);
    while since(monotonic_us()) < 7.5 {
        let t = since(monotonic_us());
        if t > 3.0 && !faulted {
            gyro.set_disconnected(true);
            faulted = true;
        }
        if t > 4.0 && !restored {
            gyro.power_cycle();
            gyro.set_disconnected(false);
            restored = true;
        }
        let Ok(n) = socket.recv(&mut datagram) else {
            continue;
        };
        let mut reader = MavlinkReader::new(&datagram[..n]);
        while let Ok(raw) = reader.read_any_raw_message::<MavMessage>() {
            match MavMessage::parse(raw.version(), raw.message_id(), raw.payload()) {
                Ok(MavMessage::OPTICAL_FLOW_RAD(m)) => flows.push(Flow {
                    t_s: since(monotonic_us()),
                    zgyro_rate_dps: (m.integrated_zgyro / (m.integration_time_us as f32 * 1e-6))
                        .to_degrees(),
                    integration_us: m.integration_time_us,
                    distance: m.distance,
                }),
                Ok(MavMessage::DISTANCE_SENSOR(d)) => {
                    distances.push((since(monotonic_us()), d.current_distance, d.signal_quality))
                }
                Ok(MavMessage::STATUSTEXT(s)) => {
                    let text: Vec<u8> = s.text.iter().copied().take_while(|&b| b != 0).collect();
                    texts.push(String::from_utf8_lossy(&text).into_owned());
                }
                _ => {}
            }
        }
    }
    stop.store(true, Ordering::Relaxed);
    let exit = daemon.join().unwrap();
    running.store(false, Ordering::Relaxed);
    sonar_writer.join().unwrap();
    assert!(exit.is_ok(), "{exit:?}");

    // The output rate holds throughout, faults included.
    let steady: Vec<&Flow> = flows
        .iter()
        .filter(|f| f.t_s > 1.0 && f.t_s < 6.8)
        .collect();
    let rate = steady.len() as f64 / (steady.last().unwrap().t_s - steady[0].t_s);
    println!("OPTICAL_FLOW_RAD at {rate:.1} Hz over the run");
    assert!((rate - 20.0).abs() < 2.0, "{rate} Hz");
    let worst_gap = steady
        .windows(2)
        .map(|w| w[1].t_s - w[0].t_s)
        .fold(0.0, f64::max);
    assert!(worst_gap < 0.2, "{worst_gap} s without OPTICAL_FLOW_RAD");

    let phase = |from: f64, to: f64| flows.iter().filter(move |f| f.t_s > from && f.t_s < to);
    // Gyro integrals: the yaw rate (bias removed) before and after the fault,
    // NaN during it. On a loaded test host a window may rarely miss its gyro
    // data (the thread runs late; the daemon then says NaN rather than
    // integrating a hole): at most one per phase is tolerated.
    for (from, to) in [(2.0, 2.9), (5.2, 6.8)] {
        let good: Vec<&Flow> = phase(from, to).filter(|f| f.integration_us > 0).collect();
        let missing = good.iter().filter(|f| f.zgyro_rate_dps.is_nan()).count();
        assert!(
            good.len() >= 10 && missing <= 1,
            "{from}–{to} s: {missing} of {} NaN",
            good.len()
        );
        for f in good.iter().filter(|f| !f.zgyro_rate_dps.is_nan()) {
            assert!(
                (f.zgyro_rate_dps - YAW_DPS).abs() < 0.05 * YAW_DPS,
                "at {:.2} s: {} °/s",
                f.t_s,
                f.zgyro_rate_dps
            );
        }
    }
    assert!(phase(3.3, 3.9).count() >= 8);
    assert!(phase(3.3, 3.9).all(|f| f.zgyro_rate_dps.is_nan()));
    // Distance: known, unknown (−1) after SONAR_TIMEOUT (0.5 s) of silence, known again.
    assert!(phase(1.0, 2.9).all(|f| f.distance == 1.5));
    assert!(phase(3.7, 4.4).count() >= 8);
    assert!(phase(3.7, 4.4).all(|f| f.distance == -1.0));
    assert!(phase(5.0, 6.8).all(|f| f.distance == 1.5));
    // DISTANCE_SENSOR follows the frames written into the pty, one message
    // per frame (every 100 ms: 19 in 1.9 s).
    let cm = |from: f64, to: f64| {
        distances
            .iter()
            .filter(move |d| d.0 > from && d.0 < to)
            .map(|d| d.1)
    };
    for (from, to) in [(1.0, 2.9), (5.0, 6.8)] {
        let n = cm(from, to).count();
        assert!(
            (15..=21).contains(&n),
            "{n} DISTANCE_SENSOR in {from}..{to} s"
        );
        assert!(cm(from, to).all(|c| c == 150));
    }
    assert!(distances
        .iter()
        .filter(|d| d.0 > 3.7 && d.0 < 4.4)
        .all(|d| d.2 <= 1));
    // One STATUSTEXT per change.
    for text in ["gyro lost", "gyro back", "sonar lost", "sonar back"] {
        assert_eq!(
            texts.iter().filter(|t| *t == text).count(),
            1,
            "{text}: {texts:?}"
        );
    }
}
