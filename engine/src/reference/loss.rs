//! CPU twin of the photometric loss kernels (f64): L = w_l1 · mean|x − y| + w_ssim ·
//! (1 − mean SSIM(x, y)), SSIM with the 11×11 Gaussian window (σ = 1.5, separable, zero
//! padding, C1 = 0.01², C2 = 0.03²), averaged over pixels and channels, and its gradient
//! with respect to the rendered image x, in the kernels' form: per-pixel partials A, B, C
//! of SSIM with respect to μx, E[x²], E[xy], blurred again with the same window.

pub const SSIM_C1: f64 = 0.01 * 0.01;
pub const SSIM_C2: f64 = 0.03 * 0.03;
pub const WINDOW_RADIUS: usize = 5;
pub const WINDOW_SIGMA: f64 = 1.5;

/// Normalised 1D Gaussian taps, k = −5..=5.
pub fn window() -> [f64; 2 * WINDOW_RADIUS + 1] {
    let mut w = [0.0; 2 * WINDOW_RADIUS + 1];
    for (i, t) in w.iter_mut().enumerate() {
        let k = i as f64 - WINDOW_RADIUS as f64;
        *t = (-k * k / (2.0 * WINDOW_SIGMA * WINDOW_SIGMA)).exp();
    }
    let s: f64 = w.iter().sum();
    w.map(|x| x / s)
}

/// Separable zero-padded blur of one plane [h][w].
pub fn blur(plane: &[f64], w: usize, h: usize) -> Vec<f64> {
    let k = window();
    let r = WINDOW_RADIUS as isize;
    let mut tmp = vec![0.0; w * h];
    for y in 0..h {
        for x in 0..w {
            let mut s = 0.0;
            for (i, kv) in k.iter().enumerate() {
                let xx = x as isize + i as isize - r;
                if xx >= 0 && (xx as usize) < w {
                    s += kv * plane[y * w + xx as usize];
                }
            }
            tmp[y * w + x] = s;
        }
    }
    let mut out = vec![0.0; w * h];
    for y in 0..h {
        for x in 0..w {
            let mut s = 0.0;
            for (i, kv) in k.iter().enumerate() {
                let yy = y as isize + i as isize - r;
                if yy >= 0 && (yy as usize) < h {
                    s += kv * tmp[yy as usize * w + x];
                }
            }
            out[y * w + x] = s;
        }
    }
    out
}

/// (loss, mean |x − y|, mean SSIM, ∂L/∂x) for interleaved [h][w][3] images.
pub fn photometric_loss(
    x: &[f64],
    y: &[f64],
    w: usize,
    h: usize,
    w_l1: f64,
    w_ssim: f64,
) -> (f64, f64, f64, Vec<f64>) {
    let n = w * h;
    let m = (n * 3) as f64;
    let mut grad = vec![0.0; n * 3];
    let mut l1 = 0.0;
    let mut ssim_sum = 0.0;
    for c in 0..3 {
        let px: Vec<f64> = (0..n).map(|i| x[3 * i + c]).collect();
        let py: Vec<f64> = (0..n).map(|i| y[3 * i + c]).collect();
        let mu_x = blur(&px, w, h);
        let mu_y = blur(&py, w, h);
        let exx = blur(&px.iter().map(|v| v * v).collect::<Vec<_>>(), w, h);
        let eyy = blur(&py.iter().map(|v| v * v).collect::<Vec<_>>(), w, h);
        let exy = blur(
            &px.iter().zip(&py).map(|(a, b)| a * b).collect::<Vec<_>>(),
            w,
            h,
        );
        let (mut a, mut b, mut cc) = (vec![0.0; n], vec![0.0; n], vec![0.0; n]);
        for i in 0..n {
            let (s, pa, pb, pc) = ssim_partials(mu_x[i], mu_y[i], exx[i], eyy[i], exy[i]);
            ssim_sum += s;
            a[i] = pa;
            b[i] = pb;
            cc[i] = pc;
        }
        let (ba, bb, bc) = (blur(&a, w, h), blur(&b, w, h), blur(&cc, w, h));
        for i in 0..n {
            let d = px[i] - py[i];
            l1 += d.abs();
            let sign = if d > 0.0 {
                1.0
            } else if d < 0.0 {
                -1.0
            } else {
                0.0
            };
            grad[3 * i + c] =
                w_l1 * sign / m - w_ssim * (ba[i] + 2.0 * px[i] * bb[i] + py[i] * bc[i]) / m;
        }
    }
    let l1m = l1 / m;
    let ssim_m = ssim_sum / m;
    (w_l1 * l1m + w_ssim * (1.0 - ssim_m), l1m, ssim_m, grad)
}

/// SSIM of one window and its partials with respect to μx, E[x²] and E[xy].
pub fn ssim_partials(mx: f64, my: f64, exx: f64, eyy: f64, exy: f64) -> (f64, f64, f64, f64) {
    let n1 = 2.0 * mx * my + SSIM_C1;
    let n2 = 2.0 * (exy - mx * my) + SSIM_C2;
    let d1 = mx * mx + my * my + SSIM_C1;
    let d2 = (exx - mx * mx) + (eyy - my * my) + SSIM_C2;
    let s = n1 * n2 / (d1 * d2);
    let (ds_n1, ds_n2, ds_d1, ds_d2) = (n2 / (d1 * d2), n1 / (d1 * d2), -s / d1, -s / d2);
    let a = ds_n1 * 2.0 * my - ds_n2 * 2.0 * my + ds_d1 * 2.0 * mx - ds_d2 * 2.0 * mx;
    (s, a, ds_d2, 2.0 * ds_n2)
}

/// Identity feature loss (f64): F* = Σ_k M_k e[code_k]; returns (λ-weighted loss, ∂L/∂F).
#[allow(clippy::too_many_arguments)]
pub fn feature_loss(
    rendered: &[f32],
    masks: &[f32],
    codes: &[u32],
    codebook: &[f32],
    pixels: usize,
    d: usize,
    weight: f64,
) -> (f64, Vec<f64>) {
    let mut loss = 0.0;
    let mut grad = vec![0.0; pixels * d];
    for p in 0..pixels {
        for c in 0..d {
            let target: f64 = codes
                .iter()
                .enumerate()
                .map(|(k, &code)| {
                    masks[k * pixels + p] as f64 * codebook[code as usize * d + c] as f64
                })
                .sum();
            let diff = rendered[p * d + c] as f64 - target;
            loss += diff * diff;
            grad[p * d + c] = 2.0 * weight * diff / pixels as f64;
        }
    }
    (weight * loss / pixels as f64, grad)
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::{Rng, SeedableRng};

    /// Central differences with h = 1e-6 on values in [0, 1]: truncation and rounding both
    /// below 1e-9 here, so 1e-6 relative to the largest gradient separates real errors.
    #[test]
    fn gradient_matches_finite_differences() {
        let mut r = rand_pcg::Pcg64::seed_from_u64(3);
        let (w, h) = (13, 9);
        let x: Vec<f64> = (0..w * h * 3).map(|_| r.gen_range(0.05..0.95)).collect();
        let y: Vec<f64> = (0..w * h * 3).map(|_| r.gen_range(0.0..1.0)).collect();
        let (_, _, _, g) = photometric_loss(&x, &y, w, h, 0.8, 0.2);
        let scale = g.iter().fold(0.0f64, |a, b| a.max(b.abs()));
        for i in (0..x.len()).step_by(7) {
            let f = |d: f64| {
                let mut xx = x.clone();
                xx[i] += d;
                photometric_loss(&xx, &y, w, h, 0.8, 0.2).0
            };
            let fd = (f(1e-6) - f(-1e-6)) / 2e-6;
            assert!(
                (fd - g[i]).abs() <= 1e-6 * scale,
                "[{i}] analytic {} vs fd {fd}",
                g[i]
            );
        }
    }

    #[test]
    fn identical_images_have_ssim_one() {
        let x: Vec<f64> = (0..8 * 8 * 3).map(|i| (i % 17) as f64 / 17.0).collect();
        let (loss, l1, ssim, _) = photometric_loss(&x, &x, 8, 8, 0.8, 0.2);
        assert!((ssim - 1.0).abs() < 1e-12 && l1 == 0.0 && loss.abs() < 1e-12);
    }
}
