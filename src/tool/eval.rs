//! `piflow eval DIR [--json] [--plot FILE.png]`: replays a dataset and
//! compares the estimates with its ground truth.

use std::fmt;
use std::path::{Path, PathBuf};

use plotters::prelude::*;

use super::replay::{load_and_replay, PipelineArgs, ReplayError, ReplayRow};
use crate::dataset::{Meta, TruthRow};
use crate::estimation::odometry::FrameStatus;

/// Command-line options of `piflow eval`.
#[derive(clap::Args, Debug)]
pub struct EvalArgs {
    /// Dataset directory with `truth.csv`.
    pub dir: PathBuf,
    /// Print one JSON object instead of a table.
    #[arg(long)]
    pub json: bool,
    /// Write a PNG: estimated vs true trajectory, velocity and heading over
    /// time, and the quality.
    #[arg(long)]
    pub plot: Option<PathBuf>,
    /// Write every frame's estimate beside its truth and errors here (CSV:
    /// frame, time, whether scored, status, quality, inliers, estimated and
    /// true velocity, velocity error, estimated and true yaw, yaw error;
    /// the names in the first line).
    #[arg(long, value_name = "FILE")]
    pub per_frame: Option<PathBuf>,
    #[command(flatten)]
    pub pipeline: PipelineArgs,
}

/// The figures of one evaluation. The error means cover the moving part of
/// the run only (frames at least `rest_s` after the first frame); positions
/// and yaw are relative to the first frame, so what drifts during the still
/// period still counts.
#[derive(Clone, Debug, Default, PartialEq, serde::Serialize)]
pub struct Evaluation {
    /// Frame intervals evaluated.
    pub frames: usize,
    /// Intervals with a metric velocity (status `Ok`: quality > 0 and a range).
    pub valid_frames: usize,
    /// Still period at the start, excluded from the error means (s).
    pub rest_s: f64,
    /// Intervals after the still period, over which the error means run.
    pub scored_frames: usize,
    /// Duration covered (s).
    pub duration_s: f64,
    /// Length of the true horizontal path (m).
    pub distance_m: f64,
    /// Mean norm of the horizontal velocity error over valid scored frames
    /// (m/s; `None` without one: JSON `null`).
    pub vel_err_mean_mps: Option<f64>,
    /// Standard deviation of that error (m/s).
    pub vel_err_std_mps: Option<f64>,
    /// Mean absolute error of the integrated yaw over scored frames (deg).
    pub yaw_err_mean_deg: f64,
    /// Yaw error at the last frame (deg).
    pub yaw_err_final_deg: f64,
    /// Mean absolute error of the yaw rate over valid scored frames (deg/s).
    pub yaw_rate_err_mean_dps: Option<f64>,
    /// Distance between estimated and true final position (m).
    pub final_pos_err_m: f64,
    /// `final_pos_err_m / distance_m × 100`.
    pub drift_pct: f64,
    /// Mean time of flow estimation (CME selection or CPU flow) + pipeline per frame (ms).
    pub ms_per_frame: f64,
    /// Mean quality.
    pub quality_mean: f64,
}

/// Why an evaluation failed.
#[derive(Debug)]
pub enum EvalError {
    /// The replay failed.
    Replay(ReplayError),
    /// The ground truth is missing or does not cover a frame.
    Truth { file: PathBuf, message: String },
    /// The plot could not be drawn.
    Plot { file: PathBuf, message: String },
    /// The per-frame file could not be written.
    Output { file: PathBuf, message: String },
}

impl fmt::Display for EvalError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            Self::Replay(e) => write!(f, "{e}"),
            Self::Truth { file, message }
            | Self::Plot { file, message }
            | Self::Output { file, message } => {
                write!(f, "{}: {message}", file.display())
            }
        }
    }
}

impl std::error::Error for EvalError {}

impl From<ReplayError> for EvalError {
    fn from(e: ReplayError) -> Self {
        Self::Replay(e)
    }
}

/// Wraps an angle difference to (−π, π].
fn wrap(a: f64) -> f64 {
    use std::f64::consts::{PI, TAU};
    let w = a - TAU * ((a + PI) / TAU).floor();
    if w <= -PI {
        w + TAU
    } else {
        w
    }
}

/// A replayed frame paired with its truth (positions relative to frame 0).
#[derive(Clone, Copy, Debug)]
pub struct Paired<'a> {
    /// The estimate.
    pub row: &'a ReplayRow,
    /// True position relative to the first frame (m).
    pub position: [f64; 2],
    /// True yaw relative to the first frame (rad).
    pub yaw: f64,
    /// Time since the first frame (µs).
    pub since_start_us: u64,
    /// The truth row.
    pub truth: &'a TruthRow,
}

/// Pairs every row with the truth of its frame; `file` names the truth in
/// errors.
pub fn pair<'a>(
    rows: &'a [ReplayRow],
    truth: &'a [TruthRow],
    file: &Path,
) -> Result<Vec<Paired<'a>>, EvalError> {
    let missing = |message: String| EvalError::Truth {
        file: file.to_path_buf(),
        message,
    };
    let origin = truth
        .iter()
        .find(|t| t.frame == 0)
        .ok_or_else(|| missing("no ground truth for frame 0".into()))?;
    rows.iter()
        .map(|row| {
            let at = truth
                .binary_search_by_key(&(row.frame as u32), |t| t.frame)
                .map_err(|_| missing(format!("no ground truth for frame {}", row.frame)))?;
            let t = &truth[at];
            Ok(Paired {
                row,
                position: [t.pose.x - origin.pose.x, t.pose.y - origin.pose.y],
                yaw: t.pose.yaw - origin.pose.yaw,
                since_start_us: t.t_us.saturating_sub(origin.t_us),
                truth: t,
            })
        })
        .collect()
}

/// The still period at the start of a dataset, s (0 for recordings and
/// datasets written before it existed).
pub fn rest_of(meta: &Meta) -> f64 {
    meta.scenario.as_ref().map_or(0.0, |s| f64::from(s.rest_s))
}

/// Compares the replay with the truth; the error means skip the frames of
/// the first `rest_s` seconds (the still period).
pub fn evaluate(paired: &[Paired<'_>], rest_s: f64) -> Evaluation {
    let rest_us = (rest_s.max(0.0) * 1e6).round() as u64;
    let mut vel_errs = Vec::new();
    let (mut yaw_sum, mut rate_sum, mut quality_sum, mut ms_sum) = (0.0, 0.0, 0.0, 0.0);
    let (mut valid, mut scored) = (0, 0);
    let mut distance = 0.0;
    let mut last_pos = [0.0, 0.0];
    for p in paired {
        let e = &p.row.estimate;
        let moving = p.since_start_us >= rest_us;
        let measured = e.status == FrameStatus::Ok;
        valid += usize::from(measured);
        if moving && measured {
            let dv = [
                f64::from(e.velocity[0]) - p.truth.vx,
                f64::from(e.velocity[1]) - p.truth.vy,
            ];
            vel_errs.push(dv[0].hypot(dv[1]));
            rate_sum += (f64::from(e.yaw_rate) - p.truth.yaw_rate).abs();
        }
        if moving {
            scored += 1;
            yaw_sum += wrap(f64::from(e.yaw) - p.yaw).abs();
        }
        quality_sum += f64::from(e.quality);
        ms_sum += p.row.elapsed_us * 1e-3;
        distance += (p.position[0] - last_pos[0]).hypot(p.position[1] - last_pos[1]);
        last_pos = p.position;
    }
    let n = paired.len().max(1) as f64;
    // Means over the valid scored frames; none without one.
    let valid_scored = (!vel_errs.is_empty()).then_some(vel_errs.len() as f64);
    let vel_mean = valid_scored.map(|k| vel_errs.iter().sum::<f64>() / k);
    let vel_std = valid_scored.zip(vel_mean).map(|(k, mean)| {
        let var = vel_errs.iter().map(|e| (e - mean).powi(2)).sum::<f64>() / k;
        var.sqrt()
    });
    let (final_pos_err, final_yaw_err, duration) = match (paired.first(), paired.last()) {
        (Some(first), Some(last)) => {
            let e = &last.row.estimate;
            let dp = [
                f64::from(e.position[0]) - last.position[0],
                f64::from(e.position[1]) - last.position[1],
            ];
            let span = last.truth.t_us.saturating_sub(first.truth.t_us) as f64 * 1e-6;
            (
                dp[0].hypot(dp[1]),
                wrap(f64::from(e.yaw) - last.yaw).abs(),
                span,
            )
        }
        _ => (0.0, 0.0, 0.0),
    };
    Evaluation {
        frames: paired.len(),
        valid_frames: valid,
        rest_s,
        scored_frames: scored,
        duration_s: duration,
        distance_m: distance,
        vel_err_mean_mps: vel_mean,
        vel_err_std_mps: vel_std,
        yaw_err_mean_deg: (yaw_sum / scored.max(1) as f64).to_degrees(),
        yaw_err_final_deg: final_yaw_err.to_degrees(),
        yaw_rate_err_mean_dps: valid_scored.map(|k| (rate_sum / k).to_degrees()),
        final_pos_err_m: final_pos_err,
        drift_pct: if distance > 0.0 {
            final_pos_err / distance * 100.0
        } else {
            0.0
        },
        ms_per_frame: ms_sum / n,
        quality_mean: quality_sum / n,
    }
}

/// System fonts tried for plot text, in order.
const FONT_PATHS: &[&str] = &[
    "/usr/share/fonts/truetype/dejavu/DejaVuSans.ttf",
    "/usr/share/fonts/TTF/DejaVuSans.ttf",
    "/usr/share/fonts/dejavu/DejaVuSans.ttf",
    "/usr/share/fonts/truetype/liberation/LiberationSans-Regular.ttf",
];

/// Registers the first readable system font for plot text; `false` when
/// none is found (the plot is then drawn without text).
fn register_font() -> bool {
    for path in FONT_PATHS {
        if let Ok(bytes) = std::fs::read(path) {
            // The font must live as long as the process: plotters keeps it.
            let bytes: &'static [u8] = Box::leak(bytes.into_boxed_slice());
            if plotters::style::register_font("sans-serif", FontStyle::Normal, bytes).is_ok() {
                return true;
            }
        }
    }
    false
}

/// Axis range of `values` with a margin, never empty.
fn span(values: impl Iterator<Item = f64>) -> std::ops::Range<f64> {
    let (lo, hi) = values.fold((f64::INFINITY, f64::NEG_INFINITY), |(lo, hi), v| {
        (lo.min(v), hi.max(v))
    });
    if !lo.is_finite() || !hi.is_finite() {
        return -1.0..1.0;
    }
    let margin = ((hi - lo) * 0.05).max(0.05);
    lo - margin..hi + margin
}

/// Draws the trajectory (left) and, over time (right), the velocities, the
/// heading (truth and estimate, unwrapped, degrees) and the quality.
pub fn plot(paired: &[Paired<'_>], file: &Path) -> Result<(), EvalError> {
    let text = register_font();
    if !text {
        eprintln!(
            "warning: no system font found (tried {}); the plot has no text. \
             Install fonts-dejavu-core.",
            FONT_PATHS.join(", ")
        );
    }
    draw(paired, file, text).map_err(|e| EvalError::Plot {
        file: file.to_path_buf(),
        message: e.to_string(),
    })
}

type DrawResult = Result<(), Box<dyn std::error::Error>>;

/// One line of a plot.
struct Series<'a> {
    points: Vec<(f64, f64)>,
    color: RGBColor,
    name: &'a str,
}

/// One chart: texts and axis ranges.
struct Panel<'a> {
    title: &'a str,
    x_label: &'a str,
    y_label: &'a str,
    xs: std::ops::Range<f64>,
    ys: std::ops::Range<f64>,
}

fn draw(paired: &[Paired<'_>], file: &Path, text: bool) -> DrawResult {
    let root = BitMapBackend::new(file, (1400, 1000)).into_drawing_area();
    root.fill(&WHITE)?;
    let (left, right) = root.split_horizontally(620);
    let (velocity_area, rest) = right.split_vertically(400);
    let (heading_area, quality_area) = rest.split_vertically(340);
    let est_pos: Vec<(f64, f64)> = paired
        .iter()
        .map(|p| {
            let e = &p.row.estimate.position;
            (f64::from(e[0]), f64::from(e[1]))
        })
        .collect();
    let true_pos: Vec<(f64, f64)> = paired
        .iter()
        .map(|p| (p.position[0], p.position[1]))
        .collect();
    let xs = span(est_pos.iter().chain(&true_pos).map(|p| p.0));
    let ys = span(est_pos.iter().chain(&true_pos).map(|p| p.1));
    let line = |points, color, name| Series {
        points,
        color,
        name,
    };
    let series = [
        line(true_pos, BLACK, "true"),
        line(est_pos, RED, "estimated"),
    ];
    let panel = Panel {
        title: "trajectory",
        x_label: "x (m)",
        y_label: "y (m)",
        xs,
        ys,
    };
    draw_panel(&left, &panel, &series, text)?;

    let t0 = paired.first().map_or(0, |p| p.truth.t_us);
    let t = |p: &Paired<'_>| p.truth.t_us.saturating_sub(t0) as f64 * 1e-6;
    let pick = |f: &dyn Fn(&Paired<'_>) -> f64| -> Vec<(f64, f64)> {
        paired
            .iter()
            .filter(|p| p.row.estimate.status == FrameStatus::Ok)
            .map(|p| (t(p), f(p)))
            .collect()
    };
    let vel = [
        line(pick(&|p| p.truth.vx), BLACK, "true vx"),
        line(
            pick(&|p| f64::from(p.row.estimate.velocity[0])),
            RED,
            "est. vx",
        ),
        line(pick(&|p| p.truth.vy), RGBColor(90, 90, 90), "true vy"),
        line(
            pick(&|p| f64::from(p.row.estimate.velocity[1])),
            BLUE,
            "est. vy",
        ),
    ];
    let panel = Panel {
        title: "velocity",
        x_label: "t (s)",
        y_label: "m/s",
        xs: span(paired.iter().map(t)),
        ys: span(vel.iter().flat_map(|s| s.points.iter().map(|p| p.1))),
    };
    draw_panel(&velocity_area, &panel, &vel, text)?;

    let heading = [
        line(unwrapped_degrees(paired, t, |p| p.yaw), BLACK, "true"),
        line(
            unwrapped_degrees(paired, t, |p| f64::from(p.row.estimate.yaw)),
            RED,
            "estimated",
        ),
    ];
    let panel = Panel {
        title: "heading",
        x_label: "t (s)",
        y_label: "deg",
        xs: span(paired.iter().map(t)),
        ys: span(heading.iter().flat_map(|s| s.points.iter().map(|p| p.1))),
    };
    draw_panel(&heading_area, &panel, &heading, text)?;

    let quality = [line(
        paired
            .iter()
            .map(|p| (t(p), f64::from(p.row.estimate.quality)))
            .collect(),
        BLUE,
        "quality",
    )];
    let panel = Panel {
        title: "quality (0-255)",
        x_label: "t (s)",
        y_label: "",
        xs: span(paired.iter().map(t)),
        ys: -5.0..260.0,
    };
    draw_panel(&quality_area, &panel, &quality, text)?;
    root.present()?;
    Ok(())
}

/// `(t, angle)` over every frame, in degrees, without the ±180° jumps.
fn unwrapped_degrees(
    paired: &[Paired<'_>],
    t: impl Fn(&Paired<'_>) -> f64,
    angle: impl Fn(&Paired<'_>) -> f64,
) -> Vec<(f64, f64)> {
    let mut previous: Option<f64> = None;
    let mut total = 0.0;
    paired
        .iter()
        .map(|p| {
            let a = angle(p);
            total += previous.map_or(a, |prev| wrap(a - prev));
            previous = Some(a);
            (t(p), total.to_degrees())
        })
        .collect()
}

fn draw_panel(
    area: &DrawingArea<BitMapBackend<'_>, plotters::coord::Shift>,
    panel: &Panel<'_>,
    series: &[Series<'_>],
    text: bool,
) -> DrawResult {
    let mut builder = ChartBuilder::on(area);
    builder.margin(15);
    if text {
        builder
            .caption(panel.title, ("sans-serif", 22))
            .x_label_area_size(40)
            .y_label_area_size(55);
    }
    let mut chart = builder.build_cartesian_2d(panel.xs.clone(), panel.ys.clone())?;
    let mut mesh = chart.configure_mesh();
    if text {
        mesh.x_desc(panel.x_label).y_desc(panel.y_label);
    } else {
        mesh.x_labels(0).y_labels(0);
    }
    mesh.draw()?;
    for s in series {
        let color = s.color;
        let drawn = chart.draw_series(LineSeries::new(
            s.points.iter().copied(),
            color.stroke_width(2),
        ))?;
        if text {
            drawn.label(s.name).legend(move |(x, y)| {
                PathElement::new([(x, y), (x + 20, y)], color.stroke_width(2))
            });
        }
    }
    if text {
        chart
            .configure_series_labels()
            .background_style(WHITE.mix(0.8))
            .border_style(BLACK)
            .draw()?;
    }
    Ok(())
}

/// Header of the `--per-frame` CSV: frame index, time since the first
/// frame (s), whether the frame is scored (after the still period), the
/// frame status, quality and inliers, estimated and true velocity (m/s),
/// the velocity error's norm (m/s; empty unless the status is `Ok`), and
/// estimated and true yaw relative to the first frame (degrees) with
/// their wrapped difference.
pub const PER_FRAME_HEADER: &str =
    "frame,t_s,scored,status,quality,inliers,vx,vy,true_vx,true_vy,vel_err,yaw_deg,true_yaw_deg,yaw_err_deg";

/// Writes one CSV row per frame ([`PER_FRAME_HEADER`]); frames of the
/// first `rest_s` seconds are marked unscored.
pub fn write_per_frame(
    paired: &[Paired<'_>],
    rest_s: f64,
    mut w: impl std::io::Write,
) -> std::io::Result<()> {
    let rest_us = (rest_s.max(0.0) * 1e6).round() as u64;
    writeln!(w, "{PER_FRAME_HEADER}")?;
    for p in paired {
        let e = &p.row.estimate;
        let (vx, vy) = (f64::from(e.velocity[0]), f64::from(e.velocity[1]));
        let vel_err = if e.status == FrameStatus::Ok {
            format!("{:.6}", (vx - p.truth.vx).hypot(vy - p.truth.vy))
        } else {
            String::new()
        };
        let yaw = f64::from(e.yaw);
        writeln!(
            w,
            "{},{:.6},{},{:?},{},{},{vx:.6},{vy:.6},{:.6},{:.6},{vel_err},{:.5},{:.5},{:.5}",
            p.row.frame,
            p.since_start_us as f64 * 1e-6,
            u8::from(p.since_start_us >= rest_us),
            e.status,
            e.quality,
            e.inliers,
            p.truth.vx,
            p.truth.vy,
            yaw.to_degrees(),
            p.yaw.to_degrees(),
            wrap(yaw - p.yaw).to_degrees()
        )?;
    }
    w.flush()
}

/// Prints the evaluation as a table.
pub fn print_table(name: &str, e: &Evaluation) {
    println!("evaluation of {name}");
    let rows: [(&str, String); 13] = [
        (
            "frames (valid)",
            format!("{} ({})", e.frames, e.valid_frames),
        ),
        ("duration", format!("{:.1} s", e.duration_s)),
        (
            "still at start",
            format!(
                "{:.1} s (errors over the {} frames after it)",
                e.rest_s, e.scored_frames
            ),
        ),
        ("true path length", format!("{:.2} m", e.distance_m)),
        (
            "velocity error mean",
            or_no_valid_frame(e.vel_err_mean_mps, |v| format!("{v:.4} m/s")),
        ),
        (
            "velocity error std",
            or_no_valid_frame(e.vel_err_std_mps, |v| format!("{v:.4} m/s")),
        ),
        ("yaw error mean", format!("{:.3}°", e.yaw_err_mean_deg)),
        ("yaw error final", format!("{:.3}°", e.yaw_err_final_deg)),
        (
            "yaw rate error mean",
            or_no_valid_frame(e.yaw_rate_err_mean_dps, |v| format!("{v:.3}°/s")),
        ),
        (
            "final position error",
            format!("{:.3} m", e.final_pos_err_m),
        ),
        ("drift", format!("{:.2} % of path", e.drift_pct)),
        ("estimation time", format!("{:.3} ms/frame", e.ms_per_frame)),
        ("quality mean", format!("{:.0}", e.quality_mean)),
    ];
    for (label, value) in rows {
        println!("  {label:<22} {value}");
    }
}

/// A figure of the valid frames, or why there is none.
fn or_no_valid_frame(value: Option<f64>, show: impl Fn(f64) -> String) -> String {
    value.map_or_else(|| "– (no valid frame after the still period)".into(), show)
}

/// `piflow eval`.
pub fn run(args: &EvalArgs) -> Result<(), EvalError> {
    let (ds, rows) = load_and_replay(&args.dir, &args.pipeline)?;
    let truth_file = args.dir.join("truth.csv");
    if ds.truth.is_empty() {
        return Err(EvalError::Truth {
            file: truth_file,
            message: "no ground truth in this dataset (a recording from the sensor has none): \
                      nothing to evaluate; `piflow replay` gives its estimates"
                .into(),
        });
    }
    let paired = pair(&rows, &ds.truth, &truth_file)?;
    let evaluation = evaluate(&paired, rest_of(&ds.meta));
    if args.json {
        let json = serde_json::to_string(&evaluation).map_err(|e| EvalError::Truth {
            file: truth_file.clone(),
            message: e.to_string(),
        })?;
        println!("{json}");
    } else {
        print_table(&args.dir.display().to_string(), &evaluation);
    }
    if let Some(file) = &args.plot {
        plot(&paired, file)?;
    }
    if let Some(file) = &args.per_frame {
        let written = std::fs::File::create(file)
            .and_then(|f| write_per_frame(&paired, evaluation.rest_s, std::io::BufWriter::new(f)));
        written.map_err(|e| EvalError::Output {
            file: file.clone(),
            message: e.to_string(),
        })?;
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::dataset::Pose;
    use crate::estimation::flow::cme::Selection;
    use crate::estimation::odometry::Estimate;

    fn row(
        frame: usize,
        position: [f32; 2],
        velocity: [f32; 2],
        yaw: f32,
        quality: u8,
    ) -> ReplayRow {
        ReplayRow {
            frame,
            estimate: Estimate {
                t_us: frame as u64 * 100_000,
                position,
                velocity,
                yaw,
                quality,
                status: if quality > 0 {
                    FrameStatus::Ok
                } else {
                    FrameStatus::NoConsensus
                },
                ..Estimate::default()
            },
            selection: Some(Selection::NoMotionInfo),
            range: None,
            elapsed_us: 500.0,
        }
    }

    fn truth(frame: u32, x: f64, vx: f64, yaw: f64) -> TruthRow {
        TruthRow {
            frame,
            t_us: u64::from(frame) * 100_000,
            pose: Pose {
                x,
                yaw,
                ..Pose::default()
            },
            vx,
            ..TruthRow::default()
        }
    }

    #[test]
    fn metrics_against_known_errors() {
        // Truth moves 1 m per frame along x; the estimate is 0.1 m/s fast
        // and 2 cm behind at the end, 1° off in yaw, one frame invalid.
        let truth: Vec<TruthRow> = (0..=4).map(|k| truth(k, f64::from(k), 10.0, 0.0)).collect();
        let yaw = 1f32.to_radians();
        let rows = [
            row(1, [1.0, 0.0], [10.1, 0.0], yaw, 200),
            row(2, [2.0, 0.0], [10.1, 0.0], yaw, 200),
            row(3, [3.0, 0.0], [0.0, 0.0], yaw, 0),
            row(4, [3.98, 0.0], [10.1, 0.0], yaw, 100),
        ];
        let paired = pair(&rows, &truth, Path::new("truth.csv")).unwrap();
        let e = evaluate(&paired, 0.0);
        assert_eq!((e.frames, e.valid_frames, e.scored_frames), (4, 3, 4));
        assert!((e.distance_m - 4.0).abs() < 1e-9);
        let (mean, std) = (e.vel_err_mean_mps.unwrap(), e.vel_err_std_mps.unwrap());
        assert!((mean - 0.1).abs() < 1e-5 && std < 1e-5);
        assert!((e.yaw_err_mean_deg - 1.0).abs() < 1e-4);
        assert!((e.final_pos_err_m - 0.02).abs() < 1e-5);
        assert!((e.drift_pct - 0.5).abs() < 1e-3);
        assert!((e.ms_per_frame - 0.5).abs() < 1e-9);
        assert!((e.quality_mean - 125.0).abs() < 1e-9);
    }

    #[test]
    fn without_a_valid_frame_there_is_no_velocity_error() {
        let truth: Vec<TruthRow> = (0..=3).map(|k| truth(k, f64::from(k), 10.0, 0.0)).collect();
        let rows = [1, 2, 3].map(|k| row(k, [0.0, 0.0], [0.0, 0.0], 0.0, 0));
        let paired = pair(&rows, &truth, Path::new("truth.csv")).unwrap();
        let e = evaluate(&paired, 0.0);
        assert_eq!((e.frames, e.valid_frames), (3, 0));
        let none = (
            e.vel_err_mean_mps,
            e.vel_err_std_mps,
            e.yaw_rate_err_mean_dps,
        );
        assert_eq!(none, (None, None, None));
        let json = serde_json::to_value(&e).unwrap();
        assert!(json["vel_err_mean_mps"].is_null(), "{json}");
    }

    #[test]
    fn frames_of_the_still_period_are_left_out_of_the_error_means() {
        // Frames every 0.1 s, still for 0.3 s: frames 1 and 2 are in the
        // still period with large errors; frame 3 (at exactly 0.3 s) is the
        // first scored one.
        let truth: Vec<TruthRow> = (0..=6)
            .map(|k| truth(k, f64::from(k.saturating_sub(3)), 0.0, 0.0))
            .collect();
        let deg = 1f32.to_radians();
        let rows = [
            row(1, [0.0, 0.0], [1.0, 0.0], 10.0 * deg, 255),
            row(2, [0.0, 0.0], [1.0, 0.0], 10.0 * deg, 255),
            row(3, [0.0, 0.0], [0.1, 0.0], 2.0 * deg, 255),
            row(4, [1.0, 0.0], [0.2, 0.0], 2.0 * deg, 255),
            row(5, [2.0, 0.0], [0.2, 0.0], 2.0 * deg, 255),
            row(6, [3.1, 0.0], [0.2, 0.0], 2.0 * deg, 255),
        ];
        let paired = pair(&rows, &truth, Path::new("truth.csv")).unwrap();
        let all = evaluate(&paired, 0.0);
        let moving = evaluate(&paired, 0.3);
        assert_eq!((all.scored_frames, moving.scored_frames), (6, 4));
        assert_eq!((moving.frames, moving.valid_frames), (6, 6));
        assert!(
            (all.vel_err_mean_mps.unwrap() - 0.45).abs() < 1e-6,
            "{all:?}"
        );
        assert!(
            (moving.vel_err_mean_mps.unwrap() - 0.175).abs() < 1e-6,
            "{moving:?}"
        );
        assert!((all.yaw_err_mean_deg - 14.0 / 3.0).abs() < 1e-4, "{all:?}");
        assert!((moving.yaw_err_mean_deg - 2.0).abs() < 1e-4, "{moving:?}");
        assert_eq!(moving.rest_s, 0.3);
        // Path length, final error and drift cover the whole run either way.
        assert!((moving.distance_m - 3.0).abs() < 1e-9);
        assert!((moving.final_pos_err_m - 0.1).abs() < 1e-6);
        assert_eq!(
            (all.distance_m, all.final_pos_err_m, all.drift_pct),
            (moving.distance_m, moving.final_pos_err_m, moving.drift_pct)
        );
    }

    #[test]
    fn per_frame_rows_carry_estimate_truth_and_errors() {
        let truth: Vec<TruthRow> = (0..=2).map(|k| truth(k, f64::from(k), 10.0, 0.0)).collect();
        let rows = [
            row(1, [1.0, 0.0], [10.5, 0.0], 0.0, 0),
            row(2, [2.0, 0.0], [10.1, 0.0], 1f32.to_radians(), 200),
        ];
        let paired = pair(&rows, &truth, Path::new("truth.csv")).unwrap();
        let mut out = Vec::new();
        write_per_frame(&paired, 0.15, &mut out).unwrap();
        let text = String::from_utf8(out).unwrap();
        let lines: Vec<&str> = text.lines().collect();
        assert_eq!(lines[0], PER_FRAME_HEADER);
        let cells = |line: &str| line.split(',').map(str::to_owned).collect::<Vec<_>>();
        let columns = PER_FRAME_HEADER.split(',').count();
        let (first, second) = (cells(lines[1]), cells(lines[2]));
        assert_eq!(
            (first.len(), second.len(), lines.len()),
            (columns, columns, 3)
        );
        // Frame 1 (0.1 s) is in the still period and has no velocity.
        assert_eq!(&first[..4], ["1", "0.100000", "0", "NoConsensus"]);
        assert_eq!(first[10], "");
        assert_eq!(&second[..6], ["2", "0.200000", "1", "Ok", "200", "0"]);
        let number = |s: &str| s.parse::<f64>().unwrap();
        assert!((number(&second[10]) - 0.1).abs() < 1e-5, "{}", second[10]);
        assert!((number(&second[13]) - 1.0).abs() < 1e-4, "{}", second[13]);
    }

    #[test]
    fn missing_truth_is_an_error_naming_the_file() {
        let truth = [truth(0, 0.0, 0.0, 0.0)];
        let rows = [row(1, [0.0; 2], [0.0; 2], 0.0, 1)];
        let err = pair(&rows, &truth, Path::new("/d/truth.csv")).unwrap_err();
        assert_eq!(err.to_string(), "/d/truth.csv: no ground truth for frame 1");
    }

    #[test]
    fn yaw_error_wraps() {
        assert!((wrap(3.0 * std::f64::consts::PI) - std::f64::consts::PI).abs() < 1e-12);
        assert!((wrap(-0.1) + 0.1).abs() < 1e-12);
    }

    #[test]
    fn plot_is_written() {
        let truth: Vec<TruthRow> = (0..=20)
            .map(|k| truth(k, f64::from(k) * 0.1, 1.0, 0.0))
            .collect();
        let rows: Vec<ReplayRow> = (1..=20)
            .map(|k| row(k, [k as f32 * 0.1, 0.01], [1.0, 0.0], 0.0, 255))
            .collect();
        let paired = pair(&rows, &truth, Path::new("truth.csv")).unwrap();
        let dir = tempfile::tempdir().unwrap();
        let file = dir.path().join("eval.png");
        plot(&paired, &file).unwrap();
        let bytes = std::fs::read(&file).unwrap();
        assert_eq!(&bytes[1..4], b"PNG");
    }
}
