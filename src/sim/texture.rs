//! Ground textures: 8-bit gray photographs (by name or path), a procedural
//! pattern or one of the hard patterns ([`Pattern`]: bricks, weak,
//! patchy), stored as a box-filtered mip pyramid for anti-aliased sampling.

use super::rng::{hash3, unit_f64, Rng};
use super::SimError;
use std::path::{Path, PathBuf};

/// Which texture covers the ground.
#[derive(Clone, Debug, PartialEq, Eq)]
pub enum TextureSpec {
    /// A texture in the texture directory, e.g. `grass` or `gravel.png`.
    Name(String),
    /// Any 8-bit gray PNG file.
    Path(PathBuf),
    /// Multi-scale value noise with blobs, generated from the seed.
    Procedural,
    /// A hard pattern, generated from the seed.
    Hard(Pattern),
}

/// Hard ground patterns, generated deterministically from the seed: the
/// surfaces a flow sensor meets that photographs of grass and gravel do
/// not cover.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Pattern {
    /// Periodic running-bond bricks (120×56 texels with 8-texel mortar
    /// joints, i.e. 12×5.6 cm at the ground scale): strong edges, flat
    /// faces (±4 gray levels per brick, σ 3 grain), a period well inside
    /// the flow estimators' search range.
    Bricks,
    /// Low contrast: smooth multi-scale noise (coarse octaves dominate)
    /// of σ 8 gray levels around 128, like concrete or a carpet in dim
    /// light (the procedural texture has σ 45).
    Weak,
    /// Partially textureless: the procedural texture, with about half the
    /// area replaced by large flat regions (uniform to ±0.5 gray level,
    /// blobs of 0.2–0.5 m with soft edges), like a painted floor with
    /// patches.
    Patchy,
}

impl Pattern {
    /// Every pattern, in the order of their names.
    pub const ALL: [Pattern; 3] = [Self::Bricks, Self::Weak, Self::Patchy];

    /// The `--texture` name.
    pub fn name(self) -> &'static str {
        match self {
            Self::Bricks => "bricks",
            Self::Weak => "weak",
            Self::Patchy => "patchy",
        }
    }

    /// Generates the `side`×`side` texture of this pattern for `seed`.
    pub fn generate(self, seed: u64, side: usize) -> Texture {
        let side = side.max(MIN_TEXTURE_SIDE);
        let texels = match self {
            Self::Bricks => bricks(seed, side),
            Self::Weak => weak(seed, side),
            Self::Patchy => patchy(seed, side),
        };
        Texture::from_level(Level {
            width: side,
            height: side,
            texels,
        })
    }
}

impl std::str::FromStr for TextureSpec {
    type Err = String;
    /// `procedural`, a [`Pattern`] name, a path (contains `/` or ends in
    /// `.png`) or a name.
    fn from_str(s: &str) -> Result<Self, String> {
        if s.is_empty() {
            Err(
                "empty texture name (valid: grass, gravel, procedural, bricks, weak, patchy \
                 or a PNG path)"
                    .into(),
            )
        } else if s == "procedural" {
            Ok(Self::Procedural)
        } else if let Some(p) = Pattern::ALL.into_iter().find(|p| p.name() == s) {
            Ok(Self::Hard(p))
        } else if s.contains('/') || s.ends_with(".png") && Path::new(s).exists() {
            Ok(Self::Path(PathBuf::from(s)))
        } else {
            Ok(Self::Name(s.to_string()))
        }
    }
}

impl std::fmt::Display for TextureSpec {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            Self::Name(n) => f.write_str(n),
            Self::Path(p) => write!(f, "{}", p.display()),
            Self::Procedural => f.write_str("procedural"),
            Self::Hard(p) => f.write_str(p.name()),
        }
    }
}

/// One level of a mip pyramid.
#[derive(Clone)]
pub struct Level {
    /// Width in texels.
    pub width: usize,
    /// Height in texels.
    pub height: usize,
    /// Texel values 0..255, row-major.
    pub texels: Vec<f32>,
}

impl std::fmt::Debug for Level {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "Level({}×{})", self.width, self.height)
    }
}

impl Level {
    /// Bilinear sample at texel coordinates (centre of texel (0,0) at 0,0),
    /// clamped to the edges.
    #[inline(always)]
    pub fn bilinear(&self, u: f32, v: f32) -> f32 {
        // Clamping to the last-but-one texel keeps the 2×2 neighbourhood inside.
        let u = u.clamp(0.0, self.width.saturating_sub(2) as f32);
        let v = v.clamp(0.0, self.height.saturating_sub(2) as f32);
        // (via i32: a cheaper conversion than f32 → usize; u, v ≥ 0 here)
        let (u0, v0) = (u as i32 as usize, v as i32 as usize);
        let (fu, fv) = (u - u0 as f32, v - v0 as f32);
        let i = v0 * self.width + u0;
        let t = &self.texels;
        let (a, b) = (t[i], t[i + 1]);
        let (c, d) = (t[i + self.width], t[i + self.width + 1]);
        let top = a + (b - a) * fu;
        let bottom = c + (d - c) * fu;
        top + (bottom - top) * fv
    }

    /// The next coarser level (2×2 box filter).
    fn downsample(&self) -> Level {
        let width = (self.width / 2).max(1);
        let height = (self.height / 2).max(1);
        let mut texels = Vec::with_capacity(width * height);
        for y in 0..height {
            for x in 0..width {
                let at = |dx: usize, dy: usize| {
                    let sx = (2 * x + dx).min(self.width - 1);
                    let sy = (2 * y + dy).min(self.height - 1);
                    self.texels[sy * self.width + sx]
                };
                texels.push((at(0, 0) + at(1, 0) + at(0, 1) + at(1, 1)) * 0.25);
            }
        }
        Level {
            width,
            height,
            texels,
        }
    }
}

/// A gray texture with its mip pyramid (level 0 = full resolution).
#[derive(Clone, Debug)]
pub struct Texture {
    /// Mip levels, each half the size of the previous.
    pub levels: Vec<Level>,
    /// Mean texel value.
    pub mean: f32,
}

/// Smallest texture side accepted (the aperiodic ground needs room).
pub const MIN_TEXTURE_SIDE: usize = 64;

impl Texture {
    /// Builds the pyramid from 8-bit texels.
    pub fn from_gray(width: usize, height: usize, gray: &[u8]) -> Result<Self, SimError> {
        if width < MIN_TEXTURE_SIDE || height < MIN_TEXTURE_SIDE || gray.len() != width * height {
            return Err(SimError::Texture(format!(
                "texture must be at least {MIN_TEXTURE_SIDE}×{MIN_TEXTURE_SIDE} (got {width}×{height})"
            )));
        }
        Ok(Self::from_level(Level {
            width,
            height,
            texels: gray.iter().map(|&g| g as f32).collect(),
        }))
    }

    /// Builds the pyramid above a full-resolution level.
    fn from_level(base: Level) -> Self {
        let mean = base.texels.iter().sum::<f32>() / base.texels.len() as f32;
        let mut levels = vec![base];
        while levels.len() < 8 && levels[levels.len() - 1].width > 8 {
            let next = levels[levels.len() - 1].downsample();
            levels.push(next);
        }
        Self { levels, mean }
    }

    /// Width and height of level 0.
    pub fn size(&self) -> (usize, usize) {
        (self.levels[0].width, self.levels[0].height)
    }

    /// Loads the texture a scenario names.
    pub fn load(spec: &TextureSpec, seed: u64) -> Result<Self, SimError> {
        match spec {
            TextureSpec::Procedural => Ok(procedural(seed, 1024)),
            TextureSpec::Hard(p) => Ok(p.generate(seed, 1024)),
            TextureSpec::Path(path) => load_png(path),
            TextureSpec::Name(name) => load_png(&find_named(name)?),
        }
    }
}

/// Directories searched for named textures, in order: `$PIFLOW_TEXTURES`,
/// then `shared/textures` in each parent of the crate's source directory
/// (`../shared/textures` first), then in each parent of the working directory.
pub fn texture_dirs() -> Vec<PathBuf> {
    let mut dirs: Vec<PathBuf> = Vec::new();
    if let Some(dir) = std::env::var_os("PIFLOW_TEXTURES") {
        dirs.push(PathBuf::from(dir));
    }
    let mut bases = vec![PathBuf::from(env!("CARGO_MANIFEST_DIR"))];
    bases.extend(std::env::current_dir().ok());
    for base in &bases {
        for parent in base.ancestors().skip(1) {
            let dir = parent.join("shared").join("textures");
            if !dirs.contains(&dir) {
                dirs.push(dir);
            }
        }
    }
    dirs
}

fn find_named(name: &str) -> Result<PathBuf, SimError> {
    let file = if name.ends_with(".png") {
        name.to_string()
    } else {
        format!("{name}.png")
    };
    let dirs = texture_dirs();
    dirs.iter().map(|d| d.join(&file)).find(|p| p.is_file()).ok_or_else(|| {
        let looked: Vec<String> = dirs.iter().map(|d| d.display().to_string()).collect();
        SimError::Texture(format!(
            "texture '{name}' not found: looked for {file} in {} (set PIFLOW_TEXTURES, give a path, or use 'procedural')",
            looked.join(", ")
        ))
    })
}

/// Reads a PNG and converts it to 8-bit gray (colour images by luma).
fn load_png(path: &Path) -> Result<Texture, SimError> {
    let err = |what: String| SimError::Texture(format!("{}: {what}", path.display()));
    let file = std::fs::File::open(path).map_err(|e| err(e.to_string()))?;
    let mut decoder = png::Decoder::new(std::io::BufReader::new(file));
    decoder.set_transformations(png::Transformations::EXPAND | png::Transformations::STRIP_16);
    let mut reader = decoder.read_info().map_err(|e| err(e.to_string()))?;
    let size = reader
        .output_buffer_size()
        .ok_or_else(|| err("image too large".into()))?;
    let mut buf = vec![0; size];
    let info = reader
        .next_frame(&mut buf)
        .map_err(|e| err(e.to_string()))?;
    let channels = match info.color_type {
        png::ColorType::Grayscale => 1,
        png::ColorType::GrayscaleAlpha => 2,
        png::ColorType::Rgb => 3,
        png::ColorType::Rgba => 4,
        png::ColorType::Indexed => return Err(err("unexpanded palette image".into())),
    };
    let (w, h) = (info.width as usize, info.height as usize);
    let gray: Vec<u8> = buf[..info.line_size * h]
        .chunks(info.line_size)
        .flat_map(|line| line[..w * channels].chunks(channels))
        .map(|px| match channels {
            1 | 2 => px[0],
            _ => ((px[0] as u32 * 77 + px[1] as u32 * 150 + px[2] as u32 * 29) >> 8) as u8,
        })
        .collect();
    Texture::from_gray(w, h, &gray).map_err(|e| err(e.to_string()))
}

/// Value noise on an integer lattice of spacing `period`, smoothstep-interpolated.
fn value_noise(seed: u64, x: f64, y: f64, period: f64) -> f64 {
    let (gx, gy) = (x / period, y / period);
    let (ix, iy) = (gx.floor(), gy.floor());
    let (fx, fy) = (gx - ix, gy - iy);
    let smooth = |t: f64| t * t * (3.0 - 2.0 * t);
    let (sx, sy) = (smooth(fx), smooth(fy));
    let corner =
        |dx: i64, dy: i64| unit_f64(hash3(seed, ix as i64 + dx, iy as i64 + dy)) * 2.0 - 1.0;
    let top = corner(0, 0) + (corner(1, 0) - corner(0, 0)) * sx;
    let bottom = corner(0, 1) + (corner(1, 1) - corner(0, 1)) * sx;
    top + (bottom - top) * sy
}

/// A `side`×`side` procedural ground: octaves of value noise from 2 to 256
/// texels (amplitude ∝ period^0.1, so fine detail is strong) plus a few
/// thousand soft-edged blobs (pebbles, leaves) of random size and
/// brightness added on top and a per-texel grain, contrast-stretched to mean 128, σ ≈ 45.
pub fn procedural(seed: u64, side: usize) -> Texture {
    let side = side.max(MIN_TEXTURE_SIDE);
    let mut field = octaves(seed, side, 2.0, 0.1);
    let mut rng = Rng::substream(seed, 78);
    for _ in 0..(side * side / 300) {
        add_blob(&mut field, side, &mut rng);
    }
    // Grain: independent per-texel noise (sand, soil).
    let grain_seed = hash3(seed, 79, 0);
    for (i, value) in field.iter_mut().enumerate() {
        *value += 0.8 * (unit_f64(hash3(grain_seed, i as i64, 0)) - 0.5);
    }
    Texture::from_level(Level {
        width: side,
        height: side,
        texels: stretch(&field, 45.0),
    })
}

/// Octaves of value noise from 256 texels down to `finest`, each octave's
/// amplitude ∝ period^`exponent` (small: fine detail strong).
fn octaves(seed: u64, side: usize, finest: f64, exponent: f64) -> Vec<f64> {
    let mut field = vec![0.0f64; side * side];
    let mut period = 256.0;
    let mut octave = 0u64;
    while period >= finest {
        let amplitude = (period / 256.0f64).powf(exponent);
        let octave_seed = hash3(seed, 77, octave as i64);
        for (i, value) in field.iter_mut().enumerate() {
            let (x, y) = ((i % side) as f64, (i / side) as f64);
            *value += amplitude * value_noise(octave_seed, x, y, period);
        }
        period /= 2.0;
        octave += 1;
    }
    field
}

/// Texels of `field` stretched to mean 128 and standard deviation `sigma`,
/// rounded to 8-bit levels.
fn stretch(field: &[f64], sigma: f64) -> Vec<f32> {
    let n = field.len() as f64;
    let mean = field.iter().sum::<f64>() / n;
    let std = (field.iter().map(|v| (v - mean).powi(2)).sum::<f64>() / n)
        .sqrt()
        .max(1e-9);
    field
        .iter()
        .map(|v| (128.0 + sigma * (v - mean) / std).clamp(0.0, 255.0).round() as f32)
        .collect()
}

/// Brick size and mortar joint of [`Pattern::Bricks`], texels.
const BRICK: (usize, usize, usize) = (120, 56, 8);

/// [`Pattern::Bricks`]: running bond, each row shifted by half a brick.
fn bricks(seed: u64, side: usize) -> Vec<f32> {
    let (bw, bh, joint) = BRICK;
    let grain_seed = hash3(seed, 81, 0);
    (0..side * side)
        .map(|i| {
            let (x, y) = (i % side, i / side);
            let row = y / bh;
            let shifted = x + (row % 2) * bw / 2;
            let (col, u, v) = (shifted / bw, shifted % bw, y % bh);
            let grain = 6.0 * (unit_f64(hash3(grain_seed, i as i64, 0)) - 0.5);
            let base = if u < joint || v < joint {
                85.0
            } else {
                let face = unit_f64(hash3(seed, 80 + col as i64, row as i64));
                160.0 + 8.0 * (face - 0.5)
            };
            (base + grain).round() as f32
        })
        .collect()
}

/// [`Pattern::Weak`]: smooth noise, coarse octaves dominant, σ 8.
fn weak(seed: u64, side: usize) -> Vec<f32> {
    stretch(&octaves(seed, side, 4.0, 0.5), 8.0)
}

/// [`Pattern::Patchy`]: the procedural texture under a soft mask of flat
/// regions (a 384-texel value noise above its median is flat).
fn patchy(seed: u64, side: usize) -> Vec<f32> {
    let textured = procedural(seed, side);
    let flat_seed = hash3(seed, 82, 0);
    textured.levels[0]
        .texels
        .iter()
        .enumerate()
        .map(|(i, &t)| {
            let (x, y) = ((i % side) as f64, (i / side) as f64);
            let n = value_noise(flat_seed, x, y, 384.0);
            let textured_weight = ((0.05 - n) / 0.1).clamp(0.0, 1.0) as f32;
            let grain = unit_f64(hash3(flat_seed, i as i64, 1)) as f32 - 0.5;
            let flat = 128.0 + grain;
            (flat + (t - flat) * textured_weight).round()
        })
        .collect()
}

/// Adds one elliptical blob with a soft edge.
fn add_blob(field: &mut [f64], side: usize, rng: &mut Rng) {
    let radius = 2.0 + 30.0 * rng.uniform().powi(3);
    let aspect = rng.range(0.4, 1.0);
    let angle = rng.range(0.0, std::f64::consts::PI);
    let (cx, cy) = (rng.range(0.0, side as f64), rng.range(0.0, side as f64));
    let level = rng.range(-2.0, 2.0);
    let (sa, ca) = angle.sin_cos();
    let reach = radius.ceil() as i64 + 2;
    for y in (cy as i64 - reach).max(0)..(cy as i64 + reach).min(side as i64) {
        for x in (cx as i64 - reach).max(0)..(cx as i64 + reach).min(side as i64) {
            let (dx, dy) = (x as f64 - cx, y as f64 - cy);
            let (a, b) = (ca * dx + sa * dy, (-sa * dx + ca * dy) / aspect);
            let r = (a * a + b * b).sqrt() / radius;
            if r < 1.2 {
                let weight = 1.0 - ((r - 0.8) / 0.4).clamp(0.0, 1.0);
                // Additive, so the finer octaves stay visible on the blob.
                field[y as usize * side + x as usize] += level * weight;
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Side of the textures tested, texels (the patchy mask's 384-texel
    /// noise needs the full size to show both kinds of region).
    const SIDE: usize = 1024;

    fn texels(p: Pattern, seed: u64) -> Vec<f32> {
        p.generate(seed, SIDE).levels[0].texels.clone()
    }

    /// Mean and standard deviation.
    fn stats(v: impl Iterator<Item = f32> + Clone) -> (f64, f64) {
        let n = v.clone().count() as f64;
        let mean = v.clone().map(f64::from).sum::<f64>() / n;
        let var = v.map(|x| (f64::from(x) - mean).powi(2)).sum::<f64>() / n;
        (mean, var.sqrt())
    }

    /// Standard deviation of each 16×16 block.
    fn block_sigmas(t: &[f32]) -> Vec<f64> {
        let mut out = Vec::new();
        for by in (0..SIDE).step_by(16) {
            for bx in (0..SIDE).step_by(16) {
                let block = (0..256).map(|k| t[(by + k / 16) * SIDE + bx + k % 16]);
                out.push(stats(block).1);
            }
        }
        out
    }

    #[test]
    fn patterns_are_named_and_deterministic_per_seed() {
        for p in Pattern::ALL {
            let spec: TextureSpec = p.name().parse().unwrap();
            assert_eq!(spec, TextureSpec::Hard(p));
            assert_eq!(spec.to_string(), p.name());
            assert_eq!(texels(p, 7), texels(p, 7), "{p:?}");
            assert_ne!(texels(p, 7), texels(p, 8), "{p:?}");
        }
    }

    #[test]
    fn bricks_repeat_with_the_brick_period() {
        let t = texels(Pattern::Bricks, 3);
        let (bw, bh, _) = BRICK;
        // One brick to the right on the next-but-one row: the same place in
        // the bond. Only the grain (±3) and the faces' ±4 differ.
        let (mut same, mut total) = (0, 0);
        for y in 0..SIDE - 2 * bh {
            for x in 0..SIDE - bw {
                total += 1;
                same +=
                    usize::from((t[y * SIDE + x] - t[(y + 2 * bh) * SIDE + x + bw]).abs() <= 14.0);
            }
        }
        assert!(same as f64 > 0.99 * total as f64, "{same} of {total}");
        // Mortar and faces: strong contrast.
        assert!(stats(t.iter().copied()).1 > 25.0);
    }

    #[test]
    fn weak_has_low_contrast_but_structure() {
        let t = texels(Pattern::Weak, 5);
        let (mean, sigma) = stats(t.iter().copied());
        assert!(
            (mean - 128.0).abs() < 1.0 && (sigma - 8.0).abs() < 0.2,
            "{mean} {sigma}"
        );
        // Not white noise: neighbours are close, far texels are not.
        let near = stats((0..SIDE * SIDE - 1).map(|i| t[i + 1] - t[i])).1;
        assert!(near < 0.3 * sigma, "{near}");
    }

    #[test]
    fn patchy_has_large_flat_regions_beside_texture() {
        let t = texels(Pattern::Patchy, 9);
        let sigmas = block_sigmas(&t);
        let flat = sigmas.iter().filter(|&&s| s < 1.0).count() as f64 / sigmas.len() as f64;
        let textured = sigmas.iter().filter(|&&s| s > 20.0).count() as f64 / sigmas.len() as f64;
        assert!((0.2..0.7).contains(&flat), "flat {flat}");
        assert!(textured > 0.2, "textured {textured}");
    }
}
