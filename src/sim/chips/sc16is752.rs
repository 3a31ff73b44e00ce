//! A register-level model of the SC16IS752 on SPI, for tests: address byte
//! decoding (R/W, register, channel), the LCR-selected register banks
//! (general, divisor latch, enhanced), 64-byte RX/TX FIFOs with RXLVL/TXLVL,
//! RX overrun in LSR, FCR resets, IER/IIR and the IRQ line, software reset.
//! The "wire" side: bytes arriving are injected into RX, bytes sent are
//! taken from TX at the programmed baud rate or on demand.

use crate::drivers::sc16is752::{reg, FIFO_DEPTH};
use embedded_hal::spi::{ErrorKind, ErrorType, Operation, SpiDevice};
use std::collections::VecDeque;
use std::sync::{Arc, Mutex, MutexGuard};

/// SPI error returned by the model.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct ModelSpiError;

impl embedded_hal::spi::Error for ModelSpiError {
    fn kind(&self) -> ErrorKind {
        ErrorKind::Other
    }
}

#[derive(Default)]
struct Uart {
    lcr: u8,
    efr: u8,
    mcr: u8,
    dll: u8,
    dlh: u8,
    ier: u8,
    fcr: u8,
    spr: u8,
    rx: VecDeque<u8>,
    tx: VecDeque<u8>,
    overrun: bool,
    sent: Vec<u8>,
}

impl Uart {
    fn divisor_latch(&self) -> bool {
        self.lcr & reg::LCR_DLAB != 0 && self.lcr != reg::LCR_ENHANCED
    }

    fn enhanced(&self) -> bool {
        self.lcr == reg::LCR_ENHANCED
    }

    fn rx_trigger(&self) -> usize {
        match self.fcr >> 6 {
            0 => 8,
            1 => 16,
            2 => 56,
            _ => 60,
        }
    }

    fn iir(&self) -> u8 {
        let rx_irq = self.ier & reg::IER_RHR != 0;
        if rx_irq && self.rx.len() >= self.rx_trigger() {
            0x04
        } else if rx_irq && !self.rx.is_empty() {
            0x0C
        } else {
            reg::IIR_NONE
        }
    }

    fn read(&mut self, register: u8) -> u8 {
        match register {
            reg::DLL if self.divisor_latch() => self.dll,
            reg::DLH if self.divisor_latch() => self.dlh,
            reg::EFR if self.enhanced() => self.efr,
            reg::RHR_THR => self.rx.pop_front().unwrap_or(0),
            reg::IER => self.ier,
            reg::IIR_FCR => self.iir(),
            reg::LCR => self.lcr,
            reg::MCR => self.mcr,
            reg::LSR => {
                let mut lsr = 0x60; // THR and transmitter empty bits when TX is empty
                if !self.tx.is_empty() {
                    lsr = 0;
                }
                if !self.rx.is_empty() {
                    lsr |= reg::LSR_DATA;
                }
                if std::mem::take(&mut self.overrun) {
                    lsr |= reg::LSR_OVERRUN;
                }
                lsr
            }
            reg::SPR => self.spr,
            reg::TXLVL => (FIFO_DEPTH - self.tx.len()) as u8,
            reg::RXLVL => self.rx.len() as u8,
            _ => 0,
        }
    }

    fn write(&mut self, register: u8, value: u8) {
        match register {
            reg::DLL if self.divisor_latch() => self.dll = value,
            reg::DLH if self.divisor_latch() => self.dlh = value,
            reg::EFR if self.enhanced() => self.efr = value,
            // A write to a full TX FIFO is lost, as on the chip.
            reg::RHR_THR if self.tx.len() < FIFO_DEPTH => self.tx.push_back(value),
            reg::IER => self.ier = value,
            reg::IIR_FCR => {
                self.fcr = value;
                if value & 0x02 != 0 {
                    self.rx.clear();
                }
                if value & 0x04 != 0 {
                    self.tx.clear();
                }
            }
            reg::LCR => self.lcr = value,
            reg::MCR => {
                // MCR[7] (prescaler) is writable only with enhanced functions on.
                let keep = if self.efr & reg::EFR_ENHANCED != 0 {
                    0
                } else {
                    0x80
                };
                self.mcr = (self.mcr & keep) | (value & !keep);
            }
            reg::SPR => self.spr = value,
            _ => {}
        }
    }
}

struct Chip {
    xtal_hz: u32,
    uarts: [Uart; 2],
    fail: bool,
    register_writes: Vec<(u8, u8, u8)>,
}

/// Handle on a modelled SC16IS752; clones share the chip.
#[derive(Clone)]
pub struct Sc16is752Model {
    chip: Arc<Mutex<Chip>>,
}

impl Sc16is752Model {
    /// A chip with a `xtal_hz` crystal.
    pub fn new(xtal_hz: u32) -> Sc16is752Model {
        Sc16is752Model {
            chip: Arc::new(Mutex::new(Chip {
                xtal_hz,
                uarts: [Uart::default(), Uart::default()],
                fail: false,
                register_writes: Vec::new(),
            })),
        }
    }

    fn chip(&self) -> MutexGuard<'_, Chip> {
        self.chip.lock().unwrap_or_else(|e| e.into_inner())
    }

    /// Bytes arrive on the RX pin of `channel` (0 = A); those beyond the FIFO are lost (overrun).
    pub fn receive(&self, channel: usize, bytes: &[u8]) {
        let mut chip = self.chip();
        let uart = &mut chip.uarts[channel];
        for &b in bytes {
            if uart.rx.len() == FIFO_DEPTH {
                uart.overrun = true;
            } else {
                uart.rx.push_back(b);
            }
        }
    }

    /// Shifts up to `n` bytes out of the TX FIFO onto the wire.
    pub fn transmit(&self, channel: usize, n: usize) {
        let mut chip = self.chip();
        let uart = &mut chip.uarts[channel];
        for _ in 0..n {
            let Some(b) = uart.tx.pop_front() else { break };
            uart.sent.push(b);
        }
    }

    /// Everything sent on the wire so far.
    pub fn sent(&self, channel: usize) -> Vec<u8> {
        self.chip().uarts[channel].sent.clone()
    }

    /// The baud rate the registers program (None with a zero divisor).
    pub fn baud(&self, channel: usize) -> Option<f64> {
        let chip = self.chip();
        let uart = &chip.uarts[channel];
        let divisor = u16::from_le_bytes([uart.dll, uart.dlh]);
        let prescaler = if uart.mcr & reg::MCR_PRESCALER_4 != 0 {
            4.0
        } else {
            1.0
        };
        (divisor > 0).then(|| chip.xtal_hz as f64 / (prescaler * 16.0 * divisor as f64))
    }

    /// LCR, FCR and IER of a channel.
    pub fn line_config(&self, channel: usize) -> (u8, u8, u8) {
        let chip = self.chip();
        let uart = &chip.uarts[channel];
        (uart.lcr, uart.fcr, uart.ier)
    }

    /// The IRQ pin (active low) is asserted.
    pub fn irq_asserted(&self) -> bool {
        self.chip()
            .uarts
            .iter()
            .any(|u| u.iir() & reg::IIR_NONE == 0)
    }

    /// Every register write as (channel, register, value).
    pub fn register_writes(&self) -> Vec<(u8, u8, u8)> {
        self.chip().register_writes.clone()
    }

    /// The IRQ pin as an edge source: reports as soon as it is asserted.
    pub fn irq(&self) -> ModelIrq {
        ModelIrq {
            model: self.clone(),
        }
    }

    /// Makes every transfer fail (chip absent or bus broken).
    pub fn set_failing(&self, fail: bool) {
        self.chip().fail = fail;
    }
}

impl ErrorType for Sc16is752Model {
    type Error = ModelSpiError;
}

impl SpiDevice for Sc16is752Model {
    fn transaction(&mut self, operations: &mut [Operation<'_, u8>]) -> Result<(), Self::Error> {
        let mut chip = self.chip();
        if chip.fail {
            return Err(ModelSpiError);
        }
        let mut address: Option<(bool, u8, usize)> = None;
        for op in operations.iter_mut() {
            match op {
                Operation::Write(bytes) => {
                    for &b in bytes.iter() {
                        match address {
                            None => address = Some(decode(b)),
                            Some((false, register, channel)) => chip.write(channel, register, b),
                            Some((true, _, _)) => {}
                        }
                    }
                }
                Operation::Read(buf) => {
                    let Some((true, register, channel)) = address else {
                        buf.fill(0xFF);
                        continue;
                    };
                    for b in buf.iter_mut() {
                        *b = chip.uarts[channel].read(register);
                    }
                }
                Operation::Transfer(..) | Operation::TransferInPlace(..) => {
                    return Err(ModelSpiError)
                }
                Operation::DelayNs(_) => {}
            }
        }
        Ok(())
    }
}

impl Chip {
    fn write(&mut self, channel: usize, register: u8, value: u8) {
        self.register_writes.push((channel as u8, register, value));
        if register == reg::IOCONTROL && value & reg::IOCONTROL_RESET != 0 {
            self.uarts = [Uart::default(), Uart::default()];
            return;
        }
        self.uarts[channel].write(register, value);
    }
}

fn decode(address: u8) -> (bool, u8, usize) {
    (
        address & 0x80 != 0,
        (address >> 3) & 0x0F,
        ((address >> 1) & 0x03) as usize & 1,
    )
}

/// The modelled IRQ pin, polled every 100 µs.
pub struct ModelIrq {
    model: Sc16is752Model,
}

impl crate::platform::hal::EdgeSource for ModelIrq {
    fn wait_edge(
        &mut self,
        timeout: std::time::Duration,
    ) -> std::io::Result<Option<crate::estimation::time::Micros>> {
        let deadline = std::time::Instant::now() + timeout;
        loop {
            if self.model.irq_asserted() {
                return Ok(Some(crate::platform::clock::monotonic_us()));
            }
            if std::time::Instant::now() >= deadline {
                return Ok(None);
            }
            std::thread::sleep(std::time::Duration::from_micros(100));
        }
    }
}
