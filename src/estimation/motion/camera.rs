//! Pinhole camera with OpenCV's 5-coefficient distortion model.
//!
//! Raw image pixels (origin at the top-left pixel's centre, x right, y down)
//! map to *normalized* ideal coordinates `(X/Z, Y/Z)` of the ray in the
//! camera frame (z along the optical axis).

/// Pinhole intrinsics in pixels.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Intrinsics {
    /// Focal length along x (px).
    pub fx: f32,
    /// Focal length along y (px).
    pub fy: f32,
    /// Principal point x (px).
    pub cx: f32,
    /// Principal point y (px).
    pub cy: f32,
}

/// OpenCV distortion coefficients `(k1, k2, p1, p2, k3)`: radial k1, k2, k3,
/// tangential p1, p2, on normalized coordinates.
pub type Distortion = [f32; 5];

/// Width and height of the reference calibration of the camera v2 (IMX219).
pub const CAMERA_V2_SIZE: u32 = 480;

/// Camera model: intrinsics and distortion.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct CameraModel {
    /// Pinhole intrinsics.
    pub intrinsics: Intrinsics,
    /// Distortion coefficients.
    pub distortion: Distortion,
}

/// Fixed-point iterations of the undistortion (stops earlier on convergence).
const UNDISTORT_ITERATIONS: usize = 20;
/// Convergence tolerance of the undistortion in normalized units.
const UNDISTORT_TOLERANCE: f32 = 1e-7;

impl Default for CameraModel {
    fn default() -> Self {
        Self::camera_v2(CAMERA_V2_SIZE, CAMERA_V2_SIZE)
    }
}

impl CameraModel {
    /// Camera v2 calibrated at 480×480 (fx 531.97, fy 531.90, principal
    /// point at the centre), scaled to `width`×`height` of the same field of
    /// view. Distortion is left at zero; datasets and configuration files
    /// carry the calibrated coefficients.
    pub fn camera_v2(width: u32, height: u32) -> Self {
        let sx = width as f32 / CAMERA_V2_SIZE as f32;
        let sy = height as f32 / CAMERA_V2_SIZE as f32;
        Self {
            intrinsics: Intrinsics {
                fx: 531.97 * sx,
                fy: 531.90 * sy,
                cx: (width as f32 - 1.0) * 0.5,
                cy: (height as f32 - 1.0) * 0.5,
            },
            distortion: [0.0; 5],
        }
    }

    /// Mean focal length (px): the scale between normalized and pixel units.
    pub fn focal(&self) -> f32 {
        0.5 * (self.intrinsics.fx + self.intrinsics.fy)
    }

    /// Applies the distortion to normalized ideal coordinates.
    pub fn distort_normalized(&self, p: [f32; 2]) -> [f32; 2] {
        let [k1, k2, p1, p2, k3] = self.distortion;
        let [x, y] = p;
        let r2 = x * x + y * y;
        let radial = 1.0 + r2 * (k1 + r2 * (k2 + r2 * k3));
        [
            x * radial + 2.0 * p1 * x * y + p2 * (r2 + 2.0 * x * x),
            y * radial + p1 * (r2 + 2.0 * y * y) + 2.0 * p2 * x * y,
        ]
    }

    /// Projects normalized ideal coordinates to raw (distorted) pixels.
    pub fn project(&self, p: [f32; 2]) -> [f32; 2] {
        let [xd, yd] = self.distort_normalized(p);
        let k = &self.intrinsics;
        [k.fx * xd + k.cx, k.fy * yd + k.cy]
    }

    /// Raw pixel → normalized ideal coordinates (iterative inversion of the
    /// distortion, as OpenCV's `undistortPoints`).
    pub fn undistort(&self, pixel: [f32; 2]) -> [f32; 2] {
        let k = &self.intrinsics;
        let xd = (pixel[0] - k.cx) / k.fx;
        let yd = (pixel[1] - k.cy) / k.fy;
        if self.distortion == [0.0; 5] {
            return [xd, yd];
        }
        let [k1, k2, p1, p2, k3] = self.distortion;
        let (mut x, mut y) = (xd, yd);
        for _ in 0..UNDISTORT_ITERATIONS {
            let r2 = x * x + y * y;
            let radial = 1.0 + r2 * (k1 + r2 * (k2 + r2 * k3));
            let dx = 2.0 * p1 * x * y + p2 * (r2 + 2.0 * x * x);
            let dy = p1 * (r2 + 2.0 * y * y) + 2.0 * p2 * x * y;
            let nx = (xd - dx) / radial;
            let ny = (yd - dy) / radial;
            let step = libm::fabsf(nx - x) + libm::fabsf(ny - y);
            x = nx;
            y = ny;
            if step < UNDISTORT_TOLERANCE {
                break;
            }
        }
        [x, y]
    }
}

/// Node spacing of the [`UndistortMap`] (px).
pub const MAP_STEP: f32 = 8.0;
/// Margin around the frame the map covers (px): matches of CME vectors may
/// lie up to 64 px outside.
pub const MAP_MARGIN: f32 = 64.0;
/// Largest number of map nodes (1280×720 with margins at 8 px spacing).
pub const MAP_CAPACITY: usize = 19_200;

/// Precomputed undistortion on a regular pixel grid, interpolated
/// bilinearly: a few multiplications per point instead of an iteration.
/// With the lens distortion of small camera modules the interpolation error
/// stays in the thousandths of a pixel. Points outside the grid fall back
/// to [`CameraModel::undistort`].
#[derive(Clone, Debug)]
pub struct UndistortMap {
    camera: CameraModel,
    size: (u32, u32),
    cols: usize,
    rows: usize,
    nodes: heapless::Vec<[f32; 2], MAP_CAPACITY>,
}

impl UndistortMap {
    /// An empty map for `camera` (built on the first [`UndistortMap::prepare`]).
    pub fn new(camera: CameraModel) -> Self {
        Self {
            camera,
            size: (0, 0),
            cols: 0,
            rows: 0,
            nodes: heapless::Vec::new(),
        }
    }

    /// Builds the map for `width`×`height` frames unless it already has
    /// that size; `true` when it was (re)built. Frames too large for the
    /// capacity leave the map empty.
    pub fn prepare(&mut self, width: u32, height: u32) -> bool {
        if self.size == (width, height) {
            return false;
        }
        self.size = (width, height);
        self.nodes.clear();
        let span = |n: u32| ((n as f32 + 2.0 * MAP_MARGIN) / MAP_STEP) as usize + 2;
        let (cols, rows) = (span(width), span(height));
        if cols * rows > MAP_CAPACITY {
            (self.cols, self.rows) = (0, 0);
            return true;
        }
        (self.cols, self.rows) = (cols, rows);
        for r in 0..rows {
            for c in 0..cols {
                let pixel = [
                    c as f32 * MAP_STEP - MAP_MARGIN,
                    r as f32 * MAP_STEP - MAP_MARGIN,
                ];
                let _ = self.nodes.push(self.camera.undistort(pixel));
            }
        }
        true
    }

    /// Raw pixel → normalized ideal coordinates.
    pub fn undistort(&self, pixel: [f32; 2]) -> [f32; 2] {
        let gx = (pixel[0] + MAP_MARGIN) * (1.0 / MAP_STEP);
        let gy = (pixel[1] + MAP_MARGIN) * (1.0 / MAP_STEP);
        let inside = gx >= 0.0
            && gy >= 0.0
            && gx < (self.cols as f32 - 1.0)
            && gy < (self.rows as f32 - 1.0);
        if !inside {
            return self.camera.undistort(pixel);
        }
        let (c, r) = (gx as usize, gy as usize);
        let (fx, fy) = (gx - c as f32, gy - r as f32);
        let at = r * self.cols + c;
        let (n00, n01) = (self.nodes[at], self.nodes[at + 1]);
        let (n10, n11) = (self.nodes[at + self.cols], self.nodes[at + self.cols + 1]);
        let lerp = |a: f32, b: f32, t: f32| a + (b - a) * t;
        [
            lerp(lerp(n00[0], n01[0], fx), lerp(n10[0], n11[0], fx), fy),
            lerp(lerp(n00[1], n01[1], fx), lerp(n10[1], n11[1], fx), fy),
        ]
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn distorted() -> CameraModel {
        CameraModel {
            distortion: [0.12, -0.25, 0.001, -0.0015, 0.08],
            ..CameraModel::default()
        }
    }

    #[test]
    fn default_is_camera_v2_at_480() {
        let k = CameraModel::default().intrinsics;
        assert_eq!((k.fx, k.fy, k.cx, k.cy), (531.97, 531.90, 239.5, 239.5));
    }

    #[test]
    fn scaling_keeps_the_field_of_view() {
        let big = CameraModel::camera_v2(960, 960);
        assert!((big.intrinsics.fx - 2.0 * 531.97).abs() < 1e-3);
        assert_eq!(big.intrinsics.cx, 479.5);
        // A corner pixel sees the same ray at both sizes.
        let small = CameraModel::default().undistort([0.0, 0.0]);
        let large = big.undistort([0.5, 0.5]);
        assert!((small[0] - large[0]).abs() < 1e-4 && (small[1] - large[1]).abs() < 1e-4);
    }

    #[test]
    fn undistortion_inverts_distortion_over_the_frame() {
        let cam = distorted();
        for row in 0..=12 {
            for col in 0..=12 {
                let pixel = [col as f32 * 40.0, row as f32 * 40.0];
                let ideal = cam.undistort(pixel);
                let back = cam.project(ideal);
                let err = (back[0] - pixel[0]).hypot(back[1] - pixel[1]);
                assert!(err < 2e-3, "pixel {pixel:?} came back as {back:?}");
            }
        }
    }

    #[test]
    fn map_matches_the_exact_undistortion() {
        for cam in [distorted(), CameraModel::default()] {
            let mut map = UndistortMap::new(cam);
            map.prepare(480, 480);
            let f = cam.focal();
            let mut worst = 0.0f32;
            // Inside, in the margin (CME matches) and beyond it (fallback).
            for i in -25..=70 {
                for j in -25..=70 {
                    let pixel = [i as f32 * 7.3 - 3.1, j as f32 * 7.1 + 0.4];
                    let (a, b) = (map.undistort(pixel), cam.undistort(pixel));
                    worst = worst.max((a[0] - b[0]).hypot(a[1] - b[1]) * f);
                }
            }
            assert!(worst < 0.02, "worst map error {worst} px");
        }
    }

    #[test]
    fn map_too_large_falls_back_to_exact() {
        let cam = distorted();
        let mut map = UndistortMap::new(cam);
        map.prepare(4000, 3000);
        assert_eq!(map.undistort([100.0, 200.0]), cam.undistort([100.0, 200.0]));
    }

    #[test]
    fn distortion_moves_corners_and_not_the_centre() {
        let cam = distorted();
        let centre = cam.undistort([239.5, 239.5]);
        assert!(centre[0].abs() < 1e-6 && centre[1].abs() < 1e-6);
        // Positive k1 pushes image points outwards: the ideal ray is closer in.
        let corner = cam.undistort([479.0, 479.0]);
        let pinhole = CameraModel::default().undistort([479.0, 479.0]);
        assert!(corner[0] < pinhole[0] && corner[1] < pinhole[1]);
    }
}
