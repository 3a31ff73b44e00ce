//! V4L2 capture (`--source v4l2:/dev/videoN[,…]`): any camera with a Linux
//! capture driver — USB (UVC) cameras, the Pi's `unicam`/libcamera-less
//! sensors, test drivers such as `vivid` — as luma planes for a CPU flow
//! estimator.
//!
//! The ioctl layer is written by hand on `nix` ([`ffi`]: the dozen
//! structures used, with their layouts checked at compile time): the `v4l`
//! crate runs bindgen at build time and is single-planar only, `v4l2r`
//! brings a memory-to-memory stack this capture path does not need.
//!
//! Frames come from mmap buffers: the luma plane of a GREY, YUYV, NV12 or
//! YU12 frame is copied out (packed, `width` bytes per row) and the buffer
//! given back at once. Times are the driver's CLOCK_MONOTONIC timestamps
//! when its buffers say so, else the time of the dequeue; frames the driver
//! dropped are counted from the sequence numbers. A device that fails or
//! vanishes is closed; the application's retry reopens it.

pub mod device;
pub mod ffi;
pub mod luma;

use std::path::{Path, PathBuf};
use std::time::Duration;

use self::device::{CaptureError, Device, Negotiated};
use self::luma::{PixelFormat, SequenceGaps, TimestampSource};
use crate::camera::{
    CameraCounters, CameraNotice, PayloadKind, SourceError, VideoBackend, VideoFrame,
};
use crate::estimation::frame::SensorFrame;
use crate::estimation::motion::camera::CameraModel;

/// Largest frame width asked for.
pub const MAX_WIDTH: u32 = 1920;
/// Largest frame height asked for.
pub const MAX_HEIGHT: u32 = 1088;
/// Highest frame rate asked for.
pub const MAX_FPS: f32 = 240.0;
/// Frame intervals without a frame before the stream counts as stalled.
pub const STALL_FRAMES: u32 = 10;
/// The first frame after opening may take this long.
pub const START_TIMEOUT: Duration = Duration::from_secs(3);

/// A validated `v4l2:` source.
#[derive(Clone, Debug, PartialEq)]
pub struct V4l2Config {
    /// The device node.
    pub device: PathBuf,
    /// Frame width asked for, px (the device may give less).
    pub width: u32,
    /// Frame height asked for, px.
    pub height: u32,
    /// Frame rate asked for, Hz.
    pub fps: f32,
    /// Pixel format asked for; `None`: the first the device takes.
    pub format: Option<PixelFormat>,
    /// Fixed exposure, µs; `None`: the device's automatic exposure.
    pub exposure_us: Option<u32>,
    /// Further controls by name (`ctrl.NAME=VALUE`), set in order.
    pub controls: Vec<(String, i32)>,
}

impl V4l2Config {
    /// Parses `DEVICE[,width=W][,height=H][,fps=F][,format=GREY|YUYV|NV12|YU12]
    /// [,exposure=US][,ctrl.NAME=VALUE…]`; unset size and rate come from the
    /// defaults given (IMAGE_WIDTH/HEIGHT, CAM_FPS).
    pub fn parse(spec: &str, width: u32, height: u32, fps: f32) -> Result<Self, String> {
        let mut parts = spec.split(',');
        let device = parts.next().filter(|d| !d.is_empty()).ok_or_else(|| {
            "v4l2: no device: expected v4l2:/dev/videoN[,key=value...]".to_string()
        })?;
        let mut config = Self {
            device: PathBuf::from(device),
            width,
            height,
            fps,
            format: None,
            exposure_us: None,
            controls: Vec::new(),
        };
        for part in parts {
            config.set_option(part)?;
        }
        config.check()?;
        Ok(config)
    }

    /// Applies one `key=value` option.
    fn set_option(&mut self, part: &str) -> Result<(), String> {
        let (key, value) = part
            .split_once('=')
            .ok_or_else(|| format!("bad v4l2 option {part:?}: expected key=value"))?;
        let bad = |what: &str| format!("bad v4l2 option {key}={value:?}: {what}");
        let integer = || value.parse::<u32>().map_err(|_| bad("not a whole number"));
        match key {
            "width" => self.width = integer()?,
            "height" => self.height = integer()?,
            "fps" => self.fps = value.parse().map_err(|_| bad("not a number"))?,
            "format" => {
                let format =
                    PixelFormat::from_name(value).ok_or_else(|| bad("GREY, YUYV, NV12 or YU12"))?;
                self.format = Some(format);
            }
            "exposure" => self.exposure_us = Some(integer()?).filter(|&us| us > 0),
            _ => {
                let name = key
                    .strip_prefix("ctrl.")
                    .filter(|n| !n.is_empty())
                    .ok_or_else(|| {
                        bad("unknown key (width, height, fps, format, exposure, ctrl.NAME)")
                    })?;
                let value = value.parse().map_err(|_| bad("not a whole number"))?;
                self.controls.push((name.to_string(), value));
            }
        }
        Ok(())
    }

    /// Checks the size and rate.
    fn check(&self) -> Result<(), String> {
        let (w, h, fps) = (self.width, self.height, self.fps);
        if !(16..=MAX_WIDTH).contains(&w) || !(16..=MAX_HEIGHT).contains(&h) {
            return Err(format!(
                "v4l2: frame size {w}x{h}: from 16x16 to {MAX_WIDTH}x{MAX_HEIGHT}"
            ));
        }
        if !(1.0..=MAX_FPS).contains(&fps) {
            return Err(format!("v4l2: fps {fps}: must be 1 to {MAX_FPS}"));
        }
        Ok(())
    }

    /// Bytes of the largest luma plane.
    pub fn frame_bytes(&self) -> usize {
        self.width as usize * self.height as usize
    }

    /// How long without a frame counts as a stall.
    pub fn stall_timeout(&self) -> Duration {
        Duration::from_secs_f32(STALL_FRAMES as f32 / self.fps)
    }
}

/// Counts of one backend, over every opening.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct V4l2Counts {
    /// Times the device was opened.
    pub opens: u32,
    /// Frames delivered.
    pub frames: u64,
    /// Frames the driver dropped (sequence gaps).
    pub dropped: u64,
    /// Frames the driver marked as damaged (skipped).
    pub damaged: u64,
    /// Times no frame came within the stall timeout.
    pub stalls: u32,
}

impl V4l2Counts {
    /// As the daemon reports a camera's counters.
    pub fn camera_counters(&self) -> CameraCounters {
        let saturate = |n: u64| u32::try_from(n).unwrap_or(u32::MAX);
        CameraCounters {
            restarts: self.opens.saturating_sub(1),
            stalls: self.stalls,
            errors: saturate(self.damaged),
            dropped: saturate(self.dropped),
            ..CameraCounters::default()
        }
    }
}

/// What the operator is told when the device is opened: "camera: v4l2
/// /dev/video0: vivid (vivid), 320x180 GREY at 30.0 fps, CLOCK_MONOTONIC
/// timestamps".
pub fn found_text(device: &Path, n: &Negotiated) -> String {
    let fps = n.fps.map(|f| format!(" at {f:.1} fps")).unwrap_or_default();
    let timestamps = match n.timestamps {
        TimestampSource::Monotonic => "CLOCK_MONOTONIC timestamps",
        TimestampSource::Dequeued => {
            "timed when dequeued (the driver's clock is not CLOCK_MONOTONIC)"
        }
    };
    format!(
        "camera: v4l2 {}: {} ({}), {}x{} {}{fps}, {timestamps}",
        device.display(),
        n.card,
        n.driver,
        n.width,
        n.height,
        n.format.name()
    )
}

/// A V4L2 capture device as a video backend of luma planes.
pub struct V4l2Backend {
    config: V4l2Config,
    device: Option<Device>,
    gaps: SequenceGaps,
    counts: V4l2Counts,
    /// Frames delivered since the device was opened.
    delivered: u64,
    /// The device found, not yet reported.
    notice: Option<CameraNotice>,
}

impl V4l2Backend {
    /// A backend for `config`; opens the device at the first frame.
    pub fn new(config: V4l2Config) -> Self {
        Self {
            config,
            device: None,
            gaps: SequenceGaps::default(),
            counts: V4l2Counts::default(),
            delivered: 0,
            notice: None,
        }
    }

    /// What happened so far.
    pub fn counts(&self) -> V4l2Counts {
        V4l2Counts {
            dropped: self.gaps.dropped,
            ..self.counts
        }
    }

    /// The open device, opening it first if needed.
    fn device(&mut self) -> Result<&mut Device, SourceError> {
        if self.device.is_none() {
            let device = self.device.insert(Device::open(&self.config)?);
            self.notice = Some(CameraNotice {
                warning: false,
                text: found_text(&self.config.device, &device.negotiated),
            });
            self.counts.opens += 1;
            self.delivered = 0;
            self.gaps.restart();
            return Ok(device);
        }
        // Just filled in when it was empty.
        self.device
            .as_mut()
            .ok_or_else(|| SourceError("v4l2: device not open".into()))
    }
}

impl VideoBackend for V4l2Backend {
    fn kind(&self) -> PayloadKind {
        PayloadKind::Luma
    }

    fn max_frame_bytes(&self) -> usize {
        self.config.frame_bytes()
    }

    fn next(
        &mut self,
        video: &mut VideoFrame,
        samples: &mut SensorFrame,
    ) -> Result<bool, SourceError> {
        samples.clear_samples();
        let timeout = if self.delivered == 0 {
            START_TIMEOUT
        } else {
            self.config.stall_timeout()
        };
        let outcome = loop {
            let device = self.device()?;
            match device.next(timeout, &mut video.data) {
                Err(CaptureError::Damaged) => self.counts.damaged += 1,
                other => {
                    break other
                        .map(|frame| (frame, device.negotiated.width, device.negotiated.height))
                }
            }
        };
        match outcome {
            Ok((frame, width, height)) => {
                if self.delivered == 0 && frame.timestamps == TimestampSource::Dequeued {
                    log::warn!(
                        "v4l2: {}: the driver's timestamps are not CLOCK_MONOTONIC: \
                         frames are timed when dequeued",
                        self.config.device.display()
                    );
                }
                self.gaps.next(frame.sequence);
                self.delivered += 1;
                self.counts.frames += 1;
                video.t_us = frame.t_us;
                video.width = width;
                video.height = height;
                video.motion = true;
                Ok(true)
            }
            Err(e) => Err(self.failure(e)),
        }
    }

    fn camera(&self) -> Option<CameraModel> {
        None
    }

    fn live(&self) -> bool {
        true
    }

    fn counters(&self) -> Option<CameraCounters> {
        Some(self.counts().camera_counters())
    }

    fn take_notice(&mut self) -> Option<CameraNotice> {
        self.notice.take()
    }
}

impl V4l2Backend {
    /// Closes the device after a failed capture (the next frame reopens
    /// it); the error to report.
    fn failure(&mut self, e: CaptureError) -> SourceError {
        self.device = None;
        match e {
            CaptureError::Timeout(d) => {
                self.counts.stalls += 1;
                SourceError(format!(
                    "v4l2: {}: no frame for {} ms; device closed for a restart",
                    self.config.device.display(),
                    d.as_millis()
                ))
            }
            CaptureError::Failed(e) => e,
            CaptureError::Damaged => SourceError("v4l2: damaged frame".into()),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn options_fill_in_the_settings() {
        let c = V4l2Config::parse(
            "/dev/video2,fps=60,width=640,format=yuyv,exposure=2000,ctrl.horizontal_movement=5",
            480,
            480,
            30.0,
        )
        .unwrap();
        assert_eq!(c.device, PathBuf::from("/dev/video2"));
        assert_eq!((c.width, c.height, c.fps), (640, 480, 60.0));
        assert_eq!(c.format, Some(PixelFormat::Yuyv));
        assert_eq!(c.exposure_us, Some(2000));
        assert_eq!(c.controls, [("horizontal_movement".to_string(), 5)]);
        assert_eq!(c.frame_bytes(), 640 * 480);
        assert_eq!(c.stall_timeout(), Duration::from_secs_f32(10.0 / 60.0));
        let auto = V4l2Config::parse("/dev/video0,exposure=0", 480, 480, 30.0).unwrap();
        assert_eq!(auto.exposure_us, None, "0: automatic exposure");
    }

    #[test]
    fn bad_options_are_named() {
        for (bad, word) in [
            ("", "no device"),
            (",width=640", "no device"),
            ("/dev/video0,width", "key=value"),
            ("/dev/video0,width=x", "width"),
            ("/dev/video0,fps=fast", "fps"),
            ("/dev/video0,format=MJPG", "GREY, YUYV"),
            ("/dev/video0,iso=100", "unknown key"),
            ("/dev/video0,ctrl.=1", "unknown key"),
            ("/dev/video0,ctrl.gain=high", "whole number"),
            ("/dev/video0,width=8", "frame size"),
            ("/dev/video0,fps=0.5", "fps"),
            ("/dev/video0,fps=NaN", "fps"),
        ] {
            let e = V4l2Config::parse(bad, 640, 480, 30.0).unwrap_err();
            assert!(e.contains(word), "{bad}: {e}");
        }
    }

    #[test]
    fn the_device_found_is_told_with_its_format_rate_and_clock() {
        let mut n = Negotiated {
            driver: "vivid".into(),
            card: "vivid".into(),
            width: 320,
            height: 180,
            stride: 320,
            format: PixelFormat::Grey,
            fps: Some(30.0),
            timestamps: TimestampSource::Monotonic,
        };
        let video0 = Path::new("/dev/video0");
        assert_eq!(
            found_text(video0, &n),
            "camera: v4l2 /dev/video0: vivid (vivid), 320x180 GREY at 30.0 fps, \
             CLOCK_MONOTONIC timestamps"
        );
        (n.fps, n.timestamps) = (None, TimestampSource::Dequeued);
        let text = found_text(video0, &n);
        assert!(
            text.ends_with(
                "320x180 GREY, timed when dequeued (the driver's clock is not CLOCK_MONOTONIC)"
            ),
            "{text}"
        );
    }

    #[test]
    fn counts_are_reported_as_camera_counters() {
        let counts = V4l2Counts {
            opens: 3,
            frames: 1000,
            dropped: 7,
            damaged: 2,
            stalls: 1,
        };
        let c = counts.camera_counters();
        assert_eq!((c.restarts, c.stalls, c.errors, c.dropped), (2, 1, 2, 7));
        assert_eq!(c.intra + c.missing_vectors + c.overflows, 0, "MMAL's only");
        let never = V4l2Counts::default().camera_counters();
        assert_eq!(never.restarts, 0, "not opened yet");
        let many = V4l2Counts {
            dropped: u64::MAX,
            ..counts
        };
        assert_eq!(many.camera_counters().dropped, u32::MAX);
    }

    #[test]
    fn a_missing_device_is_an_error_and_retried_at_the_next_frame() {
        let config = V4l2Config::parse("/dev/no-such-video", 64, 64, 30.0).unwrap();
        let mut backend = V4l2Backend::new(config);
        let mut video = VideoFrame::with_capacity(backend.kind(), backend.max_frame_bytes());
        let mut samples = SensorFrame::boxed();
        for _ in 0..2 {
            let e = backend.next(&mut video, &mut samples).unwrap_err();
            assert!(e.0.contains("/dev/no-such-video"), "{e}");
        }
        assert!(backend.live());
        assert_eq!(backend.counts().opens, 0);
    }
}
