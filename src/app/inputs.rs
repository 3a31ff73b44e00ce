//! The daemon's real sensors as seen by its frame loop: the gyro and sonar
//! threads are started from the parameters, and every frame gets the gyro
//! samples bracketing its interval and the sonar readings since the last
//! frame in place of whatever the frame source carried. A sensor that is
//! missing or fails leaves the frame without gyro samples (gyro integrals
//! NaN) or without readings (distance unknown after SONAR_TIMEOUT); its
//! thread keeps looking for it (the sonar's tty reopened, the gyro's bus
//! reopened and the chip re-detected, every 0.5 s). The [`SensorMonitor`]
//! reports each change of state once and tells whether every configured
//! sensor delivers (HEARTBEAT's state).

use crate::app::settings::Settings;
use crate::app::source::SensorFrame;
use crate::drivers::gyro_buffer::GyroBuffer;
use crate::estimation::time::Micros;
use crate::estimation::GyroSample;
use crate::platform::clock::monotonic_us;
use crate::platform::hal::{EdgeSource, GpioLine};
use crate::sensors::gyro_source::{spawn_gyro, GyroHandle, GyroSourceConfig, GyroStatus};
use crate::sensors::health::{HealthCell, HealthWatch};
use crate::sensors::sonar_source::{spawn_sonar, SonarHandle, SonarSourceConfig, SonarStatus};
use embedded_hal::i2c::I2c;
use std::io;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::time::Duration;

/// Which real sensors the daemon uses (none: the frame source's own data).
#[derive(Clone, Debug, Default)]
pub struct SensorSpec {
    /// The L3GD20H.
    pub gyro: Option<GyroSpec>,
    /// Serial device of the HRLV-EZ4, e.g. `/dev/ttyAMA0`.
    pub sonar: Option<String>,
}

/// Where the L3GD20H is: on `/dev/i2c-<bus>`, INT2 on a GPIO line (None:
/// polled). Needs a build with the `rpi` or `linux-hal` feature.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct GyroSpec {
    /// I2C bus number.
    pub bus: u8,
    /// INT2 line.
    pub int2: Option<GpioLine>,
}

impl GyroSpec {
    /// Parses `i2c:BUS[:GPIO]` or `i2c:BUS:/dev/gpiochipK:GPIO`.
    pub fn parse(text: &str) -> Result<GyroSpec, String> {
        let usage =
            || format!("gyro '{text}': expected i2c:BUS[:GPIO] or i2c:BUS:/dev/gpiochipK:GPIO");
        let rest = text.strip_prefix("i2c:").ok_or_else(usage)?;
        let (bus, int2) = match rest.split_once(':') {
            Some((bus, line)) => (
                bus,
                Some(GpioLine::parse(line).map_err(|e| format!("gyro '{text}': {e}"))?),
            ),
            None => (rest, None),
        };
        let bus = bus.parse::<u8>().map_err(|_| usage())?;
        Ok(GyroSpec { bus, int2 })
    }
}

/// An L3GD20H the caller has opened itself (a bus the configuration cannot
/// name, a chip model in tests), started by the daemon with its GYRO_*
/// settings exactly like a configured gyro.
pub struct GyroDevice(Box<dyn FnOnce(GyroSourceConfig) -> io::Result<GyroHandle> + Send>);

impl GyroDevice {
    /// The chip on `i2c`, woken by its INT2 edges `int2` (polled when None).
    pub fn new<I2C, E>(i2c: I2C, int2: Option<E>) -> GyroDevice
    where
        I2C: I2c + Send + 'static,
        E: EdgeSource + 'static,
    {
        GyroDevice(Box::new(move |config| spawn_gyro(i2c, int2, config)))
    }

    /// The chip `spec` names, opened when the gyro thread starts.
    fn from_spec(spec: &GyroSpec) -> GyroDevice {
        let GyroSpec { bus, int2 } = spec.clone();
        GyroDevice(Box::new(move |config| {
            spawn_i2c_gyro(bus, int2.as_ref(), config)
        }))
    }
}

/// A configured sensor not seen this long after the start is reported missing.
const MISSING_AFTER_US: Micros = 3_000_000;

/// Frames waiting for the gyro wait at most this long beyond the FIFO batch interval.
const GYRO_WAIT_MARGIN_US: Micros = 20_000;

struct GyroInput {
    handle: GyroHandle,
    buffer: GyroBuffer,
    scratch: Box<[GyroSample]>,
    t_prev: Option<Micros>,
    max_wait_us: Micros,
}

struct SonarInput {
    handle: SonarHandle,
    last_t: Option<Micros>,
}

/// The real sensors of a running daemon.
#[derive(Default)]
pub struct SensorInputs {
    gyro: Option<GyroInput>,
    sonar: Option<SonarInput>,
    /// A configured sensor could not be started at all.
    failed: bool,
}

impl SensorInputs {
    /// Starts the sensors `spec` names, the gyro `gyro` in place of
    /// `spec.gyro` when given (each only when the parameters enable it);
    /// returns them with the problems met, each to be reported.
    pub fn open(
        spec: &SensorSpec,
        gyro: Option<GyroDevice>,
        settings: &Settings,
    ) -> (SensorInputs, Vec<String>) {
        let mut notices = Vec::new();
        let mut inputs = SensorInputs::default();
        let gyro = gyro.or_else(|| spec.gyro.as_ref().map(GyroDevice::from_spec));
        if let (Some(device), Some(config)) = (gyro, &settings.gyro) {
            match start_gyro(device, *config) {
                Ok(input) => inputs.gyro = Some(input),
                Err(e) => {
                    inputs.failed = true;
                    notices.push(format!("gyro: {e}"));
                }
            }
        }
        if let Some(device) = &spec.sonar {
            if let Some(config) = &settings.sonar {
                let config = SonarSourceConfig {
                    device: device.clone(),
                    ..config.clone()
                };
                match spawn_sonar(config) {
                    Ok(handle) => {
                        inputs.sonar = Some(SonarInput {
                            handle,
                            last_t: None,
                        })
                    }
                    Err(e) => {
                        inputs.failed = true;
                        notices.push(format!("sonar: {e}"));
                    }
                }
            }
        }
        (inputs, notices)
    }

    /// Replaces the frame's gyro and range data with the real sensors'
    /// (only for the sensors configured). Waits briefly, never for I/O, for
    /// the gyro to cover the frame's end.
    pub fn fill(&mut self, frame: &mut SensorFrame, stop: &AtomicBool) {
        if let Some(gyro) = &mut self.gyro {
            gyro.fill(frame, stop);
        }
        if let Some(sonar) = &mut self.sonar {
            frame.range.clear();
            if let Some(reading) = sonar.handle.current(monotonic_us()) {
                if sonar.last_t != Some(reading.t_us) {
                    sonar.last_t = Some(reading.t_us);
                    // Cannot fail: the vector was just cleared.
                    let _ = frame.range.push(reading);
                }
            }
        }
    }

    /// The watch over these sensors, starting now: a sensor not seen
    /// within 3 s counts as missing.
    pub fn monitor(&self) -> SensorMonitor {
        let missing_at = monotonic_us() + MISSING_AFTER_US;
        let watched = |name, status: Arc<dyn SensorStatus>| Watched {
            status,
            watch: HealthWatch::new(name).missing_after(missing_at),
        };
        SensorMonitor {
            gyro: (self.gyro.as_ref()).map(|g| watched("gyro", g.handle.status().clone())),
            sonar: (self.sonar.as_ref()).map(|s| watched("sonar", s.handle.status().clone())),
            failed: self.failed,
        }
    }
}

/// What the monitor reads of a sensor thread's status.
trait SensorStatus: Send + Sync {
    fn health(&self) -> &HealthCell;
    fn last_error(&self) -> Option<String>;
}

impl SensorStatus for GyroStatus {
    fn health(&self) -> &HealthCell {
        &self.health
    }
    fn last_error(&self) -> Option<String> {
        GyroStatus::last_error(self)
    }
}

impl SensorStatus for SonarStatus {
    fn health(&self) -> &HealthCell {
        &self.health
    }
    fn last_error(&self) -> Option<String> {
        SonarStatus::last_error(self)
    }
}

struct Watched {
    status: Arc<dyn SensorStatus>,
    watch: HealthWatch,
}

impl Watched {
    fn check(&mut self, now_us: Micros, report: &mut impl FnMut(&str)) {
        let health = self.status.health().get();
        if self.watch.check_missing(health, now_us) {
            report(&missing(self.watch.sensor(), self.status.last_error()));
        }
        if let Some(text) = self.watch.check(health) {
            report(&text);
        }
    }
}

/// The state of the real sensors, watched from any thread (the daemon's
/// service thread), also while no frame consumes their data.
pub struct SensorMonitor {
    gyro: Option<Watched>,
    sonar: Option<Watched>,
    failed: bool,
}

impl SensorMonitor {
    /// Reports each change of a sensor's state once ("gyro lost", "gyro
    /// back", …), and a sensor not seen within 3 s of the start as
    /// missing, with its last error; `now_us` is CLOCK_MONOTONIC.
    pub fn check(&mut self, now_us: Micros, mut report: impl FnMut(&str)) {
        for sensor in [&mut self.gyro, &mut self.sonar].into_iter().flatten() {
            sensor.check(now_us, &mut report);
        }
    }

    /// False while a configured sensor is missing or lost (as last
    /// reported by [`SensorMonitor::check`]) or could not be started.
    pub fn healthy(&self) -> bool {
        let down = [&self.gyro, &self.sonar]
            .into_iter()
            .flatten()
            .any(|s| s.watch.down());
        !self.failed && !down
    }
}

impl GyroInput {
    fn fill(&mut self, frame: &mut SensorFrame, stop: &AtomicBool) {
        let t_cur = frame.t_us;
        let deadline = monotonic_us() + self.max_wait_us;
        self.handle.drain_into(&mut self.buffer);
        while self.buffer.newest_us().is_none_or(|t| t < t_cur)
            && monotonic_us() < deadline
            && !stop.load(Ordering::Relaxed)
        {
            std::thread::sleep(Duration::from_micros(500));
            self.handle.drain_into(&mut self.buffer);
        }
        frame.gyro.clear();
        frame.gyro_present = true;
        frame.temperature_c = self.handle.status().temperature_c();
        if let Some(t_prev) = self.t_prev.filter(|&t| t < t_cur) {
            let window = self.buffer.window(t_prev, t_cur, &mut self.scratch);
            if window.is_complete() && window.samples.len() <= frame.gyro.capacity() {
                // Cannot fail: the length was checked against the capacity.
                let _ = frame.gyro.extend_from_slice(window.samples);
            }
        }
        self.t_prev = Some(t_cur);
    }
}

fn missing(sensor: &str, error: Option<String>) -> String {
    format!(
        "{sensor} missing: {}",
        error.as_deref().unwrap_or("no data")
    )
}

fn start_gyro(device: GyroDevice, config: GyroSourceConfig) -> io::Result<GyroInput> {
    let batch_us = config.chip.batch_interval_us();
    let handle = (device.0)(config)?;
    Ok(GyroInput {
        handle,
        buffer: GyroBuffer::new(3 * (1e6 / config.chip.odr.hz() as f64) as Micros),
        scratch: vec![GyroSample::default(); crate::drivers::gyro_buffer::CAPACITY]
            .into_boxed_slice(),
        t_prev: None,
        max_wait_us: batch_us + GYRO_WAIT_MARGIN_US,
    })
}

#[cfg(any(feature = "rpi", feature = "linux-hal"))]
fn spawn_i2c_gyro(
    bus: u8,
    int2: Option<&GpioLine>,
    config: GyroSourceConfig,
) -> io::Result<GyroHandle> {
    crate::sensors::gyro_source::spawn_hardware_gyro(bus, int2, config)
}

#[cfg(not(any(feature = "rpi", feature = "linux-hal")))]
fn spawn_i2c_gyro(
    bus: u8,
    _int2: Option<&GpioLine>,
    _config: GyroSourceConfig,
) -> io::Result<GyroHandle> {
    Err(io::Error::other(format!(
        "/dev/i2c-{bus}: this build has no hardware I2C (build with --features rpi or linux-hal)"
    )))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn gyro_specs_parse() {
        assert_eq!(
            GyroSpec::parse("i2c:1"),
            Ok(GyroSpec { bus: 1, int2: None })
        );
        let GyroSpec { bus, int2 } = GyroSpec::parse("i2c:1:24").unwrap();
        assert_eq!(bus, 1);
        assert_eq!(int2.unwrap().line, 24);
        assert!(GyroSpec::parse("spi:0").is_err());
        assert!(GyroSpec::parse("i2c:x").is_err());
        assert!(GyroSpec::parse("i2c:1:y").is_err());
    }
}
