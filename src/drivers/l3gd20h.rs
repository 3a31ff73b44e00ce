//! ST L3GD20H three-axis gyroscope over I2C (embedded-hal 1.0), no_std.
//!
//! The driver identifies the chip, resets it, configures output data rate,
//! bandwidth, full scale and block data update, and runs the 32-level FIFO in
//! stream mode with a watermark signalled on INT2. Reading the FIFO is
//! separate from timing: [`crate::drivers::gyro::GyroReader`] turns FIFO
//! contents into timestamped samples.
//!
//! Register map and bit positions follow the ST L3GD20H datasheet (DocID023469).

use embedded_hal::delay::DelayNs;
use embedded_hal::i2c::I2c;

/// Register addresses and bits used by the driver (datasheet §7).
pub mod reg {
    /// Device identification, reads [`super::WHO_AM_I_L3GD20H`].
    pub const WHO_AM_I: u8 = 0x0F;
    /// DR[7:6] BW[5:4] PD Zen Yen Xen.
    pub const CTRL1: u8 = 0x20;
    /// High-pass filter configuration (left at reset value).
    pub const CTRL2: u8 = 0x21;
    /// Interrupt pin routing: INT1_IG INT1_Boot H_Lactive PP_OD INT2_DRDY INT2_FTH INT2_ORun INT2_Empty.
    pub const CTRL3: u8 = 0x22;
    /// BDU BLE FS[5:4] IMPen ST[2:1] SIM.
    pub const CTRL4: u8 = 0x23;
    /// BOOT FIFO_EN StopOnFTH HPen IG_Sel[3:2] Out_Sel[1:0].
    pub const CTRL5: u8 = 0x24;
    /// Temperature, 8-bit two's complement, −1 LSB/°C.
    pub const OUT_TEMP: u8 = 0x26;
    /// Data status (ZYXOR … ZYXDA).
    pub const STATUS: u8 = 0x27;
    /// First of the six output bytes X_L X_H Y_L Y_H Z_L Z_H (FIFO read port).
    pub const OUT_X_L: u8 = 0x28;
    /// Last output byte; with the FIFO enabled auto-increment wraps back to OUT_X_L.
    pub const OUT_Z_H: u8 = 0x2D;
    /// FM[7:5] FTH[4:0].
    pub const FIFO_CTRL: u8 = 0x2E;
    /// FTH OVRN EMPTY FSS[4:0].
    pub const FIFO_SRC: u8 = 0x2F;
    /// DRDY_HL I2C_dis SW_RES Low_ODR.
    pub const LOW_ODR: u8 = 0x39;

    /// Sub-address bit 7: auto-increment the register address.
    pub const AUTO_INCREMENT: u8 = 0x80;

    /// CTRL1: normal mode (PD) and the three axes enabled.
    pub const CTRL1_PD_XYZ: u8 = 0x0F;
    /// CTRL3: watermark interrupt on INT2.
    pub const CTRL3_INT2_FTH: u8 = 0x04;
    /// CTRL4: block data update.
    pub const CTRL4_BDU: u8 = 0x80;
    /// CTRL5: FIFO enable.
    pub const CTRL5_FIFO_EN: u8 = 0x40;
    /// CTRL5: reboot memory content.
    pub const CTRL5_BOOT: u8 = 0x80;
    /// FIFO_CTRL: stream mode (FM = 010).
    pub const FIFO_MODE_STREAM: u8 = 0b010 << 5;
    /// FIFO_CTRL: bypass mode (FM = 000).
    pub const FIFO_MODE_BYPASS: u8 = 0;
    /// FIFO_SRC: level at or above the watermark.
    pub const FIFO_SRC_FTH: u8 = 0x80;
    /// FIFO_SRC: FIFO completely filled (32 samples); in stream mode the next sample overwrites the oldest.
    pub const FIFO_SRC_OVRN: u8 = 0x40;
    /// FIFO_SRC: FIFO empty.
    pub const FIFO_SRC_EMPTY: u8 = 0x20;
    /// FIFO_SRC: stored level field (0–31; 32 is reported as 31 with OVRN set).
    pub const FIFO_SRC_FSS: u8 = 0x1F;
    /// LOW_ODR: software reset, cleared by the chip when done.
    pub const LOW_ODR_SW_RES: u8 = 0x04;
    /// LOW_ODR: low output data rates (12.5/25/50 Hz) instead of 100–800 Hz.
    pub const LOW_ODR_LOW: u8 = 0x01;
}

/// WHO_AM_I value of the L3GD20H.
pub const WHO_AM_I_L3GD20H: u8 = 0xD7;
/// WHO_AM_I value of the older L3GD20 (different ODR/bandwidth table, not supported).
pub const WHO_AM_I_L3GD20: u8 = 0xD4;
/// I2C address with SA0 (SDO) high, the common breakout default.
pub const ADDRESS_SA0_HIGH: u8 = 0x6B;
/// I2C address with SA0 (SDO) low.
pub const ADDRESS_SA0_LOW: u8 = 0x6A;
/// FIFO depth in samples.
pub const FIFO_DEPTH: usize = 32;
/// Bytes per FIFO sample (X, Y, Z as little-endian i16).
pub const SAMPLE_BYTES: usize = 6;

/// Output data rate (LOW_ODR = 0 table of the datasheet).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Odr {
    /// 100 Hz.
    Hz100,
    /// 200 Hz.
    Hz200,
    /// 400 Hz.
    Hz400,
    /// 800 Hz (default).
    Hz800,
}

impl Odr {
    /// Nominal rate in Hz.
    pub fn hz(self) -> f32 {
        match self {
            Odr::Hz100 => 100.0,
            Odr::Hz200 => 200.0,
            Odr::Hz400 => 400.0,
            Odr::Hz800 => 800.0,
        }
    }

    /// The rate closest to `hz` among the supported ones.
    pub fn nearest(hz: f32) -> Odr {
        [Odr::Hz100, Odr::Hz200, Odr::Hz400, Odr::Hz800]
            .into_iter()
            .min_by(|a, b| {
                let da = libm::fabsf(a.hz() - hz);
                let db = libm::fabsf(b.hz() - hz);
                da.total_cmp(&db)
            })
            .unwrap_or(Odr::Hz800)
    }

    fn dr_bits(self) -> u8 {
        match self {
            Odr::Hz100 => 0b00,
            Odr::Hz200 => 0b01,
            Odr::Hz400 => 0b10,
            Odr::Hz800 => 0b11,
        }
    }
}

/// Full-scale range with its datasheet sensitivity.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum FullScale {
    /// ±245 dps, 8.75 mdps/digit.
    Dps245,
    /// ±500 dps, 17.50 mdps/digit.
    Dps500,
    /// ±2000 dps, 70 mdps/digit.
    Dps2000,
}

impl FullScale {
    /// Sensitivity in degrees per second per digit.
    pub fn dps_per_digit(self) -> f32 {
        match self {
            FullScale::Dps245 => 8.75e-3,
            FullScale::Dps500 => 17.50e-3,
            FullScale::Dps2000 => 70e-3,
        }
    }

    /// Sensitivity in rad/s per digit.
    pub fn rad_per_digit(self) -> f32 {
        self.dps_per_digit() * (core::f32::consts::PI / 180.0)
    }

    /// The smallest range covering `dps`.
    pub fn covering(dps: f32) -> FullScale {
        if dps <= 245.0 {
            FullScale::Dps245
        } else if dps <= 500.0 {
            FullScale::Dps500
        } else {
            FullScale::Dps2000
        }
    }

    fn fs_bits(self) -> u8 {
        match self {
            FullScale::Dps245 => 0b00,
            FullScale::Dps500 => 0b01,
            FullScale::Dps2000 => 0b10,
        }
    }
}

/// How FIFO samples are fetched over the bus.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum FifoBurst {
    /// One 6-byte auto-increment read per sample (the conservative default).
    PerSample,
    /// One read of all samples, relying on the address wrapping from OUT_Z_H
    /// back to OUT_X_L while the FIFO is enabled.
    Wrapping,
}

/// Chip configuration.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Config {
    /// 7-bit I2C address ([`ADDRESS_SA0_HIGH`] or [`ADDRESS_SA0_LOW`]).
    pub address: u8,
    /// Output data rate.
    pub odr: Odr,
    /// Bandwidth selection BW[1:0] (0–3); the cut-off depends on the ODR
    /// (datasheet table 21), 3 is the widest.
    pub bandwidth: u8,
    /// Full-scale range.
    pub full_scale: FullScale,
    /// FIFO watermark (1–31 samples): INT2 rises when this many are stored.
    pub watermark: u8,
    /// FIFO read strategy.
    pub burst: FifoBurst,
}

impl Config {
    /// Time the FIFO takes to fill to the watermark: the interval between
    /// two INT2 edges, µs.
    pub fn batch_interval_us(&self) -> u64 {
        (f64::from(self.watermark) / f64::from(self.odr.hz()) * 1e6) as u64
    }
}

impl Default for Config {
    fn default() -> Self {
        Config {
            address: ADDRESS_SA0_HIGH,
            odr: Odr::Hz800,
            bandwidth: 3,
            full_scale: FullScale::Dps500,
            watermark: 16,
            burst: FifoBurst::PerSample,
        }
    }
}

/// Driver errors.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Error<E> {
    /// The I2C transaction failed.
    Bus(E),
    /// WHO_AM_I read 0xD4: an L3GD20, whose rate table differs; refused.
    OlderL3gd20,
    /// WHO_AM_I read something that is not an L3GD20H.
    UnknownDevice(u8),
    /// The software reset did not complete.
    ResetTimeout,
    /// A configuration value out of range.
    InvalidConfig(&'static str),
    /// A register read back differently from what was written.
    VerifyFailed {
        /// Register address.
        reg: u8,
        /// Value written.
        wrote: u8,
        /// Value read back.
        read: u8,
    },
}

impl<E: core::fmt::Debug> core::fmt::Display for Error<E> {
    fn fmt(&self, f: &mut core::fmt::Formatter<'_>) -> core::fmt::Result {
        match self {
            Error::Bus(e) => write!(f, "I2C bus error: {e:?}"),
            Error::OlderL3gd20 => write!(
                f,
                "WHO_AM_I is 0xD4: this is an L3GD20, not an L3GD20H (0xD7); it is not supported"
            ),
            Error::UnknownDevice(v) => {
                write!(f, "WHO_AM_I is {v:#04x}, expected 0xD7 (L3GD20H)")
            }
            Error::ResetTimeout => write!(f, "software reset did not complete"),
            Error::InvalidConfig(what) => write!(f, "invalid gyro configuration: {what}"),
            Error::VerifyFailed { reg, wrote, read } => write!(
                f,
                "register {reg:#04x} reads {read:#04x} after writing {wrote:#04x}"
            ),
        }
    }
}

/// One raw FIFO sample (X, Y, Z digits).
pub type RawSample = [i16; 3];

/// Decoded FIFO_SRC.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct FifoStatus {
    /// Samples stored (0–32).
    pub level: u8,
    /// Level at or above the watermark.
    pub watermark: bool,
    /// FIFO full: in stream mode samples may have been overwritten.
    pub overrun: bool,
}

impl FifoStatus {
    /// Decodes the FIFO_SRC register.
    pub fn from_reg(src: u8) -> FifoStatus {
        let overrun = src & reg::FIFO_SRC_OVRN != 0;
        let stored = src & reg::FIFO_SRC_FSS;
        let level = if overrun { FIFO_DEPTH as u8 } else { stored };
        FifoStatus {
            level,
            watermark: src & reg::FIFO_SRC_FTH != 0,
            overrun,
        }
    }
}

/// The L3GD20H on an I2C bus.
pub struct L3gd20h<I2C> {
    i2c: I2C,
    config: Config,
}

impl<I2C: I2c> L3gd20h<I2C> {
    /// Wraps the bus; nothing is sent until [`L3gd20h::init`].
    pub fn new(i2c: I2C, config: Config) -> Self {
        L3gd20h { i2c, config }
    }

    /// The configuration in use.
    pub fn config(&self) -> &Config {
        &self.config
    }

    /// Gives the bus back.
    pub fn release(self) -> I2C {
        self.i2c
    }

    /// Checks WHO_AM_I.
    pub fn probe(&mut self) -> Result<(), Error<I2C::Error>> {
        match self.read_reg(reg::WHO_AM_I)? {
            WHO_AM_I_L3GD20H => Ok(()),
            WHO_AM_I_L3GD20 => Err(Error::OlderL3gd20),
            other => Err(Error::UnknownDevice(other)),
        }
    }

    /// Identifies, resets and configures the chip; the FIFO runs in stream
    /// mode with the watermark on INT2 when this returns.
    pub fn init(&mut self, delay: &mut impl DelayNs) -> Result<(), Error<I2C::Error>> {
        validate(&self.config)?;
        self.probe()?;
        self.soft_reset(delay)?;
        let ctrl1 = (self.config.odr.dr_bits() << 6)
            | ((self.config.bandwidth & 0b11) << 4)
            | reg::CTRL1_PD_XYZ;
        let ctrl4 = reg::CTRL4_BDU | (self.config.full_scale.fs_bits() << 4);
        let fifo_ctrl = reg::FIFO_MODE_STREAM | (self.config.watermark & reg::FIFO_SRC_FSS);
        // Power down while configuring, then FIFO, interrupts, rate last.
        self.write_verified(reg::CTRL1, 0)?;
        self.write_verified(reg::LOW_ODR, 0)?;
        self.write_verified(reg::CTRL4, ctrl4)?;
        self.write_verified(reg::CTRL5, reg::CTRL5_FIFO_EN)?;
        // Bypass first empties the FIFO, stream then starts from an empty FIFO.
        self.write_verified(reg::FIFO_CTRL, reg::FIFO_MODE_BYPASS)?;
        self.write_verified(reg::FIFO_CTRL, fifo_ctrl)?;
        self.write_verified(reg::CTRL3, reg::CTRL3_INT2_FTH)?;
        self.write_verified(reg::CTRL1, ctrl1)?;
        Ok(())
    }

    /// Software reset through LOW_ODR.SW_RES; waits until the chip clears it.
    pub fn soft_reset(&mut self, delay: &mut impl DelayNs) -> Result<(), Error<I2C::Error>> {
        self.write_reg(reg::LOW_ODR, reg::LOW_ODR_SW_RES)?;
        for _ in 0..10 {
            delay.delay_ms(1);
            if self.read_reg(reg::LOW_ODR)? & reg::LOW_ODR_SW_RES == 0 {
                return Ok(());
            }
        }
        Err(Error::ResetTimeout)
    }

    /// Reads and decodes FIFO_SRC.
    pub fn fifo_status(&mut self) -> Result<FifoStatus, Error<I2C::Error>> {
        Ok(FifoStatus::from_reg(self.read_reg(reg::FIFO_SRC)?))
    }

    /// Reads `out.len()` samples (at most 32) from the FIFO.
    pub fn read_fifo(&mut self, out: &mut [RawSample]) -> Result<(), Error<I2C::Error>> {
        let n = out.len().min(FIFO_DEPTH);
        let sub = [reg::OUT_X_L | reg::AUTO_INCREMENT];
        match self.config.burst {
            FifoBurst::PerSample => {
                for sample in out.iter_mut().take(n) {
                    let mut bytes = [0u8; SAMPLE_BYTES];
                    self.i2c
                        .write_read(self.config.address, &sub, &mut bytes)
                        .map_err(Error::Bus)?;
                    *sample = decode_sample(&bytes);
                }
            }
            FifoBurst::Wrapping => {
                let mut bytes = [0u8; FIFO_DEPTH * SAMPLE_BYTES];
                let bytes = &mut bytes[..n * SAMPLE_BYTES];
                self.i2c
                    .write_read(self.config.address, &sub, bytes)
                    .map_err(Error::Bus)?;
                for (sample, chunk) in out.iter_mut().zip(bytes.chunks_exact(SAMPLE_BYTES)) {
                    *sample = decode_sample(chunk);
                }
            }
        }
        Ok(())
    }

    /// Raw OUT_TEMP (two's complement, −1 LSB/°C, offset uncalibrated).
    pub fn read_temperature_raw(&mut self) -> Result<i8, Error<I2C::Error>> {
        Ok(self.read_reg(reg::OUT_TEMP)? as i8)
    }

    /// Converts a sample to rad/s in the chip's axes.
    pub fn to_rad_s(&self, raw: &RawSample) -> [f32; 3] {
        let k = self.config.full_scale.rad_per_digit();
        [raw[0] as f32 * k, raw[1] as f32 * k, raw[2] as f32 * k]
    }

    fn read_reg(&mut self, reg: u8) -> Result<u8, Error<I2C::Error>> {
        let mut v = [0u8];
        self.i2c
            .write_read(self.config.address, &[reg], &mut v)
            .map_err(Error::Bus)?;
        Ok(v[0])
    }

    fn write_reg(&mut self, reg: u8, value: u8) -> Result<(), Error<I2C::Error>> {
        self.i2c
            .write(self.config.address, &[reg, value])
            .map_err(Error::Bus)
    }

    fn write_verified(&mut self, reg: u8, value: u8) -> Result<(), Error<I2C::Error>> {
        self.write_reg(reg, value)?;
        let read = self.read_reg(reg)?;
        if read != value {
            return Err(Error::VerifyFailed {
                reg,
                wrote: value,
                read,
            });
        }
        Ok(())
    }
}

/// Converts an uncalibrated OUT_TEMP reading to °C given the reading at 25 °C
/// (the chip is specified at −1 LSB/°C; the offset differs per part).
pub fn temperature_c(raw: i8, raw_at_25c: i8) -> f32 {
    25.0 - (raw as f32 - raw_at_25c as f32)
}

fn decode_sample(bytes: &[u8]) -> RawSample {
    [
        i16::from_le_bytes([bytes[0], bytes[1]]),
        i16::from_le_bytes([bytes[2], bytes[3]]),
        i16::from_le_bytes([bytes[4], bytes[5]]),
    ]
}

fn validate<E>(config: &Config) -> Result<(), Error<E>> {
    if config.address != ADDRESS_SA0_HIGH && config.address != ADDRESS_SA0_LOW {
        return Err(Error::InvalidConfig("I2C address must be 0x6A or 0x6B"));
    }
    if config.bandwidth > 3 {
        return Err(Error::InvalidConfig("bandwidth selection must be 0-3"));
    }
    if config.watermark == 0 || config.watermark as usize >= FIFO_DEPTH {
        return Err(Error::InvalidConfig("FIFO watermark must be 1-31"));
    }
    Ok(())
}
