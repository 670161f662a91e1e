//! Reconstruction scores: PSNR and the SSIM of SPEC §3.2 (the original 3DGS one).
//!
//! Images are interleaved `[height, width, channels]` with values in [0, 1] (8-bit images are
//! divided by 255 first). SSIM: 11×11 Gaussian window (σ = 1.5, normalised to sum 1), zero
//! ("same") padding, C1 = 0.01², C2 = 0.03², the SSIM map averaged over pixels and channels.
//! Computed in f64 with the separable window (two 11-tap passes per statistic).

use super::{MetricsError, Result};

/// SSIM window size.
pub const SSIM_WINDOW: usize = 11;
/// SSIM Gaussian σ in pixels.
pub const SSIM_SIGMA: f64 = 1.5;
/// SSIM stabilisers for a dynamic range of 1.
pub const SSIM_C1: f64 = 0.01 * 0.01;
pub const SSIM_C2: f64 = 0.03 * 0.03;

/// A sample of an image: f32, f64, or u8 (scaled by 1/255).
pub trait Sample: Copy {
    fn unit(self) -> f64;
}

impl Sample for f32 {
    fn unit(self) -> f64 {
        self as f64
    }
}

impl Sample for f64 {
    fn unit(self) -> f64 {
        self
    }
}

impl Sample for u8 {
    fn unit(self) -> f64 {
        self as f64 / 255.0
    }
}

fn check<A, B>(a: &[A], b: &[B], width: usize, height: usize, channels: usize) -> Result<()> {
    let want = width * height * channels;
    if a.len() != want || b.len() != want {
        return Err(MetricsError::Shape {
            what: "image",
            expected: format!("{height}x{width}x{channels} = {want} values"),
            got: format!("{} and {}", a.len(), b.len()),
        });
    }
    if want == 0 {
        return Err(MetricsError::Empty("image"));
    }
    Ok(())
}

/// PSNR in dB for a peak of 1: 10 log10(1 / MSE). Identical images give +∞.
pub fn psnr<A: Sample, B: Sample>(a: &[A], b: &[B]) -> Result<f64> {
    if a.len() != b.len() {
        return Err(MetricsError::LengthMismatch {
            what: "images",
            left: a.len(),
            right: b.len(),
        });
    }
    if a.is_empty() {
        return Err(MetricsError::Empty("image"));
    }
    let se: f64 = a
        .iter()
        .zip(b)
        .map(|(x, y)| {
            let d = x.unit() - y.unit();
            d * d
        })
        .sum();
    let mse = se / a.len() as f64;
    Ok(if mse == 0.0 {
        f64::INFINITY
    } else {
        10.0 * (1.0 / mse).log10()
    })
}

/// The normalised 1-D Gaussian of the SSIM window.
pub fn ssim_kernel() -> [f64; SSIM_WINDOW] {
    let mut g = [0.0; SSIM_WINDOW];
    let c = (SSIM_WINDOW / 2) as f64;
    for (x, v) in g.iter_mut().enumerate() {
        *v = (-((x as f64 - c).powi(2)) / (2.0 * SSIM_SIGMA * SSIM_SIGMA)).exp();
    }
    let s: f64 = g.iter().sum();
    g.iter_mut().for_each(|v| *v /= s);
    g
}

/// Blurs `src` [h, w] with the separable window, zero padding; `tmp` is scratch of the same
/// size and `pad` of w + 10. Both passes are written as shifted multiply-adds over whole rows
/// so that they vectorise.
fn blur(
    src: &[f64],
    dst: &mut [f64],
    tmp: &mut [f64],
    pad: &mut [f64],
    w: usize,
    h: usize,
    g: &[f64; SSIM_WINDOW],
) {
    let r = SSIM_WINDOW / 2;
    for y in 0..h {
        pad[r..r + w].copy_from_slice(&src[y * w..(y + 1) * w]);
        let out = &mut tmp[y * w..(y + 1) * w];
        out.iter_mut().for_each(|v| *v = 0.0);
        for (t, &k) in g.iter().enumerate() {
            for (o, s) in out.iter_mut().zip(&pad[t..t + w]) {
                *o += k * s;
            }
        }
    }
    for y in 0..h {
        let lo = y.saturating_sub(r);
        let hi = (y + r).min(h - 1);
        let out = &mut dst[y * w..(y + 1) * w];
        out.iter_mut().for_each(|v| *v = 0.0);
        for yy in lo..=hi {
            let k = g[yy + r - y];
            let src_row = &tmp[yy * w..(yy + 1) * w];
            for (o, s) in out.iter_mut().zip(src_row) {
                *o += k * s;
            }
        }
    }
}

/// Mean SSIM of two `[height, width, channels]` images.
pub fn ssim<A: Sample, B: Sample>(
    a: &[A],
    b: &[B],
    width: usize,
    height: usize,
    channels: usize,
) -> Result<f64> {
    check(a, b, width, height, channels)?;
    let g = ssim_kernel();
    let n = width * height;
    let mut planes: Vec<Vec<f64>> = vec![vec![0.0; n]; 5];
    let mut blurred: Vec<Vec<f64>> = vec![vec![0.0; n]; 5];
    let mut tmp = vec![0.0; n];
    // Zero borders of SSIM_WINDOW / 2 on each side of one row.
    let mut pad = vec![0.0; width + SSIM_WINDOW - 1];
    let mut total = 0.0;
    for ch in 0..channels {
        for p in 0..n {
            let x = a[p * channels + ch].unit();
            let y = b[p * channels + ch].unit();
            planes[0][p] = x;
            planes[1][p] = y;
            planes[2][p] = x * x;
            planes[3][p] = y * y;
            planes[4][p] = x * y;
        }
        for (src, dst) in planes.iter().zip(blurred.iter_mut()) {
            blur(src, dst, &mut tmp, &mut pad, width, height, &g);
        }
        let (bx, by, bxx, byy, bxy) = (
            &blurred[0],
            &blurred[1],
            &blurred[2],
            &blurred[3],
            &blurred[4],
        );
        for p in 0..n {
            let (mx, my) = (bx[p], by[p]);
            let sxx = bxx[p] - mx * mx;
            let syy = byy[p] - my * my;
            let sxy = bxy[p] - mx * my;
            total += ((2.0 * mx * my + SSIM_C1) * (2.0 * sxy + SSIM_C2))
                / ((mx * mx + my * my + SSIM_C1) * (sxx + syy + SSIM_C2));
        }
    }
    Ok(total / (n * channels) as f64)
}
