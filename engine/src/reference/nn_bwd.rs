//! CPU twins of the backward ops of [`crate::nn::backward`], written directly from the
//! chain rule with plain loops (f64 accumulation), each checked against finite differences
//! of the forward twin in [`super::nn`] by the tests. Gradients are added to the given
//! slices (callers zero them for a plain gradient).

use super::nn::{erf, gumbel};
use crate::nn::{Act, BiasAxis, GemmShape, SoftmaxMode};

/// act'(x).
pub fn act_deriv(x: f64, a: Act) -> f64 {
    match a {
        Act::None => 1.0,
        Act::Relu => {
            if x > 0.0 {
                1.0
            } else {
                0.0
            }
        }
        Act::Relu6 => {
            if x > 0.0 && x < 6.0 {
                1.0
            } else {
                0.0
            }
        }
        Act::Gelu => {
            0.5 * (1.0 + erf(x / std::f64::consts::SQRT_2))
                + x * (-0.5 * x * x).exp() / (2.0 * std::f64::consts::PI).sqrt()
        }
    }
}

/// dy · act'(x), element-wise.
pub fn act_backward(x: &[f32], a: Act, dy: &[f32]) -> Vec<f32> {
    x.iter()
        .zip(dy)
        .map(|(&x, &d)| (d as f64 * act_deriv(x as f64, a)) as f32)
        .collect()
}

/// Backward of `nn_gemm` (before any activation): adds alpha op(B)-products of dC into
/// dA, dB (laid out like A, B) and the bias sums into dbias (laid out like the bias).
pub fn gemm_backward(
    s: &GemmShape,
    a: &[f32],
    b: &[f32],
    dc: &[f32],
    da: Option<&mut [f32]>,
    db: Option<&mut [f32]>,
    dbias: Option<&mut [f32]>,
) {
    let mut ga = vec![0.0f64; da.as_ref().map(|v| v.len()).unwrap_or(0)];
    let mut gb = vec![0.0f64; db.as_ref().map(|v| v.len()).unwrap_or(0)];
    let mut gbias = vec![0.0f64; dbias.as_ref().map(|v| v.len()).unwrap_or(0)];
    for bt in 0..s.batch {
        for i in 0..s.m {
            for j in 0..s.n {
                let d = dc[s.off_c + bt * s.stride_c + i * s.ldc + j] as f64;
                match s.bias {
                    Some(BiasAxis::Cols) if !gbias.is_empty() => gbias[s.off_bias + j] += d,
                    Some(BiasAxis::Rows) if !gbias.is_empty() => gbias[s.off_bias + i] += d,
                    _ => {}
                }
                let d = d * s.alpha as f64;
                for kk in 0..s.k {
                    let ai = s.off_a
                        + bt * s.stride_a
                        + if s.trans_a {
                            kk * s.lda + i
                        } else {
                            i * s.lda + kk
                        };
                    let bi = s.off_b
                        + bt * s.stride_b
                        + if s.trans_b {
                            j * s.ldb + kk
                        } else {
                            kk * s.ldb + j
                        };
                    if !ga.is_empty() {
                        ga[ai] += d * b[bi] as f64;
                    }
                    if !gb.is_empty() {
                        gb[bi] += d * a[ai] as f64;
                    }
                }
            }
        }
    }
    let add = |dst: &mut [f32], src: &[f64]| {
        for (d, s) in dst.iter_mut().zip(src) {
            *d = (*d as f64 + s) as f32;
        }
    };
    if let Some(v) = da {
        add(v, &ga);
    }
    if let Some(v) = db {
        add(v, &gb);
    }
    if let Some(v) = dbias {
        add(v, &gbias);
    }
}

/// LayerNorm backward over rows of n, from x itself (stats recomputed in f64):
/// (dx, dgamma, dbeta).
pub fn layer_norm_backward(
    x: &[f32],
    n: usize,
    gamma: Option<&[f32]>,
    eps: f32,
    dy: &[f32],
) -> (Vec<f32>, Vec<f32>, Vec<f32>) {
    let rows = x.len().checked_div(n).unwrap_or(0);
    let mut dx = vec![0.0; x.len()];
    let mut dg = vec![0.0f64; n];
    let mut dbeta = vec![0.0f64; n];
    for r in 0..rows {
        let row = &x[r * n..(r + 1) * n];
        let mean = row.iter().map(|&v| v as f64).sum::<f64>() / n as f64;
        let var = row.iter().map(|&v| (v as f64 - mean).powi(2)).sum::<f64>() / n as f64;
        let inv = 1.0 / (var + eps as f64).sqrt();
        let xh: Vec<f64> = row.iter().map(|&v| (v as f64 - mean) * inv).collect();
        let g: Vec<f64> = (0..n)
            .map(|i| dy[r * n + i] as f64 * gamma.map(|g| g[i] as f64).unwrap_or(1.0))
            .collect();
        let mg = g.iter().sum::<f64>() / n as f64;
        let mgx = g.iter().zip(&xh).map(|(a, b)| a * b).sum::<f64>() / n as f64;
        for i in 0..n {
            dx[r * n + i] = ((g[i] - mg - xh[i] * mgx) * inv) as f32;
            dg[i] += dy[r * n + i] as f64 * xh[i];
            dbeta[i] += dy[r * n + i] as f64;
        }
    }
    (
        dx,
        dg.iter().map(|&v| v as f32).collect(),
        dbeta.iter().map(|&v| v as f32).collect(),
    )
}

/// Backward of `nn_softmax` on x [outer][axis][inner] (the output recomputed in f64,
/// with the same Gumbel noise in the sampled mode).
pub fn softmax_backward(
    x: &[f32],
    outer: usize,
    axis: usize,
    inner: usize,
    mode: SoftmaxMode,
    dy: &[f32],
) -> Vec<f32> {
    let mut dx = vec![0.0; x.len()];
    for o in 0..outer {
        for i in 0..inner {
            let idx = |a: usize| (o * axis + a) * inner + i;
            match mode {
                SoftmaxMode::SoftmaxAt { .. } => {
                    panic!("the reference softmax takes resolved words (SoftmaxMode::resolved)")
                }
                SoftmaxMode::Normalize { eps } => {
                    let s: f64 = (0..axis).map(|a| x[idx(a)] as f64 + eps as f64).sum();
                    let dot: f64 = (0..axis)
                        .map(|a| (x[idx(a)] as f64 + eps as f64) / s * dy[idx(a)] as f64)
                        .sum();
                    for a in 0..axis {
                        dx[idx(a)] = ((dy[idx(a)] as f64 - dot) / s) as f32;
                    }
                }
                SoftmaxMode::Softmax { tau, gumbel: g } => {
                    let val = |a: usize| {
                        let mut v = x[idx(a)] as f64;
                        if let Some(seed) = g {
                            v += gumbel(seed, idx(a) as u32);
                        }
                        v / tau as f64
                    };
                    let mx = (0..axis).map(val).fold(f64::NEG_INFINITY, f64::max);
                    let e: Vec<f64> = (0..axis).map(|a| (val(a) - mx).exp()).collect();
                    let z: f64 = e.iter().sum();
                    let dot: f64 = (0..axis).map(|a| e[a] / z * dy[idx(a)] as f64).sum();
                    for a in 0..axis {
                        dx[idx(a)] = (e[a] / z * (dy[idx(a)] as f64 - dot) / tau as f64) as f32;
                    }
                }
            }
        }
    }
    dx
}

/// Gradients of one GRU step (PyTorch GRUCell).
#[derive(Clone, Debug)]
pub struct GruGrads {
    pub dx: Vec<f32>,
    pub dh: Vec<f32>,
    pub dw_ih: Vec<f32>,
    pub dw_hh: Vec<f32>,
    pub db_ih: Vec<f32>,
    pub db_hh: Vec<f32>,
}

/// Backward of [`super::nn::gru`] given dh'.
#[allow(clippy::too_many_arguments)]
pub fn gru_backward(
    x: &[f32],
    h: &[f32],
    w_ih: &[f32],
    w_hh: &[f32],
    b_ih: &[f32],
    b_hh: &[f32],
    hidden: usize,
    dout: &[f32],
) -> GruGrads {
    let rows = h.len().checked_div(hidden).unwrap_or(0);
    let inp = x.len().checked_div(rows).unwrap_or(0);
    let h3 = 3 * hidden;
    let aff = |v: &[f32], w: &[f32], b: &[f32], r: usize, o: usize, width: usize| -> f64 {
        b[o] as f64
            + (0..width)
                .map(|t| v[r * width + t] as f64 * w[o * width + t] as f64)
                .sum::<f64>()
    };
    let sig = |v: f64| 1.0 / (1.0 + (-v).exp());
    let mut dgi = vec![0.0f64; rows * h3];
    let mut dgh = vec![0.0f64; rows * h3];
    let mut dh = vec![0.0f64; h.len()];
    for r in 0..rows {
        for u in 0..hidden {
            let gi = |o: usize| aff(x, w_ih, b_ih, r, o, inp);
            let gh = |o: usize| aff(h, w_hh, b_hh, r, o, hidden);
            let rr = sig(gi(u) + gh(u));
            let z = sig(gi(u + hidden) + gh(u + hidden));
            let ghn = gh(u + 2 * hidden);
            let n = (gi(u + 2 * hidden) + rr * ghn).tanh();
            let d = dout[r * hidden + u] as f64;
            let dan = d * (1.0 - z) * (1.0 - n * n);
            let daz = d * (h[r * hidden + u] as f64 - n) * z * (1.0 - z);
            let dar = dan * ghn * rr * (1.0 - rr);
            let g = r * h3 + u;
            dgi[g] = dar;
            dgi[g + hidden] = daz;
            dgi[g + 2 * hidden] = dan;
            dgh[g] = dar;
            dgh[g + hidden] = daz;
            dgh[g + 2 * hidden] = rr * dan;
            dh[r * hidden + u] += d * z;
        }
    }
    let mut dx = vec![0.0f64; x.len()];
    let mut dw_ih = vec![0.0f64; w_ih.len()];
    let mut dw_hh = vec![0.0f64; w_hh.len()];
    let mut db_ih = vec![0.0f64; h3];
    let mut db_hh = vec![0.0f64; h3];
    for r in 0..rows {
        for o in 0..h3 {
            let (a, b) = (dgi[r * h3 + o], dgh[r * h3 + o]);
            db_ih[o] += a;
            db_hh[o] += b;
            for t in 0..inp {
                dx[r * inp + t] += a * w_ih[o * inp + t] as f64;
                dw_ih[o * inp + t] += a * x[r * inp + t] as f64;
            }
            for t in 0..hidden {
                dh[r * hidden + t] += b * w_hh[o * hidden + t] as f64;
                dw_hh[o * hidden + t] += b * h[r * hidden + t] as f64;
            }
        }
    }
    let f = |v: Vec<f64>| v.into_iter().map(|x| x as f32).collect();
    GruGrads {
        dx: f(dx),
        dh: f(dh),
        dw_ih: f(dw_ih),
        dw_hh: f(dw_hh),
        db_ih: f(db_ih),
        db_hh: f(db_hh),
    }
}

/// col2im by scatter-adding every column entry back onto the pixel it was read from.
pub fn col2im(
    dcols: &[f32],
    (b, c, h, w): (usize, usize, usize, usize),
    k: usize,
    stride: usize,
    pad: usize,
    (oh, ow): (usize, usize),
) -> Vec<f32> {
    let mut dx = vec![0.0f64; b * c * h * w];
    let rows = c * k * k;
    for bi in 0..b {
        for r in 0..rows {
            let (ci, dy, dxx) = (r / (k * k), (r / k) % k, r % k);
            for oy in 0..oh {
                for ox in 0..ow {
                    let iy = (oy * stride + dy) as isize - pad as isize;
                    let ix = (ox * stride + dxx) as isize - pad as isize;
                    if iy < 0 || ix < 0 || iy >= h as isize || ix >= w as isize {
                        continue;
                    }
                    dx[((bi * c + ci) * h + iy as usize) * w + ix as usize] +=
                        dcols[(bi * rows + r) * oh * ow + oy * ow + ox] as f64;
                }
            }
        }
    }
    dx.into_iter().map(|v| v as f32).collect()
}

/// Backward of the direct convolution [`super::nn::conv2d`] (before its activation):
/// (dx, dweight, dbias).
#[allow(clippy::too_many_arguments)]
pub fn conv2d_backward(
    x: &[f32],
    (b, cin, h, w): (usize, usize, usize, usize),
    weight: &[f32],
    cout: usize,
    k: usize,
    stride: usize,
    pad: usize,
    dy: &[f32],
) -> (Vec<f32>, Vec<f32>, Vec<f32>) {
    let oh = (h + 2 * pad - k) / stride + 1;
    let ow = (w + 2 * pad - k) / stride + 1;
    let mut dx = vec![0.0f64; x.len()];
    let mut dw = vec![0.0f64; weight.len()];
    let mut db = vec![0.0f64; cout];
    for bi in 0..b {
        for co in 0..cout {
            for oy in 0..oh {
                for ox in 0..ow {
                    let d = dy[((bi * cout + co) * oh + oy) * ow + ox] as f64;
                    db[co] += d;
                    for ci in 0..cin {
                        for ky in 0..k {
                            for kx in 0..k {
                                let iy = (oy * stride + ky) as isize - pad as isize;
                                let ix = (ox * stride + kx) as isize - pad as isize;
                                if iy < 0 || ix < 0 || iy >= h as isize || ix >= w as isize {
                                    continue;
                                }
                                let xi = ((bi * cin + ci) * h + iy as usize) * w + ix as usize;
                                let wi = ((co * cin + ci) * k + ky) * k + kx;
                                dx[xi] += d * weight[wi] as f64;
                                dw[wi] += d * x[xi] as f64;
                            }
                        }
                    }
                }
            }
        }
    }
    let f = |v: Vec<f64>| v.into_iter().map(|x| x as f32).collect();
    (f(dx), f(dw), f(db))
}

/// Backward of a sum (scale 1) or mean (scale 1/axis) along the axis of [outer][axis][inner].
pub fn reduce_backward(
    dy: &[f32],
    outer: usize,
    axis: usize,
    inner: usize,
    scale: f32,
) -> Vec<f32> {
    let mut dx = vec![0.0; outer * axis * inner];
    for o in 0..outer {
        for a in 0..axis {
            for i in 0..inner {
                dx[(o * axis + a) * inner + i] = dy[o * inner + i] * scale;
            }
        }
    }
    dx
}

/// Central finite difference of a scalar function along one coordinate of `x` (the
/// coordinate is restored afterwards).
pub fn finite_difference(x: &mut [f32], i: usize, h: f32, f: &mut dyn FnMut(&[f32]) -> f64) -> f64 {
    let x0 = x[i];
    x[i] = x0 + h;
    let up = f(x);
    x[i] = x0 - h;
    let down = f(x);
    x[i] = x0;
    // The step actually taken in f32.
    let step = ((x0 + h) as f64) - ((x0 - h) as f64);
    (up - down) / step
}

/// Backward of [`super::nn::reparam`]: adds dμ and d s into `dmu`, `dls` (laid out like μ
/// and s).
pub fn reparam_backward(
    ls: &[f32],
    p: &crate::nn::backward::Reparam,
    dy: &[f32],
    dmu: &mut [f32],
    dls: &mut [f32],
) {
    use super::nn::normal;
    let mut gm = vec![0.0f64; dmu.len()];
    let mut gl = vec![0.0f64; dls.len()];
    for r in 0..p.rows {
        for j in 0..p.d {
            let b = r * p.row_stride + j;
            let i = r * p.d + j;
            let s = ls[b + p.ls_off] as f64;
            gm[b + p.mu_off] += dy[i] as f64;
            gl[b + p.ls_off] +=
                dy[i] as f64 * p.a as f64 * (p.a as f64 * s).exp() * normal(p.seed, i as u32);
        }
    }
    for (d, g) in dmu.iter_mut().zip(&gm) {
        *d = (*d as f64 + g) as f32;
    }
    for (d, g) in dls.iter_mut().zip(&gl) {
        *d = (*d as f64 + g) as f32;
    }
}

/// CPU twin of [`crate::nn::Graph::mix`] (kernels/nn_mix.comp): the mixture y [N, F] of
/// slot rows x [K, N, ldx] by weights w (from `off_w`), or a gradient, with the same
/// summation order as the kernel.
pub fn mix(
    mode: crate::nn::backward::MixMode,
    s: &crate::nn::backward::MixShape,
    w: &mut [f32],
    x: &mut [f32],
    y: &mut [f32],
    accumulate: bool,
) {
    use crate::nn::backward::MixMode;
    let (k, n, f, ldx) = (s.slots, s.n, s.f, s.ldx);
    match mode {
        MixMode::Mix => {
            for p in 0..n {
                for j in 0..f {
                    let mut acc = if accumulate { y[p * f + j] } else { 0.0 };
                    for kk in 0..k {
                        acc = w[s.off_w + kk * n + p].mul_add(x[(kk * n + p) * ldx + j], acc);
                    }
                    y[p * f + j] = acc;
                }
            }
        }
        MixMode::SlotGrad => {
            for kp in 0..k * n {
                for j in 0..f {
                    let v = w[s.off_w + kp] * y[(kp % n) * f + j];
                    let xi = kp * ldx + j;
                    x[xi] = if accumulate { x[xi] + v } else { v };
                }
            }
        }
        MixMode::WeightGrad => {
            for kp in 0..k * n {
                let p = kp % n;
                let mut acc = 0.0f32;
                for j in 0..f {
                    acc = y[p * f + j].mul_add(x[kp * ldx + j], acc);
                }
                let wi = s.off_w + kp;
                w[wi] = if accumulate { w[wi] + acc } else { acc };
            }
        }
    }
}
