//! The L3GD20H driver and reader against the register-level chip model.

use piflow::drivers::gyro::{AxisMap, GyroEvent, GyroReader, Wake};
use piflow::drivers::l3gd20h::{self, reg, Config, Error, FifoBurst, FullScale, L3gd20h, Odr};
use piflow::estimation::GyroSample;
use piflow::platform::hal::StdDelay;
use piflow::sim::chips::l3gd20h::{Clock, L3gd20hModel, ManualClock};
use std::sync::Arc;
use std::time::Duration;

const T0: u64 = 5_000_000;

fn model_with_clock() -> (L3gd20hModel, Arc<ManualClock>) {
    let clock = ManualClock::new(T0);
    let model = L3gd20hModel::new(l3gd20h::ADDRESS_SA0_HIGH, clock.clone());
    (model, clock)
}

fn started_reader(config: Config) -> (L3gd20hModel, Arc<ManualClock>, GyroReader<L3gd20hModel>) {
    let (model, clock) = model_with_clock();
    let mut dev = L3gd20h::new(model.clone(), config);
    dev.init(&mut StdDelay).expect("init");
    (model, clock, GyroReader::new(dev, AxisMap::IDENTITY))
}

/// Collects samples and gaps from one service call; each bus access takes 40 µs.
fn service(
    reader: &mut GyroReader<L3gd20hModel>,
    clock: &ManualClock,
    wake: Wake,
    samples: &mut Vec<GyroSample>,
    gaps: &mut Vec<(u64, u64)>,
) -> Result<usize, Error<piflow::sim::chips::l3gd20h::ModelBusError>> {
    let mut now = || {
        clock.advance(40);
        clock.now_us()
    };
    reader.service(wake, &mut now, &mut |event| match event {
        GyroEvent::Sample(s) => samples.push(s),
        GyroEvent::Gap {
            after_us,
            before_us,
        } => gaps.push((after_us, before_us)),
    })
}

/// Deterministic jitter in [0, max) µs.
struct Jitter(u64);
impl Jitter {
    fn next(&mut self, max: u64) -> u64 {
        self.0 = self
            .0
            .wrapping_mul(6364136223846793005)
            .wrapping_add(1442695040888963407);
        (self.0 >> 33) % max
    }
}

/// Reconstructed minus true time for every delivered sample, µs.
fn timestamp_errors(model: &L3gd20hModel, samples: &[GyroSample]) -> Vec<f64> {
    let log = model.read_log();
    assert_eq!(log.len(), samples.len(), "every sample read is delivered");
    samples
        .iter()
        .zip(log)
        .map(|(s, index)| s.t_us as f64 - model.sample_time(index).expect("history"))
        .collect()
}

#[test]
fn configuration_sequence_writes_the_expected_registers() {
    let (model, _clock) = model_with_clock();
    let mut dev = L3gd20h::new(model.clone(), Config::default());
    dev.init(&mut StdDelay).unwrap();
    assert_eq!(
        model.writes(),
        vec![
            (reg::LOW_ODR, reg::LOW_ODR_SW_RES),
            (reg::CTRL1, 0x00),
            (reg::LOW_ODR, 0x00),
            (reg::CTRL4, 0x80 | 0x10),   // BDU, ±500 dps
            (reg::CTRL5, 0x40),          // FIFO enable
            (reg::FIFO_CTRL, 0x00),      // bypass clears the FIFO
            (reg::FIFO_CTRL, 0x40 | 16), // stream, watermark 16
            (reg::CTRL3, 0x04),          // watermark on INT2
            (reg::CTRL1, 0xFF),          // 800 Hz, widest bandwidth, on, XYZ
        ]
    );
}

#[test]
fn wrong_chips_are_refused_with_a_clear_error() {
    let (model, _clock) = model_with_clock();
    model.set_who_am_i(l3gd20h::WHO_AM_I_L3GD20);
    let mut dev = L3gd20h::new(model.clone(), Config::default());
    let err = dev.init(&mut StdDelay).unwrap_err();
    assert_eq!(err, Error::OlderL3gd20);
    let text = err.to_string();
    assert!(text.contains("0xD4") && text.contains("L3GD20H"), "{text}");
    model.set_who_am_i(0x33);
    let err = dev.init(&mut StdDelay).unwrap_err();
    assert_eq!(err, Error::UnknownDevice(0x33));
    assert!(err.to_string().contains("0x33"));
    // Nothing but the identification was attempted.
    assert!(model.writes().is_empty());
}

#[test]
fn invalid_configurations_are_refused_before_touching_the_bus() {
    let (model, _clock) = model_with_clock();
    for config in [
        Config {
            watermark: 0,
            ..Config::default()
        },
        Config {
            watermark: 32,
            ..Config::default()
        },
        Config {
            bandwidth: 4,
            ..Config::default()
        },
        Config {
            address: 0x50,
            ..Config::default()
        },
    ] {
        let mut dev = L3gd20h::new(model.clone(), config);
        assert!(matches!(
            dev.init(&mut StdDelay),
            Err(Error::InvalidConfig(_))
        ));
    }
    assert!(model.writes().is_empty());
}

#[test]
fn missing_chip_is_a_bus_error() {
    let (model, _clock) = model_with_clock();
    let mut dev = L3gd20h::new(
        model,
        Config {
            address: l3gd20h::ADDRESS_SA0_LOW,
            ..Config::default()
        },
    );
    assert!(matches!(dev.init(&mut StdDelay), Err(Error::Bus(_))));
}

#[test]
fn rates_are_scaled_with_the_datasheet_sensitivities() {
    let truth = [120.0f32, -60.0, 230.0];
    for (fs, odr) in [
        (FullScale::Dps245, Odr::Hz100),
        (FullScale::Dps500, Odr::Hz400),
        (FullScale::Dps2000, Odr::Hz800),
    ] {
        let (model, clock) = model_with_clock();
        model.set_angular_rate(move |_| truth);
        let config = Config {
            full_scale: fs,
            odr,
            ..Config::default()
        };
        let mut dev = L3gd20h::new(model.clone(), config);
        dev.init(&mut StdDelay).unwrap();
        clock.advance((20.0 / odr.hz() * 1e6) as u64);
        let status = dev.fifo_status().unwrap();
        assert!(status.level >= 19 && status.level <= 20, "{status:?}");
        let mut raw = vec![[0i16; 3]; status.level as usize];
        dev.read_fifo(&mut raw).unwrap();
        for sample in &raw {
            let rad_s = dev.to_rad_s(sample);
            for axis in 0..3 {
                let dps = rad_s[axis].to_degrees();
                assert!(
                    (dps - truth[axis]).abs() <= fs.dps_per_digit(),
                    "{fs:?}: {dps} vs {}",
                    truth[axis]
                );
            }
        }
        assert_eq!(dev.fifo_status().unwrap().level, 0);
    }
}

#[test]
fn wrapping_burst_reads_the_same_samples_as_per_sample_reads() {
    for burst in [FifoBurst::PerSample, FifoBurst::Wrapping] {
        let (model, clock) = model_with_clock();
        model.set_angular_rate(|t| [(t * 1000.0).sin() as f32 * 100.0, 5.0, -5.0]);
        let mut dev = L3gd20h::new(
            model.clone(),
            Config {
                burst,
                ..Config::default()
            },
        );
        dev.init(&mut StdDelay).unwrap();
        clock.advance(25_000);
        let level = dev.fifo_status().unwrap().level as usize;
        let mut raw = vec![[0i16; 3]; level];
        dev.read_fifo(&mut raw).unwrap();
        let log = model.read_log();
        assert_eq!(log.len(), level);
        for (sample, &index) in raw.iter().zip(&log) {
            let t = model.sample_time(index).unwrap() * 1e-6;
            let expected = ((t * 1000.0).sin() * 100.0 / 17.5e-3).round() as i16;
            assert_eq!(sample[0], expected, "{burst:?} sample {index}");
        }
    }
}

#[test]
fn int2_rises_when_the_watermark_is_reached() {
    let (model, clock) = model_with_clock();
    let mut dev = L3gd20h::new(
        model.clone(),
        Config {
            watermark: 10,
            ..Config::default()
        },
    );
    dev.init(&mut StdDelay).unwrap();
    let mut int2 = model.int2(0);
    let edge = int2.wait_rising(Duration::from_millis(100)).expect("edge");
    assert_eq!(clock.now_us(), edge);
    assert_eq!(model.fifo_level(), 10);
    let status = dev.fifo_status().unwrap();
    assert!(status.watermark && !status.overrun);
    // The edge is the production time of the 10th sample.
    let tenth = model.sample_time(9).unwrap();
    assert!((edge as f64 - tenth).abs() <= 1.0, "{edge} vs {tenth}");
    // No new edge while the level stays at or above the watermark...
    assert_eq!(int2.wait_rising(Duration::from_millis(20)), None);
    // ...and one after draining below it.
    let mut raw = [[0i16; 3]; 32];
    let level = dev.fifo_status().unwrap().level as usize;
    dev.read_fifo(&mut raw[..level]).unwrap();
    assert!(int2.wait_rising(Duration::from_millis(20)).is_some());
}

#[test]
fn timestamps_track_an_off_nominal_drifting_odr_with_interrupts() {
    let (model, clock, mut reader) = started_reader(Config::default());
    model.set_rate_factor(1.015);
    model.set_rate_drift(0.001); // +0.1 % per second on top
    let mut int2 = model.int2(0);
    let mut jitter = Jitter(7);
    let (mut samples, mut gaps) = (Vec::new(), Vec::new());
    while clock.now_us() < T0 + 20_000_000 {
        let edge = int2.wait_rising(Duration::from_millis(100)).expect("edge");
        // Kernel timestamp jitter of up to 60 µs, then up to 300 µs until the thread runs.
        let stamped = edge + jitter.next(60);
        clock.advance(jitter.next(300));
        service(
            &mut reader,
            &clock,
            Wake::Edge(stamped),
            &mut samples,
            &mut gaps,
        )
        .unwrap();
    }
    assert!(gaps.is_empty());
    let errors = timestamp_errors(&model, &samples);
    let period = 1e6 / (800.0 * 1.025);
    let settled = &errors[800..];
    let worst = settled.iter().fold(0.0f64, |m, e| m.max(e.abs()));
    let rms = (settled.iter().map(|e| e * e).sum::<f64>() / settled.len() as f64).sqrt();
    println!(
        "interrupt mode, ODR +1.5 % drifting +0.1 %/s: timestamp error worst {worst:.1} µs, rms {rms:.1} µs (period {period:.0} µs), measured ODR {:.2} Hz",
        reader.measured_odr_hz()
    );
    assert!(worst < 0.25 * period, "worst {worst} µs");
    assert!(rms < 0.1 * period, "rms {rms} µs");
    let true_rate_now = 800.0 * (1.015 + 0.001 * clock.now_us() as f64 * 1e-6);
    assert!((reader.measured_odr_hz() / true_rate_now - 1.0).abs() < 0.002);
    // Strictly increasing.
    assert!(samples.windows(2).all(|w| w[1].t_us > w[0].t_us));
}

#[test]
fn timestamps_in_polling_mode_stay_within_half_a_period() {
    let (model, clock, mut reader) = started_reader(Config::default());
    model.set_rate_factor(0.985);
    let mut jitter = Jitter(11);
    let (mut samples, mut gaps) = (Vec::new(), Vec::new());
    while clock.now_us() < T0 + 10_000_000 {
        clock.advance(8_000 + jitter.next(4_000));
        service(&mut reader, &clock, Wake::Poll, &mut samples, &mut gaps).unwrap();
    }
    assert!(gaps.is_empty());
    let errors = timestamp_errors(&model, &samples);
    let period = 1e6 / (800.0 * 0.985);
    let settled = &errors[800..];
    let worst = settled.iter().fold(0.0f64, |m, e| m.max(e.abs()));
    let rms = (settled.iter().map(|e| e * e).sum::<f64>() / settled.len() as f64).sqrt();
    println!("polling mode, ODR −1.5 %: timestamp error worst {worst:.1} µs, rms {rms:.1} µs (period {period:.0} µs)");
    assert!(worst < 0.5 * period, "worst {worst} µs");
}

#[test]
fn overrun_is_flagged_as_a_gap_and_timing_recovers() {
    let (model, clock, mut reader) = started_reader(Config::default());
    model.set_rate_factor(1.01);
    let mut int2 = model.int2(0);
    let (mut samples, mut gaps) = (Vec::new(), Vec::new());
    let mut run = |reader: &mut GyroReader<L3gd20hModel>,
                   until: u64,
                   samples: &mut Vec<GyroSample>,
                   gaps: &mut Vec<(u64, u64)>| {
        while clock.now_us() < until {
            let edge = int2.wait_rising(Duration::from_millis(100)).expect("edge");
            service(reader, &clock, Wake::Edge(edge), samples, gaps).unwrap();
        }
    };
    run(&mut reader, T0 + 1_000_000, &mut samples, &mut gaps);
    let before = samples.len();
    // The thread stalls for 120 ms: the FIFO fills and overwrites.
    clock.advance(120_000);
    let (_, overwritten) = model.produced_and_overwritten();
    assert!(overwritten > 0);
    service(&mut reader, &clock, Wake::Poll, &mut samples, &mut gaps).unwrap();
    assert_eq!(reader.counters().overruns, 1);
    assert_eq!(gaps.len(), 1, "exactly one gap is reported");
    let (after_us, before_us) = gaps[0];
    assert_eq!(after_us, samples[before - 1].t_us);
    assert_eq!(before_us, samples[before].t_us);
    run(&mut reader, T0 + 3_000_000, &mut samples, &mut gaps);
    assert_eq!(gaps.len(), 1);
    let errors = timestamp_errors(&model, &samples);
    let period = 1e6 / 808.0;
    // Right after the overrun only the FIFO level anchors the time; within
    // 0.5 s of interrupts it is as good as before.
    let late = &errors[errors.len() - 400..];
    let worst_late = late.iter().fold(0.0f64, |m, e| m.max(e.abs()));
    let first_after = errors[before].abs();
    println!(
        "overrun: first sample after it off by {first_after:.1} µs, later worst {worst_late:.1} µs"
    );
    assert!(first_after < period, "{first_after}");
    assert!(worst_late < 0.25 * period, "{worst_late}");
}

#[test]
fn bus_errors_are_errors_and_leave_a_marked_gap() {
    let (model, clock, mut reader) = started_reader(Config::default());
    let mut int2 = model.int2(0);
    let (mut samples, mut gaps) = (Vec::new(), Vec::new());
    for _ in 0..20 {
        let edge = int2.wait_rising(Duration::from_millis(100)).unwrap();
        service(
            &mut reader,
            &clock,
            Wake::Edge(edge),
            &mut samples,
            &mut gaps,
        )
        .unwrap();
    }
    let edge = int2.wait_rising(Duration::from_millis(100)).unwrap();
    model.fail_next(1);
    let failed = service(
        &mut reader,
        &clock,
        Wake::Edge(edge),
        &mut samples,
        &mut gaps,
    );
    assert!(matches!(failed, Err(Error::Bus(_))));
    let delivered = samples.len();
    // The retry a millisecond later succeeds; the interval is marked.
    clock.advance(1_000);
    service(&mut reader, &clock, Wake::Poll, &mut samples, &mut gaps).unwrap();
    assert!(samples.len() > delivered);
    assert_eq!(
        gaps,
        vec![(samples[delivered - 1].t_us, samples[delivered].t_us)]
    );
    // Right after the discontinuity only the FIFO level anchors the time
    // (within about half a period); later interrupts refine it again.
    for _ in 0..40 {
        let edge = int2.wait_rising(Duration::from_millis(100)).unwrap();
        service(
            &mut reader,
            &clock,
            Wake::Edge(edge),
            &mut samples,
            &mut gaps,
        )
        .unwrap();
    }
    let errors = timestamp_errors(&model, &samples);
    let period = 1250.0;
    assert!(errors[200..].iter().all(|e| e.abs() < 0.6 * period));
    assert!(errors[errors.len() - 200..]
        .iter()
        .all(|e| e.abs() < 0.25 * period));
}

#[test]
fn temperature_is_read() {
    let (model, _clock) = model_with_clock();
    model.set_temperature_raw(-7);
    let mut dev = L3gd20h::new(model, Config::default());
    dev.init(&mut StdDelay).unwrap();
    let raw = dev.read_temperature_raw().unwrap();
    assert_eq!(raw, -7);
    assert_eq!(l3gd20h::temperature_c(raw, 0), 32.0);
}
