//! The camera modules the MMAL backend knows: their sensor modes, the
//! frame rates each mode reaches, the sensor mode piflow picks, and the
//! focal length in pixels of a frame taken in a mode (the intrinsics
//! defaults). Pure Rust; `docs/camera.md` gives the tables and their
//! sources.

use std::fmt;

/// The sensor of the camera found.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Sensor {
    /// Camera module v1: OmniVision OV5647.
    Ov5647,
    /// Camera module v2: Sony IMX219.
    Imx219,
    /// A sensor this build has no tables for: run with
    /// [`CONSERVATIVE`] limits and the CAM_F* parameters.
    Unknown,
}

/// One sensor mode (`MMAL_PARAMETER_CAMERA_CUSTOM_SENSOR_CONFIG`).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct SensorMode {
    /// The mode's number (1–7).
    pub number: u32,
    /// Width of the frame the sensor sends, px.
    pub width: u32,
    /// Height of the frame the sensor sends, px.
    pub height: u32,
    /// Lowest frame rate; exclusive when `min_open`.
    pub min_fps: f32,
    /// `min_fps` itself is not reached ("40 < fps").
    pub min_open: bool,
    /// Highest frame rate.
    pub max_fps: f32,
    /// Sensor pixels per mode pixel along each axis (binning and
    /// skipping): 1 unbinned, 2 for 2×2 binning.
    pub bin: f32,
}

impl SensorMode {
    /// True when the mode runs at `fps`.
    pub fn reaches(&self, fps: f32) -> bool {
        let above_min = if self.min_open {
            fps > self.min_fps
        } else {
            fps >= self.min_fps
        };
        above_min && fps <= self.max_fps
    }

    /// The part of the mode's frame a `width`×`height` output uses (the
    /// ISP crops the mode's frame to the output's aspect ratio, then
    /// scales), in mode pixels.
    fn used(&self, width: u32, height: u32) -> (f32, f32) {
        let aspect = width as f32 / height as f32;
        let (mw, mh) = (self.width as f32, self.height as f32);
        if mw / mh > aspect {
            (mh * aspect, mh)
        } else {
            (mw, mw / aspect)
        }
    }

    /// Output pixels per mode pixel for a `width`×`height` output.
    pub fn scale(&self, width: u32, height: u32) -> f32 {
        let (uw, _) = self.used(width, height);
        width as f32 / uw
    }

    /// Sensor area (in sensor pixels) the output sees: its field of view.
    fn area(&self, width: u32, height: u32) -> f32 {
        let (uw, uh) = self.used(width, height);
        uw * uh * self.bin * self.bin
    }
}

impl fmt::Display for SensorMode {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        let op = if self.min_open { ">" } else { "" };
        write!(
            f,
            "mode {} ({}x{}, {op}{}-{} fps)",
            self.number, self.width, self.height, self.min_fps, self.max_fps
        )
    }
}

/// What the backend knows of a camera module.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct CameraSpec {
    /// The sensor.
    pub sensor: Sensor,
    /// The name the module is reported with ("IMX219 (v2)").
    pub label: &'static str,
    /// Lens focal length, mm (0 when unknown).
    pub focal_mm: f32,
    /// Pixel pitch, µm (0 when unknown).
    pub pixel_um: f32,
    /// Its sensor modes, mode 1 first.
    pub modes: &'static [SensorMode],
    /// Highest frame rate of any output.
    pub max_fps: f32,
}

const fn mode(
    number: u32,
    (width, height): (u32, u32),
    (min_fps, min_open, max_fps): (f32, bool, f32),
    bin: f32,
) -> SensorMode {
    SensorMode {
        number,
        width,
        height,
        min_fps,
        min_open,
        max_fps,
        bin,
    }
}

/// Camera module v1 (OV5647, 2592×1944, 1.4 µm pixels, 3.60 mm lens).
/// Modes 6 and 7 bin 2×2 and skip 2×2: 2592 / 640 sensor pixels per
/// mode pixel.
pub const OV5647: CameraSpec = CameraSpec {
    sensor: Sensor::Ov5647,
    label: "OV5647 (v1)",
    focal_mm: 3.60,
    pixel_um: 1.4,
    modes: &[
        mode(1, (1920, 1080), (1.0, false, 30.0), 1.0),
        mode(2, (2592, 1944), (1.0, false, 15.0), 1.0),
        mode(3, (2592, 1944), (1.0 / 6.0, false, 1.0), 1.0),
        mode(4, (1296, 972), (1.0, false, 42.0), 2.0),
        mode(5, (1296, 730), (1.0, false, 49.0), 2.0),
        mode(6, (640, 480), (42.0, true, 60.0), 2592.0 / 640.0),
        mode(7, (640, 480), (60.0, true, 90.0), 2592.0 / 640.0),
    ],
    max_fps: 90.0,
};

/// Camera module v2 (IMX219, 3280×2464, 1.12 µm pixels, 3.04 mm lens).
/// Modes 6 and 7 bin 2×2 from a centred crop (partial field of view).
pub const IMX219: CameraSpec = CameraSpec {
    sensor: Sensor::Imx219,
    label: "IMX219 (v2)",
    focal_mm: 3.04,
    pixel_um: 1.12,
    modes: &[
        mode(1, (1920, 1080), (0.1, false, 30.0), 1.0),
        mode(2, (3280, 2464), (0.1, false, 15.0), 1.0),
        mode(3, (3280, 2464), (0.1, false, 15.0), 1.0),
        mode(4, (1640, 1232), (0.1, false, 40.0), 2.0),
        mode(5, (1640, 922), (0.1, false, 40.0), 2.0),
        mode(6, (1280, 720), (40.0, true, 90.0), 2.0),
        mode(7, (640, 480), (40.0, true, 90.0), 2.0),
    ],
    max_fps: 90.0,
};

/// An unknown sensor: no mode tables (the firmware picks the mode), at
/// most 30 fps, the focal length from CAM_FX/CAM_FY.
pub const CONSERVATIVE: CameraSpec = CameraSpec {
    sensor: Sensor::Unknown,
    label: "unknown sensor",
    focal_mm: 0.0,
    pixel_um: 0.0,
    modes: &[],
    max_fps: 30.0,
};

/// The spec of the sensor `name` (as MMAL_PARAMETER_CAMERA_INFO gives it,
/// e.g. "imx219"; case does not matter).
pub fn spec_for(name: &str) -> &'static CameraSpec {
    match name.trim().to_ascii_lowercase().as_str() {
        "ov5647" => &OV5647,
        "imx219" => &IMX219,
        _ => &CONSERVATIVE,
    }
}

/// How the camera is run: the mode chosen for a frame size and rate.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct ModeChoice {
    /// The mode; `None` for an unknown sensor (the firmware picks).
    pub mode: Option<SensorMode>,
    /// The frame rate.
    pub fps: f32,
}

impl CameraSpec {
    /// The mode numbered `n`.
    pub fn mode(&self, n: u32) -> Option<&'static SensorMode> {
        self.modes.iter().find(|m| m.number == n)
    }

    /// Checks that the camera runs `width`×`height` at `fps` in `mode`
    /// (0: piflow picks, see [`CameraSpec::pick`]) and returns the mode.
    pub fn check(
        &self,
        width: u32,
        height: u32,
        fps: f32,
        mode: u32,
    ) -> Result<ModeChoice, String> {
        if fps.is_nan() || fps > self.max_fps {
            return Err(format!(
                "{}: {fps} fps is more than its {} fps",
                self.label, self.max_fps
            ));
        }
        if self.modes.is_empty() {
            return match mode {
                0 => Ok(ModeChoice { mode: None, fps }),
                _ => Err(format!(
                    "{}: no mode table, only CAM_MODE 0 (the firmware picks)",
                    self.label
                )),
            };
        }
        let m = match mode {
            0 => self.pick(width, height, fps),
            n => self.mode(n).copied(),
        };
        match m {
            Some(m) if m.reaches(fps) => Ok(ModeChoice { mode: Some(m), fps }),
            Some(m) => Err(format!("{}: {m} does not run at {fps} fps", self.label)),
            None if mode == 0 => Err(format!("{}: no mode runs at {fps} fps", self.label)),
            None => Err(format!("{}: no sensor mode {mode} (1-7)", self.label)),
        }
    }

    /// The mode piflow runs `width`×`height` at `fps` in: of the modes
    /// that reach the rate, one that needs no upscaling if any does, with
    /// the widest field of view (the largest sensor area the output
    /// sees); the lower number on a tie.
    pub fn pick(&self, width: u32, height: u32, fps: f32) -> Option<SensorMode> {
        let fits = |m: &SensorMode| m.scale(width, height) <= 1.0;
        let candidates = self.modes.iter().filter(|m| m.reaches(fps));
        let any_fits = candidates.clone().any(fits);
        candidates
            .filter(|m| !any_fits || fits(m))
            .fold(None, |best: Option<&SensorMode>, m| match best {
                Some(b) if b.area(width, height) >= m.area(width, height) => Some(b),
                _ => Some(m),
            })
            .copied()
    }

    /// The nearest configuration the camera runs: the rate clamped to
    /// what `mode` (or, for a mode it lacks, any mode) reaches. What the
    /// camera is started with when a stored or configured value does not
    /// fit the camera found.
    pub fn nearest(&self, width: u32, height: u32, fps: f32, mode: u32) -> (f32, u32) {
        let mode = if self.mode(mode).is_some() { mode } else { 0 };
        let (lo, hi) = match self.mode(mode) {
            Some(m) => (m.min_fps + if m.min_open { 1.0 } else { 0.0 }, m.max_fps),
            None => (0.1_f32.min(fps), self.max_fps),
        };
        let fps = fps.clamp(lo, hi.min(self.max_fps));
        match self.check(width, height, fps, mode) {
            Ok(_) => (fps, mode),
            Err(_) => (fps.min(30.0), 0),
        }
    }

    /// Focal length in pixels of a `width`×`height` frame taken in
    /// `mode`: f / pixel pitch, divided by the mode's binning, times the
    /// ISP's scale. `None` for an unknown sensor.
    pub fn focal_px(&self, mode: &SensorMode, width: u32, height: u32) -> Option<f32> {
        if self.focal_mm <= 0.0 || self.pixel_um <= 0.0 {
            return None;
        }
        let sensor_px = self.focal_mm * 1000.0 / self.pixel_um;
        Some(sensor_px / mode.bin * mode.scale(width, height))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn names_map_onto_the_tables() {
        assert_eq!(spec_for("imx219").sensor, Sensor::Imx219);
        assert_eq!(spec_for("OV5647").sensor, Sensor::Ov5647);
        assert_eq!(spec_for("imx477").sensor, Sensor::Unknown);
        for spec in [&OV5647, &IMX219] {
            let numbers: Vec<u32> = spec.modes.iter().map(|m| m.number).collect();
            assert_eq!(numbers, [1, 2, 3, 4, 5, 6, 7]);
        }
    }

    #[test]
    fn the_widest_field_of_view_that_reaches_the_rate_is_picked() {
        let n = |s: &CameraSpec, w, h, fps| s.pick(w, h, fps).map(|m| m.number);
        // The reference design's 480x480 at 30 fps on the v2 is mode 4.
        assert_eq!(n(&IMX219, 480, 480, 30.0), Some(4));
        assert_eq!(n(&IMX219, 640, 480, 90.0), Some(6));
        assert_eq!(n(&IMX219, 640, 480, 40.0), Some(4));
        assert_eq!(n(&OV5647, 480, 480, 30.0), Some(4));
        assert_eq!(n(&OV5647, 640, 480, 60.0), Some(6));
        assert_eq!(n(&OV5647, 640, 480, 90.0), Some(7));
        assert_eq!(n(&OV5647, 1280, 720, 45.0), Some(5));
        assert_eq!(n(&OV5647, 640, 480, 91.0), None);
    }

    #[test]
    fn modes_and_rates_the_camera_cannot_do_are_refused() {
        assert!(OV5647.check(640, 480, 90.0, 7).is_ok());
        assert!(IMX219.check(640, 480, 90.0, 7).is_ok());
        let e = OV5647.check(640, 480, 30.0, 7).unwrap_err();
        assert!(e.contains("mode 7") && e.contains("30 fps"), "{e}");
        let e = IMX219.check(480, 480, 60.0, 4).unwrap_err();
        assert!(e.contains("IMX219") && e.contains("mode 4"), "{e}");
        assert!(IMX219.check(480, 480, 95.0, 0).is_err());
        assert!(IMX219.check(480, 480, f32::NAN, 0).is_err());
        assert!(IMX219
            .check(480, 480, 30.0, 8)
            .unwrap_err()
            .contains("no sensor mode 8"));
        assert!(CONSERVATIVE.check(480, 480, 30.0, 0).is_ok());
        assert!(CONSERVATIVE.check(480, 480, 60.0, 0).is_err());
        assert!(CONSERVATIVE.check(480, 480, 30.0, 4).is_err());
    }

    #[test]
    fn values_the_camera_cannot_do_are_clamped_to_what_it_does() {
        assert_eq!(OV5647.nearest(640, 480, 30.0, 7), (61.0, 7));
        assert_eq!(IMX219.nearest(480, 480, 60.0, 4), (40.0, 4));
        assert_eq!(CONSERVATIVE.nearest(480, 480, 90.0, 7), (30.0, 0));
        assert_eq!(IMX219.nearest(480, 480, 30.0, 0), (30.0, 0));
    }

    #[test]
    fn focal_lengths_follow_lens_pitch_binning_and_scale() {
        let f = |s: &CameraSpec, m, w, h| s.focal_px(s.mode(m).unwrap(), w, h).unwrap();
        // v2 mode 4 at 480x480: 3.04 mm / 1.12 um / 2 * 480/1232 = 528.8 px,
        // against the reference design's calibrated 531.97 (0.6 %).
        assert!((f(&IMX219, 4, 480, 480) - 528.76).abs() < 0.05);
        assert!((f(&IMX219, 7, 640, 480) - 1357.14).abs() < 0.05);
        // v1 mode 7: 3.6 mm / 1.4 um / 4.05 = 634.9 px at 640 wide.
        assert!((f(&OV5647, 7, 640, 480) - 634.92).abs() < 0.05);
        assert!((f(&OV5647, 4, 480, 480) - 634.92).abs() < 0.05);
        assert_eq!(CONSERVATIVE.focal_px(&IMX219.modes[3], 480, 480), None);
    }
}
