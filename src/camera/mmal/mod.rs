//! The Raspberry Pi camera through MMAL: `vc.ril.camera` → `vc.ril.video_encode`
//! (H.264 with inline CME vectors), the preview port into `vc.null_sink`.
//!
//! The parts that need no VideoCore are plain Rust and build everywhere:
//! the buffer [`pairing`], the callback's [`ring`], the STC →
//! CLOCK_MONOTONIC [`clock`] map and the [`stream`] that combines them.
//! The bindings and the backend itself need the `mmal` feature and the
//! userland libraries.

pub mod clock;
pub mod pairing;
pub mod ring;
pub mod sensor;
pub mod stream;

#[cfg(feature = "mmal")]
mod backend;
#[cfg(feature = "mmal")]
pub mod ffi;

#[cfg(feature = "mmal")]
pub use backend::MmalBackend;

use std::time::Duration;

use crate::estimation::flow::cme;
use crate::estimation::motion::camera::CameraModel;

/// Frame-size and rate options of `--source mmal:…`; unset ones come from
/// the camera settings (IMAGE_WIDTH/HEIGHT, CAM_FPS).
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct MmalOptions {
    /// `width=`.
    pub width: Option<u32>,
    /// `height=`.
    pub height: Option<u32>,
    /// `fps=`.
    pub fps: Option<f32>,
}

impl MmalOptions {
    /// Parses `width=W,height=H,fps=F` (any subset, any order; empty for
    /// none).
    pub fn parse(s: &str) -> Result<Self, String> {
        let mut o = Self::default();
        for part in s.split(',').filter(|p| !p.is_empty()) {
            let (key, value) = part
                .split_once('=')
                .ok_or_else(|| format!("bad mmal option {part:?}: expected key=value"))?;
            let bad = |what: &str| format!("bad mmal option {key}={value:?}: {what}");
            match key {
                "width" => o.width = Some(value.parse().map_err(|_| bad("not an integer"))?),
                "height" => o.height = Some(value.parse().map_err(|_| bad("not an integer"))?),
                "fps" => o.fps = Some(value.parse().map_err(|_| bad("not a number"))?),
                _ => return Err(bad("unknown key (width, height, fps)")),
            }
        }
        Ok(o)
    }

    /// The configuration with unset options taken from the defaults given.
    pub fn resolve(&self, width: u32, height: u32, fps: f32) -> Result<MmalConfig, String> {
        MmalConfig::new(
            self.width.unwrap_or(width),
            self.height.unwrap_or(height),
            self.fps.unwrap_or(fps),
        )
    }
}

/// Largest frame width the encoder's vectors are asked for.
pub const MAX_WIDTH: u32 = 1920;
/// Largest frame height.
pub const MAX_HEIGHT: u32 = 1088;
/// Highest frame rate (the v1 and v2 cameras' fastest video modes).
pub const MAX_FPS: f32 = 90.0;
/// Frame intervals without any buffer before the stream counts as stalled.
pub const STALL_FRAMES: u32 = 10;
/// The first buffer after a start may take this long (sensor start-up,
/// exposure settling).
pub const START_TIMEOUT: Duration = Duration::from_secs(3);
/// How often the STC mapping is refreshed.
pub const CLOCK_REFRESH: Duration = Duration::from_secs(1);

/// Exposure mode (CAM_EXPOSURE).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub enum Exposure {
    /// The firmware's automatic exposure.
    #[default]
    Auto,
    /// Automatic, preferring short exposures (less motion blur).
    Sports,
    /// Exposure and gains frozen where the automatic control left them.
    Off,
}

impl Exposure {
    /// CAM_EXPOSURE's value: 0 auto, 1 sports, 2 off (anything else: auto).
    pub fn from_param(v: i64) -> Self {
        match v {
            1 => Self::Sports,
            2 => Self::Off,
            _ => Self::Auto,
        }
    }
}

/// Exposure and white balance: what may change while the camera runs.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct CameraControls {
    /// Fixed exposure time, µs; 0: automatic (CAM_SHUTTER).
    pub shutter_us: u32,
    /// Exposure mode (CAM_EXPOSURE).
    pub exposure: Exposure,
    /// AWB mode, MMAL_PARAM_AWBMODE_T's order: 0 off, 1 auto … 9 horizon
    /// (CAM_AWB).
    pub awb: u32,
}

/// How the image is turned: set once, for the way the camera is mounted.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct Orientation {
    /// Mirror left-right (CAM_HFLIP).
    pub hflip: bool,
    /// Mirror top-bottom (CAM_VFLIP).
    pub vflip: bool,
    /// Rotation, degrees: 0, 90, 180 or 270 (CAM_ROT).
    pub rotation: u32,
}

/// A validated camera configuration.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct MmalConfig {
    /// Frame width, pixels (a multiple of 16).
    pub width: u32,
    /// Frame height, pixels (a multiple of 16).
    pub height: u32,
    /// Frames per second.
    pub fps: f32,
    /// Sensor mode (CAM_MODE): 0 piflow picks, 1–7 the camera's.
    pub mode: u32,
    /// Exposure and white balance.
    pub controls: CameraControls,
    /// Flips and rotation.
    pub orientation: Orientation,
    /// The lens as the CAM_* parameters give it.
    pub lens: CameraModel,
    /// CAM_FX/CAM_FY were set (config file, MAVLink or command line):
    /// otherwise the focal length comes from the camera's mode table.
    pub focal_set: bool,
    /// CAM_CX/CAM_CY were set: otherwise the principal point is the
    /// frame's centre.
    pub centre_set: bool,
}

impl MmalConfig {
    /// Checks the frame size (multiples of 16, at most
    /// [`MAX_WIDTH`]×[`MAX_HEIGHT`]) and the rate (1 to [`MAX_FPS`]).
    pub fn new(width: u32, height: u32, fps: f32) -> Result<Self, String> {
        let size_ok = |v: u32, max: u32| (16..=max).contains(&v) && v.is_multiple_of(16);
        if !size_ok(width, MAX_WIDTH) || !size_ok(height, MAX_HEIGHT) {
            return Err(format!(
                "mmal: frame size {width}x{height}: width and height must be multiples of 16, \
                 at most {MAX_WIDTH}x{MAX_HEIGHT}"
            ));
        }
        if !(1.0..=MAX_FPS).contains(&fps) {
            return Err(format!("mmal: fps {fps}: must be 1 to {MAX_FPS}"));
        }
        Ok(Self {
            width,
            height,
            fps,
            mode: 0,
            controls: CameraControls {
                awb: 1,
                ..CameraControls::default()
            },
            orientation: Orientation::default(),
            lens: CameraModel::default(),
            focal_set: false,
            centre_set: false,
        })
    }

    /// Bytes of one CME vector buffer.
    pub fn frame_bytes(&self) -> usize {
        cme::frame_bytes(self.width, self.height)
    }

    /// How long without any buffer counts as a stall.
    pub fn stall_timeout(&self) -> Duration {
        Duration::from_secs_f32(STALL_FRAMES as f32 / self.fps)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn options_fill_in_the_settings() {
        let o = MmalOptions::parse("fps=60,width=640").unwrap();
        let c = o.resolve(480, 480, 30.0).unwrap();
        assert_eq!((c.width, c.height, c.fps), (640, 480, 60.0));
        assert_eq!(MmalOptions::parse("").unwrap(), MmalOptions::default());
        assert_eq!(c.frame_bytes(), 41 * 30 * 4);
        assert_eq!(c.stall_timeout(), Duration::from_secs_f32(10.0 / 60.0));
    }

    #[test]
    fn bad_options_are_named() {
        for (bad, word) in [
            ("width", "key=value"),
            ("width=x", "width"),
            ("fps=fast", "fps"),
            ("iso=100", "unknown key"),
        ] {
            let e = MmalOptions::parse(bad).unwrap_err();
            assert!(e.contains(word), "{bad}: {e}");
        }
        for (w, h, fps) in [
            (0, 480, 30.0),
            (481, 480, 30.0),
            (4096, 480, 30.0),
            (480, 480, 0.5),
            (480, 480, 120.0),
            (480, 480, f32::NAN),
        ] {
            assert!(MmalConfig::new(w, h, fps).is_err(), "{w}x{h}@{fps}");
        }
    }
}
