//! `piflow bench --flows`: speed and accuracy of the CPU flow estimators
//! on frame pairs with a known motion, rendered from a ground texture.
//!
//! Each pair is a view of the texture and the same view moved by a random
//! translation (up to ±`max_shift` px) and rotation (up to ±0.3°), with
//! Gaussian noise of σ 2 gray levels. Each estimator gets the previous
//! frame untimed and the current one timed (the thread's CPU time): what a
//! frame costs in a stream (one pyramid, one matching). Errors are against the true motion:
//! the mean end-point error of the vectors returned, and the error of the
//! frame's translation (the median vector's for the field estimators, the
//! histogram vote for PX4Flow's algorithm).
//! `tests/interop/bench_flow.py` runs OpenCV on the pairs written with
//! `--write-pairs`, at the same points.

use std::io::Write;
use std::path::{Path, PathBuf};

use crate::estimation::flow::block::{BlockConfig, BlockFlow};
use crate::estimation::flow::lk::{LkConfig, LkFlow};
use crate::estimation::flow::px4flow::{Px4Flow, Px4FlowConfig};
use crate::estimation::flow::{FlowError, FlowEstimator, MotionField, Payload};
use crate::estimation::motion::ransac::SplitMix64;
use crate::sim::texture::{Texture, TextureSpec};
use crate::sim::thread_cpu_seconds;

/// Largest rotation of a pair, ° (9 °/s of yaw at 30 fps).
const MAX_ROTATION_DEG: f64 = 0.3;

/// Texels per frame pixel (the simulator's ground at 0.46 m: ~0.9).
const TEXELS_PER_PIXEL: f64 = 0.75;

/// One frame pair and its true motion.
#[derive(Clone, Debug)]
pub struct Pair {
    /// Previous frame, 8-bit.
    pub prev: Vec<u8>,
    /// Current frame.
    pub cur: Vec<u8>,
    /// The current frame's point `p` was at `R(angle)(p − c) + c + shift`
    /// in the previous one (`c` the frame centre).
    pub angle: f64,
    /// Translation, px.
    pub shift: [f64; 2],
}

impl Pair {
    /// Where the current frame's `p` was in the previous frame.
    pub fn prev_of(&self, p: [f64; 2], width: usize, height: usize) -> [f64; 2] {
        let c = [(width as f64 - 1.0) / 2.0, (height as f64 - 1.0) / 2.0];
        let (s, co) = self.angle.sin_cos();
        let (dx, dy) = (p[0] - c[0], p[1] - c[1]);
        [
            co * dx - s * dy + c[0] + self.shift[0],
            s * dx + co * dy + c[1] + self.shift[1],
        ]
    }
}

/// Renders `count` pairs of `width × height` from `texture`.
pub fn pairs(
    texture: &Texture,
    width: usize,
    height: usize,
    count: usize,
    max_shift: f64,
    seed: u64,
) -> Vec<Pair> {
    let mut rng = SplitMix64::new(seed);
    let mut uniform = move || rng.next_u64() as f64 / u64::MAX as f64 * 2.0 - 1.0;
    (0..count)
        .map(|_| {
            let shift = [max_shift * uniform(), max_shift * uniform()];
            let angle = MAX_ROTATION_DEG.to_radians() * uniform();
            let origin = [uniform() * 8.0, uniform() * 8.0];
            let mut pair = Pair {
                prev: Vec::new(),
                cur: Vec::new(),
                angle,
                shift,
            };
            let mut noise = SplitMix64::new(seed ^ (shift[0].to_bits()));
            let identity = |p: [f64; 2]| p;
            pair.cur = render(texture, width, height, origin, &mut noise, identity);
            // The previous frame at q shows the current frame's point p
            // with prev_of(p) = q: invert the rigid motion.
            let inverse = |q: [f64; 2]| invert(&pair, q, width, height);
            pair.prev = render(texture, width, height, origin, &mut noise, inverse);
            pair
        })
        .collect()
}

/// The current frame's point that the motion carries to `q`.
fn invert(pair: &Pair, q: [f64; 2], width: usize, height: usize) -> [f64; 2] {
    let c = [(width as f64 - 1.0) / 2.0, (height as f64 - 1.0) / 2.0];
    let (s, co) = (-pair.angle).sin_cos();
    let (dx, dy) = (q[0] - c[0] - pair.shift[0], q[1] - c[1] - pair.shift[1]);
    [co * dx - s * dy + c[0], s * dx + co * dy + c[1]]
}

/// One frame: the texture under `map` (frame px → current-frame px),
/// noise σ 2.
fn render(
    texture: &Texture,
    width: usize,
    height: usize,
    origin: [f64; 2],
    noise: &mut SplitMix64,
    map: impl Fn([f64; 2]) -> [f64; 2],
) -> Vec<u8> {
    let level = &texture.levels[0];
    let centre = [level.width as f64 / 2.0, level.height as f64 / 2.0];
    let mut out = Vec::with_capacity(width * height);
    for y in 0..height {
        for x in 0..width {
            let p = map([x as f64, y as f64]);
            let u = centre[0] + origin[0] + (p[0] - width as f64 / 2.0) * TEXELS_PER_PIXEL;
            let v = centre[1] + origin[1] + (p[1] - height as f64 / 2.0) * TEXELS_PER_PIXEL;
            let g = level.bilinear(u as f32, v as f32) as f64 + 2.0 * gaussian(noise);
            out.push(g.round().clamp(0.0, 255.0) as u8);
        }
    }
    out
}

/// A standard normal draw (sum of 12 uniforms).
fn gaussian(rng: &mut SplitMix64) -> f64 {
    (0..12)
        .map(|_| rng.next_u64() as f64 / u64::MAX as f64)
        .sum::<f64>()
        - 6.0
}

/// What one estimator did over all pairs.
#[derive(Clone, Debug, Default, serde::Serialize)]
pub struct FlowMeasurement {
    /// Estimator and settings.
    pub name: String,
    /// Mean CPU time of the thread per frame, µs (the fastest pass; CPU
    /// time, so that other jobs on a shared machine count less).
    pub us_per_frame: f64,
    /// Mean vectors per frame.
    pub vectors: f64,
    /// Mean end-point error of the vectors, px.
    pub epe_px: f64,
    /// Mean error of the frame's translation, px.
    pub translation_err_px: f64,
}

/// A flow estimator under test.
enum Subject {
    /// A field estimator: its translation is the median vector.
    Field(String, Box<dyn FlowEstimator>),
    /// PX4Flow's algorithm: its translation is the histogram vote.
    Px4(String, Box<Px4Flow>),
}

impl Subject {
    fn name(&self) -> &str {
        match self {
            Self::Field(name, _) | Self::Px4(name, _) => name,
        }
    }

    fn flow(&mut self) -> &mut dyn FlowEstimator {
        match self {
            Self::Field(_, flow) => flow.as_mut(),
            Self::Px4(_, flow) => flow.as_mut(),
        }
    }

    /// The frame's translation (current → previous frame), px.
    fn translation(&self, field: &MotionField) -> Option<[f32; 2]> {
        match self {
            Self::Field(..) => median_displacement(field),
            Self::Px4(_, flow) => flow
                .last
                .filter(|r| r.quality > 0)
                .map(|r| [-r.flow[0], -r.flow[1]]),
        }
    }
}

/// The estimators compared at `width × height`.
fn subjects(width: u32, height: u32) -> Result<Vec<Subject>, FlowError> {
    let sad = BlockConfig::default();
    let exhaustive = BlockConfig::exhaustive(4);
    let grid = |len: u32| crate::estimation::flow::block::anchors(len as usize, 8, 16).count();
    let px4_dense = Px4FlowConfig {
        blocks: grid(width).max(grid(height)),
        ..Px4FlowConfig::default()
    };
    let lk = LkConfig::default();
    let window = 2 * lk.radius + 1;
    Ok(vec![
        Subject::Field(
            format!(
                "sad: 8x8 every 16 px, {} levels, ±{} at the top",
                sad.levels, sad.radius
            ),
            Box::new(BlockFlow::new(width, height, sad)?),
        ),
        Subject::Field(
            "sad: exhaustive ±4, 8x8 every 16 px".into(),
            Box::new(BlockFlow::new(width, height, exhaustive)?),
        ),
        Subject::Px4(
            "px4flow: 5x5 tiles (the firmware's)".into(),
            Box::new(Px4Flow::new(width, height, Px4FlowConfig::default())?),
        ),
        Subject::Px4(
            format!("px4flow: {0}x{0} tiles", px4_dense.blocks),
            Box::new(Px4Flow::new(width, height, px4_dense)?),
        ),
        Subject::Field(
            format!(
                "lk: every {} px, {window}x{window}, {} levels, fb check",
                lk.step, lk.levels
            ),
            Box::new(LkFlow::new(width, height, lk)?),
        ),
        Subject::Field(
            "lk (no fb check): the same, tracked one way".into(),
            Box::new(LkFlow::new(width, height, LkConfig { fb_max: None, ..lk })?),
        ),
    ])
}

/// Median of the displacements `prev − cur`, per axis.
fn median_displacement(field: &MotionField) -> Option<[f32; 2]> {
    if field.vectors.is_empty() {
        return None;
    }
    let mut out = [0.0; 2];
    for (axis, o) in out.iter_mut().enumerate() {
        let mut d: Vec<f32> = field
            .vectors
            .iter()
            .map(|v| v.prev[axis] - v.cur[axis])
            .collect();
        d.sort_by(f32::total_cmp);
        *o = d[d.len() / 2];
    }
    Some(out)
}

/// Runs `subject` over every pair `passes` times.
fn measure(
    subject: &mut Subject,
    pairs: &[Pair],
    width: usize,
    height: usize,
    passes: usize,
) -> Result<FlowMeasurement, FlowError> {
    let mut field = Box::new(MotionField::new(0, 0));
    let (w, h) = (width as u32, height as u32);
    let mut best = f64::INFINITY;
    let (mut vectors, mut epe, mut translation) = (0.0, 0.0, 0.0);
    for pass in 0..passes.max(1) {
        let mut elapsed = 0.0;
        for pair in pairs {
            subject.flow().reset();
            let luma = |pixels| Payload::Luma {
                pixels,
                width: w,
                height: h,
            };
            subject.flow().estimate(luma(&pair.prev), &mut field)?;
            let start = thread_cpu_seconds();
            subject.flow().estimate(luma(&pair.cur), &mut field)?;
            elapsed += thread_cpu_seconds() - start;
            if pass == 0 {
                let (n, e, t) = score(subject, &field, pair, width, height);
                vectors += n;
                epe += e;
                translation += t;
            }
        }
        best = best.min(elapsed);
    }
    let n = pairs.len().max(1) as f64;
    Ok(FlowMeasurement {
        name: subject.name().to_string(),
        us_per_frame: best * 1e6 / n,
        vectors: vectors / n,
        epe_px: epe / n,
        translation_err_px: translation / n,
    })
}

/// Vectors, their mean end-point error and the translation error of one
/// pair's field.
fn score(
    subject: &Subject,
    field: &MotionField,
    pair: &Pair,
    width: usize,
    height: usize,
) -> (f64, f64, f64) {
    let mut epe = 0.0;
    for v in &field.vectors {
        let t = pair.prev_of([v.cur[0].into(), v.cur[1].into()], width, height);
        epe += (f64::from(v.prev[0]) - t[0]).hypot(f64::from(v.prev[1]) - t[1]);
    }
    let n = field.vectors.len();
    let translation = subject.translation(field);
    // The true translation at the frame centre.
    let truth = pair.shift;
    let t_err = translation.map_or(f64::NAN, |t| {
        (f64::from(t[0]) - truth[0]).hypot(f64::from(t[1]) - truth[1])
    });
    (n as f64, epe / n.max(1) as f64, t_err)
}

/// Options of `piflow bench --flows`.
#[derive(Clone, Debug)]
pub struct FlowBenchOptions {
    /// Frame sizes.
    pub sizes: Vec<(u32, u32)>,
    /// Frame pairs per size.
    pub pairs: usize,
    /// Timing passes over the pairs (the fastest counts).
    pub passes: usize,
    /// Largest translation per axis, px.
    pub max_shift: f64,
    /// Ground texture.
    pub texture: TextureSpec,
    /// Seed of the motions and the noise.
    pub seed: u64,
    /// Write the pairs and the LK points here (for the OpenCV script).
    pub write_pairs: Option<PathBuf>,
}

/// The measurements at one frame size.
#[derive(Clone, Debug, serde::Serialize)]
pub struct SizeReport {
    /// Frame width.
    pub width: u32,
    /// Frame height.
    pub height: u32,
    /// One per estimator.
    pub results: Vec<FlowMeasurement>,
}

/// Runs every estimator at every size.
pub fn run(options: &FlowBenchOptions) -> Result<Vec<SizeReport>, String> {
    let texture = Texture::load(&options.texture, options.seed).map_err(|e| e.to_string())?;
    let mut reports = Vec::new();
    for &(w, h) in &options.sizes {
        let (wu, hu) = (w as usize, h as usize);
        let pairs = pairs(
            &texture,
            wu,
            hu,
            options.pairs,
            options.max_shift,
            options.seed,
        );
        let mut subjects = subjects(w, h).map_err(|e| format!("{w}x{h}: {e}"))?;
        if let Some(dir) = &options.write_pairs {
            let lk = LkFlow::new(w, h, LkConfig::default()).map_err(|e| e.to_string())?;
            write_pairs(&dir.join(format!("{w}x{h}")), &pairs, &lk)
                .map_err(|e| format!("{}: {e}", dir.display()))?;
        }
        let mut results = Vec::new();
        for subject in &mut subjects {
            results.push(
                measure(subject, &pairs, wu, hu, options.passes)
                    .map_err(|e| format!("{}: {e}", subject.name()))?,
            );
        }
        reports.push(SizeReport {
            width: w,
            height: h,
            results,
        });
    }
    Ok(reports)
}

/// Writes `NNN_prev.raw`, `NNN_cur.raw` (8-bit planes), `pairs.json` (the
/// motions) and `lk_points.json` (the LK grid) into `dir`.
fn write_pairs(dir: &Path, pairs: &[Pair], lk: &LkFlow) -> std::io::Result<()> {
    std::fs::create_dir_all(dir)?;
    let mut motions = Vec::new();
    for (i, pair) in pairs.iter().enumerate() {
        std::fs::write(dir.join(format!("{i:03}_prev.raw")), &pair.prev)?;
        std::fs::write(dir.join(format!("{i:03}_cur.raw")), &pair.cur)?;
        motions.push(serde_json::json!({"angle": pair.angle, "shift": pair.shift}));
    }
    let config = lk.config();
    let points: Vec<[f32; 2]> = lk.points().collect();
    let meta = serde_json::json!({
        "pairs": motions,
        "lk": {
            "points": points,
            "window": 2 * config.radius + 1,
            "levels": config.levels,
            "iterations": config.iterations,
            "epsilon": config.epsilon,
            "fb_max": config.fb_max,
        },
    });
    let mut f = std::fs::File::create(dir.join("pairs.json"))?;
    writeln!(f, "{meta}")
}

/// Prints the reports as a table, with each estimator's time and errors
/// against the first line's and PX4Flow's.
pub fn print(reports: &[SizeReport]) {
    for r in reports {
        println!("{}x{}", r.width, r.height);
        println!(
            "  {:<48} {:>10} {:>8} {:>9} {:>10}",
            "estimator", "µs/frame", "vectors", "EPE px", "transl. px"
        );
        for m in &r.results {
            println!(
                "  {:<48} {:>10.1} {:>8.0} {:>9.4} {:>10.4}",
                m.name, m.us_per_frame, m.vectors, m.epe_px, m.translation_err_px
            );
        }
        let find = |prefix: &str| r.results.iter().find(|m| m.name.starts_with(prefix));
        if let (Some(sad), Some(px4)) = (find("sad:"), find("px4flow: ").filter(|_| true)) {
            let dense = r
                .results
                .iter()
                .filter(|m| m.name.starts_with("px4flow"))
                .nth(1);
            println!(
                "  px4flow (5x5) / sad time: {:.2}x",
                px4.us_per_frame / sad.us_per_frame
            );
            if let Some(d) = dense {
                println!(
                    "  px4flow ({}) / sad time: {:.2}x",
                    d.name.trim_start_matches("px4flow: "),
                    d.us_per_frame / sad.us_per_frame
                );
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn pairs_follow_their_motion_and_the_estimators_find_it() {
        let texture = crate::sim::texture::procedural(3, 256);
        let pairs = pairs(&texture, 160, 128, 2, 3.0, 7);
        let mut sad = Subject::Field(
            "sad".into(),
            Box::new(BlockFlow::new(160, 128, BlockConfig::exhaustive(4)).unwrap()),
        );
        let m = measure(&mut sad, &pairs, 160, 128, 1).unwrap();
        assert!(m.vectors > 50.0, "{m:?}");
        assert!(m.translation_err_px < 0.3, "{m:?}");
    }
}
