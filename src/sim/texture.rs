//! Ground textures: 8-bit gray photographs (by name or path) or a procedural
//! pattern, stored as a box-filtered mip pyramid for anti-aliased sampling.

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
}

impl std::str::FromStr for TextureSpec {
    type Err = String;
    /// `procedural`, a path (contains `/` or ends in `.png`) or a name.
    fn from_str(s: &str) -> Result<Self, String> {
        if s.is_empty() {
            Err("empty texture name (valid: grass, gravel, procedural or a PNG path)".into())
        } else if s == "procedural" {
            Ok(Self::Procedural)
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
    let mut field = vec![0.0f64; side * side];
    let mut period = 256.0;
    let mut octave = 0u64;
    while period >= 2.0 {
        let amplitude = (period / 256.0f64).powf(0.1);
        let octave_seed = hash3(seed, 77, octave as i64);
        for (i, value) in field.iter_mut().enumerate() {
            let (x, y) = ((i % side) as f64, (i / side) as f64);
            *value += amplitude * value_noise(octave_seed, x, y, period);
        }
        period /= 2.0;
        octave += 1;
    }
    let mut rng = Rng::substream(seed, 78);
    for _ in 0..(side * side / 300) {
        add_blob(&mut field, side, &mut rng);
    }
    // Grain: independent per-texel noise (sand, soil).
    let grain_seed = hash3(seed, 79, 0);
    for (i, value) in field.iter_mut().enumerate() {
        *value += 0.8 * (unit_f64(hash3(grain_seed, i as i64, 0)) - 0.5);
    }
    let n = field.len() as f64;
    let mean = field.iter().sum::<f64>() / n;
    let std = (field.iter().map(|v| (v - mean).powi(2)).sum::<f64>() / n)
        .sqrt()
        .max(1e-9);
    let texels = field
        .iter()
        .map(|v| (128.0 + 45.0 * (v - mean) / std).clamp(0.0, 255.0).round() as f32)
        .collect();
    Texture::from_level(Level {
        width: side,
        height: side,
        texels,
    })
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
