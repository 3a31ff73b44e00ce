//! The textured ground does not repeat inside the camera footprint, and far
//! views are filtered rather than aliased.

use piflow::sim::camera::CameraModel;
use piflow::sim::ground::Ground;
use piflow::sim::render::Renderer;
use piflow::sim::texture::{Texture, TextureSpec};
use piflow::sim::{Pose, TEXEL_M};

const W: usize = 480;

fn view(spec: &TextureSpec, pose: &Pose) -> Vec<u8> {
    let texture = Texture::load(spec, 3).expect("texture");
    let mut r = Renderer::new(
        CameraModel::camera_v2(480, 480),
        480,
        480,
        Ground::new(texture, TEXEL_M, 5),
    );
    let (mut acc, mut frame) = (vec![0.0; W * W], vec![0; W * W]);
    r.render(pose, &mut acc, &mut frame);
    frame
}

/// Smallest mean absolute difference between the 16×16 block at (bx, by)
/// and any other 16×16 block of the image at least 12 px away.
fn closest_other_block(image: &[u8], bx: usize, by: usize) -> f64 {
    let block: Vec<&[u8]> = (0..16).map(|r| &image[(by + r) * W + bx..][..16]).collect();
    let mut best = u32::MAX;
    for y in 0..=W - 16 {
        for x in 0..=W - 16 {
            if x.abs_diff(bx) < 12 && y.abs_diff(by) < 12 {
                continue;
            }
            let mut sad = 0u32;
            for (r, row) in block.iter().enumerate() {
                let other = &image[(y + r) * W + x..][..16];
                sad += row
                    .iter()
                    .zip(other)
                    .map(|(a, b)| a.abs_diff(*b) as u32)
                    .sum::<u32>();
                if sad >= best {
                    break;
                }
            }
            best = best.min(sad);
        }
    }
    best as f64 / 256.0
}

fn blocks() -> impl Iterator<Item = (usize, usize)> {
    (0..3).flat_map(|j| (0..3).map(move |i| (40 + i * 180, 40 + j * 180)))
}

#[test]
fn no_patch_of_the_view_repeats_elsewhere_in_it() {
    for spec in [TextureSpec::Name("grass".into()), TextureSpec::Procedural] {
        for altitude in [0.46, 1.5, 3.0] {
            let image = view(
                &spec,
                &Pose {
                    x: 3.1,
                    y: -7.4,
                    altitude,
                    yaw: 0.7,
                    ..Pose::default()
                },
            );
            for (bx, by) in blocks() {
                let mad = closest_other_block(&image, bx, by);
                assert!(
                    mad > 2.0,
                    "{spec} at {altitude} m: block ({bx},{by}) repeats (MAD {mad:.2})"
                );
            }
        }
    }
}

#[test]
fn the_repeat_detector_finds_a_planted_copy() {
    let mut image = view(
        &TextureSpec::Name("grass".into()),
        &Pose {
            altitude: 3.0,
            ..Pose::default()
        },
    );
    for r in 0..16 {
        let src = (40 + r) * W + 40;
        let dst = (300 + r) * W + 333;
        image.copy_within(src..src + 16, dst);
    }
    assert!(closest_other_block(&image, 40, 40) < 0.01);
}

/// Mean absolute difference of horizontally adjacent pixels.
fn roughness(image: &[u8]) -> f64 {
    let sum: u64 = image
        .chunks_exact(W)
        .flat_map(|row| row.windows(2).map(|p| p[0].abs_diff(p[1]) as u64))
        .sum();
    sum as f64 / (W * (W - 1)) as f64
}

#[test]
fn far_views_are_prefiltered() {
    // Without mip filtering, a 3 m view samples every ~6th texel and looks
    // like white noise: adjacent pixels would differ as much as random ones.
    let spec = TextureSpec::Name("gravel".into());
    let image = view(
        &spec,
        &Pose {
            altitude: 3.0,
            ..Pose::default()
        },
    );
    let mean = image.iter().map(|&p| p as f64).sum::<f64>() / image.len() as f64;
    let random_pair = image.iter().map(|&p| (p as f64 - mean).abs()).sum::<f64>()
        / image.len() as f64
        * 2f64.sqrt();
    let adjacent = roughness(&image);
    assert!(
        adjacent < 0.75 * random_pair,
        "adjacent {adjacent:.1} vs random pairs {random_pair:.1}"
    );
}

/// Mean absolute difference between pixels `du`, `dv` apart.
fn gradient(image: &[f32], du: usize, dv: usize) -> f64 {
    let mut sum = 0.0;
    let mut n = 0usize;
    for v in 0..W - dv {
        for u in 0..W - du {
            sum += (image[v * W + u] - image[(v + dv) * W + u + du]).abs() as f64;
            n += 1;
        }
    }
    sum / n as f64
}

#[test]
fn motion_blur_smears_along_the_motion_only() {
    let texture = Texture::load(&TextureSpec::Name("gravel".into()), 3).expect("texture");
    let mut r = Renderer::new(
        CameraModel::camera_v2(480, 480),
        480,
        480,
        Ground::new(texture, TEXEL_M, 5),
    );
    let centre = Pose {
        altitude: 0.46,
        ..Pose::default()
    };
    // Sub-frames spread over 8 px of motion along x, then along y.
    let step = 2.0 * 0.46 / 531.97;
    let (mut sharp, mut blurred) = (vec![0.0; W * W], vec![0.0; W * W]);
    for along_x in [true, false] {
        let poses: Vec<Pose> = (-2..=2)
            .map(|k| {
                let d = k as f64 * step;
                if along_x {
                    Pose { x: d, ..centre }
                } else {
                    Pose { y: d, ..centre }
                }
            })
            .collect();
        r.render_blurred(&centre, &poses, &mut sharp, &mut blurred);
        let ratio_u = gradient(&blurred, 1, 0) / gradient(&sharp, 1, 0);
        let ratio_v = gradient(&blurred, 0, 1) / gradient(&sharp, 0, 1);
        // Averaging shifted copies lowers every gradient a little, the
        // gradient along the motion much more.
        let (along, across) = if along_x {
            (ratio_u, ratio_v)
        } else {
            (ratio_v, ratio_u)
        };
        assert!(
            along < 0.7 * across,
            "along x: {along_x}: along {along:.3}, across {across:.3}"
        );
    }
    // Without motion, the blurred image is the sharp one.
    r.render_blurred(&centre, &[centre; 3], &mut sharp, &mut blurred);
    assert!(sharp
        .iter()
        .zip(&blurred)
        .all(|(a, b)| (a - b).abs() < 1e-3));
}
