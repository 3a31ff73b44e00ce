//! The textured ground plane, without visible repetition.
//!
//! A texture is laid on the ground at a physical scale (`texel_m` metres per
//! texel). The plane is cut into square cells; each cell shows its own
//! window of the texture, rotated by one of 256 angles, optionally mirrored
//! and centred at a random point of the texture (16-bit resolution per
//! axis), all keyed on a hash of the cell and the seed. Neighbouring cells overlap by a blend band and are mixed
//! with smooth, variance-preserving weights, so there are neither seams nor
//! two identical patches: a window repeats only if two cells draw the same
//! angle, mirror and 16-bit offsets.

use super::rng::hash3;
use super::texture::{Level, Texture};

/// Width of the blend band on each side of a cell, as a fraction of the cell.
const BAND: f32 = 0.15;
/// Number of distinct rotation angles.
const ANGLES: usize = 256;

/// Per-cell affine mapping from world metres to texels.
#[derive(Clone, Copy, Debug)]
struct CellMap {
    m: [f32; 4],
    centre: [f32; 2],
}

/// Cell mappings precomputed for the area a frame sees.
#[derive(Clone, Debug, Default)]
pub struct CellCache {
    ix0: i32,
    iy0: i32,
    nx: i32,
    ny: i32,
    maps: Vec<CellMap>,
}

impl CellCache {
    /// A cache with room for `cells` cells before it has to grow.
    pub fn with_capacity(cells: usize) -> Self {
        Self {
            maps: Vec::with_capacity(cells),
            ..Self::default()
        }
    }

    #[inline]
    fn get(&self, ix: i32, iy: i32) -> Option<CellMap> {
        let (dx, dy) = (ix.wrapping_sub(self.ix0), iy.wrapping_sub(self.iy0));
        if (0..self.nx).contains(&dx) && (0..self.ny).contains(&dy) {
            Some(self.maps[(dy * self.nx + dx) as usize])
        } else {
            None
        }
    }
}

/// Mip level blend for one frame: sample `lower` (and `lower + 1` with weight `upper_weight`).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct LevelBlend {
    /// Finer level index.
    pub lower: usize,
    /// Weight of the next coarser level, 0..1.
    pub upper_weight: f32,
}

/// An infinite, non-periodic textured plane.
#[derive(Clone)]
pub struct Ground {
    texture: Texture,
    seed: u64,
    texel_m: f32,
    cell_m: f32,
    window_radius: f32,
    rotations: Vec<[f32; 2]>,
}

impl std::fmt::Debug for Ground {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Ground")
            .field("texture", &self.texture.size())
            .field("texel_m", &self.texel_m)
            .field("cell_m", &self.cell_m)
            .finish_non_exhaustive()
    }
}

impl Ground {
    /// Lays `texture` on the ground at `texel_m` metres per texel.
    pub fn new(texture: Texture, texel_m: f64, seed: u64) -> Self {
        let (w, h) = texture.size();
        let side = w.min(h) as f32 - 4.0;
        // The window (cell plus two bands), rotated by any angle, must fit.
        let diagonal_per_cell = (1.0 + 2.0 * BAND) * std::f32::consts::SQRT_2;
        let cell_texels = 0.9 * side / diagonal_per_cell;
        let rotations = (0..ANGLES)
            .map(|k| {
                let a = k as f32 * std::f32::consts::TAU / ANGLES as f32;
                [a.cos(), a.sin()]
            })
            .collect();
        Self {
            texture,
            seed,
            texel_m: texel_m as f32,
            cell_m: cell_texels * texel_m as f32,
            window_radius: cell_texels * diagonal_per_cell / 2.0,
            rotations,
        }
    }

    /// Metres per texel.
    pub fn texel_m(&self) -> f64 {
        self.texel_m as f64
    }

    /// Mean brightness of the texture (shown where a ray misses the ground).
    pub fn mean(&self) -> f32 {
        self.texture.mean
    }

    /// The mip blend for a ground footprint of `texels_per_pixel` texels.
    pub fn level_blend(&self, texels_per_pixel: f64) -> LevelBlend {
        let level = texels_per_pixel.max(1.0).log2();
        let top = self.texture.levels.len() - 1;
        let lower = (level.floor() as usize).min(top);
        let upper_weight = if lower == top {
            0.0
        } else {
            (level - lower as f64) as f32
        };
        LevelBlend {
            lower,
            upper_weight,
        }
    }

    /// The texture mapping of cell (ix, iy), from world metres to texels.
    fn cell_map(&self, ix: i32, iy: i32) -> CellMap {
        let h = hash3(self.seed, ix as i64, iy as i64);
        let [c, s] = self.rotations[(h & 0xFF) as usize];
        let mirror = if h & 0x100 == 0 { 1.0 } else { -1.0 };
        let inv = 1.0 / self.texel_m;
        let (w, ht) = self.texture.size();
        let span = |size: usize, bits: u64| {
            let free = size as f32 - 3.0 - 2.0 * self.window_radius;
            1.0 + self.window_radius + free * (bits & 0xFFFF) as f32 / 65535.0
        };
        let m = [c * inv * mirror, -s * inv, s * inv * mirror, c * inv];
        // Window centre in texels, moved so that the map applies to world coordinates.
        let (cx, cy) = (
            (ix as f32 + 0.5) * self.cell_m,
            (iy as f32 + 0.5) * self.cell_m,
        );
        let centre = [
            span(w, h >> 16) - m[0] * cx - m[1] * cy,
            span(ht, h >> 32) - m[2] * cx - m[3] * cy,
        ];
        CellMap { m, centre }
    }

    /// Fills `cache` with the mappings of every cell overlapping the
    /// world rectangle `[x0, x1] × [y0, y1]` (plus the blend bands).
    pub fn prepare(&self, x0: f32, y0: f32, x1: f32, y1: f32, cache: &mut CellCache) {
        let inv = 1.0 / self.cell_m;
        let clamp = |v: f32| (v * inv).floor().clamp(-1e6, 1e6) as i32;
        let (ix0, iy0) = (clamp(x0) - 1, clamp(y0) - 1);
        let (ix1, iy1) = (clamp(x1) + 1, clamp(y1) + 1);
        // Bounded so that a nearly horizontal view cannot exhaust memory.
        cache.nx = (ix1 - ix0 + 1).clamp(1, 256);
        cache.ny = (iy1 - iy0 + 1).clamp(1, 256);
        cache.ix0 = ix0;
        cache.iy0 = iy0;
        cache.maps.clear();
        for iy in iy0..iy0 + cache.ny {
            for ix in ix0..ix0 + cache.nx {
                cache.maps.push(self.cell_map(ix, iy));
            }
        }
    }

    /// Blend weights of the (up to two) cells along one axis at cell coordinate `g`.
    #[inline]
    fn axis_weights(g: f32) -> [(i32, f32); 2] {
        // floor() without a libm call (|g| is far below 2^31).
        let truncated = g as i32;
        let i = truncated - (g < truncated as f32) as i32;
        let f = g - i as f32;
        let smooth = |t: f32| t * t * (3.0 - 2.0 * t);
        if f < BAND {
            let w = smooth((f + BAND) / (2.0 * BAND));
            [(i, w), (i - 1, 1.0 - w)]
        } else if f > 1.0 - BAND {
            let w = smooth((1.0 - f + BAND) / (2.0 * BAND));
            [(i, w), (i + 1, 1.0 - w)]
        } else {
            [(i, 1.0), (i, 0.0)]
        }
    }

    /// Brightness (0..255) of the ground at world (x, y) metres; `cache`
    /// should have been [`prepare`](Self::prepare)d for the area.
    #[inline]
    pub fn sample(&self, cache: &CellCache, x: f32, y: f32, blend: LevelBlend) -> f32 {
        let inv = 1.0 / self.cell_m;
        let wx = Self::axis_weights(x * inv);
        let wy = Self::axis_weights(y * inv);
        let map_at = |ix: i32, iy: i32| cache.get(ix, iy).unwrap_or_else(|| self.cell_map(ix, iy));
        if wx[0].1 == 1.0 && wy[0].1 == 1.0 {
            // Inside a cell's core: one texture sample.
            let map = map_at(wx[0].0, wy[0].0);
            let u = map.centre[0] + map.m[0] * x + map.m[1] * y;
            let v = map.centre[1] + map.m[2] * x + map.m[3] * y;
            return self.sample_levels(u, v, blend);
        }
        let mean = self.texture.mean;
        let (mut acc, mut norm) = (0.0f32, 0.0f32);
        for &(iy, wyv) in &wy {
            if wyv == 0.0 {
                continue;
            }
            for &(ix, wxv) in &wx {
                let w = wxv * wyv;
                if w == 0.0 {
                    continue;
                }
                let map = map_at(ix, iy);
                let u = map.centre[0] + map.m[0] * x + map.m[1] * y;
                let v = map.centre[1] + map.m[2] * x + map.m[3] * y;
                acc += w * (self.sample_levels(u, v, blend) - mean);
                norm += w * w;
            }
        }
        mean + acc / norm.sqrt()
    }

    #[inline]
    fn sample_levels(&self, u: f32, v: f32, blend: LevelBlend) -> f32 {
        let at = |level: &Level, index: usize| {
            if index == 0 {
                return level.bilinear(u, v);
            }
            let scale = 1.0 / (1u32 << index) as f32;
            level.bilinear((u + 0.5) * scale - 0.5, (v + 0.5) * scale - 0.5)
        };
        let levels = &self.texture.levels;
        let fine = at(&levels[blend.lower], blend.lower);
        if blend.upper_weight < 0.02 {
            return fine;
        }
        let coarse = at(&levels[blend.lower + 1], blend.lower + 1);
        fine + (coarse - fine) * blend.upper_weight
    }
}
