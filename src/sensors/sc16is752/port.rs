//! The SC16IS752 as a byte stream (`std::io::Read` + `Write`), so a MAVLink
//! link can run over it: link kind `sc16is752:/dev/spidevB.C[:BAUD[:CHANNEL]]`.

use super::{Channel, Sc16is752, DEFAULT_XTAL_HZ};
use embedded_hal::spi::SpiDevice;
use std::io;
use std::time::{Duration, Instant};

/// Default baud rate of the link (PX4Flow's USART default).
pub const DEFAULT_BAUD: u32 = 115_200;
/// SPI clock used when opening a spidev (the chip's SPI limit is 4 MHz).
pub const SPI_CLOCK_HZ: u32 = 4_000_000;

/// A parsed `sc16is752:` link specification.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct BridgeSpec {
    /// spidev node, e.g. `/dev/spidev1.0`.
    pub spidev: String,
    /// UART baud rate.
    pub baud: u32,
    /// UART channel.
    pub channel: Channel,
    /// Crystal frequency.
    pub xtal_hz: u32,
}

impl BridgeSpec {
    /// Parses `sc16is752:/dev/spidev1.0[:BAUD[:CHANNEL]]` (CHANNEL `A` or `B`).
    pub fn parse(spec: &str) -> Result<BridgeSpec, String> {
        let rest = spec
            .strip_prefix("sc16is752:")
            .ok_or_else(|| format!("'{spec}' is not an sc16is752: link"))?;
        let mut parts = rest.split(':');
        let spidev = parts.next().filter(|p| !p.is_empty()).ok_or_else(|| {
            format!("'{spec}': missing spidev path (sc16is752:/dev/spidevB.C[:BAUD[:A|B]])")
        })?;
        let baud = match parts.next() {
            None => DEFAULT_BAUD,
            Some(b) => b
                .parse::<u32>()
                .ok()
                .filter(|&b| b > 0)
                .ok_or_else(|| format!("'{spec}': bad baud rate '{b}'"))?,
        };
        let channel = match parts.next() {
            None | Some("A") | Some("a") | Some("0") => Channel::A,
            Some("B") | Some("b") | Some("1") => Channel::B,
            Some(c) => return Err(format!("'{spec}': channel must be A or B, not '{c}'")),
        };
        if let Some(extra) = parts.next() {
            return Err(format!("'{spec}': unexpected '{extra}'"));
        }
        super::divisor_for(DEFAULT_XTAL_HZ, baud).map_err(|_| {
            format!("'{spec}': baud {baud} not reachable from a 14.7456 MHz crystal")
        })?;
        Ok(BridgeSpec {
            spidev: spidev.to_string(),
            baud,
            channel,
            xtal_hz: DEFAULT_XTAL_HZ,
        })
    }
}

/// One SC16IS752 channel as a blocking byte stream with a read timeout.
pub struct BridgePort<SPI> {
    uart: Sc16is752<SPI>,
    read_timeout: Duration,
    idle_wait: Duration,
}

fn io_error<E: core::fmt::Debug>(e: super::Error<E>) -> io::Error {
    io::Error::other(e.to_string())
}

impl<SPI: SpiDevice> BridgePort<SPI> {
    /// Initialises the channel at `baud`; reads return `TimedOut` after `read_timeout`.
    pub fn open(
        spi: SPI,
        channel: Channel,
        xtal_hz: u32,
        baud: u32,
        read_timeout: Duration,
    ) -> io::Result<Self> {
        let mut uart = Sc16is752::new(spi, channel, xtal_hz);
        uart.init(baud, true).map_err(io_error)?;
        Ok(BridgePort {
            uart,
            read_timeout,
            idle_wait: Duration::from_micros(500),
        })
    }

    /// The underlying driver (counters, levels).
    pub fn uart(&mut self) -> &mut Sc16is752<SPI> {
        &mut self.uart
    }
}

impl<SPI: SpiDevice> io::Read for BridgePort<SPI> {
    fn read(&mut self, buf: &mut [u8]) -> io::Result<usize> {
        if buf.is_empty() {
            return Ok(0);
        }
        let deadline = Instant::now() + self.read_timeout;
        loop {
            let n = self.uart.read(buf).map_err(io_error)?;
            if n > 0 {
                return Ok(n);
            }
            if Instant::now() >= deadline {
                return Err(io::Error::new(
                    io::ErrorKind::TimedOut,
                    "no data from SC16IS752",
                ));
            }
            std::thread::sleep(self.idle_wait);
        }
    }
}

impl<SPI: SpiDevice> io::Write for BridgePort<SPI> {
    fn write(&mut self, data: &[u8]) -> io::Result<usize> {
        if data.is_empty() {
            return Ok(0);
        }
        let deadline = Instant::now() + self.read_timeout;
        loop {
            let n = self.uart.write(data).map_err(io_error)?;
            if n > 0 {
                return Ok(n);
            }
            if Instant::now() >= deadline {
                return Err(io::Error::new(
                    io::ErrorKind::TimedOut,
                    "SC16IS752 TX FIFO stays full",
                ));
            }
            std::thread::sleep(self.idle_wait);
        }
    }

    fn flush(&mut self) -> io::Result<()> {
        Ok(())
    }
}

/// Opens a spidev node (mode 0, 4 MHz) as an SC16IS752 byte stream.
#[cfg(feature = "linux-hal")]
pub fn open_spidev(
    spec: &BridgeSpec,
    read_timeout: Duration,
) -> io::Result<BridgePort<linux_embedded_hal::SpidevDevice>> {
    use linux_embedded_hal::spidev::{SpiModeFlags, SpidevOptions};
    let mut spi = linux_embedded_hal::SpidevDevice::open(&spec.spidev)
        .map_err(|e| io::Error::other(format!("{}: {e:?}", spec.spidev)))?;
    let options = SpidevOptions::new()
        .bits_per_word(8)
        .max_speed_hz(SPI_CLOCK_HZ)
        .mode(SpiModeFlags::SPI_MODE_0)
        .build();
    spi.configure(&options)
        .map_err(|e| io::Error::other(format!("{}: {e:?}", spec.spidev)))?;
    BridgePort::open(spi, spec.channel, spec.xtal_hz, spec.baud, read_timeout)
}
