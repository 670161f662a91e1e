//! CPU twins of `bin.comp`, the key sort, `tile_ranges.comp` and `raster_fwd.comp`, in f64.
//! Each pixel also records whether it lies in the *boundary band*: some Gaussian's alpha
//! was within [`BAND`] (relative) of the 1/255 skip threshold, or the transmittance within
//! [`BAND`] of the 1e-4 stop. There f32 and f64 may legitimately take different branches,
//! so comparisons exclude those pixels.

use super::project::{Projected, ALPHA_MAX, ALPHA_MIN, T_MIN};
use crate::raster::{Camera, TILE};

/// Relative width of the boundary band around the alpha-skip and transmittance-stop
/// thresholds. f32 evaluation of exp(-σ) and of a product of ≤ 10⁴ factors (1 − α) is
/// within ~1e-5 relative of f64 here; 1e-3 leaves a wide margin and flags few pixels.
pub const BAND: f64 = 1e-3;

/// Intersections (tile, depth, Gaussian) in the device's order: by tile, then by depth as
/// f32 bits, ties in Gaussian order (the sort is stable and binning emits in index order).
pub fn bin(proj: &[Projected], cam: &Camera) -> Vec<(u32, f32, u32)> {
    let mut out = vec![];
    for (i, p) in proj.iter().enumerate() {
        if p.radius == 0 {
            continue;
        }
        for y in p.rect[1]..p.rect[3] {
            for x in p.rect[0]..p.rect[2] {
                out.push((y * cam.tiles_x() + x, p.depth as f32, i as u32));
            }
        }
    }
    out.sort_by(|a, b| a.0.cmp(&b.0).then(a.1.to_bits().cmp(&b.1.to_bits())));
    out
}

/// `ranges[tile] = (first, one past last)` over sorted intersections.
pub fn tile_ranges(isects: &[(u32, f32, u32)], tiles: usize) -> Vec<[u32; 2]> {
    let mut r = vec![[0u32; 2]; tiles];
    for (i, is) in isects.iter().enumerate() {
        let t = is.0 as usize;
        if i == 0 || isects[i - 1].0 != is.0 {
            r[t][0] = i as u32;
        }
        if i + 1 == isects.len() || isects[i + 1].0 != is.0 {
            r[t][1] = i as u32 + 1;
        }
    }
    r
}

#[derive(Clone, Debug)]
pub struct Image {
    pub width: u32,
    pub height: u32,
    pub channels: usize,
    /// [H][W][3]
    pub rgb: Vec<f64>,
    /// [H][W] final transmittance
    pub t: Vec<f64>,
    /// [H][W] one past the last contributing intersection
    pub last: Vec<u32>,
    /// [H][W][D]
    pub features: Vec<f64>,
    /// [H][W] pixel in the boundary band
    pub band: Vec<bool>,
}

fn near(x: f64, threshold: f64) -> bool {
    (x - threshold).abs() <= BAND * threshold
}

/// Forward rasterization of projected Gaussians with features `features` ([N][D]).
pub fn raster_fwd(
    proj: &[Projected],
    features: &[f32],
    channels: usize,
    cam: &Camera,
    background: [f64; 3],
) -> Image {
    let isects = bin(proj, cam);
    let ranges = tile_ranges(&isects, (cam.tiles_x() * cam.tiles_y()) as usize);
    let (w, h) = (cam.width, cam.height);
    let npix = (w * h) as usize;
    let mut img = Image {
        width: w,
        height: h,
        channels,
        rgb: vec![0.0; npix * 3],
        t: vec![1.0; npix],
        last: vec![0; npix],
        features: vec![0.0; npix * channels],
        band: vec![false; npix],
    };
    for py in 0..h {
        for px in 0..w {
            let pidx = (py * w + px) as usize;
            let tile = (py / TILE) * cam.tiles_x() + px / TILE;
            let [start, end] = ranges[tile as usize];
            let (fx, fy) = (px as f64 + 0.5, py as f64 + 0.5);
            let mut t = 1.0f64;
            let mut c = [0.0f64; 3];
            let mut last = start;
            let mut band = false;
            for (k, is) in isects
                .iter()
                .enumerate()
                .take(end as usize)
                .skip(start as usize)
            {
                let g = &proj[is.2 as usize];
                let (dx, dy) = (g.xy[0] - fx, g.xy[1] - fy);
                let sigma =
                    0.5 * (g.conic[0] * dx * dx + g.conic[2] * dy * dy) + g.conic[1] * dx * dy;
                if sigma < 0.0 {
                    continue;
                }
                let raw = g.opacity * (-sigma).exp();
                let alpha = raw.min(ALPHA_MAX);
                band |= near(raw, ALPHA_MIN);
                if alpha < ALPHA_MIN {
                    continue;
                }
                let next_t = t * (1.0 - alpha);
                band |= near(next_t, T_MIN);
                if next_t < T_MIN {
                    break;
                }
                let wgt = alpha * t;
                for (acc, col) in c.iter_mut().zip(g.rgb) {
                    *acc += wgt * col;
                }
                let fb = is.2 as usize * channels;
                for ch in 0..channels {
                    img.features[pidx * channels + ch] += wgt * features[fb + ch] as f64;
                }
                t = next_t;
                last = k as u32 + 1;
            }
            for ch in 0..3 {
                img.rgb[pidx * 3 + ch] = c[ch] + t * background[ch];
            }
            img.t[pidx] = t;
            img.last[pidx] = last;
            img.band[pidx] = band;
        }
    }
    img
}
