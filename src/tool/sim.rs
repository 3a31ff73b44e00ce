//! `piflow sim`: simulate a scenario and write it as a dataset.

use crate::dataset::{DatasetError, DatasetWriter};
use crate::sim::{NoiseLevel, Rig, Scenario, SimError, TextureSpec, Trajectory};
use std::io::IsTerminal;
use std::path::PathBuf;

/// Options of `piflow sim`.
#[derive(clap::Args, Debug, Clone)]
pub struct SimArgs {
    /// Trajectory: squares, circles, hover-yaw, flight.
    #[arg(long)]
    pub trajectory: Trajectory,
    /// Ground texture: a name (grass, gravel: photographs in the texture
    /// directory), a PNG path, `procedural` (value noise with blobs), or a
    /// hard pattern generated from the seed: `bricks` (periodic running-bond
    /// bricks, 12×5.6 cm), `weak` (low contrast, σ 8 gray levels), `patchy`
    /// (about half the area flat, in patches of 0.2–0.5 m).
    #[arg(long)]
    pub texture: TextureSpec,
    /// Nominal altitude, m (default: the trajectory's own).
    #[arg(long)]
    pub altitude: Option<f32>,
    /// Frame rate, Hz.
    #[arg(long, default_value_t = 30.0)]
    pub fps: f32,
    /// Duration, s (the still period included).
    #[arg(long, default_value_t = 60.0)]
    pub duration: f32,
    /// Still period, s: the rig stands still for S seconds before it moves,
    /// as a vehicle does after power-on (the estimator calibrates its gyro
    /// then). 0 moves from the first frame.
    #[arg(long, value_name = "S", default_value_t = crate::sim::DEFAULT_REST_S)]
    pub rest: f32,
    /// Noise level: none, nominal, harsh.
    #[arg(long, default_value = "nominal")]
    pub noise: NoiseLevel,
    /// Seed of every random choice.
    #[arg(long, default_value_t = 1)]
    pub seed: u64,
    /// Add sun glints: two saturated specular spots (σ 10–25 px, placed by
    /// the seed) fixed in the image, so they move against the ground.
    #[arg(long)]
    pub glint: bool,
    /// Frame width, pixels.
    #[arg(long, default_value_t = 480)]
    pub width: u32,
    /// Frame height, pixels.
    #[arg(long, default_value_t = 480)]
    pub height: u32,
    /// Also write the raw gray frames (frames/NNNNNN.pgm).
    #[arg(long)]
    pub frames: bool,
    /// Also write every frame's luma plane into luma.raw (what `--flow
    /// sad|lk` reads; width × height bytes per frame: 6.9 MB/s at 480×480,
    /// 30 fps).
    #[arg(long)]
    pub luma: bool,
    /// Output directory.
    #[arg(long)]
    pub out: PathBuf,
}

/// Why `piflow sim` failed.
#[derive(Debug)]
pub enum SimToolError {
    /// The scenario could not be set up.
    Sim(SimError),
    /// The dataset could not be written.
    Dataset(DatasetError),
}

impl std::fmt::Display for SimToolError {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            Self::Sim(e) => write!(f, "{e}"),
            Self::Dataset(e) => write!(f, "{e}"),
        }
    }
}

impl std::error::Error for SimToolError {}

impl From<SimError> for SimToolError {
    fn from(e: SimError) -> Self {
        Self::Sim(e)
    }
}

impl From<DatasetError> for SimToolError {
    fn from(e: DatasetError) -> Self {
        Self::Dataset(e)
    }
}

impl SimArgs {
    /// The scenario these options describe.
    pub fn scenario(&self) -> Scenario {
        Scenario {
            trajectory: self.trajectory,
            texture: self.texture.clone(),
            altitude_m: self.altitude,
            fps: self.fps,
            duration_s: self.duration,
            rest_s: self.rest,
            noise: self.noise,
            seed: self.seed,
            width: self.width,
            height: self.height,
            glint: self.glint,
        }
    }
}

/// Runs the simulation and writes the dataset; prints a short summary.
pub fn run(args: &SimArgs) -> Result<(), SimToolError> {
    let scenario = args.scenario();
    let mut rig = Rig::new(&scenario)?;
    let cores = std::thread::available_parallelism().map_or(1, |n| n.get());
    rig.set_render_threads(cores.min(4));
    let mut writer = DatasetWriter::create(&args.out, rig.dataset_meta(), args.frames)?;
    if args.luma {
        writer = writer.with_luma()?;
    }
    let progress = if std::io::stderr().is_terminal() {
        let bar = indicatif::ProgressBar::new(scenario.frames() as u64);
        if let Ok(style) =
            indicatif::ProgressStyle::with_template("sim {bar:40} {pos}/{len} frames {eta}")
        {
            bar.set_style(style);
        }
        Some(bar)
    } else {
        None
    };
    let mut path_length = 0.0;
    let mut last: Option<(f64, f64)> = None;
    while let Some(step) = rig.step() {
        writer.write_step(&step)?;
        let (x, y) = (step.truth.pose.x, step.truth.pose.y);
        if let Some((lx, ly)) = last {
            path_length += ((x - lx).powi(2) + (y - ly).powi(2)).sqrt();
        }
        last = Some((x, y));
        if let Some(bar) = &progress {
            bar.inc(1);
        }
    }
    if let Some(bar) = progress {
        bar.finish_and_clear();
    }
    let meta = writer.finish()?;
    let timing = rig.timing();
    let per_frame = |s: f64| 1e3 * s / timing.frames.max(1) as f64;
    println!(
        "{}: {} frames ({}×{} @ {} fps), {} on {}{}, noise {}, path length {:.2} m; \
         CPU per frame: render {:.2} ms, CME {:.2} ms",
        args.out.display(),
        meta.frames,
        meta.width,
        meta.height,
        meta.fps,
        scenario.trajectory,
        scenario.texture,
        if scenario.glint { " with glints" } else { "" },
        scenario.noise,
        path_length,
        per_frame(timing.render_s),
        per_frame(timing.cme_s)
    );
    Ok(())
}
