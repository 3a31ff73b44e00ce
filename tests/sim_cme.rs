//! The CME emulator against ground truth: buffer format, pure translation,
//! rotation about the optical axis.

use piflow::estimation::flow::cme::frame_bytes;
use piflow::estimation::flow::cme::grid;
use piflow::sim::camera::CameraModel;
use piflow::sim::cme::CmeEmulator;
use piflow::sim::ground::Ground;
use piflow::sim::render::{ground_point, view_pixel, Renderer};
use piflow::sim::texture::{Texture, TextureSpec};
use piflow::sim::{NoiseLevel, Pose, Rig, Scenario, Trajectory, TEXEL_M};

fn renderer(spec: &TextureSpec, width: u32, height: u32) -> Renderer {
    let texture = Texture::load(spec, 7).expect("texture loads");
    let ground = Ground::new(texture, TEXEL_M, 11);
    Renderer::new(CameraModel::camera_v2(width, height), width, height, ground)
}

fn render(r: &mut Renderer, pose: &Pose) -> Vec<u8> {
    let n = (r.width() * r.height()) as usize;
    let (mut acc, mut frame) = (vec![0.0; n], vec![0; n]);
    r.render(pose, &mut acc, &mut frame);
    frame
}

/// Decoded entries `(x, y, sad)` of one buffer, row-major, padding included.
fn entries(buffer: &[u8]) -> Vec<(i8, i8, u16)> {
    buffer
        .chunks_exact(4)
        .map(|e| (e[0] as i8, e[1] as i8, u16::from_le_bytes([e[2], e[3]])))
        .collect()
}

/// CME vectors of `cur` against `prev`.
fn vectors(width: u32, height: u32, prev: &[u8], cur: &[u8]) -> Vec<(i8, i8, u16)> {
    let mut cme = CmeEmulator::new(width, height);
    let mut out = vec![0; cme.frame_bytes()];
    cme.process(prev, &mut out);
    cme.process(cur, &mut out);
    entries(&out)
}

/// True vector (prev − cur) of every macroblock centre, from the exact
/// projection of the ground point it sees; `None` near the border.
fn true_vectors(
    camera: &CameraModel,
    width: u32,
    height: u32,
    prev: &Pose,
    cur: &Pose,
) -> Vec<Option<(f64, f64)>> {
    let (cols, rows) = grid(width, height);
    let mut out = Vec::new();
    for by in 0..rows {
        for bx in 0..cols {
            let (u, v) = (bx as f64 * 16.0 + 7.5, by as f64 * 16.0 + 7.5);
            let (xn, yn) = camera.undistort_pixel(u, v);
            let g = ground_point(cur, xn, yn);
            let inside = |p: (f64, f64)| {
                p.0 >= 8.0 && p.1 >= 8.0 && p.0 <= width as f64 - 9.0 && p.1 <= height as f64 - 9.0
            };
            let truth = view_pixel(camera, prev, g)
                .filter(|&p| bx + 1 < cols && inside(p))
                .map(|p| (p.0 - u, p.1 - v));
            out.push(truth);
        }
    }
    out
}

fn median(mut v: Vec<i32>) -> i32 {
    v.sort_unstable();
    v[v.len() / 2]
}

fn round_to_even(x: f64) -> i32 {
    2 * (x / 2.0).round() as i32
}

#[test]
fn buffer_format_on_a_noisy_flight() {
    // 200×136 is not a multiple of 16: 13 block columns + padding, 9 rows.
    let scenario = Scenario {
        trajectory: Trajectory::Flight,
        texture: TextureSpec::Procedural,
        duration_s: 1.0,
        rest_s: 0.0,
        noise: NoiseLevel::Harsh,
        width: 200,
        height: 136,
        ..Scenario::default()
    };
    assert_eq!(grid(200, 136), (14, 9));
    assert_eq!(frame_bytes(200, 136), 14 * 9 * 4);
    assert_eq!(frame_bytes(480, 480), 31 * 30 * 4);
    let mut rig = Rig::new(&scenario).expect("rig");
    let mut nonzero = 0;
    while let Some(step) = rig.step() {
        assert_eq!(step.cme.len(), 14 * 9 * 4);
        let e = entries(step.cme);
        if step.index == 0 {
            assert!(
                step.cme.iter().all(|&b| b == 0),
                "first frame carries no vectors"
            );
        }
        for (i, &(x, y, sad)) in e.iter().enumerate() {
            if i % 14 == 13 {
                assert_eq!((x, y, sad), (0, 0, 0), "padding column must be zero");
            } else {
                assert!(x % 2 == 0 && y % 2 == 0, "odd vector ({x},{y})");
                assert!(x.abs() <= 64 && y.abs() <= 64);
                nonzero += (x != 0 || y != 0) as usize;
            }
        }
    }
    assert!(nonzero > 0, "a moving camera yields vectors");
}

#[test]
fn pure_translation_gives_truth_rounded_to_even() {
    let (w, h) = (480, 480);
    let mut r = renderer(&TextureSpec::Name("gravel".into()), w, h);
    let camera = *r.camera();
    let altitude = 0.46;
    // Image displacements 6.3 px in x and −10.4 px in y at the principal point.
    let (du, dv) = (6.3, -10.4);
    let prev = Pose {
        x: 0.3,
        y: -0.2,
        altitude,
        ..Pose::default()
    };
    // prev = cur + v: the camera moved by +v·Z/f between the frames.
    let cur = Pose {
        x: prev.x + du * altitude / camera.fx,
        y: prev.y + dv * altitude / camera.fy,
        ..prev
    };
    let v = vectors(w, h, &render(&mut r, &prev), &render(&mut r, &cur));
    let blocks: Vec<_> = v
        .iter()
        .enumerate()
        .filter(|(i, _)| i % 31 != 30)
        .map(|(_, e)| *e)
        .collect();
    assert_eq!(
        median(blocks.iter().map(|e| e.0 as i32).collect()),
        round_to_even(du)
    );
    assert_eq!(
        median(blocks.iter().map(|e| e.1 as i32).collect()),
        round_to_even(dv)
    );
    // Block by block against the exact (distorted) field.
    let truth = true_vectors(&camera, w, h, &prev, &cur);
    let (mut good, mut total) = (0, 0);
    for (e, t) in v.iter().zip(&truth) {
        if let Some((tx, ty)) = t {
            total += 1;
            good += ((e.0 as f64 - tx).abs() <= 1.5 && (e.1 as f64 - ty).abs() <= 1.5) as usize;
        }
    }
    assert!(
        good * 100 >= total * 95,
        "{good}/{total} blocks within 1.5 px of the truth"
    );
}

#[test]
fn rotation_about_the_optical_axis_follows_the_rotation_field() {
    let (w, h) = (480, 480);
    let mut r = renderer(&TextureSpec::Name("grass".into()), w, h);
    let camera = *r.camera();
    let prev = Pose {
        x: 1.0,
        y: 2.0,
        altitude: 0.8,
        yaw: 0.4,
        ..Pose::default()
    };
    // 4° per frame: up to ~24 px at the image corners.
    let cur = Pose {
        yaw: prev.yaw + 4f64.to_radians(),
        ..prev
    };
    let v = vectors(w, h, &render(&mut r, &prev), &render(&mut r, &cur));
    let truth = true_vectors(&camera, w, h, &prev, &cur);
    let (mut good, mut total, mut largest) = (0, 0, 0.0f64);
    for (e, t) in v.iter().zip(&truth) {
        if let Some((tx, ty)) = t {
            total += 1;
            largest = largest.max(tx.hypot(*ty));
            good += ((e.0 as f64 - tx).abs() <= 1.5 && (e.1 as f64 - ty).abs() <= 1.5) as usize;
        }
    }
    assert!(
        largest > 20.0,
        "the field must exercise large vectors ({largest})"
    );
    assert!(
        good * 100 >= total * 90,
        "{good}/{total} blocks within 1.5 px of the rotation field"
    );
}

#[test]
fn large_translation_near_the_search_limit() {
    let (w, h) = (320, 240);
    let mut r = renderer(&TextureSpec::Procedural, w, h);
    let camera = *r.camera();
    let altitude = 1.0;
    let (du, dv) = (-50.2, 37.9);
    let prev = Pose {
        altitude,
        ..Pose::default()
    };
    let cur = Pose {
        x: du * altitude / camera.fx,
        y: dv * altitude / camera.fy,
        ..prev
    };
    let v = vectors(w, h, &render(&mut r, &prev), &render(&mut r, &cur));
    let truth = true_vectors(&camera, w, h, &prev, &cur);
    let (mut good, mut total) = (0, 0);
    for (e, t) in v.iter().zip(&truth) {
        if let Some((tx, ty)) = t {
            total += 1;
            good += ((e.0 as f64 - tx).abs() <= 1.5 && (e.1 as f64 - ty).abs() <= 1.5) as usize;
        }
    }
    assert!(total > 50);
    assert!(
        good * 100 >= total * 90,
        "{good}/{total} blocks within 1.5 px"
    );
}

#[test]
fn identical_frames_give_zero_vectors_and_sad() {
    let (w, h) = (160, 128);
    let mut r = renderer(&TextureSpec::Procedural, w, h);
    let frame = render(
        &mut r,
        &Pose {
            altitude: 0.5,
            ..Pose::default()
        },
    );
    let v = vectors(w, h, &frame, &frame);
    assert!(v.iter().all(|&e| e == (0, 0, 0)));
}

/// A macroblock's CME entry beside the true field.
#[derive(Clone, Debug)]
struct Judged {
    vector: (i8, i8),
    sad: u16,
    /// Within 2 px of the true field on both axes.
    good: bool,
}

/// Every macroblock (away from the border, true motion inside the search
/// range) of every frame of a run, judged against the exact field between
/// consecutive frames: `frames[i][row][col]`, `None` where not judged.
fn judge_run(scenario: &Scenario) -> Vec<Vec<Vec<Option<Judged>>>> {
    let mut rig = Rig::new(scenario).expect("rig");
    let camera = rig.intrinsics();
    let (cols, _) = grid(scenario.width, scenario.height);
    let mut frames = Vec::new();
    let mut prev_t = None;
    while let Some((t, cme)) = rig.step().map(|s| (s.t_us, s.cme.to_vec())) {
        if let Some(pt) = prev_t {
            let truth = true_vectors(
                &camera,
                scenario.width,
                scenario.height,
                &rig.pose_at(pt),
                &rig.pose_at(t),
            );
            let judged: Vec<Option<Judged>> = entries(&cme)
                .iter()
                .zip(&truth)
                .map(|(e, t)| {
                    let (tx, ty) = (*t)?;
                    (tx.abs() < 62.0 && ty.abs() < 62.0).then(|| Judged {
                        vector: (e.0, e.1),
                        sad: e.2,
                        good: (e.0 as f64 - tx).abs() <= 2.0 && (e.1 as f64 - ty).abs() <= 2.0,
                    })
                })
                .collect();
            frames.push(judged.chunks(cols).map(<[_]>::to_vec).collect());
        }
        prev_t = Some(t);
    }
    frames
}

/// Fraction of the judged macroblocks whose vector is within 2 px of the truth.
fn good_fraction(frames: &[Vec<Vec<Option<Judged>>>]) -> f64 {
    let judged = frames.iter().flatten().flatten().flatten();
    let (good, total) = judged.fold((0, 0), |(g, t), j| (g + j.good as usize, t + 1));
    good as f64 / total as f64
}

/// A short run moving from the first frame (no still period: these tests
/// judge the emulator on moving frames).
fn run_scenario(trajectory: Trajectory, texture: &str, noise: NoiseLevel) -> Scenario {
    Scenario {
        trajectory,
        texture: texture.parse().expect("texture"),
        duration_s: 3.0,
        rest_s: 0.0,
        noise,
        width: 320,
        height: 240,
        ..Scenario::default()
    }
}

#[test]
fn whole_runs_have_the_intended_share_of_wrong_vectors() {
    // Without injected failures the search itself is nearly perfect; with
    // them, the bad share is the hardware-like band of the noise level.
    let cases = [
        (Trajectory::Squares, "grass", NoiseLevel::None, 0.0, 0.003),
        (Trajectory::Flight, "gravel", NoiseLevel::None, 0.0, 0.003),
        (
            Trajectory::HoverYaw,
            "procedural",
            NoiseLevel::None,
            0.0,
            0.003,
        ),
        (
            Trajectory::Squares,
            "grass",
            NoiseLevel::Nominal,
            0.10,
            0.15,
        ),
        (
            Trajectory::Circles,
            "gravel",
            NoiseLevel::Nominal,
            0.10,
            0.15,
        ),
        (Trajectory::Flight, "grass", NoiseLevel::Nominal, 0.10, 0.15),
        (
            Trajectory::HoverYaw,
            "procedural",
            NoiseLevel::Harsh,
            0.25,
            0.30,
        ),
        (Trajectory::Flight, "gravel", NoiseLevel::Harsh, 0.25, 0.30),
    ];
    for (trajectory, texture, noise, low, high) in cases {
        let bad = 1.0 - good_fraction(&judge_run(&run_scenario(trajectory, texture, noise)));
        println!(
            "{trajectory} {texture} {noise}: {:.1} % of blocks off by more than 2 px",
            100.0 * bad
        );
        assert!(
            (low..=high).contains(&bad),
            "{trajectory} on {texture}, {noise}: bad share {bad:.3} outside {low}..{high}"
        );
    }
}

#[test]
fn failures_cluster_lock_on_zero_and_some_hide_behind_a_good_sad() {
    let frames = judge_run(&run_scenario(
        Trajectory::Squares,
        "gravel",
        NoiseLevel::Nominal,
    ));
    // Clusters: horizontally or vertically adjacent wrong blocks mostly
    // share their vector (isolated wrong vectors almost never would).
    let (mut adjacent, mut shared) = (0, 0);
    for frame in &frames {
        for (r, row) in frame.iter().enumerate() {
            for (c, judged) in row.iter().enumerate() {
                let Some(a) = judged.as_ref().filter(|j| !j.good) else {
                    continue;
                };
                let right = row.get(c + 1).and_then(Option::as_ref);
                let below = frame.get(r + 1).and_then(|next| next[c].as_ref());
                for b in [right, below].into_iter().flatten().filter(|b| !b.good) {
                    adjacent += 1;
                    shared += (a.vector == b.vector) as usize;
                }
            }
        }
    }
    println!("{shared}/{adjacent} adjacent wrong pairs share their vector");
    assert!(shared >= 100, "too few clustered failures ({shared})");
    assert!(shared * 100 >= adjacent * 60, "{shared}/{adjacent} shared");

    // Zero lock-ins: wrong blocks reporting the zero vector (a uniformly
    // drawn wrong vector is zero once in 65² draws).
    let judged: Vec<&Judged> = frames.iter().flatten().flatten().flatten().collect();
    let locked = judged
        .iter()
        .filter(|j| !j.good && j.vector == (0, 0))
        .count();
    println!("{locked}/{} blocks wrongly locked on zero", judged.len());
    assert!(
        locked * 200 >= judged.len(),
        "too few zero lock-ins ({locked})"
    );

    // A SAD threshold above nearly all good matches removes a part of the
    // wrong vectors, not all of them.
    let mut good_sads: Vec<u16> = judged.iter().filter(|j| j.good).map(|j| j.sad).collect();
    good_sads.sort_unstable();
    let threshold = good_sads[good_sads.len() * 99 / 100];
    let bad: Vec<&&Judged> = judged.iter().filter(|j| !j.good).collect();
    let removed = bad.iter().filter(|j| j.sad > threshold).count() as f64 / bad.len() as f64;
    println!(
        "SAD > {threshold} (99th percentile of good matches) removes {:.1} % of the wrong vectors",
        100.0 * removed
    );
    assert!(
        (0.3..=0.9).contains(&removed),
        "SAD threshold removes {removed:.3} of wrong vectors"
    );
}

#[test]
fn no_noise_means_no_injected_failures() {
    // The rig at `none` gives exactly what the bare search gives on its frames.
    let scenario = run_scenario(Trajectory::Flight, "gravel", NoiseLevel::None);
    let mut rig = Rig::new(&scenario).expect("rig");
    let mut bare = CmeEmulator::new(scenario.width, scenario.height);
    let mut out = vec![0; bare.frame_bytes()];
    while let Some(step) = rig.step() {
        bare.process(step.frame, &mut out);
        assert_eq!(step.cme, &out[..], "frame {}", step.index);
    }
}

/// Fraction of frames whose median CME vector matches the truth velocity.
fn velocity_agreement(trajectory: Trajectory) -> f64 {
    let scenario = Scenario {
        trajectory,
        texture: TextureSpec::Name("grass".into()),
        duration_s: 12.0,
        // Moving from the first frame: still frames would agree trivially.
        rest_s: 0.0,
        noise: NoiseLevel::None,
        width: 320,
        height: 240,
        ..Scenario::default()
    };
    let mut rig = Rig::new(&scenario).expect("rig");
    let camera = rig.intrinsics();
    let (cols, _) = grid(320, 240);
    let (mut good, mut total) = (0, 0);
    while let Some(step) = rig.step() {
        if step.index == 0 {
            continue;
        }
        let e: Vec<_> = entries(step.cme)
            .into_iter()
            .enumerate()
            .filter(|(i, _)| i % cols != cols - 1)
            .map(|(_, e)| e)
            .collect();
        let mx = median(e.iter().map(|v| v.0 as i32).collect()) as f64;
        let my = median(e.iter().map(|v| v.1 as i32).collect()) as f64;
        // prev = cur + v = f·(velocity·dt)/Z along the sensor axes.
        let t = &step.truth;
        let ex = camera.fx * t.vx / scenario.fps as f64 / t.pose.altitude;
        let ey = camera.fy * t.vy / scenario.fps as f64 / t.pose.altitude;
        total += 1;
        good += ((mx - ex).abs() <= 1.6 && (my - ey).abs() <= 1.6) as usize;
    }
    good as f64 / total as f64
}

#[test]
fn median_vector_matches_truth_velocity_in_the_heading_frame() {
    // Squares move along both sensor axes in both directions (signs);
    // circles turn the heading with the path (the velocity's frame).
    for trajectory in [Trajectory::Squares, Trajectory::Circles] {
        let agreement = velocity_agreement(trajectory);
        assert!(agreement >= 0.9, "{trajectory}: {agreement:.3} of frames");
    }
}
