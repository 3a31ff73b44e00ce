//! NXP SC16IS752 dual UART behind SPI (embedded-hal 1.0 `SpiDevice`), no_std.
//!
//! The flight-controller link normally uses the kernel's sc16is7xx driver
//! (`/dev/ttySC0` from the `sc16is752-spi1` overlay) as a plain `serial:`
//! link. This user-space driver is for kernels without it: it programs the
//! baud divisor from the crystal, enables the 64-byte FIFOs, and moves bytes
//! through THR/RHR bounded by TXLVL/RXLVL, with the RX interrupt on IRQ.
//!
//! SPI register address byte (datasheet §10): bit 7 R/W (1 = read), bits 6:3
//! register A[3:0], bits 2:1 channel, bit 0 unused.

use embedded_hal::spi::{Operation, SpiDevice};

/// Register numbers (general set unless noted).
pub mod reg {
    /// RX holding register (read) / TX holding register (write).
    pub const RHR_THR: u8 = 0x0;
    /// Interrupt enable.
    pub const IER: u8 = 0x1;
    /// Interrupt identification (read) / FIFO control (write).
    pub const IIR_FCR: u8 = 0x2;
    /// Line control.
    pub const LCR: u8 = 0x3;
    /// Modem control (bit 7: clock prescaler ÷4, writable with EFR[4]).
    pub const MCR: u8 = 0x4;
    /// Line status.
    pub const LSR: u8 = 0x5;
    /// Scratch pad.
    pub const SPR: u8 = 0x7;
    /// Free spaces in the TX FIFO (0–64).
    pub const TXLVL: u8 = 0x8;
    /// Characters in the RX FIFO (0–64).
    pub const RXLVL: u8 = 0x9;
    /// I/O control (bit 3: software reset of the device).
    pub const IOCONTROL: u8 = 0xE;
    /// Divisor latch low/high, with LCR[7] = 1 (and LCR ≠ 0xBF).
    pub const DLL: u8 = 0x0;
    /// Divisor latch high.
    pub const DLH: u8 = 0x1;
    /// Enhanced features, with LCR = 0xBF.
    pub const EFR: u8 = 0x2;

    /// LCR: divisor latch enable.
    pub const LCR_DLAB: u8 = 0x80;
    /// LCR value that exposes the enhanced register set.
    pub const LCR_ENHANCED: u8 = 0xBF;
    /// LCR: 8 data bits, no parity, 1 stop bit.
    pub const LCR_8N1: u8 = 0x03;
    /// EFR: enable enhanced functions.
    pub const EFR_ENHANCED: u8 = 0x10;
    /// MCR: clock prescaler ÷4.
    pub const MCR_PRESCALER_4: u8 = 0x80;
    /// FCR: FIFO enable, reset RX FIFO, reset TX FIFO.
    pub const FCR_ENABLE_RESET: u8 = 0x07;
    /// IER: RX data available interrupt.
    pub const IER_RHR: u8 = 0x01;
    /// IIR bit 0: no interrupt pending.
    pub const IIR_NONE: u8 = 0x01;
    /// LSR: data in the receiver.
    pub const LSR_DATA: u8 = 0x01;
    /// LSR: overrun error (a character was lost, RX FIFO full).
    pub const LSR_OVERRUN: u8 = 0x02;
    /// LSR: parity, framing, break (errors in received data).
    pub const LSR_ERRORS: u8 = 0x1C;
    /// IOControl: software reset.
    pub const IOCONTROL_RESET: u8 = 0x08;
}

/// FIFO depth in bytes.
pub const FIFO_DEPTH: usize = 64;
/// The crystal on common SC16IS752 boards and in the `sc16is752-spi1` overlay.
pub const DEFAULT_XTAL_HZ: u32 = 14_745_600;
/// Largest baud-rate error accepted.
pub const MAX_BAUD_ERROR: f32 = 0.02;

/// One of the two UARTs.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Channel {
    /// Channel A.
    A,
    /// Channel B.
    B,
}

impl Channel {
    fn bits(self) -> u8 {
        match self {
            Channel::A => 0,
            Channel::B => 1,
        }
    }
}

/// The SPI address byte for `register` on `channel`.
pub fn address_byte(read: bool, register: u8, channel: Channel) -> u8 {
    ((read as u8) << 7) | ((register & 0x0F) << 3) | (channel.bits() << 1)
}

/// Prescaler and divisor for a baud rate.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Divisor {
    /// Clock prescaler, 1 or 4.
    pub prescaler: u8,
    /// Divisor latch value (DLH:DLL).
    pub divisor: u16,
    /// The baud rate this gives.
    pub actual_baud: f32,
}

/// Baud = xtal / prescaler / (16 × divisor); picks prescaler 1 when it fits.
pub fn divisor_for(xtal_hz: u32, baud: u32) -> Result<Divisor, BaudError> {
    if baud == 0 {
        return Err(BaudError::Unreachable { baud, xtal_hz });
    }
    for prescaler in [1u8, 4] {
        let exact = xtal_hz as f64 / (prescaler as f64 * 16.0 * baud as f64);
        let divisor = libm::round(exact);
        if divisor < 1.0 || divisor > u16::MAX as f64 {
            continue;
        }
        let actual = xtal_hz as f64 / (prescaler as f64 * 16.0 * divisor);
        let error = libm::fabs(actual / baud as f64 - 1.0) as f32;
        if error <= MAX_BAUD_ERROR {
            return Ok(Divisor {
                prescaler,
                divisor: divisor as u16,
                actual_baud: actual as f32,
            });
        }
    }
    Err(BaudError::Unreachable { baud, xtal_hz })
}

/// A baud rate the crystal cannot make within [`MAX_BAUD_ERROR`].
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum BaudError {
    /// No prescaler/divisor pair is close enough.
    Unreachable {
        /// Requested rate.
        baud: u32,
        /// Crystal frequency.
        xtal_hz: u32,
    },
}

/// Driver errors.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Error<E> {
    /// SPI transfer failed.
    Spi(E),
    /// The baud rate cannot be made from the crystal.
    Baud(BaudError),
    /// The scratch-pad register did not read back: no chip answering.
    NotResponding,
}

impl<E: core::fmt::Debug> core::fmt::Display for Error<E> {
    fn fmt(&self, f: &mut core::fmt::Formatter<'_>) -> core::fmt::Result {
        match self {
            Error::Spi(e) => write!(f, "SPI error: {e:?}"),
            Error::Baud(BaudError::Unreachable { baud, xtal_hz }) => write!(
                f,
                "baud {baud} is not reachable within 2 % from a {xtal_hz} Hz crystal"
            ),
            Error::NotResponding => write!(
                f,
                "SC16IS752 does not respond (scratch register test failed)"
            ),
        }
    }
}

/// Line status counters.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct UartCounters {
    /// RX overruns reported by LSR (characters lost).
    pub overruns: u32,
    /// Parity/framing/break errors reported by LSR.
    pub line_errors: u32,
}

/// One channel of an SC16IS752.
pub struct Sc16is752<SPI> {
    spi: SPI,
    channel: Channel,
    xtal_hz: u32,
    counters: UartCounters,
}

impl<SPI: SpiDevice> Sc16is752<SPI> {
    /// Wraps the SPI device; nothing is sent until [`Sc16is752::init`].
    pub fn new(spi: SPI, channel: Channel, xtal_hz: u32) -> Self {
        Sc16is752 {
            spi,
            channel,
            xtal_hz,
            counters: UartCounters::default(),
        }
    }

    /// Line status counters so far.
    pub fn counters(&self) -> UartCounters {
        self.counters
    }

    /// Software reset of the whole device (both channels).
    pub fn reset_device(&mut self) -> Result<(), Error<SPI::Error>> {
        // The reset bit self-clears; the chip does not acknowledge the write.
        self.write_reg(reg::IOCONTROL, reg::IOCONTROL_RESET)
    }

    /// Checks the chip answers, sets 8N1 at `baud`, enables and clears the
    /// FIFOs and, if asked, the RX interrupt. Returns the divisor used.
    pub fn init(&mut self, baud: u32, rx_interrupt: bool) -> Result<Divisor, Error<SPI::Error>> {
        let divisor = divisor_for(self.xtal_hz, baud).map_err(Error::Baud)?;
        for probe in [0x5A, 0xA5] {
            self.write_reg(reg::SPR, probe)?;
            if self.read_reg(reg::SPR)? != probe {
                return Err(Error::NotResponding);
            }
        }
        // Enhanced functions make MCR[7] (prescaler) writable.
        self.write_reg(reg::LCR, reg::LCR_ENHANCED)?;
        self.write_reg(reg::EFR, reg::EFR_ENHANCED)?;
        self.write_reg(reg::LCR, reg::LCR_8N1)?;
        let mcr = if divisor.prescaler == 4 {
            reg::MCR_PRESCALER_4
        } else {
            0
        };
        self.write_reg(reg::MCR, mcr)?;
        self.write_reg(reg::LCR, reg::LCR_DLAB | reg::LCR_8N1)?;
        let [dll, dlh] = divisor.divisor.to_le_bytes();
        self.write_reg(reg::DLL, dll)?;
        self.write_reg(reg::DLH, dlh)?;
        self.write_reg(reg::LCR, reg::LCR_8N1)?;
        self.write_reg(reg::IIR_FCR, reg::FCR_ENABLE_RESET)?;
        let ier = if rx_interrupt { reg::IER_RHR } else { 0 };
        self.write_reg(reg::IER, ier)?;
        Ok(divisor)
    }

    /// Queues as much of `data` as the TX FIFO has room for; returns the count.
    pub fn write(&mut self, data: &[u8]) -> Result<usize, Error<SPI::Error>> {
        let space = (self.read_reg(reg::TXLVL)? as usize).min(FIFO_DEPTH);
        let n = space.min(data.len());
        if n == 0 {
            return Ok(0);
        }
        let address = [address_byte(false, reg::RHR_THR, self.channel)];
        self.spi
            .transaction(&mut [Operation::Write(&address), Operation::Write(&data[..n])])
            .map_err(Error::Spi)?;
        Ok(n)
    }

    /// Reads what the RX FIFO holds, up to `buf.len()`; returns the count.
    pub fn read(&mut self, buf: &mut [u8]) -> Result<usize, Error<SPI::Error>> {
        let status = self.read_reg(reg::LSR)?;
        self.count_line_status(status);
        let available = (self.read_reg(reg::RXLVL)? as usize).min(FIFO_DEPTH);
        let n = available.min(buf.len());
        if n == 0 {
            return Ok(0);
        }
        let address = [address_byte(true, reg::RHR_THR, self.channel)];
        self.spi
            .transaction(&mut [Operation::Write(&address), Operation::Read(&mut buf[..n])])
            .map_err(Error::Spi)?;
        Ok(n)
    }

    /// An interrupt is pending on this channel (IIR bit 0 clear).
    pub fn interrupt_pending(&mut self) -> Result<bool, Error<SPI::Error>> {
        Ok(self.read_reg(reg::IIR_FCR)? & reg::IIR_NONE == 0)
    }

    /// Characters waiting in the RX FIFO.
    pub fn rx_level(&mut self) -> Result<u8, Error<SPI::Error>> {
        self.read_reg(reg::RXLVL)
    }

    /// Free spaces in the TX FIFO.
    pub fn tx_space(&mut self) -> Result<u8, Error<SPI::Error>> {
        self.read_reg(reg::TXLVL)
    }

    fn count_line_status(&mut self, lsr: u8) {
        if lsr & reg::LSR_OVERRUN != 0 {
            self.counters.overruns += 1;
        }
        if lsr & reg::LSR_ERRORS != 0 {
            self.counters.line_errors += 1;
        }
    }

    fn read_reg(&mut self, register: u8) -> Result<u8, Error<SPI::Error>> {
        let address = [address_byte(true, register, self.channel)];
        let mut value = [0u8];
        self.spi
            .transaction(&mut [Operation::Write(&address), Operation::Read(&mut value)])
            .map_err(Error::Spi)?;
        Ok(value[0])
    }

    fn write_reg(&mut self, register: u8, value: u8) -> Result<(), Error<SPI::Error>> {
        self.spi
            .write(&[address_byte(false, register, self.channel), value])
            .map_err(Error::Spi)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn address_byte_layout() {
        assert_eq!(
            address_byte(true, reg::RXLVL, Channel::A),
            0x80 | (0x9 << 3)
        );
        assert_eq!(address_byte(false, reg::LCR, Channel::B), (0x3 << 3) | 0x02);
    }

    #[test]
    fn divisors_from_the_default_crystal() {
        let d = divisor_for(DEFAULT_XTAL_HZ, 115_200).unwrap();
        assert_eq!((d.prescaler, d.divisor), (1, 8));
        let d = divisor_for(DEFAULT_XTAL_HZ, 921_600).unwrap();
        assert_eq!((d.prescaler, d.divisor), (1, 1));
        let d = divisor_for(DEFAULT_XTAL_HZ, 57_600).unwrap();
        assert_eq!((d.prescaler, d.divisor), (1, 16));
        assert!(divisor_for(DEFAULT_XTAL_HZ, 2_000_000).is_err());
        // 50 baud needs 18432 — still prescaler 1; 10 baud needs ÷4.
        assert_eq!(divisor_for(DEFAULT_XTAL_HZ, 10).unwrap().prescaler, 4);
    }
}
