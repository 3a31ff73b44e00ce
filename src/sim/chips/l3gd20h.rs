//! A register-level model of the L3GD20H on an I2C bus, for tests.
//!
//! It implements [`embedded_hal::i2c::I2c`] with the chip's register file,
//! WHO_AM_I, sub-address auto-increment (wrapping OUT_Z_H → OUT_X_L while the
//! FIFO is enabled), software reset, the 32-level FIFO in bypass and stream
//! modes filling at a slightly off-nominal, optionally drifting output data
//! rate from a simulated or real clock, the watermark flag and the INT2 line
//! (as a queue of timestamped rising edges, like the kernel's GPIO events),
//! overrun, and injected bus errors. It records every register write and the
//! true production time of every sample so tests can compare against truth.

use crate::drivers::l3gd20h::{reg, RawSample, FIFO_DEPTH, WHO_AM_I_L3GD20H};
use crate::estimation::time::Micros;
use embedded_hal::i2c::{ErrorKind, ErrorType, I2c, NoAcknowledgeSource, Operation};
use std::collections::VecDeque;
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::{Arc, Mutex, MutexGuard};
use std::time::Duration;

/// Time for the model: simulated or CLOCK_MONOTONIC.
pub trait Clock: Send + Sync {
    /// Current time, µs.
    fn now_us(&self) -> Micros;
    /// Waits (or, simulated, jumps) until `t_us`.
    fn sleep_until(&self, t_us: Micros);
}

/// A simulated clock that only moves when told to.
#[derive(Debug, Default)]
pub struct ManualClock(AtomicU64);

impl ManualClock {
    /// A clock at `t_us`.
    pub fn new(t_us: Micros) -> Arc<ManualClock> {
        Arc::new(ManualClock(AtomicU64::new(t_us)))
    }

    /// Moves the clock forward by `dt_us`.
    pub fn advance(&self, dt_us: Micros) {
        self.0.fetch_add(dt_us, Ordering::SeqCst);
    }
}

impl Clock for ManualClock {
    fn now_us(&self) -> Micros {
        self.0.load(Ordering::SeqCst)
    }
    fn sleep_until(&self, t_us: Micros) {
        self.0.fetch_max(t_us, Ordering::SeqCst);
    }
}

/// CLOCK_MONOTONIC, with real sleeps.
#[derive(Debug, Default)]
pub struct MonotonicClock;

impl Clock for MonotonicClock {
    fn now_us(&self) -> Micros {
        crate::platform::clock::monotonic_us()
    }
    fn sleep_until(&self, t_us: Micros) {
        let now = self.now_us();
        if t_us > now {
            std::thread::sleep(Duration::from_micros(t_us - now));
        }
    }
}

/// Bus error returned by the model.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct ModelBusError(pub ErrorKind);

impl embedded_hal::i2c::Error for ModelBusError {
    fn kind(&self) -> ErrorKind {
        self.0
    }
}

/// Angular rate in the chip axes (°/s) as a function of time (s).
pub type RateFn = Box<dyn FnMut(f64) -> [f32; 3] + Send>;

/// Production times kept for comparison (enough for minutes at 800 Hz).
const HISTORY_LIMIT: usize = 200_000;
/// Edges the GPIO layer queues before dropping (like a kernel event FIFO).
const EDGE_QUEUE: usize = 16;

struct Chip {
    address: u8,
    who_am_i: u8,
    regs: [u8; 0x40],
    fifo: VecDeque<(u64, RawSample)>,
    latest: (u64, RawSample),
    /// Absolute time of the next sample, µs (None while powered down).
    next_sample_us: Option<f64>,
    produced: u64,
    overwritten: u64,
    rate_factor: f64,
    drift_per_s: f64,
    rate: RateFn,
    zero_rate_dps: [f32; 3],
    noise_dps: f32,
    noise_state: u64,
    temperature_raw: i8,
    disconnected: bool,
    fail_next: u32,
    writes: Vec<(u8, u8)>,
    history: Vec<f64>,
    read_log: Vec<u64>,
    int2_high: bool,
    edges: VecDeque<Micros>,
}

impl Chip {
    fn new(address: u8) -> Chip {
        let mut chip = Chip {
            address,
            who_am_i: WHO_AM_I_L3GD20H,
            regs: [0; 0x40],
            fifo: VecDeque::with_capacity(FIFO_DEPTH),
            latest: (0, [0; 3]),
            next_sample_us: None,
            produced: 0,
            overwritten: 0,
            rate_factor: 1.0,
            drift_per_s: 0.0,
            rate: Box::new(|_| [0.0; 3]),
            zero_rate_dps: [0.0; 3],
            noise_dps: 0.0,
            noise_state: 0x9E37_79B9_7F4A_7C15,
            temperature_raw: 0,
            disconnected: false,
            fail_next: 0,
            writes: Vec::new(),
            history: Vec::new(),
            read_log: Vec::new(),
            int2_high: false,
            edges: VecDeque::new(),
        };
        chip.reset_registers();
        chip
    }

    fn reset_registers(&mut self) {
        self.regs = [0; 0x40];
        self.regs[reg::CTRL1 as usize] = 0x07;
        self.fifo.clear();
        self.next_sample_us = None;
        self.int2_high = false;
    }

    fn nominal_odr_hz(&self) -> f64 {
        let ctrl1 = self.regs[reg::CTRL1 as usize];
        let base = match ctrl1 >> 6 {
            0 => 100.0,
            1 => 200.0,
            2 => 400.0,
            _ => 800.0,
        };
        if self.regs[reg::LOW_ODR as usize] & reg::LOW_ODR_LOW != 0 {
            base / 8.0
        } else {
            base
        }
    }

    fn powered(&self) -> bool {
        self.regs[reg::CTRL1 as usize] & 0x08 != 0
    }

    fn fifo_enabled(&self) -> bool {
        self.regs[reg::CTRL5 as usize] & reg::CTRL5_FIFO_EN != 0
    }

    fn stream_mode(&self) -> bool {
        self.fifo_enabled() && self.regs[reg::FIFO_CTRL as usize] >> 5 == 0b010
    }

    fn watermark(&self) -> usize {
        (self.regs[reg::FIFO_CTRL as usize] & reg::FIFO_SRC_FSS) as usize
    }

    fn period_us(&self, t_us: f64) -> f64 {
        let factor = self.rate_factor + self.drift_per_s * t_us * 1e-6;
        1e6 / (self.nominal_odr_hz() * factor)
    }

    fn sensitivity_dps(&self) -> f32 {
        match (self.regs[reg::CTRL4 as usize] >> 4) & 0b11 {
            0 => 8.75e-3,
            1 => 17.5e-3,
            _ => 70e-3,
        }
    }

    /// Produces every sample due up to `now`.
    fn advance(&mut self, now: Micros) {
        let Some(mut next) = self.next_sample_us else {
            return;
        };
        while next <= now as f64 {
            self.produce(next);
            next += self.period_us(next);
        }
        self.next_sample_us = Some(next);
    }

    fn produce(&mut self, t_us: f64) {
        let dps = (self.rate)(t_us * 1e-6);
        let k = self.sensitivity_dps();
        let mut raw = [0i16; 3];
        for axis in 0..3 {
            let noise = self.noise_dps * self.gaussian();
            let digits = ((dps[axis] + self.zero_rate_dps[axis] + noise) / k).round();
            raw[axis] = digits.clamp(i16::MIN as f32, i16::MAX as f32) as i16;
        }
        let index = self.produced;
        self.produced += 1;
        if self.history.len() < HISTORY_LIMIT {
            self.history.push(t_us);
        }
        self.latest = (index, raw);
        if self.stream_mode() {
            if self.fifo.len() == FIFO_DEPTH {
                self.fifo.pop_front();
                self.overwritten += 1;
            }
            self.fifo.push_back((index, raw));
        }
        self.update_int2(t_us as Micros);
    }

    fn update_int2(&mut self, t_us: Micros) {
        let enabled = self.regs[reg::CTRL3 as usize] & reg::CTRL3_INT2_FTH != 0;
        let wtm = self.watermark();
        let high = enabled && self.stream_mode() && wtm > 0 && self.fifo.len() >= wtm;
        if high && !self.int2_high && self.edges.len() < EDGE_QUEUE {
            self.edges.push_back(t_us);
        }
        self.int2_high = high;
    }

    /// Time the INT2 line will next rise if nothing is read meanwhile.
    fn next_rise_us(&self) -> Option<Micros> {
        let next = self.next_sample_us?;
        let wtm = self.watermark();
        if self.int2_high || wtm == 0 || !self.stream_mode() {
            return None;
        }
        let missing = wtm.saturating_sub(self.fifo.len()).max(1) - 1;
        Some((next + missing as f64 * self.period_us(next)).ceil() as Micros)
    }

    /// Standard normal deviate from a small deterministic generator.
    fn gaussian(&mut self) -> f32 {
        let mut uniform = || {
            self.noise_state ^= self.noise_state << 13;
            self.noise_state ^= self.noise_state >> 7;
            self.noise_state ^= self.noise_state << 17;
            ((self.noise_state >> 11) as f64 + 0.5) / (1u64 << 53) as f64
        };
        let (u1, u2) = (uniform(), uniform());
        ((-2.0 * u1.ln()).sqrt() * (2.0 * std::f64::consts::PI * u2).cos()) as f32
    }

    fn fifo_src(&self) -> u8 {
        let level = self.fifo.len();
        let mut v = (level.min(31)) as u8;
        if level == FIFO_DEPTH {
            v |= reg::FIFO_SRC_OVRN;
        }
        if level == 0 {
            v |= reg::FIFO_SRC_EMPTY;
        }
        let wtm = self.watermark();
        if wtm > 0 && level >= wtm {
            v |= reg::FIFO_SRC_FTH;
        }
        v
    }

    fn read_byte(&mut self, addr: u8, current: &mut Option<(u64, RawSample)>) -> u8 {
        match addr {
            reg::WHO_AM_I => self.who_am_i,
            reg::OUT_TEMP => self.temperature_raw as u8,
            reg::STATUS => {
                if self.fifo.is_empty() && !self.powered() {
                    0
                } else {
                    0x0F
                }
            }
            reg::FIFO_SRC => self.fifo_src(),
            reg::OUT_X_L..=reg::OUT_Z_H => {
                let sample = *current.get_or_insert_with(|| {
                    if self.stream_mode() {
                        self.fifo.front().copied().unwrap_or(self.latest)
                    } else {
                        self.latest
                    }
                });
                let offset = (addr - reg::OUT_X_L) as usize;
                sample.1[offset / 2].to_le_bytes()[offset % 2]
            }
            _ => self.regs[addr as usize & 0x3F],
        }
    }

    /// Consumes the sample the output registers showed (after OUT_Z_H was read).
    fn pop_sample(&mut self, now: Micros) {
        if self.stream_mode() {
            if let Some((index, _)) = self.fifo.pop_front() {
                self.read_log.push(index);
            }
            self.update_int2(now);
        }
    }

    fn write_byte(&mut self, addr: u8, value: u8, now: Micros) {
        self.writes.push((addr, value));
        match addr {
            reg::LOW_ODR if value & reg::LOW_ODR_SW_RES != 0 => self.reset_registers(),
            reg::CTRL1 => {
                let was_powered = self.powered();
                let old_rate = self.regs[addr as usize] >> 6;
                self.regs[addr as usize] = value;
                if !self.powered() {
                    self.next_sample_us = None;
                } else if !was_powered || old_rate != value >> 6 {
                    self.next_sample_us = Some(now as f64 + self.period_us(now as f64));
                }
            }
            reg::CTRL5 => self.regs[addr as usize] = value & !reg::CTRL5_BOOT,
            reg::FIFO_CTRL => {
                self.regs[addr as usize] = value;
                if value >> 5 == 0 {
                    self.fifo.clear();
                }
                self.update_int2(now);
            }
            reg::CTRL2 | reg::CTRL3 | reg::CTRL4 | 0x25 | 0x30..=0x38 | reg::LOW_ODR => {
                self.regs[addr as usize] = value
            }
            _ => {}
        }
    }

    /// Next sub-address after `addr` with auto-increment.
    fn next_address(&self, addr: u8) -> u8 {
        if addr == reg::OUT_Z_H && self.fifo_enabled() {
            reg::OUT_X_L
        } else {
            (addr + 1) & 0x3F
        }
    }

    fn transaction(
        &mut self,
        address: u8,
        operations: &mut [Operation<'_>],
        now: Micros,
    ) -> Result<(), ModelBusError> {
        self.advance(now);
        if self.disconnected || address != self.address {
            return Err(ModelBusError(ErrorKind::NoAcknowledge(
                NoAcknowledgeSource::Address,
            )));
        }
        if self.fail_next > 0 {
            self.fail_next -= 1;
            return Err(ModelBusError(ErrorKind::Bus));
        }
        let mut pointer: Option<(u8, bool)> = None;
        for op in operations.iter_mut() {
            match op {
                Operation::Write(bytes) => {
                    let Some((&sub, data)) = bytes.split_first() else {
                        continue;
                    };
                    let (mut addr, inc) = (sub & 0x7F, sub & reg::AUTO_INCREMENT != 0);
                    for &value in data {
                        self.write_byte(addr, value, now);
                        if inc {
                            addr = (addr + 1) & 0x3F;
                        }
                    }
                    pointer = Some((addr, inc));
                }
                Operation::Read(buf) => {
                    let Some((mut addr, inc)) = pointer else {
                        return Err(ModelBusError(ErrorKind::Other));
                    };
                    let mut current = None;
                    for byte in buf.iter_mut() {
                        *byte = self.read_byte(addr, &mut current);
                        if addr == reg::OUT_Z_H && current.is_some() {
                            self.pop_sample(now);
                            current = None;
                        }
                        if inc {
                            addr = self.next_address(addr);
                        }
                    }
                    pointer = Some((addr, inc));
                }
            }
        }
        Ok(())
    }
}

/// Handle on a modelled L3GD20H; clones share the chip.
#[derive(Clone)]
pub struct L3gd20hModel {
    chip: Arc<Mutex<Chip>>,
    clock: Arc<dyn Clock>,
}

impl L3gd20hModel {
    /// A chip at I2C address `address` running on `clock`.
    pub fn new(address: u8, clock: Arc<dyn Clock>) -> L3gd20hModel {
        L3gd20hModel {
            chip: Arc::new(Mutex::new(Chip::new(address))),
            clock,
        }
    }

    fn chip(&self) -> MutexGuard<'_, Chip> {
        // A panic in another test thread must not hide this chip's state.
        self.chip.lock().unwrap_or_else(|e| e.into_inner())
    }

    /// The clock the chip runs on.
    pub fn clock(&self) -> Arc<dyn Clock> {
        self.clock.clone()
    }

    /// Actual ODR = nominal × `factor` (e.g. 1.015 for +1.5 %).
    pub fn set_rate_factor(&self, factor: f64) {
        self.chip().rate_factor = factor;
    }

    /// The factor changes by `per_s` each second (thermal drift).
    pub fn set_rate_drift(&self, per_s: f64) {
        self.chip().drift_per_s = per_s;
    }

    /// The angular rate the chip senses, °/s in chip axes, as a function of time in s.
    pub fn set_angular_rate(&self, rate: impl FnMut(f64) -> [f32; 3] + Send + 'static) {
        self.chip().rate = Box::new(rate);
    }

    /// Zero-rate level (bias) added to every sample, °/s.
    pub fn set_zero_rate_level(&self, dps: [f32; 3]) {
        self.chip().zero_rate_dps = dps;
    }

    /// White noise standard deviation, °/s.
    pub fn set_noise(&self, dps: f32) {
        self.chip().noise_dps = dps;
    }

    /// Value WHO_AM_I reads.
    pub fn set_who_am_i(&self, value: u8) {
        self.chip().who_am_i = value;
    }

    /// Raw OUT_TEMP.
    pub fn set_temperature_raw(&self, raw: i8) {
        self.chip().temperature_raw = raw;
    }

    /// A disconnected chip NACKs every transaction.
    pub fn set_disconnected(&self, disconnected: bool) {
        self.chip().disconnected = disconnected;
    }

    /// The next `n` transactions fail with a bus error and have no effect.
    pub fn fail_next(&self, n: u32) {
        self.chip().fail_next = n;
    }

    /// Power loss: registers back to their reset values, FIFO emptied.
    pub fn power_cycle(&self) {
        self.chip().reset_registers();
    }

    /// Every register write so far, in order.
    pub fn writes(&self) -> Vec<(u8, u8)> {
        self.chip().writes.clone()
    }

    /// A register's current content.
    pub fn register(&self, reg: u8) -> u8 {
        self.chip().regs[reg as usize & 0x3F]
    }

    /// Samples stored in the FIFO now (advancing to the clock's time first).
    pub fn fifo_level(&self) -> usize {
        let now = self.clock.now_us();
        let mut chip = self.chip();
        chip.advance(now);
        chip.fifo.len()
    }

    /// Samples produced so far and samples overwritten in the FIFO.
    pub fn produced_and_overwritten(&self) -> (u64, u64) {
        let now = self.clock.now_us();
        let mut chip = self.chip();
        chip.advance(now);
        (chip.produced, chip.overwritten)
    }

    /// True production time (µs, fractional) of sample number `index`.
    pub fn sample_time(&self, index: u64) -> Option<f64> {
        self.chip().history.get(index as usize).copied()
    }

    /// Sample numbers in the order they were read out of the FIFO.
    pub fn read_log(&self) -> Vec<u64> {
        self.chip().read_log.clone()
    }

    /// The chip's INT2 pin as seen through a GPIO edge-event interface.
    pub fn int2(&self, latency_us: Micros) -> ModelInt2 {
        ModelInt2 {
            model: self.clone(),
            latency_us,
        }
    }
}

impl std::fmt::Debug for L3gd20hModel {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        let chip = self.chip();
        f.debug_struct("L3gd20hModel")
            .field("address", &chip.address)
            .field("produced", &chip.produced)
            .finish()
    }
}

impl ErrorType for L3gd20hModel {
    type Error = ModelBusError;
}

impl I2c for L3gd20hModel {
    fn transaction(
        &mut self,
        address: u8,
        operations: &mut [Operation<'_>],
    ) -> Result<(), Self::Error> {
        let now = self.clock.now_us();
        self.chip().transaction(address, operations, now)
    }
}

/// INT2 rising edges of a modelled chip, timestamped like kernel GPIO events
/// (edge time + a fixed latency).
pub struct ModelInt2 {
    model: L3gd20hModel,
    latency_us: Micros,
}

impl ModelInt2 {
    /// Waits up to `timeout` for a rising edge; returns its timestamp.
    pub fn wait_rising(&mut self, timeout: Duration) -> Option<Micros> {
        let clock = self.model.clock.clone();
        let deadline = clock.now_us() + timeout.as_micros() as Micros;
        loop {
            let now = clock.now_us();
            let (edge, next_rise) = {
                let mut chip = self.model.chip();
                chip.advance(now);
                (chip.edges.pop_front(), chip.next_rise_us())
            };
            if let Some(t) = edge {
                clock.sleep_until(t + self.latency_us);
                return Some(t + self.latency_us);
            }
            if now >= deadline {
                return None;
            }
            let wake = next_rise.map_or(deadline, |t| t.min(deadline)).max(now + 1);
            clock.sleep_until(wake);
        }
    }
}

impl crate::platform::hal::EdgeSource for ModelInt2 {
    fn wait_edge(&mut self, timeout: Duration) -> std::io::Result<Option<Micros>> {
        Ok(self.wait_rising(timeout))
    }
}
