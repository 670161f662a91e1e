//! CPU twin of densification: `densify_stats`, `densify_mark`, the slot scan and
//! `densify_apply`, with the same decision bits and the same hash for split children.

use crate::densify::{
    DensifyParams, KEEP_A, KEEP_B, KIND_CLONE, KIND_MASK, KIND_SPLIT, SPLIT_SHRINK,
};

/// Statistics after one view: (Σ gradient norm, views seen, largest radius) per Gaussian.
pub fn stats_update(
    grad_sum: &mut [f32],
    seen: &mut [u32],
    max_radius: &mut [u32],
    radius: &[u32],
    grad_xy: &[f32],
    width: u32,
    height: u32,
) {
    for i in 0..radius.len() {
        if radius[i] == 0 {
            continue;
        }
        let gx = grad_xy[2 * i] as f64 * width as f64 * 0.5;
        let gy = grad_xy[2 * i + 1] as f64 * height as f64 * 0.5;
        grad_sum[i] += (gx * gx + gy * gy).sqrt() as f32;
        seen[i] += 1;
        max_radius[i] = max_radius[i].max(radius[i]);
    }
}

/// The decision bits per Gaussian.
pub fn mark(
    grad_sum: &[f32],
    seen: &[u32],
    max_radius: &[u32],
    log_scales: &[f32],
    opacity_logits: &[f32],
    p: &DensifyParams,
) -> Vec<u32> {
    let min_logit = {
        let q = (p.min_opacity as f64).clamp(1e-7, 1.0 - 1e-7);
        (q / (1.0 - q)).ln()
    };
    (0..seen.len())
        .map(|i| {
            let grad = if seen[i] > 0 {
                grad_sum[i] as f64 / seen[i] as f64
            } else {
                0.0
            };
            let ls = log_scales[3 * i..3 * i + 3]
                .iter()
                .fold(f64::NEG_INFINITY, |a, &b| a.max(b as f64));
            // NaN opacity counts as low, as in the kernel.
            let o = opacity_logits[i] as f64;
            let low = o.is_nan() || o < min_logit;
            let (too_big, too_wide, child_big) = match p.size_tests {
                Some((r, s)) => (
                    ls > (s as f64).ln(),
                    max_radius[i] > r,
                    ls - (SPLIT_SHRINK as f64).ln() > (s as f64).ln(),
                ),
                None => (false, false, false),
            };
            let dense = p.grow && grad >= p.grad_threshold as f64;
            if dense && ls <= (p.clone_scale as f64).ln() {
                let mut d = KIND_CLONE;
                if !(low || too_big || too_wide) {
                    d |= KEEP_A;
                }
                if !(low || too_big) {
                    d |= KEEP_B;
                }
                d
            } else if dense {
                if low || child_big {
                    KIND_SPLIT
                } else {
                    KIND_SPLIT | KEEP_A | KEEP_B
                }
            } else if low || too_big || too_wide {
                0
            } else {
                KEEP_A
            }
        })
        .collect()
}

/// Output slots of each decision.
pub fn slots(d: u32) -> u32 {
    (d & KEEP_A != 0) as u32 + (d & KEEP_B != 0) as u32
}

fn hash(v: u32) -> u32 {
    let s = v.wrapping_mul(747_796_405).wrapping_add(2_891_336_453);
    let w = ((s >> ((s >> 28) + 4)) ^ s).wrapping_mul(277_803_737);
    (w >> 22) ^ w
}

/// The standard normals behind child `c` of Gaussian `i` (as `child_offset` in the kernel).
pub fn child_normals(seed: u32, i: u32, c: u32) -> [f64; 3] {
    let mut h = hash(seed ^ hash(2 * i + c));
    let mut u = || {
        h = hash(h);
        ((h >> 8) as f64 + 0.5) / 16_777_216.0
    };
    let (u1, u2, u3, u4) = (u(), u(), u(), u());
    let (r1, r2) = ((-2.0 * u1.ln()).sqrt(), (-2.0 * u3.ln()).sqrt());
    let tau = std::f64::consts::TAU;
    [
        r1 * (tau * u2).cos(),
        r1 * (tau * u2).sin(),
        r2 * (tau * u4).cos(),
    ]
}

/// How a group moves (as [`crate::densify::GroupKind`], with host arrays).
pub enum Kind<'a> {
    Param,
    Moment,
    LogScale,
    Means {
        log_scales: &'a [f32],
        quats: &'a [f32],
    },
}

/// The compacted group.
pub fn apply(src: &[f32], stride: usize, decision: &[u32], kind: &Kind, seed: u32) -> Vec<f32> {
    let mut out = vec![];
    let shrink = (SPLIT_SHRINK as f64).ln();
    for (i, &d) in decision.iter().enumerate() {
        let split = d & KIND_MASK == KIND_SPLIT;
        let x = &src[i * stride..(i + 1) * stride];
        let (a, b): (Vec<f64>, Vec<f64>) = match kind {
            Kind::Param => (
                x.iter().map(|&v| v as f64).collect(),
                x.iter().map(|&v| v as f64).collect(),
            ),
            Kind::Moment => (
                x.iter()
                    .map(|&v| if split { 0.0 } else { v as f64 })
                    .collect(),
                vec![0.0; stride],
            ),
            Kind::LogScale => {
                let v: Vec<f64> = x
                    .iter()
                    .map(|&v| v as f64 - if split { shrink } else { 0.0 })
                    .collect();
                (v.clone(), v)
            }
            Kind::Means { log_scales, quats } => {
                if split {
                    let q: Vec<f64> = quats[4 * i..4 * i + 4].iter().map(|&v| v as f64).collect();
                    let n = q.iter().map(|v| v * v).sum::<f64>().sqrt();
                    let q = if n > 0.0 {
                        [q[0] / n, q[1] / n, q[2] / n, q[3] / n]
                    } else {
                        [1.0, 0.0, 0.0, 0.0]
                    };
                    let r = super::project::quat_to_rot(q);
                    let s: Vec<f64> = (0..3)
                        .map(|k| (log_scales[3 * i + k] as f64).exp())
                        .collect();
                    let child = |c: u32| -> Vec<f64> {
                        let z = child_normals(seed, i as u32, c);
                        (0..3)
                            .map(|row| {
                                x[row] as f64 + (0..3).map(|k| r[row][k] * s[k] * z[k]).sum::<f64>()
                            })
                            .collect()
                    };
                    (child(0), child(1))
                } else {
                    let v: Vec<f64> = x.iter().map(|&v| v as f64).collect();
                    (v.clone(), v)
                }
            }
        };
        if d & KEEP_A != 0 {
            out.extend(a.iter().map(|&v| v as f32));
        }
        if d & KEEP_B != 0 {
            out.extend(b.iter().map(|&v| v as f32));
        }
    }
    out
}
