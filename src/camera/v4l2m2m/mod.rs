//! Hardware H.264 encoders as a flow source (`--source
//! v4l2m2m:/dev/videoN[,…]`): raw frames from a V4L2 capture device fed
//! into a stateful V4L2 memory-to-memory H.264 encoder (the Raspberry Pi's
//! `bcm2835-codec` is `/dev/video11`), whose access units the bitstream
//! estimator ([`crate::estimation::flow::h264::H264Flow`]) reads.
//!
//! The encoder is asked for the Baseline profile (Constrained Baseline
//! if it has not Baseline; refused, naming what it offers, if it has
//! neither), CAVLC, a long I-frame period, no B frames, and its sequence
//! headers with every I frame; parameter sets it sends in a buffer of
//! their own go in front of the next coded frame. Its input is NV12 or
//! YU12: the capture's luma and a neutral (grey) chroma, written once when
//! the buffers are mapped. Every raw frame goes in with its capture time
//! as the OUTPUT buffer's timestamp, which the encoder copies to the
//! CAPTURE buffer coded from it: coded frames are paired with raw frames
//! by that timestamp, exactly. All waits are polls with timeouts; an
//! encoder that stalls, stops (EOS, its last buffer) or vanishes is closed
//! and reopened by the application's retry, as the capture device is.

pub mod encoder;
pub mod ffi;
pub mod io;

use std::collections::VecDeque;
use std::path::PathBuf;
use std::time::Duration;

use self::encoder::{Coded, Encoder, M2mError, HEADER_BYTES, MAX_IN_FLIGHT};
use self::ffi::H264_LEVELS;
use self::io::{KernelIo, M2mIo};
use crate::camera::v4l2::luma::PixelFormat;
use crate::camera::v4l2::{V4l2Backend, V4l2Config, START_TIMEOUT};
use crate::camera::{CameraNotice, PayloadKind, SourceError, VideoBackend, VideoFrame};
use crate::estimation::frame::SensorFrame;
use crate::estimation::motion::camera::CameraModel;

/// The encoder the Raspberry Pi's kernel gives (`bcm2835-codec`).
pub const DEFAULT_ENCODER: &str = "/dev/video11";
/// The capture device used when `capture=` is not given.
pub const DEFAULT_CAPTURE: &str = "/dev/video0";
/// I-frame period asked for when `gop=` is not given (clamped to what the
/// encoder takes): one intra frame, without vectors, every 1000 frames.
pub const DEFAULT_GOP: u32 = 1000;
/// Level asked for when `level=` is not given: 4 (1080p at 30 fps).
pub const DEFAULT_LEVEL: usize = 11;

/// A validated `v4l2m2m:` source.
#[derive(Clone, Debug, PartialEq)]
pub struct M2mConfig {
    /// The encoder's device node.
    pub encoder: PathBuf,
    /// The capture device and its options (size and rate are the
    /// encoder's too).
    pub capture: V4l2Config,
    /// The encoder's raw input format asked for; `None`: NV12, else YU12.
    pub input: Option<PixelFormat>,
    /// The I-frame period asked for.
    pub gop: u32,
    /// The level asked for (index of [`H264_LEVELS`]); `None`: the
    /// encoder's own.
    pub level: Option<usize>,
    /// The bit rate asked for, bit/s; `None`: the encoder's own.
    pub bitrate: Option<u32>,
}

impl M2mConfig {
    /// Parses `ENCODER[,capture=DEVICE][,input=NV12|YU12][,gop=N][,level=L|auto]
    /// [,bitrate=BPS]` followed by any option of the capture device
    /// (`width=`, `height=`, `fps=`, `format=`, `exposure=`, `ctrl.NAME=`;
    /// see [`V4l2Config::parse`]); unset size and rate come from the
    /// defaults given.
    pub fn parse(spec: &str, width: u32, height: u32, fps: f32) -> Result<Self, String> {
        let mut parts = spec.split(',');
        let encoder = parts.next().filter(|d| !d.is_empty()).ok_or_else(|| {
            "v4l2m2m: no encoder: expected v4l2m2m:/dev/videoN[,key=value...]".to_string()
        })?;
        let mut capture = DEFAULT_CAPTURE.to_string();
        let mut config = Self {
            encoder: PathBuf::from(encoder),
            capture: V4l2Config::parse(DEFAULT_CAPTURE, width, height, fps)?,
            input: None,
            gop: DEFAULT_GOP,
            level: Some(DEFAULT_LEVEL),
            bitrate: None,
        };
        let mut capture_options = String::new();
        for part in parts {
            if let Some(device) = part.strip_prefix("capture=") {
                capture = device.to_string();
            } else if !config.set_option(part)? {
                capture_options.push(',');
                capture_options.push_str(part);
            }
        }
        config.capture = V4l2Config::parse(&(capture + &capture_options), width, height, fps)
            .map_err(|e| format!("v4l2m2m capture {e}"))?;
        Ok(config)
    }

    /// Applies one encoder option; `false` if it is not one (it belongs
    /// to the capture device).
    fn set_option(&mut self, part: &str) -> Result<bool, String> {
        let Some((key, value)) = part.split_once('=') else {
            return Ok(false);
        };
        let bad = |what: &str| format!("bad v4l2m2m option {key}={value:?}: {what}");
        let whole = || value.parse::<u32>().map_err(|_| bad("not a whole number"));
        match key {
            "input" => {
                let f = PixelFormat::from_name(value)
                    .filter(|f| matches!(f, PixelFormat::Nv12 | PixelFormat::Yu12))
                    .ok_or_else(|| bad("NV12 or YU12"))?;
                self.input = Some(f);
            }
            "gop" => self.gop = Some(whole()?).filter(|&n| n > 0).ok_or_else(|| bad("0"))?,
            "bitrate" => self.bitrate = Some(whole()?).filter(|&n| n > 0),
            "level" if value == "auto" => self.level = None,
            "level" => {
                let level = H264_LEVELS.iter().position(|&l| l == value);
                self.level = Some(level.ok_or_else(|| bad("1, 1b, 1.1 ... 6.2 or auto"))?);
            }
            _ => return Ok(false),
        }
        Ok(true)
    }

    /// Bytes of the largest coded frame taken (a raw frame's 4:2:0 size;
    /// coded frames are far smaller).
    pub fn coded_bytes(&self) -> usize {
        self.capture.frame_bytes() * 3 / 2
    }
}

/// What the encoder side counted, over every opening (sent as
/// NAMED_VALUE_INT with the link statistics).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct M2mCounters {
    /// Times the encoder was opened and started.
    pub opens: u64,
    /// Raw frames queued.
    pub frames_in: u64,
    /// Coded frames delivered.
    pub frames_out: u64,
    /// Raw frames whose coded frame never came (a later one did).
    pub lost: u64,
    /// Coded frames whose timestamp no queued raw frame had (dropped).
    pub unpaired: u64,
    /// Coded frames the encoder marked with the error flag.
    pub buffer_errors: u64,
    /// Coded frames larger than the frame buffer (dropped).
    pub oversize: u64,
    /// Buffers of parameter sets alone (kept for the next frame).
    pub headers: u64,
    /// Stalls: nothing came back within the timeout.
    pub stalls: u64,
    /// Failures: the device failed, vanished or stopped.
    pub failures: u64,
}

/// Opens the encoder device (the kernel's, or a model in tests).
pub type Opener = Box<dyn FnMut(&M2mConfig) -> Result<Box<dyn M2mIo>, SourceError> + Send>;

/// A capture device feeding a V4L2 H.264 encoder, as a video backend of
/// access units.
pub struct M2mBackend {
    config: M2mConfig,
    capture: Box<dyn VideoBackend>,
    raw: VideoFrame,
    opener: Opener,
    encoder: Option<Encoder>,
    counters: M2mCounters,
    notices: VecDeque<CameraNotice>,
    /// Coded frames delivered since the encoder was opened.
    delivered: u64,
}

impl M2mBackend {
    /// The configured capture device and encoder device node; both are
    /// opened at the first frame.
    pub fn new(config: M2mConfig) -> Self {
        let capture = Box::new(V4l2Backend::new(config.capture.clone()));
        let opener: Opener = Box::new(|c: &M2mConfig| {
            KernelIo::open(&c.encoder)
                .map(|io| Box::new(io) as Box<dyn M2mIo>)
                .map_err(|e| SourceError(format!("v4l2m2m: {}: {e}", c.encoder.display())))
        });
        Self::with_parts(config, capture, opener)
    }

    /// Raw frames from `capture` (luma planes of the configured size)
    /// into the encoders `opener` opens.
    pub fn with_parts(config: M2mConfig, capture: Box<dyn VideoBackend>, opener: Opener) -> Self {
        let raw = VideoFrame::with_capacity(capture.kind(), capture.max_frame_bytes());
        Self {
            config,
            capture,
            raw,
            opener,
            encoder: None,
            counters: M2mCounters::default(),
            notices: VecDeque::new(),
            delivered: 0,
        }
    }

    /// What the encoder side counted so far.
    pub fn m2m_counters(&self) -> M2mCounters {
        self.counters
    }

    /// The open encoder, opening it first if needed.
    fn encoder(&mut self) -> Result<&mut Encoder, SourceError> {
        if self.encoder.is_none() {
            let io = (self.opener)(&self.config)?;
            let encoder = Encoder::open(io, &self.config)?;
            self.announce(&encoder);
            self.counters.opens += 1;
            self.delivered = 0;
            return Ok(self.encoder.insert(encoder));
        }
        self.encoder
            .as_mut()
            .ok_or_else(|| SourceError("v4l2m2m: encoder not open".into()))
    }

    /// Tells what the encoder agreed to, once per opening.
    fn announce(&mut self, encoder: &Encoder) {
        let a = &encoder.agreed;
        let c = &self.config;
        let text = format!(
            "v4l2m2m: {} ({}): H.264 {} level {}, I-period {}, from {} {}x{} of {}",
            c.encoder.display(),
            a.card,
            a.profile,
            a.level.unwrap_or("the encoder's own"),
            a.i_period
                .map_or("the encoder's own".to_string(), |p| p.to_string()),
            a.input.name(),
            c.capture.width,
            c.capture.height,
            c.capture.device.display()
        );
        log::info!("{text}");
        let notice = |warning, text| CameraNotice { warning, text };
        self.notices.push_back(notice(false, text));
        for n in &encoder.notices {
            let text = format!("v4l2m2m: {}: {n}", c.encoder.display());
            log::warn!("{text}");
            self.notices.push_back(notice(true, text));
        }
    }

    /// How long to wait for the encoder before it counts as stalled.
    fn stall_timeout(&self) -> Duration {
        if self.delivered == 0 {
            START_TIMEOUT
        } else {
            self.config.capture.stall_timeout()
        }
    }

    /// Encodes until a coded frame comes; `Ok(None)` when the capture
    /// ended.
    fn step(
        &mut self,
        video: &mut VideoFrame,
        samples: &mut SensorFrame,
    ) -> Result<Option<Coded>, M2mStep> {
        let stall = self.stall_timeout();
        let interval = Duration::from_secs_f32(1.0 / self.config.capture.fps);
        let counts = &mut self.counters;
        let encoder = self.encoder.as_mut().ok_or(M2mStep::Closed)?;
        loop {
            if let Some(c) = encoder.pull(&mut video.data, Duration::ZERO, counts)? {
                return Ok(Some(c));
            }
            if encoder.in_flight() >= MAX_IN_FLIGHT {
                return match encoder.pull(&mut video.data, stall, counts)? {
                    Some(c) => Ok(Some(c)),
                    None => Err(M2mError::Timeout(stall).into()),
                };
            }
            if !self
                .capture
                .next(&mut self.raw, samples)
                .map_err(M2mStep::Capture)?
            {
                return Ok(None);
            }
            encoder.push(&self.raw.data, self.raw.t_us, stall, counts)?;
            if let Some(c) = encoder.pull(&mut video.data, interval, counts)? {
                return Ok(Some(c));
            }
        }
    }

    /// The error of a failed step; the encoder is closed unless the
    /// capture failed.
    fn failed(&mut self, step: M2mStep) -> SourceError {
        let name = self.config.encoder.display().to_string();
        let error = match step {
            M2mStep::Capture(e) => return e,
            M2mStep::Closed => SourceError(format!("v4l2m2m: {name}: encoder not open")),
            M2mStep::Encoder(M2mError::Timeout(d)) => {
                self.counters.stalls += 1;
                SourceError(format!(
                    "v4l2m2m: {name}: no coded frame for {} ms; encoder closed for a restart",
                    d.as_millis()
                ))
            }
            M2mStep::Encoder(M2mError::Stopped(why)) => {
                self.counters.failures += 1;
                SourceError(format!(
                    "v4l2m2m: {name}: {why}; encoder closed for a restart"
                ))
            }
            M2mStep::Encoder(M2mError::Failed(e)) => {
                self.counters.failures += 1;
                e
            }
        };
        self.encoder = None;
        error
    }
}

/// Why a step failed.
enum M2mStep {
    /// The capture device failed (it restarts itself).
    Capture(SourceError),
    /// No encoder is open.
    Closed,
    /// The encoder failed.
    Encoder(M2mError),
}

impl From<M2mError> for M2mStep {
    fn from(e: M2mError) -> Self {
        Self::Encoder(e)
    }
}

impl VideoBackend for M2mBackend {
    fn kind(&self) -> PayloadKind {
        PayloadKind::H264
    }

    fn max_frame_bytes(&self) -> usize {
        self.config.coded_bytes() + HEADER_BYTES
    }

    fn next(
        &mut self,
        video: &mut VideoFrame,
        samples: &mut SensorFrame,
    ) -> Result<bool, SourceError> {
        samples.clear_samples();
        self.encoder()?;
        let coded = match self.step(video, samples) {
            Ok(Some(c)) => c,
            Ok(None) => return Ok(false),
            Err(step) => return Err(self.failed(step)),
        };
        let (w, h) = (self.config.capture.width, self.config.capture.height);
        self.delivered += 1;
        if coded.damaged {
            // The next frame's interval starts here.
            video.mark_no_motion(coded.t_us, w, h);
        } else {
            video.t_us = coded.t_us;
            video.width = w;
            video.height = h;
            video.motion = true;
        }
        Ok(true)
    }

    fn camera(&self) -> Option<CameraModel> {
        None
    }

    fn live(&self) -> bool {
        self.capture.live()
    }

    fn take_notice(&mut self) -> Option<CameraNotice> {
        self.notices
            .pop_front()
            .or_else(|| self.capture.take_notice())
    }

    fn encoder_counters(&self) -> Option<M2mCounters> {
        Some(self.counters)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_issue_spelling_takes_the_defaults() {
        let c = M2mConfig::parse("/dev/video11", 480, 480, 30.0).unwrap();
        assert_eq!(c.encoder, PathBuf::from("/dev/video11"));
        assert_eq!(c.capture.device, PathBuf::from(DEFAULT_CAPTURE));
        assert_eq!(
            (c.capture.width, c.capture.height, c.capture.fps),
            (480, 480, 30.0)
        );
        assert_eq!((c.input, c.gop, c.bitrate), (None, DEFAULT_GOP, None));
        assert_eq!(c.level.map(|l| H264_LEVELS[l]), Some("4"));
        assert_eq!(c.coded_bytes(), 480 * 480 * 3 / 2);
    }

    #[test]
    fn encoder_options_and_capture_options_go_to_their_device() {
        let c = M2mConfig::parse(
            "/dev/video11,width=640,capture=/dev/video2,input=yu12,gop=250,level=3.1,\
             bitrate=2000000,format=yuyv,ctrl.gain=3",
            480,
            480,
            30.0,
        )
        .unwrap();
        assert_eq!(c.capture.device, PathBuf::from("/dev/video2"));
        assert_eq!((c.capture.width, c.capture.height), (640, 480));
        assert_eq!(c.capture.format, Some(PixelFormat::Yuyv));
        assert_eq!(c.capture.controls, [("gain".to_string(), 3)]);
        assert_eq!(c.input, Some(PixelFormat::Yu12));
        assert_eq!((c.gop, c.bitrate), (250, Some(2_000_000)));
        assert_eq!(c.level.map(|l| H264_LEVELS[l]), Some("3.1"));
        let auto = M2mConfig::parse("/dev/video11,level=auto", 480, 480, 30.0).unwrap();
        assert_eq!(auto.level, None);
    }

    #[test]
    fn a_missing_encoder_or_a_file_that_is_none_is_named_and_retried() {
        let dir = tempfile::tempdir().unwrap();
        let plain = dir.path().join("video11");
        std::fs::write(&plain, b"").unwrap();
        for (node, words) in [
            ("/dev/no-such-encoder".to_string(), "No such file"),
            (plain.display().to_string(), "not a V4L2 device (QUERYCAP)"),
        ] {
            let config = M2mConfig::parse(&node, 64, 64, 30.0).unwrap();
            let mut backend = M2mBackend::new(config);
            let mut video = VideoFrame::with_capacity(backend.kind(), backend.max_frame_bytes());
            let mut samples = SensorFrame::boxed();
            for _ in 0..2 {
                let e = backend.next(&mut video, &mut samples).unwrap_err();
                assert!(e.0.contains(&node) && e.0.contains(words), "{e}");
            }
            assert_eq!(backend.m2m_counters().opens, 0);
        }
    }

    #[test]
    fn bad_options_are_named() {
        for (bad, word) in [
            ("", "no encoder"),
            (",gop=5", "no encoder"),
            ("/dev/video11,input=YUYV", "NV12 or YU12"),
            ("/dev/video11,gop=0", "gop"),
            ("/dev/video11,gop=many", "whole number"),
            ("/dev/video11,level=7", "1b"),
            ("/dev/video11,iso=100", "unknown key"),
            ("/dev/video11,capture=,fps=30", "no device"),
            ("/dev/video11,width=8", "frame size"),
        ] {
            let e = M2mConfig::parse(bad, 480, 480, 30.0).unwrap_err();
            assert!(e.contains(word), "{bad}: {e}");
        }
    }
}
