//! Rendering: one ray per output pixel through the distorted pinhole camera,
//! intersected with the ground plane, sampled with mip-mapped bilinear
//! filtering.

use super::camera::CameraModel;
use super::ground::{CellCache, Ground, LevelBlend};
use super::thread_cpu_seconds;
use super::trajectory::Pose;

/// Renders views of a [`Ground`] through a [`CameraModel`].
#[derive(Clone)]
pub struct Renderer {
    camera: CameraModel,
    width: u32,
    height: u32,
    rays: Vec<f32>,
    ground: Ground,
    cells: CellCache,
    threads: usize,
    worker_cpu_s: f64,
}

/// One pose's ray-casting parameters.
struct View {
    r: [[f32; 3]; 3],
    px: f32,
    py: f32,
    alt: f32,
    blend: LevelBlend,
}

/// Ground cells cached without reallocation: a 480×480 view sees ~200 at
/// 3 m, ~1500 at 10 m.
const CELLS_RESERVED: usize = 4096;

/// Smallest z component (in the world) of a ray that still meets the ground;
/// flatter rays show the texture mean (never reached by the trajectories).
const MIN_RAY_Z: f32 = 0.05;

impl std::fmt::Debug for Renderer {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Renderer")
            .field("camera", &self.camera)
            .field("size", &(self.width, self.height))
            .field("ground", &self.ground)
            .field("threads", &self.threads)
            .finish_non_exhaustive()
    }
}

impl Renderer {
    /// Precomputes the undistorted ray of every pixel.
    pub fn new(camera: CameraModel, width: u32, height: u32, ground: Ground) -> Self {
        let rays = camera.ray_table(width, height);
        Self {
            camera,
            width,
            height,
            rays,
            ground,
            cells: CellCache::with_capacity(CELLS_RESERVED),
            threads: 1,
            worker_cpu_s: 0.0,
        }
    }

    /// The camera model.
    pub fn camera(&self) -> &CameraModel {
        &self.camera
    }

    /// Ray-casts the view from `pose` into `out` (`width*height`, row-major,
    /// brightness 0..255).
    pub fn cast_view(&mut self, pose: &Pose, out: &mut [f32]) {
        let r = pose.rotation().map(|row| row.map(|v| v as f32));
        self.prepare_cells(pose, &r);
        // Footprint of one pixel on the ground, in texels, along the optical axis.
        let range = pose.altitude / (r[2][2] as f64).max(MIN_RAY_Z as f64);
        let texels_per_pixel = range / (self.camera.fx * self.ground.texel_m());
        let view = View {
            r,
            px: pose.x as f32,
            py: pose.y as f32,
            alt: pose.altitude as f32,
            blend: self.ground.level_blend(texels_per_pixel),
        };
        if self.threads <= 1 {
            self.cast(&view, &self.rays, out);
        } else {
            self.worker_cpu_s += self.cast_parallel(&view, out);
        }
    }

    /// [`cast`](Self::cast) with the rows split evenly between `threads`
    /// scoped threads; returns their CPU time.
    fn cast_parallel(&self, view: &View, out: &mut [f32]) -> f64 {
        let rows_per_thread = (self.height as usize).div_ceil(self.threads);
        let chunk = rows_per_thread * self.width as usize;
        std::thread::scope(|scope| {
            let workers: Vec<_> = out
                .chunks_mut(chunk)
                .zip(self.rays.chunks(2 * chunk))
                .map(|(out, rays)| {
                    scope.spawn(move || {
                        let start = thread_cpu_seconds();
                        self.cast(view, rays, out);
                        thread_cpu_seconds() - start
                    })
                })
                .collect();
            workers
                .into_iter()
                .map(|w| {
                    w.join()
                        .unwrap_or_else(|panic| std::panic::resume_unwind(panic))
                })
                .sum()
        })
    }

    /// CPU time spent so far by ray-casting worker threads, s.
    pub fn worker_cpu_s(&self) -> f64 {
        self.worker_cpu_s
    }

    /// Ray-casts the pixels whose rays are `rays` into `out`.
    fn cast(&self, view: &View, rays: &[f32], out: &mut [f32]) {
        let (r, mean) = (&view.r, self.ground.mean());
        for (out, ray) in out.iter_mut().zip(rays.chunks_exact(2)) {
            let (xn, yn) = (ray[0], ray[1]);
            let dz = r[2][0] * xn + r[2][1] * yn + r[2][2];
            let value = if dz < MIN_RAY_Z {
                mean
            } else {
                let t = view.alt / dz;
                let gx = view.px + t * (r[0][0] * xn + r[0][1] * yn + r[0][2]);
                let gy = view.py + t * (r[1][0] * xn + r[1][1] * yn + r[1][2]);
                self.ground.sample(&self.cells, gx, gy, view.blend)
            };
            *out = value;
        }
    }

    /// Spreads ray casting over `threads` threads (1: the calling thread
    /// only, the default). With more, each frame spawns scoped threads, so
    /// it allocates: meant for offline simulation.
    pub fn set_threads(&mut self, threads: usize) {
        self.threads = threads.max(1);
    }

    /// Renders the view from `pose` into `frame` (8-bit gray), using `acc`
    /// as scratch (both `width*height`).
    pub fn render(&mut self, pose: &Pose, acc: &mut [f32], frame: &mut [u8]) {
        self.cast_view(pose, acc);
        for (f, a) in frame.iter_mut().zip(acc.iter()) {
            *f = to_gray(*a);
        }
    }

    /// Renders a motion-blurred view: the exposure's central pose `centre`
    /// is ray-cast into `sharp`, and `out` is the average of that image as
    /// seen from each of `poses` (the sub-frame poses over the exposure),
    /// each obtained by warping `sharp` with the affine map that takes the
    /// sub-frame view to the central one. The sub-frame motion is a few
    /// pixels, so the affine approximation of the plane-induced warp is
    /// exact to well under a pixel, at a fraction of the ray-casting cost.
    pub fn render_blurred(
        &mut self,
        centre: &Pose,
        poses: &[Pose],
        sharp: &mut [f32],
        out: &mut [f32],
    ) {
        self.cast_view(centre, sharp);
        if poses.len() <= 1 {
            out.copy_from_slice(sharp);
            return;
        }
        out.fill(0.0);
        let weight = 1.0 / poses.len() as f32;
        for pose in poses {
            if pose == centre {
                out.iter_mut()
                    .zip(sharp.iter())
                    .for_each(|(o, s)| *o += weight * s);
            } else {
                let warp = self.subframe_warp(centre, pose);
                self.add_warped(sharp, warp, weight, out);
            }
        }
    }

    /// Adds `weight` × `image` resampled through the affine `warp` to `out`.
    fn add_warped(&self, image: &[f32], warp: [f32; 6], weight: f32, out: &mut [f32]) {
        let [a, b, c, d, e, f] = warp;
        let (w, h) = (self.width as usize, self.height as usize);
        for (v, row) in out.chunks_exact_mut(w).enumerate() {
            let v = v as f32;
            for (u, o) in row.iter_mut().enumerate() {
                let u = u as f32;
                *o += weight * bilinear(image, w, h, a * u + b * v + c, d * u + e * v + f);
            }
        }
    }

    /// Affine map `[a, b, c, d, e, f]` with (u', v') = (a u + b v + c, d u +
    /// e v + f): where the ground seen at pixel (u, v) from `other` appears
    /// in the view from `centre`. Fitted on three pixels.
    fn subframe_warp(&self, centre: &Pose, other: &Pose) -> [f32; 6] {
        let cam = &self.camera;
        let step = self.width as f64 / 4.0;
        let pixels = [
            (cam.cx, cam.cy),
            (cam.cx + step, cam.cy),
            (cam.cx, cam.cy + step),
        ];
        let mapped = pixels.map(|(u, v)| {
            let (xn, yn) = cam.undistort_pixel(u, v);
            let g = ground_point(other, xn, yn);
            view_pixel(cam, centre, g).unwrap_or((u, v))
        });
        let (p0, p1, p2) = (mapped[0], mapped[1], mapped[2]);
        let a = (p1.0 - p0.0) / step;
        let d = (p1.1 - p0.1) / step;
        let b = (p2.0 - p0.0) / step;
        let e = (p2.1 - p0.1) / step;
        let c = p0.0 - a * pixels[0].0 - b * pixels[0].1;
        let f = p0.1 - d * pixels[0].0 - e * pixels[0].1;
        [a, b, c, d, e, f].map(|v| v as f32)
    }

    /// Caches the cell mappings of the ground area inside the view: the
    /// bounding box of the rays through the image border.
    fn prepare_cells(&mut self, pose: &Pose, r: &[[f32; 3]; 3]) {
        let (w, h) = (self.width as usize, self.height as usize);
        let (px, py, alt) = (pose.x as f32, pose.y as f32, pose.altitude as f32);
        // Rays that miss the ground are limited to 20 altitudes away.
        let reach = 20.0 * alt;
        let (mut x0, mut y0, mut x1, mut y1) = (px, py, px, py);
        let border = (0..w)
            .step_by(8)
            .flat_map(|u| [u, (h - 1) * w + u])
            .chain((0..h).step_by(8).flat_map(|v| [v * w, v * w + w - 1]));
        for pixel in border {
            let (xn, yn) = (self.rays[2 * pixel], self.rays[2 * pixel + 1]);
            let dz = (r[2][0] * xn + r[2][1] * yn + r[2][2]).max(alt / reach);
            let t = alt / dz;
            let gx = px + t * (r[0][0] * xn + r[0][1] * yn + r[0][2]);
            let gy = py + t * (r[1][0] * xn + r[1][1] * yn + r[1][2]);
            (x0, x1, y0, y1) = (x0.min(gx), x1.max(gx), y0.min(gy), y1.max(gy));
        }
        self.ground.prepare(x0, y0, x1, y1, &mut self.cells);
    }

    /// Frame width in pixels.
    pub fn width(&self) -> u32 {
        self.width
    }

    /// Frame height in pixels.
    pub fn height(&self) -> u32 {
        self.height
    }
}

/// Where the ray of ideal normalised coordinates (xn, yn) from `pose` meets
/// the ground (world x, y), or the camera's nadir if it does not.
pub fn ground_point(pose: &Pose, xn: f64, yn: f64) -> [f64; 2] {
    let r = pose.rotation();
    let dz = r[2][0] * xn + r[2][1] * yn + r[2][2];
    if dz < MIN_RAY_Z as f64 {
        return [pose.x, pose.y];
    }
    let t = pose.altitude / dz;
    [
        pose.x + t * (r[0][0] * xn + r[0][1] * yn + r[0][2]),
        pose.y + t * (r[1][0] * xn + r[1][1] * yn + r[1][2]),
    ]
}

/// The raw (distorted) pixel at which the ground point `g` appears from
/// `pose`, or `None` if it is behind the camera.
pub fn view_pixel(camera: &CameraModel, pose: &Pose, g: [f64; 2]) -> Option<(f64, f64)> {
    let r = pose.rotation();
    let d = [g[0] - pose.x, g[1] - pose.y, pose.altitude];
    // Sensor coordinates: R^T d.
    let p: [f64; 3] = [0, 1, 2].map(|i| r[0][i] * d[0] + r[1][i] * d[1] + r[2][i] * d[2]);
    if p[2] <= 1e-6 {
        return None;
    }
    Some(camera.project(p[0] / p[2], p[1] / p[2]))
}

/// Sun glints: bright specular spots fixed in the image. A reflection of
/// the sun on wet or glossy ground stays where the geometry of sun, ground
/// and camera puts it, so it moves with the camera, against the texture.
/// Two spots, drawn from the seed: centres in the middle 60 % of the frame,
/// core σ 10–25 px (at 480 px width) saturating the sensor (peak +300 gray
/// levels), each within a halo three times as wide (+40).
#[derive(Clone, Debug, PartialEq)]
pub struct Glints {
    /// Brightness added to each pixel, row-major.
    added: Vec<f32>,
}

/// Number of glint spots.
const GLINTS: usize = 2;

impl Glints {
    /// The glints of a `width`×`height` frame for `seed`.
    pub fn new(width: u32, height: u32, seed: u64) -> Self {
        let (w, h) = (width as usize, height as usize);
        let scale = width as f64 / 480.0;
        let mut rng = super::rng::Rng::substream(seed, 90);
        let spots: Vec<[f64; 3]> = (0..GLINTS)
            .map(|_| {
                let cx = rng.range(0.2, 0.8) * width as f64;
                let cy = rng.range(0.2, 0.8) * height as f64;
                [cx, cy, rng.range(10.0, 25.0) * scale]
            })
            .collect();
        let added = (0..w * h)
            .map(|i| {
                let (u, v) = ((i % w) as f64, (i / w) as f64);
                spots.iter().map(|&s| spot(u, v, s)).sum::<f64>() as f32
            })
            .collect();
        Self { added }
    }

    /// Adds the glints to `image` (the frame's size).
    pub fn add_to(&self, image: &mut [f32]) {
        image.iter_mut().zip(&self.added).for_each(|(p, a)| *p += a);
    }
}

/// Brightness a spot `[cx, cy, σ]` adds at pixel (u, v).
fn spot(u: f64, v: f64, [cx, cy, sigma]: [f64; 3]) -> f64 {
    let r2 = (u - cx).powi(2) + (v - cy).powi(2);
    let core = 300.0 * (-r2 / (2.0 * sigma * sigma)).exp();
    let halo = 40.0 * (-r2 / (18.0 * sigma * sigma)).exp();
    core + halo
}

/// Bilinear sample of a `w`×`h` image at (u, v), clamped to the edges.
#[inline]
fn bilinear(image: &[f32], w: usize, h: usize, u: f32, v: f32) -> f32 {
    let u = u.clamp(0.0, (w - 1) as f32);
    let v = v.clamp(0.0, (h - 1) as f32);
    let (u0, v0) = (u as i32 as usize, v as i32 as usize);
    let (u1, v1) = ((u0 + 1).min(w - 1), (v0 + 1).min(h - 1));
    let (fu, fv) = (u - u0 as f32, v - v0 as f32);
    let top = image[v0 * w + u0] + (image[v0 * w + u1] - image[v0 * w + u0]) * fu;
    let bottom = image[v1 * w + u0] + (image[v1 * w + u1] - image[v1 * w + u0]) * fu;
    top + (bottom - top) * fv
}

/// Rounds a brightness to 8 bits, saturating (without a libm call).
#[inline]
pub fn to_gray(value: f32) -> u8 {
    (value.clamp(0.0, 255.0) + 0.5) as u8
}
