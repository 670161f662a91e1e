//! CPU twins of the `nn_*` kernels, f32 storage with f64 accumulation, taking the same
//! shapes and index maps as the ops in [`crate::nn`]. The tests' oracles, and the building
//! blocks of the GOLD reference forward ([`super::gold`]).

use crate::nn::{Act, BiasAxis, Gather, GemmShape, ReduceOp, Scatter, SoftmaxMode};

/// erf in f64: the Maclaurin series below 3 (terms shrink past n ≈ 9; error < 1e-13) and
/// the continued fraction of erfc above.
pub fn erf(x: f64) -> f64 {
    let a = x.abs();
    let v = if a < 3.0 {
        let mut term = a;
        let mut sum = a;
        let mut n = 0.0;
        loop {
            n += 1.0;
            term *= -a * a / n;
            let t = term / (2.0 * n + 1.0);
            sum += t;
            if t.abs() < 1e-17 * sum.abs() {
                break;
            }
        }
        sum * 2.0 / std::f64::consts::PI.sqrt()
    } else {
        // erfc(a) = exp(−a²)/√π · 1/(a + 1/2/(a + 1/(a + 3/2/(a + ...)))) (Lentz-free, 60 levels).
        let mut f = 0.0;
        for k in (1..=60).rev() {
            f = (k as f64 / 2.0) / (a + f);
        }
        1.0 - (-a * a).exp() / std::f64::consts::PI.sqrt() / (a + f)
    };
    v.copysign(x)
}

pub fn act(x: f64, a: Act) -> f64 {
    match a {
        Act::None => x,
        Act::Relu => x.max(0.0),
        Act::Gelu => 0.5 * x * (1.0 + erf(x / std::f64::consts::SQRT_2)),
        Act::Relu6 => x.clamp(0.0, 6.0),
    }
}

// The random stream is a definition shared with production code, not a computation under
// test.
pub use crate::nn::random::{gumbel, hash, normal, uniform};

/// `nn_reparam`: y[r][j] = μ[r·stride + j + mu_off] + exp(a · s[r·stride + j + ls_off]) · ε.
pub fn reparam(mu: &[f32], ls: &[f32], p: &crate::nn::backward::Reparam) -> Vec<f32> {
    let mut y = vec![0.0; p.rows * p.d];
    for r in 0..p.rows {
        for j in 0..p.d {
            let b = r * p.row_stride + j;
            let i = r * p.d + j;
            y[i] = (mu[b + p.mu_off] as f64
                + (p.a as f64 * ls[b + p.ls_off] as f64).exp() * normal(p.seed, i as u32))
                as f32;
        }
    }
    y
}

/// `nn_gemm`: c is read when accumulating and written in place.
pub fn gemm(s: &GemmShape, a: &[f32], b: &[f32], bias: Option<&[f32]>, c: &mut [f32]) {
    for bt in 0..s.batch {
        for i in 0..s.m {
            for j in 0..s.n {
                let mut acc = 0.0f64;
                for kk in 0..s.k {
                    let ai = if s.trans_a {
                        kk * s.lda + i
                    } else {
                        i * s.lda + kk
                    };
                    let bi = if s.trans_b {
                        j * s.ldb + kk
                    } else {
                        kk * s.ldb + j
                    };
                    acc += a[s.off_a + bt * s.stride_a + ai] as f64
                        * b[s.off_b + bt * s.stride_b + bi] as f64;
                }
                let ci = s.off_c + bt * s.stride_c + i * s.ldc + j;
                let mut v = s.alpha as f64 * acc;
                match (s.bias, bias) {
                    (Some(BiasAxis::Cols), Some(b)) => v += b[s.off_bias + j] as f64,
                    (Some(BiasAxis::Rows), Some(b)) => v += b[s.off_bias + i] as f64,
                    _ => {}
                }
                if s.accumulate {
                    v += c[ci] as f64;
                }
                c[ci] = act(v, s.act) as f32;
            }
        }
    }
}

/// y = act(x Wᵀ + b), x [m][in], W [out][in].
pub fn linear(x: &[f32], w: &[f32], b: Option<&[f32]>, out: usize, a: Act) -> Vec<f32> {
    let inp = w.len() / out.max(1);
    let m = x.len().checked_div(inp).unwrap_or(0);
    let mut y = vec![0.0; m * out];
    let mut s = GemmShape::dense(m, out, inp, false, true);
    s.bias = b.map(|_| BiasAxis::Cols);
    s.act = a;
    gemm(&s, x, w, b, &mut y);
    y
}

/// LayerNorm over rows of n: (y, stats [rows][2] = mean, 1/σ).
pub fn layer_norm(
    x: &[f32],
    n: usize,
    affine: Option<(&[f32], &[f32])>,
    eps: f32,
) -> (Vec<f32>, Vec<f32>) {
    let rows = x.len().checked_div(n).unwrap_or(0);
    let mut y = vec![0.0; x.len()];
    let mut stats = vec![0.0; 2 * rows];
    for r in 0..rows {
        let row = &x[r * n..(r + 1) * n];
        let mean = row.iter().map(|&v| v as f64).sum::<f64>() / n as f64;
        let var = row.iter().map(|&v| (v as f64 - mean).powi(2)).sum::<f64>() / n as f64;
        let inv = 1.0 / (var + eps as f64).sqrt();
        for i in 0..n {
            let mut v = (row[i] as f64 - mean) * inv;
            if let Some((g, b)) = affine {
                v = v * g[i] as f64 + b[i] as f64;
            }
            y[r * n + i] = v as f32;
        }
        stats[2 * r] = mean as f32;
        stats[2 * r + 1] = inv as f32;
    }
    (y, stats)
}

/// `nn_softmax` on x viewed as [outer][axis][inner].
pub fn softmax(x: &[f32], outer: usize, axis: usize, inner: usize, mode: SoftmaxMode) -> Vec<f32> {
    let mut y = vec![0.0; x.len()];
    for o in 0..outer {
        for i in 0..inner {
            let idx = |a: usize| (o * axis + a) * inner + i;
            match mode {
                SoftmaxMode::SoftmaxAt { .. } => {
                    panic!("the reference softmax takes resolved words (SoftmaxMode::resolved)")
                }
                SoftmaxMode::Normalize { eps } => {
                    let s: f64 = (0..axis).map(|a| x[idx(a)] as f64 + eps as f64).sum();
                    for a in 0..axis {
                        y[idx(a)] = ((x[idx(a)] as f64 + eps as f64) / s) as f32;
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
                    let s: f64 = (0..axis).map(|a| (val(a) - mx).exp()).sum();
                    for a in 0..axis {
                        y[idx(a)] = ((val(a) - mx).exp() / s) as f32;
                    }
                }
            }
        }
    }
    y
}

/// `nn_eltwise` over an output of at least off_y + n elements.
pub fn eltwise(
    n: usize,
    a: (&[f32], Gather, f32),
    b: Option<(&[f32], Gather, f32)>,
    act_: Act,
    y: &mut [f32],
    off_y: usize,
) {
    eltwise_to(n, a, b, act_, y, Scatter::contiguous(off_y))
}

/// `nn_eltwise` with a strided output map.
pub fn eltwise_to(
    n: usize,
    a: (&[f32], Gather, f32),
    b: Option<(&[f32], Gather, f32)>,
    act_: Act,
    y: &mut [f32],
    ys: Scatter,
) {
    for i in 0..n {
        let mut v = a.2 as f64 * a.0[a.1.index(i)] as f64;
        if let Some((t, g, s)) = b {
            if s != 0.0 {
                v += s as f64 * t[g.index(i)] as f64;
            }
        }
        y[ys.index(i)] = act(v, act_) as f32;
    }
}

/// Direct 2D convolution of x [B][Cin][H][W] with W [Cout][Cin][k][k]: [B][Cout][Ho][Wo].
#[allow(clippy::too_many_arguments)]
pub fn conv2d(
    x: &[f32],
    (b, cin, h, w): (usize, usize, usize, usize),
    weight: &[f32],
    bias: Option<&[f32]>,
    cout: usize,
    k: usize,
    stride: usize,
    pad: usize,
    a: Act,
) -> (Vec<f32>, usize, usize) {
    let oh = (h + 2 * pad - k) / stride + 1;
    let ow = (w + 2 * pad - k) / stride + 1;
    let y = conv2d_grouped(
        x,
        (b, cin, h, w),
        weight,
        bias,
        (cout, 1),
        (k, stride),
        (pad, pad),
        (oh, ow),
        a,
    );
    (y, oh, ow)
}

/// Direct grouped 2D convolution of x [B][Cin][H][W] with W [Cout][Cin/groups][k][k] into
/// [B][Cout][Ho][Wo], input pixel (oy·stride + dy − top, ox·stride + dx − left), zero
/// outside: any padding, symmetric or not.
#[allow(clippy::too_many_arguments)]
pub fn conv2d_grouped(
    x: &[f32],
    (b, cin, h, w): (usize, usize, usize, usize),
    weight: &[f32],
    bias: Option<&[f32]>,
    (cout, groups): (usize, usize),
    (k, stride): (usize, usize),
    (top, left): (usize, usize),
    (oh, ow): (usize, usize),
    a: Act,
) -> Vec<f32> {
    let (gin, gout) = (cin / groups.max(1), cout / groups.max(1));
    let mut y = vec![0.0; b * cout * oh * ow];
    for bi in 0..b {
        for co in 0..cout {
            let g = co / gout.max(1);
            for oy in 0..oh {
                for ox in 0..ow {
                    let mut acc = bias.map(|v| v[co] as f64).unwrap_or(0.0);
                    for cj in 0..gin {
                        let ci = g * gin + cj;
                        for dy in 0..k {
                            for dx in 0..k {
                                let iy = (oy * stride + dy) as isize - top as isize;
                                let ix = (ox * stride + dx) as isize - left as isize;
                                if iy < 0 || ix < 0 || iy >= h as isize || ix >= w as isize {
                                    continue;
                                }
                                let xv = x[((bi * cin + ci) * h + iy as usize) * w + ix as usize];
                                let wv = weight[((co * gin + cj) * k + dy) * k + dx];
                                acc += xv as f64 * wv as f64;
                            }
                        }
                    }
                    y[((bi * cout + co) * oh + oy) * ow + ox] = act(acc, a) as f32;
                }
            }
        }
    }
    y
}

/// `nn_depthwise`: x [B][C][H][W] with W [C][k][k] (groups = C) into [B][C][Ho][Wo], the
/// padding resolved as the op does. Returns (y, Ho, Wo).
pub fn depthwise(
    x: &[f32],
    dims: (usize, usize, usize, usize),
    weight: &[f32],
    bias: Option<&[f32]>,
    (k, stride): (usize, usize),
    pad: crate::nn::Padding,
    a: Act,
) -> (Vec<f32>, usize, usize) {
    let (_, c, h, w) = dims;
    let (oh, top) = pad.resolve(h, k, stride).unwrap_or((0, 0));
    let (ow, left) = pad.resolve(w, k, stride).unwrap_or((0, 0));
    let y = conv2d_grouped(
        x,
        dims,
        weight,
        bias,
        (c, c),
        (k, stride),
        (top, left),
        (oh, ow),
        a,
    );
    (y, oh, ow)
}

/// One GRU step (PyTorch GRUCell) for rows of x [N][in], h [N][H].
pub fn gru(
    x: &[f32],
    h: &[f32],
    w_ih: &[f32],
    w_hh: &[f32],
    b_ih: &[f32],
    b_hh: &[f32],
    hidden: usize,
) -> Vec<f32> {
    let gi = linear(x, w_ih, Some(b_ih), 3 * hidden, Act::None);
    let gh = linear(h, w_hh, Some(b_hh), 3 * hidden, Act::None);
    let rows = h.len().checked_div(hidden).unwrap_or(0);
    let sig = |v: f64| 1.0 / (1.0 + (-v).exp());
    let mut out = vec![0.0; h.len()];
    for r in 0..rows {
        for u in 0..hidden {
            let g = r * 3 * hidden + u;
            let rr = sig(gi[g] as f64 + gh[g] as f64);
            let z = sig(gi[g + hidden] as f64 + gh[g + hidden] as f64);
            let n = (gi[g + 2 * hidden] as f64 + rr * gh[g + 2 * hidden] as f64).tanh();
            out[r * hidden + u] = ((1.0 - z) * n + z * h[r * hidden + u] as f64) as f32;
        }
    }
    out
}

/// `nn_reduce` on x viewed as [outer][axis][inner]: [outer][inner].
pub fn reduce(x: &[f32], outer: usize, axis: usize, inner: usize, op: ReduceOp) -> Vec<f32> {
    let mut y = vec![0.0; outer * inner];
    for o in 0..outer {
        for i in 0..inner {
            let vals = (0..axis).map(|a| x[(o * axis + a) * inner + i] as f64);
            y[o * inner + i] = match op {
                ReduceOp::Sum => vals.sum::<f64>() as f32,
                ReduceOp::Mean => (vals.sum::<f64>() / axis.max(1) as f64) as f32,
                ReduceOp::Max => vals.fold(f64::NEG_INFINITY, f64::max) as f32,
                ReduceOp::Argmax => {
                    let mut best = (0usize, f64::NEG_INFINITY);
                    for (a, v) in vals.enumerate() {
                        if v > best.1 || a == 0 {
                            best = (a, v);
                        }
                    }
                    best.0 as f32
                }
            };
        }
    }
    y
}

/// Bilinear resize with half-pixel centres of planes [P][H][W] → [P][oh][ow].
pub fn resize(x: &[f32], planes: usize, h: usize, w: usize, oh: usize, ow: usize) -> Vec<f32> {
    let mut y = vec![0.0; planes * oh * ow];
    for p in 0..planes {
        for oy in 0..oh {
            for ox in 0..ow {
                // Source coordinates in f32, in the kernel's order of operations.
                let sy = ((oy as f32 + 0.5) * h as f32 / oh as f32 - 0.5).max(0.0) as f64;
                let sx = ((ox as f32 + 0.5) * w as f32 / ow as f32 - 0.5).max(0.0) as f64;
                let (y0, x0) = ((sy as usize).min(h - 1), (sx as usize).min(w - 1));
                let (y1, x1) = ((y0 + 1).min(h - 1), (x0 + 1).min(w - 1));
                let (fy, fx) = (sy - y0 as f64, sx - x0 as f64);
                let at = |yy: usize, xx: usize| x[(p * h + yy) * w + xx] as f64;
                let top = at(y0, x0) * (1.0 - fx) + at(y0, x1) * fx;
                let bot = at(y1, x0) * (1.0 - fx) + at(y1, x1) * fx;
                y[(p * oh + oy) * ow + ox] = (top * (1.0 - fy) + bot * fy) as f32;
            }
        }
    }
    y
}

/// Multi-head self-attention core: per head softmax(Q_h K_hᵀ/√dh) V_h on [T][heads·dh].
pub fn attention(q: &[f32], k: &[f32], v: &[f32], t: usize, heads: usize) -> Vec<f32> {
    let width = q.len().checked_div(t).unwrap_or(0);
    let dh = width / heads;
    let mut out = vec![0.0; t * width];
    let scale = 1.0 / (dh as f64).sqrt();
    for hd in 0..heads {
        for i in 0..t {
            let scores: Vec<f64> = (0..t)
                .map(|j| {
                    (0..dh)
                        .map(|d| {
                            q[i * width + hd * dh + d] as f64 * k[j * width + hd * dh + d] as f64
                        })
                        .sum::<f64>()
                        * scale
                })
                .collect();
            let mx = scores.iter().cloned().fold(f64::NEG_INFINITY, f64::max);
            let e: Vec<f64> = scores.iter().map(|s| (s - mx).exp()).collect();
            let z: f64 = e.iter().sum();
            for d in 0..dh {
                let acc: f64 = (0..t)
                    .map(|j| e[j] / z * v[j * width + hd * dh + d] as f64)
                    .sum();
                out[i * width + hd * dh + d] = acc as f32;
            }
        }
    }
    out
}
