//! The simulated rig: textured ground, trajectories, camera/gyro/sonar
//! models, CME emulator, ground truth.
//!
//! A [`Scenario`] names what to simulate; a [`Rig`] steps through it one
//! camera frame at a time, producing the frame, its VideoCore CME buffer,
//! the gyro and sonar samples since the previous frame, and the ground
//! truth — deterministically for a seed. Frames are produced without
//! allocation (single-threaded rendering, views up to ~15 m altitude), so
//! the daemon can run a rig in real time.

pub mod camera;
pub mod chips;
pub mod cme;
pub mod ground;
pub mod render;
pub mod rng;
pub mod sensors;
pub mod source;
pub mod texture;
pub mod trajectory;

pub use crate::dataset::TruthRow;
use crate::dataset::{self, Meta};
pub use camera::CameraModel;
pub use cme::{CmeEmulator, CmeFaults};
pub use sensors::{NoiseLevel, NoiseParams};
pub use texture::TextureSpec;
pub use trajectory::{Pose, Trajectory};

use crate::estimation::time::Micros;
use crate::estimation::{GyroSample, RangeSample};
use ground::Ground;
use render::Renderer;
use rng::Rng;
use sensors::{GyroModel, SonarModel, GYRO_PERIOD_US, SONAR_PERIOD_US};
use texture::Texture;
use trajectory::{body_rate, Path};

/// Timestamp of the first frame, µs.
pub const FIRST_FRAME_US: Micros = 1_000_000;
/// Ground scale of the textures: metres per texel (1 mm: at 0.46 m one
/// image pixel covers ~0.9 texel).
pub const TEXEL_M: f64 = 0.001;

/// Default still period at the start of a run, s.
pub const DEFAULT_REST_S: f32 = 2.0;
/// Longest still period accepted, s.
pub const MAX_REST_S: f32 = 60.0;

/// What to simulate.
#[derive(Clone, Debug, PartialEq)]
pub struct Scenario {
    /// The motion of the rig.
    pub trajectory: Trajectory,
    /// The ground texture.
    pub texture: TextureSpec,
    /// Overrides the trajectory's nominal altitude, m.
    pub altitude_m: Option<f32>,
    /// Frame rate, Hz.
    pub fps: f32,
    /// Length of the run, s (the still period included).
    pub duration_s: f32,
    /// Still period at the start, s: the rig stands still (no jitter, zero
    /// body rate) for this long after the first frame before it moves, as a
    /// vehicle does after power-on. 0 starts moving at once.
    pub rest_s: f32,
    /// Sensor imperfection.
    pub noise: NoiseLevel,
    /// Seed of every random choice.
    pub seed: u64,
    /// Frame width, pixels.
    pub width: u32,
    /// Frame height, pixels.
    pub height: u32,
    /// Sun glints: bright spots fixed in the image ([`render::Glints`]).
    pub glint: bool,
}

impl Default for Scenario {
    /// Squares on grass, 480×480 at 30 fps for 60 s (the first 2 s still),
    /// nominal noise, seed 1.
    fn default() -> Self {
        Self {
            trajectory: Trajectory::Squares,
            texture: TextureSpec::Name("grass".into()),
            altitude_m: None,
            fps: 30.0,
            duration_s: 60.0,
            rest_s: DEFAULT_REST_S,
            noise: NoiseLevel::Nominal,
            seed: 1,
            width: 480,
            height: 480,
            glint: false,
        }
    }
}

impl Scenario {
    /// Number of frames the run produces.
    pub fn frames(&self) -> u32 {
        ((self.duration_s as f64 * self.fps as f64).round() as u32).max(1)
    }

    /// Timestamp of frame `index`, µs.
    pub fn frame_time(&self, index: u32) -> Micros {
        FIRST_FRAME_US + (index as f64 * 1e6 / self.fps as f64).round() as Micros
    }

    fn validate(&self) -> Result<(), SimError> {
        let bad = |what: String| Err(SimError::Scenario(what));
        if !(32..=1920).contains(&self.width) || !(32..=1088).contains(&self.height) {
            return bad(format!(
                "frame size {}×{} outside 32×32..1920×1088",
                self.width, self.height
            ));
        }
        if !(self.fps.is_finite() && self.fps >= 1.0 && self.fps <= 240.0) {
            return bad(format!("fps {} outside 1..240", self.fps));
        }
        if !(self.duration_s.is_finite() && self.duration_s > 0.0 && self.duration_s <= 86_400.0) {
            return bad(format!("duration {} s outside (0, 86400]", self.duration_s));
        }
        if !(self.rest_s.is_finite() && (0.0..=MAX_REST_S).contains(&self.rest_s)) {
            return bad(format!("rest {} s outside 0..{MAX_REST_S}", self.rest_s));
        }
        if let Some(a) = self.altitude_m {
            if !(a.is_finite() && (0.05..=50.0).contains(&a)) {
                return bad(format!("altitude {a} m outside 0.05..50"));
            }
        }
        Ok(())
    }
}

/// Why a rig could not be built.
#[derive(Debug, Clone, PartialEq)]
pub enum SimError {
    /// The texture could not be found or read.
    Texture(String),
    /// A scenario parameter is out of range.
    Scenario(String),
}

impl std::fmt::Display for SimError {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            Self::Texture(m) => write!(f, "texture: {m}"),
            Self::Scenario(m) => write!(f, "scenario: {m}"),
        }
    }
}

impl std::error::Error for SimError {}

/// One step of the rig: a frame as a dataset records it.
pub type SimStep<'a> = crate::dataset::FrameRecord<'a>;

/// The simulated sensor rig, stepping through a [`Scenario`] frame by frame.
pub struct Rig {
    scenario: Scenario,
    params: NoiseParams,
    path: Path,
    renderer: Renderer,
    glints: Option<render::Glints>,
    cme: CmeEmulator,
    gyro: GyroModel,
    sonar: SonarModel,
    image_rng: Rng,
    start: Pose,
    index: u32,
    next_gyro_us: Micros,
    next_sonar_us: Micros,
    blurred: Vec<f32>,
    sharp: Vec<f32>,
    frame: Vec<u8>,
    cme_buffer: Vec<u8>,
    gyro_buffer: Vec<GyroSample>,
    range_buffer: Vec<RangeSample>,
    timing: StepTiming,
}

/// Cumulative CPU time per stage (of the stepping thread and, for
/// rendering, its worker threads).
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct StepTiming {
    /// Frames produced.
    pub frames: u32,
    /// Rendering (ray casting, blur, noise), s.
    pub render_s: f64,
    /// CME emulation, s.
    pub cme_s: f64,
}

/// CPU time of the calling thread, s (0 where the clock is unavailable).
pub fn thread_cpu_seconds() -> f64 {
    use nix::time::{clock_gettime, ClockId};
    clock_gettime(ClockId::CLOCK_THREAD_CPUTIME_ID)
        .map(|t| t.tv_sec() as f64 + t.tv_nsec() as f64 * 1e-9)
        .unwrap_or(0.0)
}

/// Most sub-frame poses averaged for motion blur.
const MAX_SUBFRAMES: usize = 8;

/// Half-step of the central differences for velocities and rates, s.
const DIFF_STEP_S: f64 = 2.5e-4;

impl std::fmt::Debug for Rig {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Rig")
            .field("scenario", &self.scenario)
            .field("next_frame", &self.index)
            .field("renderer", &self.renderer)
            .field("timing", &self.timing)
            .finish_non_exhaustive()
    }
}

impl Rig {
    /// The metadata of a dataset recorded from this rig (frame count from
    /// its scenario).
    pub fn dataset_meta(&self) -> Meta {
        let s = self.scenario();
        let camera = self.intrinsics();
        Meta {
            format_version: dataset::FORMAT_VERSION,
            width: s.width,
            height: s.height,
            fps: s.fps,
            frames: s.frames(),
            intrinsics: dataset::Intrinsics {
                fx: camera.fx,
                fy: camera.fy,
                cx: camera.cx,
                cy: camera.cy,
            },
            distortion: camera.distortion,
            live: false,
            scenario: Some(dataset::ScenarioMeta {
                trajectory: s.trajectory.name().to_string(),
                texture: s.texture.to_string(),
                altitude_m: s
                    .altitude_m
                    .unwrap_or(s.trajectory.nominal_altitude() as f32),
                noise: s.noise.name().to_string(),
                seed: s.seed,
                duration_s: s.duration_s,
                rest_s: s.rest_s,
                glint: s.glint,
            }),
        }
    }

    /// Loads the texture, draws the trajectory and sensor errors from the
    /// seed and allocates every buffer.
    pub fn new(scenario: &Scenario) -> Result<Rig, SimError> {
        scenario.validate()?;
        let (w, h) = (scenario.width, scenario.height);
        let texture = Texture::load(&scenario.texture, scenario.seed)?;
        let ground = Ground::new(texture, TEXEL_M, rng::hash3(scenario.seed, 4, 0));
        let renderer = Renderer::new(CameraModel::camera_v2(w, h), w, h, ground);
        let params = scenario.noise.params();
        let path = Path::new(
            scenario.trajectory,
            scenario.altitude_m.map(f64::from),
            scenario.seed,
            scenario.duration_s as f64,
        )
        .with_rest(scenario.rest_s as f64);
        let mut phase = Rng::substream(scenario.seed, 5);
        let gyro_phase = (phase.uniform() * GYRO_PERIOD_US as f64) as Micros;
        let sonar_phase = (phase.uniform() * SONAR_PERIOD_US as f64) as Micros;
        let pixels = (w * h) as usize;
        // Capacities cover the longest frame interval, so stepping never allocates.
        let interval_us = 1e6 / scenario.fps as f64 + 1.0;
        let gyro_per_frame = (interval_us / GYRO_PERIOD_US as f64).ceil() as usize + 9;
        let range_per_frame = (interval_us / SONAR_PERIOD_US as f64).ceil() as usize + 2;
        let cme = CmeEmulator::new(w, h).with_faults(params.cme_faults, scenario.seed);
        Ok(Rig {
            params,
            start: path.pose(0.0),
            path,
            renderer,
            glints: scenario
                .glint
                .then(|| render::Glints::new(w, h, scenario.seed)),
            cme_buffer: vec![0; cme.frame_bytes()],
            cme,
            gyro: GyroModel::new(&params, scenario.seed),
            sonar: SonarModel::new(&params, scenario.seed),
            image_rng: Rng::substream(scenario.seed, 6),
            index: 0,
            next_gyro_us: FIRST_FRAME_US - 8 * GYRO_PERIOD_US + gyro_phase,
            next_sonar_us: FIRST_FRAME_US - SONAR_PERIOD_US + sonar_phase,
            blurred: vec![0.0; pixels],
            sharp: vec![0.0; pixels],
            frame: vec![0; pixels],
            gyro_buffer: Vec::with_capacity(gyro_per_frame),
            range_buffer: Vec::with_capacity(range_per_frame),
            timing: StepTiming::default(),
            scenario: scenario.clone(),
        })
    }

    /// The camera model the frames are rendered with.
    pub fn intrinsics(&self) -> CameraModel {
        *self.renderer.camera()
    }

    /// The scenario this rig runs.
    pub fn scenario(&self) -> &Scenario {
        &self.scenario
    }

    /// The gyro of this run (its bias, scale error and temperature).
    pub fn gyro(&self) -> &GyroModel {
        &self.gyro
    }

    /// Renders with `threads` threads (default 1, which allocates nothing
    /// per frame). The output does not depend on it, only the time does.
    pub fn set_render_threads(&mut self, threads: usize) {
        self.renderer.set_threads(threads);
    }

    /// CPU time spent so far rendering frames and emulating the CME.
    pub fn timing(&self) -> StepTiming {
        self.timing
    }

    /// The true pose at `t_us`.
    pub fn pose_at(&self, t_us: Micros) -> Pose {
        self.path.pose(sim_seconds(t_us))
    }

    /// The true body rate (sensor frame, rad/s) at `t_us`.
    pub fn body_rate_at(&self, t_us: Micros) -> [f64; 3] {
        let t = sim_seconds(t_us);
        body_rate(
            &self.path.pose(t - DIFF_STEP_S),
            &self.path.pose(t + DIFF_STEP_S),
            2.0 * DIFF_STEP_S,
        )
    }

    /// Produces the next frame, or `None` after the scenario's duration.
    pub fn step(&mut self) -> Option<SimStep<'_>> {
        if self.index >= self.scenario.frames() {
            return None;
        }
        let index = self.index;
        let t_us = self.scenario.frame_time(index);
        self.collect_gyro(t_us);
        self.collect_range(t_us);
        let before_render = thread_cpu_seconds() + self.renderer.worker_cpu_s();
        self.render_frame(sim_seconds(t_us));
        let before_cme = thread_cpu_seconds();
        let render_s = before_cme + self.renderer.worker_cpu_s() - before_render;
        self.cme.process(&self.frame, &mut self.cme_buffer);
        let after_cme = thread_cpu_seconds();
        self.timing.frames += 1;
        self.timing.render_s += render_s;
        self.timing.cme_s += after_cme - before_cme;
        let truth = self.truth(index, t_us);
        self.index += 1;
        Some(SimStep {
            index,
            t_us,
            cme: &self.cme_buffer,
            gyro: &self.gyro_buffer,
            range: &self.range_buffer,
            truth,
            frame: &self.frame,
        })
    }

    fn collect_gyro(&mut self, until_us: Micros) {
        self.gyro_buffer.clear();
        while self.next_gyro_us <= until_us {
            let rate = self.body_rate_at(self.next_gyro_us);
            let sample = self.gyro.sample(self.next_gyro_us, rate);
            self.gyro_buffer.push(sample);
            self.next_gyro_us += GYRO_PERIOD_US;
        }
    }

    fn collect_range(&mut self, until_us: Micros) {
        self.range_buffer.clear();
        while self.next_sonar_us <= until_us {
            let pose = self.pose_at(self.next_sonar_us);
            if let Some(reading) = self.sonar.sample(self.next_sonar_us, &pose) {
                self.range_buffer.push(reading);
            }
            self.next_sonar_us += SONAR_PERIOD_US;
        }
    }

    /// Renders the frame at `t` s: sub-frame poses over the exposure (motion
    /// blur), global gain (flicker), per-pixel noise, 8-bit quantisation.
    fn render_frame(&mut self, t: f64) {
        let p = self.params;
        let n = (p.blur_subframes as usize).clamp(1, MAX_SUBFRAMES);
        let mut poses = [Pose::default(); MAX_SUBFRAMES];
        for (k, pose) in poses[..n].iter_mut().enumerate() {
            let offset = if n == 1 {
                0.0
            } else {
                (k as f64 / (n - 1) as f64 - 0.5) * p.exposure_s
            };
            *pose = self.path.pose(t + offset);
        }
        let centre = self.path.pose(t);
        self.renderer
            .render_blurred(&centre, &poses[..n], &mut self.sharp, &mut self.blurred);
        if let Some(glints) = &self.glints {
            glints.add_to(&mut self.blurred);
        }
        let gain = (1.0 + p.flicker_sigma * self.image_rng.gaussian()) as f32;
        let sigma = p.image_sigma;
        for (out, &value) in self.frame.iter_mut().zip(&self.blurred) {
            let noise = if sigma > 0.0 {
                sigma * self.image_rng.fast_gaussian()
            } else {
                0.0
            };
            *out = render::to_gray(gain * value + noise);
        }
    }

    /// Ground truth of frame `index` at `t_us` (see [`TruthRow`]).
    fn truth(&self, index: u32, t_us: Micros) -> TruthRow {
        let t = sim_seconds(t_us);
        let pose = self.path.pose(t);
        let before = self.path.pose(t - DIFF_STEP_S);
        let after = self.path.pose(t + DIFF_STEP_S);
        let dt = 2.0 * DIFF_STEP_S;
        let (vwx, vwy) = ((after.x - before.x) / dt, (after.y - before.y) / dt);
        let (s0, c0) = self.start.yaw.sin_cos();
        let (dx, dy) = (pose.x - self.start.x, pose.y - self.start.y);
        let (s, c) = pose.yaw.sin_cos();
        TruthRow {
            frame: index,
            t_us,
            pose: Pose {
                x: c0 * dx + s0 * dy,
                y: -s0 * dx + c0 * dy,
                yaw: pose.yaw - self.start.yaw,
                ..pose
            },
            vx: c * vwx + s * vwy,
            vy: -s * vwx + c * vwy,
            yaw_rate: (after.yaw - before.yaw) / dt,
        }
    }
}

/// Simulation time (s since the first frame) of a timestamp.
fn sim_seconds(t_us: Micros) -> f64 {
    (t_us as f64 - FIRST_FRAME_US as f64) * 1e-6
}

#[cfg(test)]
mod tests {
    use super::*;

    fn still_then_moving(rest_s: f32) -> Scenario {
        Scenario {
            trajectory: Trajectory::Flight,
            texture: TextureSpec::Procedural,
            duration_s: 4.0,
            rest_s,
            noise: NoiseLevel::Nominal,
            width: 48,
            height: 32,
            ..Scenario::default()
        }
    }

    #[test]
    fn rest_outside_0_to_60_s_is_refused() {
        for rest_s in [-0.1, f32::NAN, f32::INFINITY, 60.5] {
            let err = still_then_moving(rest_s).validate().unwrap_err();
            assert!(err.to_string().contains("rest"), "{rest_s}: {err}");
        }
        for rest_s in [0.0, 2.0, MAX_REST_S] {
            assert_eq!(still_then_moving(rest_s).validate(), Ok(()));
        }
    }

    #[test]
    fn during_the_rest_truth_is_still_and_the_gyro_reads_bias_plus_noise() {
        let mut rig = Rig::new(&still_then_moving(1.0)).expect("rig");
        let bias = rig.gyro().bias();
        let (mut still, mut moving) = (Vec::new(), 0);
        while let Some(step) = rig.step() {
            let t = sim_seconds(step.t_us);
            let r = step.truth;
            if t < 1.0 {
                assert_eq!(
                    (r.pose.x, r.pose.y, r.pose.yaw),
                    (0.0, 0.0, 0.0),
                    "frame {}",
                    step.index
                );
                assert_eq!((r.vx, r.vy, r.yaw_rate), (0.0, 0.0, 0.0));
                still.extend(
                    step.gyro
                        .iter()
                        .filter(|g| sim_seconds(g.t_us) < 0.999)
                        .copied(),
                );
            } else if r.vx.hypot(r.vy) > 1e-3 {
                moving += 1;
            }
        }
        assert!(moving > 30, "moves after the rest ({moving} frames)");
        assert!(still.len() > 700, "{} still gyro samples", still.len());
        for g in &still {
            assert_eq!(rig.body_rate_at(g.t_us), [0.0; 3]);
        }
        // Bias plus white noise (σ ≈ 0.0038 rad/s per sample at nominal).
        let n = still.len() as f64;
        for (axis, &b) in bias.iter().enumerate() {
            let mean = still.iter().map(|g| f64::from(g.rate[axis])).sum::<f64>() / n;
            assert!(
                (mean - b).abs() < 4.0 * 0.0038 / n.sqrt() + 1e-4,
                "axis {axis}"
            );
        }
    }
}
