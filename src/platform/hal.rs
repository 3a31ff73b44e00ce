//! Linux plumbing for the sensors: I2C buses, INT2 edge events, delays.
//!
//! On a Raspberry Pi (feature `rpi`) rppal provides I2C and GPIO edge
//! interrupts; elsewhere (feature `linux-hal`) linux-embedded-hal provides
//! `/dev/i2c-N` and the GPIO character device. Without an interrupt line the
//! gyro is polled (by the gyro thread). Edge timestamps are
//! the kernel's, taken in the interrupt handler on CLOCK_MONOTONIC (the
//! default event clock of the GPIO character device since Linux 5.7).

use crate::estimation::time::Micros;
use std::io;
use std::time::Duration;

/// A source of timestamped edges of one kind (the gyro's INT2 rising, the
/// bridge's active-low IRQ falling).
pub trait EdgeSource: Send {
    /// Waits up to `timeout` for the edge; returns its CLOCK_MONOTONIC time.
    fn wait_edge(&mut self, timeout: Duration) -> io::Result<Option<Micros>>;
}

/// Which edge a line reports.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Edge {
    /// Low → high (L3GD20H INT2, active high).
    Rising,
    /// High → low (SC16IS752 IRQ, active low).
    Falling,
}

/// `embedded_hal::delay::DelayNs` on `std::thread::sleep`.
#[derive(Clone, Copy, Debug, Default)]
pub struct StdDelay;

impl embedded_hal::delay::DelayNs for StdDelay {
    fn delay_ns(&mut self, ns: u32) {
        std::thread::sleep(Duration::from_nanos(ns as u64));
    }
}

/// Where the INT2 line is wired.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct GpioLine {
    /// GPIO character device, e.g. `/dev/gpiochip0` (ignored by rppal).
    pub chip: String,
    /// Line offset on that chip (the BCM GPIO number on a Raspberry Pi).
    pub line: u32,
}

impl GpioLine {
    /// The chip a bare line number refers to.
    pub const DEFAULT_CHIP: &'static str = "/dev/gpiochip0";

    /// Parses `N` (on [`GpioLine::DEFAULT_CHIP`]) or `/dev/gpiochipK:N`.
    pub fn parse(spec: &str) -> Result<GpioLine, String> {
        let (chip, line) = match spec.rsplit_once(':') {
            Some((chip, line)) => (chip.to_string(), line),
            None => (Self::DEFAULT_CHIP.to_string(), spec),
        };
        let line = line
            .parse::<u32>()
            .map_err(|_| format!("bad GPIO line '{spec}' (expected N or /dev/gpiochipK:N)"))?;
        Ok(GpioLine { chip, line })
    }
}

/// The platform I2C bus type.
#[cfg(feature = "rpi")]
pub type SystemI2c = rppal::i2c::I2c;
/// The platform I2C bus type.
#[cfg(all(feature = "linux-hal", not(feature = "rpi")))]
pub type SystemI2c = linux_embedded_hal::I2cdev;

/// Opens I2C bus `bus` (`/dev/i2c-<bus>`).
#[cfg(feature = "rpi")]
pub fn open_i2c(bus: u8) -> io::Result<SystemI2c> {
    rppal::i2c::I2c::with_bus(bus).map_err(|e| io::Error::other(format!("/dev/i2c-{bus}: {e}")))
}

/// Opens I2C bus `bus` (`/dev/i2c-<bus>`).
#[cfg(all(feature = "linux-hal", not(feature = "rpi")))]
pub fn open_i2c(bus: u8) -> io::Result<SystemI2c> {
    linux_embedded_hal::I2cdev::new(format!("/dev/i2c-{bus}"))
        .map_err(|e| io::Error::other(format!("/dev/i2c-{bus}: {e}")))
}

/// Rising edges through rppal's GPIO interrupts.
#[cfg(feature = "rpi")]
pub struct RppalEdges {
    pin: rppal::gpio::InputPin,
}

#[cfg(feature = "rpi")]
impl RppalEdges {
    /// Configures BCM GPIO `line.line` as an input interrupting on `edge`.
    pub fn open(line: &GpioLine, edge: Edge) -> io::Result<RppalEdges> {
        let bcm = u8::try_from(line.line)
            .map_err(|_| io::Error::other(format!("GPIO {} out of range", line.line)))?;
        let gpio = rppal::gpio::Gpio::new().map_err(|e| io::Error::other(format!("GPIO: {e}")))?;
        let mut pin = gpio
            .get(bcm)
            .map_err(|e| io::Error::other(format!("GPIO {bcm}: {e}")))?
            .into_input();
        let trigger = match edge {
            Edge::Rising => rppal::gpio::Trigger::RisingEdge,
            Edge::Falling => rppal::gpio::Trigger::FallingEdge,
        };
        pin.set_interrupt(trigger, None)
            .map_err(|e| io::Error::other(format!("GPIO {bcm} interrupt: {e}")))?;
        Ok(RppalEdges { pin })
    }
}

#[cfg(feature = "rpi")]
impl EdgeSource for RppalEdges {
    fn wait_edge(&mut self, timeout: Duration) -> io::Result<Option<Micros>> {
        let event = self
            .pin
            .poll_interrupt(false, Some(timeout))
            .map_err(|e| io::Error::other(format!("GPIO interrupt: {e}")))?;
        Ok(event.map(|e| e.timestamp.as_micros() as Micros))
    }
}

/// Rising edges through the GPIO character device (gpio-cdev).
#[cfg(feature = "linux-hal")]
pub struct CdevEdges {
    events: linux_embedded_hal::gpio_cdev::LineEventHandle,
}

#[cfg(feature = "linux-hal")]
impl CdevEdges {
    /// Requests `edge` events on `line`.
    pub fn open(line: &GpioLine, edge: Edge) -> io::Result<CdevEdges> {
        use linux_embedded_hal::gpio_cdev::{Chip, EventRequestFlags, LineRequestFlags};
        let context = |e: linux_embedded_hal::gpio_cdev::Error| {
            io::Error::other(format!("{} line {}: {e}", line.chip, line.line))
        };
        let mut chip = Chip::new(&line.chip).map_err(context)?;
        let events = chip
            .get_line(line.line)
            .map_err(context)?
            .events(
                LineRequestFlags::INPUT,
                match edge {
                    Edge::Rising => EventRequestFlags::RISING_EDGE,
                    Edge::Falling => EventRequestFlags::FALLING_EDGE,
                },
                "piflow",
            )
            .map_err(context)?;
        Ok(CdevEdges { events })
    }
}

#[cfg(feature = "linux-hal")]
impl EdgeSource for CdevEdges {
    fn wait_edge(&mut self, timeout: Duration) -> io::Result<Option<Micros>> {
        use nix::poll::{poll, PollFd, PollFlags, PollTimeout};
        use std::os::fd::{AsRawFd, BorrowedFd};
        let raw = self.events.as_raw_fd();
        // SAFETY: the descriptor belongs to `self.events`, which outlives this call.
        let fd = unsafe { BorrowedFd::borrow_raw(raw) };
        let mut fds = [PollFd::new(fd, PollFlags::POLLIN)];
        let timeout = PollTimeout::try_from(timeout).unwrap_or(PollTimeout::MAX);
        if poll(&mut fds, timeout).map_err(io::Error::from)? == 0 {
            return Ok(None);
        }
        let event = self
            .events
            .get_event()
            .map_err(|e| io::Error::other(format!("GPIO event: {e}")))?;
        Ok(Some(event.timestamp() / 1_000))
    }
}

/// Opens the platform's edge source for `line`.
#[cfg(feature = "rpi")]
pub fn open_edges(line: &GpioLine, edge: Edge) -> io::Result<Box<dyn EdgeSource>> {
    Ok(Box::new(RppalEdges::open(line, edge)?))
}

/// Opens the platform's edge source for `line`.
#[cfg(all(feature = "linux-hal", not(feature = "rpi")))]
pub fn open_edges(line: &GpioLine, edge: Edge) -> io::Result<Box<dyn EdgeSource>> {
    Ok(Box::new(CdevEdges::open(line, edge)?))
}

impl EdgeSource for Box<dyn EdgeSource> {
    fn wait_edge(&mut self, timeout: Duration) -> io::Result<Option<Micros>> {
        (**self).wait_edge(timeout)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn parses_gpio_lines() {
        assert_eq!(
            GpioLine::parse("24").unwrap(),
            GpioLine {
                chip: "/dev/gpiochip0".into(),
                line: 24
            }
        );
        assert_eq!(
            GpioLine::parse("/dev/gpiochip2:5").unwrap(),
            GpioLine {
                chip: "/dev/gpiochip2".into(),
                line: 5
            }
        );
        assert!(GpioLine::parse("x").is_err());
    }
}
