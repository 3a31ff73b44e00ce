//! The SC16IS752 as a byte stream (`std::io::Read` + `Write`), so a MAVLink
//! link can run over it: link kind `sc16is752:/dev/spidevB.C[:BAUD[:CHANNEL]]`.

use crate::drivers::sc16is752::{Channel, Sc16is752, DEFAULT_XTAL_HZ};
use crate::platform::hal::{EdgeSource, GpioLine};
use embedded_hal::spi::SpiDevice;
use std::io;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex};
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
    /// GPIO of the chip's IRQ output (None: poll RXLVL).
    pub irq: Option<GpioLine>,
}

impl BridgeSpec {
    /// Parses `sc16is752:/dev/spidev1.0[:BAUD[:CHANNEL[:IRQ_GPIO]]]`
    /// (CHANNEL `A` or `B`, IRQ_GPIO a line on `/dev/gpiochip0`).
    pub fn parse(spec: &str) -> Result<BridgeSpec, String> {
        let rest = spec
            .strip_prefix("sc16is752:")
            .ok_or_else(|| format!("'{spec}' is not an sc16is752: link"))?;
        let mut parts = rest.splitn(4, ':');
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
        let irq = match parts.next() {
            None => None,
            Some(line) => Some(GpioLine::parse(line).map_err(|e| format!("'{spec}': IRQ: {e}"))?),
        };
        crate::drivers::sc16is752::divisor_for(DEFAULT_XTAL_HZ, baud).map_err(|_| {
            format!("'{spec}': baud {baud} not reachable from a 14.7456 MHz crystal")
        })?;
        Ok(BridgeSpec {
            spidev: spidev.to_string(),
            baud,
            channel,
            xtal_hz: DEFAULT_XTAL_HZ,
            irq,
        })
    }
}

/// One SC16IS752 channel as a blocking byte stream with a read timeout.
pub struct BridgePort<SPI> {
    uart: Sc16is752<SPI>,
    read_timeout: Duration,
    wait: DataWait,
}

/// How a port waits for received data: on the chip's IRQ line (falling
/// edges), or by sleeping briefly and polling RXLVL again.
struct DataWait {
    irq: Option<Box<dyn EdgeSource>>,
    idle: Duration,
}

impl DataWait {
    /// Blocks until the IRQ fires or `left` passes (polling: a short sleep).
    /// A failing IRQ line is given up for polling, with a warning.
    fn wait(&mut self, left: Duration) {
        match self.irq.as_mut() {
            Some(irq) => {
                if let Err(e) = irq.wait_edge(left) {
                    log::warn!("SC16IS752 IRQ line failed ({e}); polling instead");
                    self.irq = None;
                }
            }
            None => std::thread::sleep(self.idle.min(left)),
        }
    }
}

/// Sends all of `data` through `write_some` (which takes what fits in the
/// TX FIFO), failing when nothing fits for `timeout`.
fn send_all(
    data: &[u8],
    timeout: Duration,
    idle: Duration,
    mut write_some: impl FnMut(&[u8]) -> io::Result<usize>,
) -> io::Result<usize> {
    let mut sent = 0;
    let mut deadline = Instant::now() + timeout;
    while sent < data.len() {
        let n = write_some(&data[sent..])?;
        if n > 0 {
            sent += n;
            deadline = Instant::now() + timeout;
        } else if Instant::now() >= deadline {
            return Err(io::Error::new(
                io::ErrorKind::TimedOut,
                "SC16IS752 TX FIFO stays full",
            ));
        } else {
            std::thread::sleep(idle);
        }
    }
    Ok(data.len())
}

fn io_error<E: core::fmt::Debug>(e: crate::drivers::sc16is752::Error<E>) -> io::Error {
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
            wait: DataWait {
                irq: None,
                idle: Duration::from_micros(500),
            },
        })
    }

    /// Waits on the chip's IRQ line (falling edges) instead of polling RXLVL.
    pub fn with_irq(mut self, irq: Box<dyn EdgeSource>) -> Self {
        self.wait.irq = Some(irq);
        self
    }

    /// With the IRQ line of `spec`, if it names one.
    #[cfg(any(feature = "rpi", feature = "linux-hal"))]
    fn with_irq_of(self, spec: &BridgeSpec) -> io::Result<Self> {
        use crate::platform::hal::{open_edges, Edge};
        Ok(match &spec.irq {
            Some(line) => self.with_irq(open_edges(line, Edge::Falling)?),
            None => self,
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
            let now = Instant::now();
            if now >= deadline {
                return Err(io::Error::new(
                    io::ErrorKind::TimedOut,
                    "no data from SC16IS752",
                ));
            }
            self.wait.wait(deadline - now);
        }
    }
}

impl<SPI: SpiDevice> io::Write for BridgePort<SPI> {
    fn write(&mut self, data: &[u8]) -> io::Result<usize> {
        let (timeout, idle) = (self.read_timeout, self.wait.idle);
        send_all(data, timeout, idle, |rest| {
            self.uart.write(rest).map_err(io_error)
        })
    }

    fn flush(&mut self) -> io::Result<()> {
        Ok(())
    }
}

/// Opens a spidev node (mode 0, 4 MHz) as an SC16IS752 byte stream.
#[cfg(all(feature = "linux-hal", not(feature = "rpi")))]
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
    BridgePort::open(spi, spec.channel, spec.xtal_hz, spec.baud, read_timeout)?.with_irq_of(spec)
}

/// Opens `/dev/spidevB.S` through rppal (mode 0, 4 MHz) as an SC16IS752
/// byte stream (rppal is preferred where both backends are built, as for
/// I2C and GPIO in [`crate::platform::hal`]).
#[cfg(feature = "rpi")]
pub fn open_spidev(
    spec: &BridgeSpec,
    read_timeout: Duration,
) -> io::Result<BridgePort<rppal::spi::SimpleHalSpiDevice>> {
    use rppal::spi::{Bus, Mode, SlaveSelect, Spi};
    let bad = || {
        io::Error::other(format!(
            "{}: expected /dev/spidevB.S with B 0-6, S 0-2",
            spec.spidev
        ))
    };
    let (bus, select) = spec
        .spidev
        .strip_prefix("/dev/spidev")
        .and_then(|rest| rest.split_once('.'))
        .ok_or_else(bad)?;
    let bus = match bus {
        "0" => Bus::Spi0,
        "1" => Bus::Spi1,
        "2" => Bus::Spi2,
        "3" => Bus::Spi3,
        "4" => Bus::Spi4,
        "5" => Bus::Spi5,
        "6" => Bus::Spi6,
        _ => return Err(bad()),
    };
    let select = match select {
        "0" => SlaveSelect::Ss0,
        "1" => SlaveSelect::Ss1,
        "2" => SlaveSelect::Ss2,
        _ => return Err(bad()),
    };
    let spi = Spi::new(bus, select, SPI_CLOCK_HZ, Mode::Mode0)
        .map_err(|e| io::Error::other(format!("{}: {e}", spec.spidev)))?;
    let device = rppal::spi::SimpleHalSpiDevice::new(spi);
    BridgePort::open(device, spec.channel, spec.xtal_hz, spec.baud, read_timeout)?.with_irq_of(spec)
}

/// Receiving half of a split [`BridgePort`]: blocks until data arrives and
/// returns `Ok(0)` once `stop` is set.
pub struct BridgeReader<SPI> {
    uart: Arc<Mutex<Sc16is752<SPI>>>,
    wait: DataWait,
    stop: Arc<AtomicBool>,
}

/// Sending half of a split [`BridgePort`]: each `write` sends the whole
/// buffer (or fails after the port's timeout with the TX FIFO stuck full).
pub struct BridgeWriter<SPI> {
    uart: Arc<Mutex<Sc16is752<SPI>>>,
    idle_wait: Duration,
    timeout: Duration,
}

/// Longest a reader waits for the IRQ before looking at the stop flag.
const STOP_POLL: Duration = Duration::from_millis(100);

impl<SPI: SpiDevice> BridgePort<SPI> {
    /// Splits into a reader and a writer for separate threads; they share
    /// the SPI device through a mutex held only for single transfers.
    pub fn split(self, stop: Arc<AtomicBool>) -> (BridgeReader<SPI>, BridgeWriter<SPI>) {
        let uart = Arc::new(Mutex::new(self.uart));
        let writer = BridgeWriter {
            uart: uart.clone(),
            idle_wait: self.wait.idle,
            timeout: self.read_timeout,
        };
        let reader = BridgeReader {
            uart,
            wait: self.wait,
            stop,
        };
        (reader, writer)
    }
}

fn poisoned() -> io::Error {
    io::Error::other("SC16IS752 port poisoned by a panic")
}

impl<SPI: SpiDevice> io::Read for BridgeReader<SPI> {
    fn read(&mut self, buf: &mut [u8]) -> io::Result<usize> {
        while !self.stop.load(Ordering::Relaxed) && !buf.is_empty() {
            let n = self
                .uart
                .lock()
                .map_err(|_| poisoned())?
                .read(buf)
                .map_err(io_error)?;
            if n > 0 {
                return Ok(n);
            }
            self.wait.wait(STOP_POLL);
        }
        Ok(0)
    }
}

impl<SPI: SpiDevice> io::Write for BridgeWriter<SPI> {
    fn write(&mut self, data: &[u8]) -> io::Result<usize> {
        send_all(data, self.timeout, self.idle_wait, |rest| {
            self.uart
                .lock()
                .map_err(|_| poisoned())?
                .write(rest)
                .map_err(io_error)
        })
    }

    fn flush(&mut self) -> io::Result<()> {
        Ok(())
    }
}

impl std::fmt::Display for BridgeSpec {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        let channel = match self.channel {
            Channel::A => "A",
            Channel::B => "B",
        };
        write!(f, "sc16is752:{}:{}:{channel}", self.spidev, self.baud)?;
        match &self.irq {
            Some(irq) if irq.chip == GpioLine::DEFAULT_CHIP => write!(f, ":{}", irq.line)?,
            Some(irq) => write!(f, ":{}:{}", irq.chip, irq.line)?,
            None => {}
        }
        Ok(())
    }
}

/// The two halves of a MAVLink link over the bridge.
pub type LinkHalves = (Box<dyn io::Read + Send>, Box<dyn io::Write + Send>);

/// Opens the bridge described by `spec` as a link: the reader returns
/// `Ok(0)` once `stop` is set.
#[cfg(any(feature = "rpi", feature = "linux-hal"))]
pub fn open_link(spec: &BridgeSpec, stop: Arc<AtomicBool>) -> io::Result<LinkHalves> {
    let port = open_spidev(spec, Duration::from_millis(500))?;
    let (reader, writer) = port.split(stop);
    Ok((Box::new(reader), Box::new(writer)))
}

/// Opens the bridge described by `spec` as a link (needs SPI support).
#[cfg(not(any(feature = "rpi", feature = "linux-hal")))]
pub fn open_link(spec: &BridgeSpec, _stop: Arc<AtomicBool>) -> io::Result<LinkHalves> {
    Err(io::Error::other(format!(
        "{}: this build has no SPI support (build with --features rpi or linux-hal)",
        spec.spidev
    )))
}
