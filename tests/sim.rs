//! The simulated rig: determinism, trajectories within their specification,
//! sensor models, textures.

use piflow::sim::sensors::{GYRO_PERIOD_US, SONAR_PERIOD_US};
use piflow::sim::texture::{texture_dirs, Texture};
use piflow::sim::trajectory::{body_rate, Path, Pose};
use piflow::sim::{NoiseLevel, Rig, Scenario, SimError, TextureSpec, Trajectory};
use std::f64::consts::PI;

fn small(trajectory: Trajectory, noise: NoiseLevel, duration_s: f32) -> Scenario {
    Scenario {
        trajectory,
        texture: TextureSpec::Name("grass".into()),
        duration_s,
        noise,
        width: 64,
        height: 48,
        ..Scenario::default()
    }
}

/// Every output of a run, flattened to bytes.
fn run_bytes(scenario: &Scenario, threads: usize) -> Vec<u8> {
    let mut rig = Rig::new(scenario).expect("rig");
    rig.set_render_threads(threads);
    let mut out = Vec::new();
    while let Some(step) = rig.step() {
        out.extend_from_slice(step.frame);
        out.extend_from_slice(step.cme);
        out.extend(
            step.gyro
                .iter()
                .flat_map(|g| g.rate.iter().flat_map(|r| r.to_le_bytes())),
        );
        out.extend(step.range.iter().flat_map(|r| r.distance_m.to_le_bytes()));
        out.extend(format!("{:?}", step.truth).bytes());
    }
    out
}

#[test]
fn same_seed_same_bytes_other_seed_other_bytes() {
    let mut scenario = small(Trajectory::Flight, NoiseLevel::Harsh, 0.5);
    scenario.texture = TextureSpec::Procedural;
    // Still, then moving: both parts of a run are covered.
    scenario.rest_s = 0.2;
    let a = run_bytes(&scenario, 1);
    assert_eq!(a, run_bytes(&scenario, 1));
    assert_eq!(
        a,
        run_bytes(&scenario, 3),
        "output independent of render threads"
    );
    scenario.seed = 2;
    assert_ne!(a, run_bytes(&scenario, 1));
}

#[test]
fn frame_count_and_timestamps() {
    let scenario = Scenario {
        fps: 25.0,
        ..small(Trajectory::Squares, NoiseLevel::None, 2.0)
    };
    let mut rig = Rig::new(&scenario).expect("rig");
    let mut times = Vec::new();
    while let Some(step) = rig.step() {
        assert_eq!(step.index as usize, times.len());
        assert_eq!(step.frame.len(), 64 * 48);
        times.push(step.t_us);
    }
    assert_eq!(times.len(), 50);
    assert!(times[0] > 0);
    assert!(times.windows(2).all(|w| w[1] - w[0] == 40_000));
}

/// Horizontal speed, altitude and yaw rate sampled every 10 ms.
fn profile(path: &Path, duration: f64) -> Vec<(Pose, f64, f64)> {
    let h = 1e-3;
    (0..(duration * 100.0) as usize)
        .map(|i| {
            let t = i as f64 * 0.01;
            let (a, b) = (path.pose(t - h), path.pose(t + h));
            let speed = (b.x - a.x).hypot(b.y - a.y) / (2.0 * h);
            (path.pose(t), speed, (b.yaw - a.yaw) / (2.0 * h))
        })
        .collect()
}

#[test]
fn table_trajectories_stay_within_their_specification() {
    for kind in [Trajectory::Squares, Trajectory::Circles] {
        for seed in 1..4 {
            let path = Path::new(kind, None, seed, 120.0);
            let samples = profile(&path, 120.0);
            let max_speed = samples.iter().map(|s| s.1).fold(0.0, f64::max);
            let moving: Vec<f64> = samples.iter().map(|s| s.1).filter(|&v| v > 0.05).collect();
            assert!(
                (0.3..=0.55).contains(&max_speed),
                "{kind} seed {seed}: max speed {max_speed}"
            );
            assert!(moving.len() * 2 > samples.len(), "{kind}: mostly moving");
            for (pose, _, _) in &samples {
                assert!(
                    (pose.altitude - 0.46).abs() < 0.005,
                    "{kind}: altitude {}",
                    pose.altitude
                );
                assert!(
                    pose.roll.abs() < 0.5f64.to_radians() && pose.pitch.abs() < 0.5f64.to_radians()
                );
            }
            let extent = samples
                .iter()
                .map(|s| s.0.x.hypot(s.0.y))
                .fold(0.0, f64::max);
            assert!(
                (0.8..2.5).contains(&extent),
                "{kind}: ~1 m paths (extent {extent})"
            );
        }
    }
}

#[test]
fn squares_keep_heading_and_circles_turn_with_the_path() {
    let squares = profile(&Path::new(Trajectory::Squares, None, 1, 60.0), 60.0);
    assert!(squares.iter().all(|s| s.0.yaw.abs() < 1.0f64.to_radians()));
    let circles = profile(&Path::new(Trajectory::Circles, None, 1, 60.0), 60.0);
    let turned = circles.last().map(|s| s.0.yaw).unwrap_or(0.0);
    assert!(
        turned > 2.0 * PI,
        "several laps in a minute (turned {turned} rad)"
    );
}

#[test]
fn hover_yaw_turns_in_place_with_stops() {
    let path = Path::new(Trajectory::HoverYaw, Some(1.5), 3, 60.0);
    let samples = profile(&path, 60.0);
    let deg = PI / 180.0;
    assert!(samples.iter().all(|s| s.1 < 0.08), "stays in place");
    assert!(samples.iter().all(|s| (s.0.altitude - 1.5).abs() < 0.02));
    let max_rate = samples.iter().map(|s| s.2.abs()).fold(0.0, f64::max);
    assert!(
        max_rate > 20.0 * deg && max_rate < 65.0 * deg,
        "max yaw rate {} °/s",
        max_rate / deg
    );
    let stopped = samples.iter().filter(|s| s.2.abs() < 1.0 * deg).count();
    assert!(stopped * 10 > samples.len(), "some stops");
}

#[test]
fn flight_stays_within_its_envelope() {
    for seed in 1..4 {
        let path = Path::new(Trajectory::Flight, None, seed, 180.0);
        let samples = profile(&path, 180.0);
        let deg = PI / 180.0;
        let max_speed = samples.iter().map(|s| s.1).fold(0.0, f64::max);
        assert!(
            max_speed <= 2.0 && max_speed > 1.0,
            "seed {seed}: max speed {max_speed}"
        );
        let (lo, hi) = samples.iter().fold((9.0f64, 0.0f64), |(l, h), s| {
            (l.min(s.0.altitude), h.max(s.0.altitude))
        });
        assert!(
            lo >= 1.0 && hi <= 3.0 && hi - lo > 0.5,
            "seed {seed}: altitude {lo}..{hi}"
        );
        let tilt = samples
            .iter()
            .map(|s| s.0.roll.abs().max(s.0.pitch.abs()))
            .fold(0.0, f64::max);
        assert!(
            tilt > 1.0 * deg && tilt <= 3.0 * deg + 1e-9,
            "seed {seed}: tilt {}",
            tilt / deg
        );
        let (ylo, yhi) = samples.iter().fold((0.0f64, 0.0f64), |(l, h), s| {
            (l.min(s.0.yaw), h.max(s.0.yaw))
        });
        assert!(yhi - ylo > 90.0 * deg, "seed {seed}: yaw turns");
    }
}

#[test]
fn body_rate_of_a_pure_yaw_is_about_z() {
    let a = Pose {
        yaw: 0.3,
        ..Pose::default()
    };
    let b = Pose {
        yaw: 0.31,
        ..Pose::default()
    };
    let w = body_rate(&a, &b, 0.1);
    assert!(w[0].abs() < 1e-9 && w[1].abs() < 1e-9 && (w[2] - 0.1).abs() < 1e-9);
    // Roll at zero attitude is a rotation about sensor x.
    let c = Pose {
        roll: 0.02,
        ..Pose::default()
    };
    let w = body_rate(&Pose::default(), &c, 1.0);
    assert!((w[0] - 0.02).abs() < 1e-9 && w[1].abs() < 1e-9 && w[2].abs() < 1e-9);
}

#[test]
fn gyro_runs_at_800_hz_and_reads_the_scaled_true_rate_plus_its_warming_bias() {
    let scenario = small(Trajectory::Flight, NoiseLevel::Nominal, 10.0);
    let mut rig = Rig::new(&scenario).expect("rig");
    let gyro = rig.gyro().clone();
    let scale = gyro.scale_error();
    let (mut samples, mut frame_times) = (Vec::new(), Vec::<u64>::new());
    while let Some(step) = rig.step() {
        for g in step.gyro {
            assert!(
                frame_times.last().is_none_or(|&t| g.t_us > t) && g.t_us <= step.t_us,
                "sample in (prev, this]"
            );
        }
        samples.extend_from_slice(step.gyro);
        frame_times.push(step.t_us);
    }
    assert!(
        samples[0].t_us < frame_times[0],
        "the first frame interval is covered"
    );
    assert!(samples
        .windows(2)
        .all(|w| w[1].t_us - w[0].t_us == GYRO_PERIOD_US));
    assert_eq!(GYRO_PERIOD_US, 1250);
    let n = samples.len() as f64;
    for axis in 0..3 {
        let expected =
            |t_us| rig.body_rate_at(t_us)[axis] * (1.0 + scale[axis]) + gyro.bias_at(t_us)[axis];
        let error: f64 = samples
            .iter()
            .map(|g| g.rate[axis] as f64 - expected(g.t_us))
            .sum::<f64>()
            / n;
        // Noise: 0.011 °/s/√Hz over 400 Hz → σ ≈ 0.0038 rad/s per sample.
        let tolerance = 4.0 * 0.0038 / n.sqrt() + 1e-4;
        assert!(error.abs() < tolerance, "axis {axis}: mean error {error}");
        let deg = gyro.bias()[axis].abs().to_degrees();
        assert!((0.5..=2.0).contains(&deg), "nominal bias {deg} °/s");
        assert!(scale[axis].abs() <= 0.01, "nominal scale error {scale:?}");
    }
}

#[test]
fn sonar_quantisation_rate_minimum_and_dropouts() {
    // Flying 0.25 m above the ground: the HRLV-EZ4 reads its 300 mm minimum.
    let mut scenario = small(Trajectory::HoverYaw, NoiseLevel::None, 5.0);
    scenario.altitude_m = Some(0.25);
    let mut rig = Rig::new(&scenario).expect("rig");
    let mut low = Vec::new();
    while let Some(step) = rig.step() {
        low.extend_from_slice(step.range);
    }
    assert!(
        low.len() >= 49 && low.len() <= 51,
        "10 Hz: {} readings in 5 s",
        low.len()
    );
    assert!(low.iter().all(|r| r.distance_m == 0.3));
    assert!(low
        .windows(2)
        .all(|w| w[1].t_us - w[0].t_us == SONAR_PERIOD_US));

    let scenario = small(Trajectory::Flight, NoiseLevel::Harsh, 30.0);
    let mut rig = Rig::new(&scenario).expect("rig");
    let mut readings = Vec::new();
    while let Some(step) = rig.step() {
        readings.extend_from_slice(step.range);
    }
    let mut truth_err = Vec::new();
    for r in &readings {
        let mm = r.distance_m as f64 * 1000.0;
        assert!((mm - mm.round()).abs() < 1e-3, "1 mm steps: {mm}");
        assert!((0.3..=5.0).contains(&r.distance_m));
        let p = rig.pose_at(r.t_us);
        truth_err.push((r.distance_m as f64 - p.altitude / (p.roll.cos() * p.pitch.cos())).abs());
    }
    let missing = 300 - readings.len();
    assert!(
        missing > 3 && missing < 40,
        "harsh dropouts: {missing} of 300"
    );
    let outliers = truth_err.iter().filter(|&&e| e > 0.05).count();
    assert!(outliers > 0 && outliers < 30, "harsh outliers: {outliers}");
    let good: Vec<f64> = truth_err.iter().copied().filter(|&e| e <= 0.05).collect();
    let rms = (good.iter().map(|e| e * e).sum::<f64>() / good.len() as f64).sqrt();
    assert!(rms > 0.002 && rms < 0.01, "harsh noise rms {rms}");
}

#[test]
fn parse_names_and_list_valid_ones() {
    assert_eq!("hover-yaw".parse::<Trajectory>(), Ok(Trajectory::HoverYaw));
    assert_eq!("harsh".parse::<NoiseLevel>(), Ok(NoiseLevel::Harsh));
    let err = "spiral".parse::<Trajectory>().unwrap_err();
    assert!(err.contains("squares, circles, hover-yaw, flight"), "{err}");
    let err = "loud".parse::<NoiseLevel>().unwrap_err();
    assert!(err.contains("none, nominal, harsh"), "{err}");
    assert_eq!(
        "procedural".parse::<TextureSpec>(),
        Ok(TextureSpec::Procedural)
    );
    assert_eq!(
        "gravel".parse::<TextureSpec>(),
        Ok(TextureSpec::Name("gravel".into()))
    );
    assert_eq!(
        "dir/x.png".parse::<TextureSpec>(),
        Ok(TextureSpec::Path("dir/x.png".into()))
    );
}

#[test]
fn unknown_texture_error_lists_where_it_looked() {
    let err = Texture::load(&TextureSpec::Name("marble".into()), 1).unwrap_err();
    let SimError::Texture(message) = err else {
        panic!("texture error expected")
    };
    assert!(message.contains("marble.png"));
    for dir in texture_dirs() {
        assert!(message.contains(&dir.display().to_string()), "{message}");
    }
}

#[test]
fn texture_from_a_png_path() {
    let dir = tempfile::tempdir().expect("tempdir");
    let path = dir.path().join("stripes.png");
    let (w, h) = (96u32, 80u32);
    let pixels: Vec<u8> = (0..w * h)
        .map(|i| if (i % w) / 8 % 2 == 0 { 40 } else { 200 })
        .collect();
    {
        let file = std::fs::File::create(&path).expect("create");
        let mut encoder = png::Encoder::new(std::io::BufWriter::new(file), w, h);
        encoder.set_color(png::ColorType::Grayscale);
        encoder.set_depth(png::BitDepth::Eight);
        let mut writer = encoder.write_header().expect("header");
        writer.write_image_data(&pixels).expect("data");
    }
    let texture = Texture::load(&TextureSpec::Path(path.clone()), 1).expect("loads");
    assert_eq!(texture.size(), (96, 80));
    assert_eq!(texture.levels[0].texels[0], 40.0);
    assert_eq!(texture.levels[0].texels[8], 200.0);
    assert!((texture.mean - 120.0).abs() < 1.0);
    std::fs::write(&path, b"not a png").expect("write");
    let err = Texture::load(&TextureSpec::Path(path), 1).unwrap_err();
    assert!(err.to_string().contains("stripes.png"), "{err}");
}

#[test]
fn scenario_out_of_range_is_an_error() {
    let bad = [
        Scenario {
            fps: 0.0,
            ..Scenario::default()
        },
        Scenario {
            width: 8,
            ..Scenario::default()
        },
        Scenario {
            duration_s: -1.0,
            ..Scenario::default()
        },
        Scenario {
            altitude_m: Some(f32::NAN),
            ..Scenario::default()
        },
        Scenario {
            rest_s: -1.0,
            ..Scenario::default()
        },
    ];
    for s in bad {
        assert!(matches!(Rig::new(&s), Err(SimError::Scenario(_))), "{s:?}");
    }
}

/// Standard deviation of the change of mean frame brightness between frames.
fn brightness_jitter(noise: NoiseLevel) -> f64 {
    let scenario = Scenario {
        width: 160,
        height: 160,
        ..small(Trajectory::HoverYaw, noise, 3.0)
    };
    let mut rig = Rig::new(&scenario).expect("rig");
    let mut means = Vec::new();
    while let Some(step) = rig.step() {
        means.push(step.frame.iter().map(|&p| p as f64).sum::<f64>() / step.frame.len() as f64);
    }
    let d: Vec<f64> = means.windows(2).map(|w| w[1] - w[0]).collect();
    let mean = d.iter().sum::<f64>() / d.len() as f64;
    (d.iter().map(|x| (x - mean).powi(2)).sum::<f64>() / d.len() as f64).sqrt()
}

#[test]
fn harsh_noise_flickers_and_none_does_not() {
    let none = brightness_jitter(NoiseLevel::None);
    let harsh = brightness_jitter(NoiseLevel::Harsh);
    // 4 % gain σ on a mean near 120 → ~7 gray levels frame to frame.
    assert!(none < 0.5, "none: {none}");
    assert!(harsh > 3.0, "harsh: {harsh}");
}

#[test]
fn truth_velocity_integrates_to_truth_position_and_gyro_to_yaw() {
    for trajectory in [
        Trajectory::Circles,
        Trajectory::Flight,
        Trajectory::HoverYaw,
    ] {
        let scenario = small(trajectory, NoiseLevel::None, 20.0);
        let mut rig = Rig::new(&scenario).expect("rig");
        let (mut truth, mut gyro) = (Vec::new(), Vec::new());
        while let Some(step) = rig.step() {
            truth.push(step.truth);
            gyro.extend_from_slice(step.gyro);
        }
        // Velocity is in the current heading frame: rotate by yaw into the
        // start frame and integrate (trapezoids at 30 Hz).
        let (mut x, mut y) = (0.0, 0.0);
        for w in truth.windows(2) {
            let dt = (w[1].t_us - w[0].t_us) as f64 * 1e-6;
            let start_frame = |r: &piflow::dataset::TruthRow| {
                let (s, c) = r.pose.yaw.sin_cos();
                (c * r.vx - s * r.vy, s * r.vx + c * r.vy)
            };
            let (a, b) = (start_frame(&w[0]), start_frame(&w[1]));
            x += 0.5 * (a.0 + b.0) * dt;
            y += 0.5 * (a.1 + b.1) * dt;
        }
        let last = truth.last().expect("frames");
        let path: f64 = truth
            .windows(2)
            .map(|w| (w[1].pose.x - w[0].pose.x).hypot(w[1].pose.y - w[0].pose.y))
            .sum();
        let error = (x - last.pose.x).hypot(y - last.pose.y);
        assert!(
            error < 0.002 * path.max(1.0),
            "{trajectory}: integrated {x:.3},{y:.3} vs {:.3},{:.3}",
            last.pose.x,
            last.pose.y
        );
        // Gyro z (no noise, no bias) integrates to the heading change; the
        // small tilt makes body z differ slightly from the vertical.
        let first = gyro.partition_point(|g| g.t_us <= truth[0].t_us);
        let end = gyro.partition_point(|g| g.t_us <= last.t_us);
        let yaw: f64 = gyro[first..end]
            .iter()
            .map(|g| g.rate[2] as f64 * 1.25e-3)
            .sum();
        let tolerance = 0.02 * last.pose.yaw.abs() + 0.02;
        assert!(
            (yaw - last.pose.yaw).abs() < tolerance,
            "{trajectory}: gyro yaw {yaw:.4} vs truth {:.4}",
            last.pose.yaw
        );
        assert!(truth.iter().all(|r| r.pose.altitude > 0.3));
    }
}

/// The frames of a run.
fn frames_of(scenario: &Scenario) -> Vec<Vec<u8>> {
    let mut rig = Rig::new(scenario).expect("rig");
    let mut frames = Vec::new();
    while let Some(step) = rig.step() {
        frames.push(step.frame.to_vec());
    }
    frames
}

#[test]
fn glints_stay_in_the_image_while_the_ground_moves() {
    let mut scenario = small(Trajectory::Squares, NoiseLevel::None, 3.0);
    (scenario.width, scenario.height, scenario.rest_s) = (96, 96, 0.0);
    let plain = frames_of(&scenario);
    scenario.glint = true;
    let glinted = frames_of(&scenario);
    let saturated = |f: &[u8]| -> Vec<usize> { (0..f.len()).filter(|&i| f[i] == 255).collect() };
    let (first, last) = (&glinted[0], &glinted[glinted.len() - 1]);
    // The ground moved under the camera...
    let moved = plain[0].iter().zip(&plain[plain.len() - 1]);
    assert!(moved.filter(|(a, b)| a != b).count() > 96 * 96 / 2);
    // ...while the glints' saturated cores stayed where they were (their
    // edges follow the texture under them).
    let (start, end) = (saturated(first), saturated(last));
    let both = start.iter().filter(|i| end.contains(i)).count();
    assert!(start.len() > 40, "{} saturated pixels", start.len());
    assert!(
        both as f64 > 0.85 * start.len().max(end.len()) as f64,
        "{both} of {start:?} {end:?}"
    );
    assert!(saturated(&plain[0]).is_empty());
    // Far from the spots the image is the plain one.
    let same = |f: &[u8], g: &[u8]| f.iter().zip(g).filter(|(a, b)| a == b).count();
    assert!(same(first, &plain[0]) > 96 * 96 / 4);
}
