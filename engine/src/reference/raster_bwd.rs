//! CPU reference of the rasterizer's backward pass, in f64: gradients of a loss with
//! respect to every projected Gaussian's 2D mean, conic, opacity, colour and identity
//! features, given the loss gradients of the rendered colour and feature maps.
//!
//! It is written independently of the GPU's reverse traversal: for each pixel it replays
//! the forward blend, then uses suffix sums, ∂C/∂αᵢ = cᵢTᵢ − (Σ_{j>i} cⱼαⱼTⱼ + T_N·bg)/(1 − αᵢ),
//! so the two can be compared. Checked against finite differences of [`super::raster`].

use super::project::{Projected, ALPHA_MAX, ALPHA_MIN, T_MIN};
use super::raster::{bin, tile_ranges};
use crate::raster::{Camera, TILE};

/// Gradients per projected Gaussian.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct Grad2d {
    pub xy: [f64; 2],
    pub conic: [f64; 3],
    pub opacity: f64,
    pub rgb: [f64; 3],
    /// Σ over pixels of |∂L/∂xy| per pixel, per axis (densification statistic).
    pub xy_abs: [f64; 2],
}

/// Backward of `raster_fwd`: `d_rgb` is ∂L/∂C ([H][W][3]), `d_features` ∂L/∂F ([H][W][D]).
/// Returns per-Gaussian gradients and ∂L/∂features ([N][D]).
pub fn raster_bwd(
    proj: &[Projected],
    features: &[f32],
    channels: usize,
    cam: &Camera,
    background: [f64; 3],
    d_rgb: &[f64],
    d_features: &[f64],
) -> (Vec<Grad2d>, Vec<f64>) {
    let isects = bin(proj, cam);
    let ranges = tile_ranges(&isects, cam.num_tiles() as usize);
    let mut grads = vec![Grad2d::default(); proj.len()];
    let mut d_feat = vec![0.0; proj.len() * channels];
    let d = channels;
    for py in 0..cam.height {
        for px in 0..cam.width {
            let pidx = (py * cam.width + px) as usize;
            let tile = (py / TILE) * cam.tiles_x() + px / TILE;
            let [start, end] = ranges[tile as usize];
            let (fx, fy) = (px as f64 + 0.5, py as f64 + 0.5);
            // Replay the forward blend, keeping every contributor.
            struct Hit {
                g: usize,
                alpha: f64,
                clamped: bool,
                gauss: f64,
                dx: f64,
                dy: f64,
                t: f64,
            }
            let mut hits = vec![];
            let mut t = 1.0f64;
            for is in &isects[start as usize..end as usize] {
                let p = &proj[is.2 as usize];
                let (dx, dy) = (p.xy[0] - fx, p.xy[1] - fy);
                let sigma =
                    0.5 * (p.conic[0] * dx * dx + p.conic[2] * dy * dy) + p.conic[1] * dx * dy;
                if sigma < 0.0 {
                    continue;
                }
                let gauss = (-sigma).exp();
                let raw = p.opacity * gauss;
                let alpha = raw.min(ALPHA_MAX);
                if alpha < ALPHA_MIN {
                    continue;
                }
                let next_t = t * (1.0 - alpha);
                if next_t < T_MIN {
                    break;
                }
                hits.push(Hit {
                    g: is.2 as usize,
                    alpha,
                    clamped: raw > ALPHA_MAX,
                    gauss,
                    dx,
                    dy,
                    t,
                });
                t = next_t;
            }
            let t_final = t;
            let dc = &d_rgb[3 * pidx..3 * pidx + 3];
            let df = &d_features[d * pidx..d * (pidx + 1)];
            // Suffix sums S_after(i) of colour and features, starting from the background.
            let mut s_rgb = background.map(|b| t_final * b);
            let mut s_feat = vec![0.0; d];
            for h in hits.iter().rev() {
                let p = &proj[h.g];
                let w = h.alpha * h.t;
                let fbase = h.g * d;
                let mut d_alpha = 0.0;
                for ch in 0..3 {
                    grads[h.g].rgb[ch] += w * dc[ch];
                    d_alpha += (p.rgb[ch] * h.t - s_rgb[ch] / (1.0 - h.alpha)) * dc[ch];
                }
                for ch in 0..d {
                    let f = features[fbase + ch] as f64;
                    d_feat[fbase + ch] += w * df[ch];
                    d_alpha += (f * h.t - s_feat[ch] / (1.0 - h.alpha)) * df[ch];
                }
                for (acc, c) in s_rgb.iter_mut().zip(p.rgb) {
                    *acc += c * w;
                }
                for ch in 0..d {
                    s_feat[ch] += features[fbase + ch] as f64 * w;
                }
                if h.clamped {
                    continue; // alpha = 0.99 does not depend on the Gaussian here
                }
                let gr = &mut grads[h.g];
                gr.opacity += d_alpha * h.gauss;
                let d_sigma = -d_alpha * p.opacity * h.gauss;
                gr.conic[0] += 0.5 * h.dx * h.dx * d_sigma;
                gr.conic[1] += h.dx * h.dy * d_sigma;
                gr.conic[2] += 0.5 * h.dy * h.dy * d_sigma;
                let gx = (p.conic[0] * h.dx + p.conic[1] * h.dy) * d_sigma;
                let gy = (p.conic[2] * h.dy + p.conic[1] * h.dx) * d_sigma;
                gr.xy[0] += gx;
                gr.xy[1] += gy;
                gr.xy_abs[0] += gx.abs();
                gr.xy_abs[1] += gy.abs();
            }
        }
    }
    (grads, d_feat)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::raster::Camera;
    use crate::reference::raster::raster_fwd;
    use rand::{Rng, SeedableRng};

    /// Central differences of the f64 reference against the analytic gradients. Step and
    /// tolerance: with h = 1e-6 the truncation error is ~h² · |f'''| and the rounding error
    /// ~1e-16 / h; both stay below 1e-7 on these tiny scenes, so 1e-5 (relative to the
    /// gradient's scale) separates real errors from noise.
    const FD_STEP: f64 = 1e-6;
    const FD_RTOL: f64 = 1e-5;

    fn cam() -> Camera {
        Camera {
            width: 20,
            height: 18,
            fx: 20.0,
            fy: 20.0,
            cx: 10.0,
            cy: 9.0,
            viewmat: [
                [1.0, 0.0, 0.0, 0.0],
                [0.0, 1.0, 0.0, 0.0],
                [0.0, 0.0, 1.0, 0.0],
                [0.0, 0.0, 0.0, 1.0],
            ],
            near: 0.01,
        }
    }

    fn setup() -> (Vec<Projected>, Vec<f32>, usize, Vec<f64>, Vec<f64>) {
        let mut r = rand_pcg::Pcg64::seed_from_u64(9);
        let d = 3;
        let cam = cam();
        let mut proj = vec![];
        for i in 0..6 {
            let (a, c): (f64, f64) = (r.gen_range(0.02..0.1), r.gen_range(0.02..0.1));
            let b = r.gen_range(-0.5..0.5) * (a * c).sqrt();
            let xy = [r.gen_range(2.0..18.0), r.gen_range(2.0..16.0)];
            let rad = 3.0 * (1.0f64 / a.min(c)).sqrt();
            let rect = [
                ((xy[0] - rad) / 16.0).floor().max(0.0) as u32,
                ((xy[1] - rad) / 16.0).floor().max(0.0) as u32,
                (((xy[0] + rad) / 16.0).ceil() as u32).min(cam.tiles_x()),
                (((xy[1] + rad) / 16.0).ceil() as u32).min(cam.tiles_y()),
            ];
            proj.push(Projected {
                xy,
                conic: [a, b, c],
                rgb: [r.gen(), r.gen(), r.gen()],
                opacity: r.gen_range(0.2..0.9),
                depth: 1.0 + i as f64,
                radius: rad.ceil() as u32,
                rect,
            });
        }
        let feats: Vec<f32> = (0..proj.len() * d)
            .map(|_| r.gen_range(-1.0..1.0))
            .collect();
        let npix = (cam.width * cam.height) as usize;
        let w_rgb: Vec<f64> = (0..npix * 3).map(|_| r.gen_range(-1.0..1.0)).collect();
        let w_feat: Vec<f64> = (0..npix * d).map(|_| r.gen_range(-1.0..1.0)).collect();
        (proj, feats, d, w_rgb, w_feat)
    }

    fn loss(proj: &[Projected], feats: &[f32], d: usize, w_rgb: &[f64], w_feat: &[f64]) -> f64 {
        let img = raster_fwd(proj, feats, d, &cam(), [0.2, 0.1, 0.4]);
        img.rgb.iter().zip(w_rgb).map(|(a, b)| a * b).sum::<f64>()
            + img
                .features
                .iter()
                .zip(w_feat)
                .map(|(a, b)| a * b)
                .sum::<f64>()
    }

    #[test]
    fn matches_finite_differences() {
        let (proj, feats, d, w_rgb, w_feat) = setup();
        let (grads, d_feat) =
            raster_bwd(&proj, &feats, d, &cam(), [0.2, 0.1, 0.4], &w_rgb, &w_feat);
        let check = |what: &str, analytic: f64, perturb: &dyn Fn(&mut Vec<Projected>, f64)| {
            let mut plus = proj.clone();
            perturb(&mut plus, FD_STEP);
            let mut minus = proj.clone();
            perturb(&mut minus, -FD_STEP);
            let fd = (loss(&plus, &feats, d, &w_rgb, &w_feat)
                - loss(&minus, &feats, d, &w_rgb, &w_feat))
                / (2.0 * FD_STEP);
            let scale = analytic.abs().max(fd.abs()).max(1e-3);
            assert!(
                (analytic - fd).abs() <= FD_RTOL * scale,
                "{what}: analytic {analytic} vs finite difference {fd}"
            );
        };
        for i in 0..proj.len() {
            for k in 0..2 {
                check(&format!("xy[{i}][{k}]"), grads[i].xy[k], &|p, h| {
                    p[i].xy[k] += h
                });
            }
            for k in 0..3 {
                check(&format!("conic[{i}][{k}]"), grads[i].conic[k], &|p, h| {
                    p[i].conic[k] += h
                });
                check(&format!("rgb[{i}][{k}]"), grads[i].rgb[k], &|p, h| {
                    p[i].rgb[k] += h
                });
            }
            check(&format!("opacity[{i}]"), grads[i].opacity, &|p, h| {
                p[i].opacity += h
            });
        }
        // Features are f32 inputs: difference in f64 through a copy of the loss.
        for j in 0..feats.len() {
            let f = |h: f64| {
                let mut fs: Vec<f64> = feats.iter().map(|&x| x as f64).collect();
                fs[j] += h;
                // Linear in the features: evaluate with the perturbed value directly.
                let img = raster_fwd(
                    &proj,
                    &fs.iter().map(|&x| x as f32).collect::<Vec<_>>(),
                    d,
                    &cam(),
                    [0.2, 0.1, 0.4],
                );
                img.features
                    .iter()
                    .zip(&w_feat)
                    .map(|(a, b)| a * b)
                    .sum::<f64>()
            };
            // The loss is linear in each feature, so a unit step is exact up to f32 rounding.
            let fd = f(1.0) - f(0.0);
            assert!(
                (d_feat[j] - fd).abs() <= 1e-5 * d_feat[j].abs().max(1.0),
                "feature {j}: {} vs {fd}",
                d_feat[j]
            );
        }
        assert!(
            grads.iter().any(|g| g.xy_abs[0] > 0.0),
            "no Gaussian received a gradient"
        );
    }
}
