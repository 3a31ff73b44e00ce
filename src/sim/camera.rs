//! The simulated camera: pinhole intrinsics with OpenCV's 5-coefficient
//! radial/tangential distortion model.

/// Pinhole intrinsics (pixels) and OpenCV distortion `[k1, k2, p1, p2, k3]`.
///
/// Pixel coordinates have their origin at the centre of the top-left pixel,
/// x right, y down.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct CameraModel {
    /// Focal length along x, pixels.
    pub fx: f64,
    /// Focal length along y, pixels.
    pub fy: f64,
    /// Principal point x, pixels.
    pub cx: f64,
    /// Principal point y, pixels.
    pub cy: f64,
    /// OpenCV distortion coefficients `[k1, k2, p1, p2, k3]`.
    pub distortion: [f64; 5],
}

/// Default distortion for the camera v2 lens at 480×480: a mild radial term
/// (k1 = 0.05, k2 = −0.01, points pushed outwards) and a small decentring
/// term (p1 = 0.0004, p2 = −0.0003). The stock lens is nearly rectilinear;
/// these values are a realistic small distortion, not a calibration. At the
/// image corner they move a point by about 6 px.
pub const DEFAULT_DISTORTION: [f64; 5] = [0.05, -0.01, 0.0004, -0.0003, 0.0];

impl CameraModel {
    /// Camera v2 (IMX219, sensor mode 4) intrinsics scaled to `width`×`height`
    /// from the calibration at 480×480 (fx 531.97, fy 531.90, centre 239.5).
    pub fn camera_v2(width: u32, height: u32) -> Self {
        let scale = width as f64 / 480.0;
        Self {
            fx: 531.97 * scale,
            fy: 531.90 * scale,
            cx: (width as f64 - 1.0) / 2.0,
            cy: (height as f64 - 1.0) / 2.0,
            distortion: DEFAULT_DISTORTION,
        }
    }

    /// Applies the distortion to ideal normalised coordinates.
    pub fn distort_normalized(&self, x: f64, y: f64) -> (f64, f64) {
        let [k1, k2, p1, p2, k3] = self.distortion;
        let r2 = x * x + y * y;
        let radial = 1.0 + r2 * (k1 + r2 * (k2 + r2 * k3));
        let xd = x * radial + 2.0 * p1 * x * y + p2 * (r2 + 2.0 * x * x);
        let yd = y * radial + p1 * (r2 + 2.0 * y * y) + 2.0 * p2 * x * y;
        (xd, yd)
    }

    /// Projects ideal normalised coordinates to raw (distorted) pixels.
    pub fn project(&self, x: f64, y: f64) -> (f64, f64) {
        let (xd, yd) = self.distort_normalized(x, y);
        (self.fx * xd + self.cx, self.fy * yd + self.cy)
    }

    /// Raw pixel → ideal normalised coordinates (Newton iterations on the
    /// distortion model; converges to < 1e-9 px for this lens).
    pub fn undistort_pixel(&self, u: f64, v: f64) -> (f64, f64) {
        let xd = (u - self.cx) / self.fx;
        let yd = (v - self.cy) / self.fy;
        let (mut x, mut y) = (xd, yd);
        for _ in 0..20 {
            let (fx, fy) = self.distort_normalized(x, y);
            let (ex, ey) = (fx - xd, fy - yd);
            if ex.abs() < 1e-12 && ey.abs() < 1e-12 {
                break;
            }
            // Numerical Jacobian of the distortion map.
            let h = 1e-7;
            let (ax, ay) = self.distort_normalized(x + h, y);
            let (bx, by) = self.distort_normalized(x, y + h);
            let (j11, j21) = ((ax - fx) / h, (ay - fy) / h);
            let (j12, j22) = ((bx - fx) / h, (by - fy) / h);
            let det = j11 * j22 - j12 * j21;
            if det.abs() < 1e-12 {
                break;
            }
            x -= (j22 * ex - j12 * ey) / det;
            y -= (-j21 * ex + j11 * ey) / det;
        }
        (x, y)
    }

    /// Ideal normalised coordinates of every pixel centre, row-major,
    /// interleaved `[x0, y0, x1, y1, ...]` (the renderer's ray table).
    pub fn ray_table(&self, width: u32, height: u32) -> Vec<f32> {
        let mut table = Vec::with_capacity(width as usize * height as usize * 2);
        for v in 0..height {
            for u in 0..width {
                let (x, y) = self.undistort_pixel(u as f64, v as f64);
                table.push(x as f32);
                table.push(y as f32);
            }
        }
        table
    }
}
