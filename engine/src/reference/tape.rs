//! A reverse-mode tape in f64: every op computes its value when it is recorded and knows
//! its own derivative, so [`Tape::grad`] gives the exact (analytic) gradient of a scalar
//! with respect to every value on the tape. It is the reference the device backward is
//! checked against ([`super::gold_grad`]); finite differences only check the tape itself.
//!
//! Values are flat `Vec<f64>`; shapes live with the caller. Broadcasting, slicing,
//! transposes and concatenation are all [`Tape::gather`] (y[i] = x[idx[i]]) and sums over
//! groups [`Tape::seg_sum`], so the op set stays small and each backward is a few lines.

/// A value on the tape.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct V(pub(crate) usize);

/// Elementwise functions.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Unary {
    Relu,
    Sigmoid,
    Tanh,
    Exp,
    Square,
}

/// Index of [`Tape::gather`] that reads 0.
pub const ZERO: usize = usize::MAX;

enum Op {
    Leaf,
    /// C [m][n] = op(A) op(B); A is [m][k] ([k][m] when `ta`), B [k][n] ([n][k] when `tb`).
    Matmul {
        a: V,
        b: V,
        m: usize,
        k: usize,
        n: usize,
        ta: bool,
        tb: bool,
    },
    Add(V, V),
    Sub(V, V),
    Mul(V, V),
    /// s · x + c (the gradient needs s only).
    Affine(V, f64),
    Unary(V, Unary),
    Gather(V, Vec<usize>),
    Concat(Vec<V>),
    /// y[seg[i]] += x[i].
    SegSum(V, Vec<usize>),
    /// Rows of `cols`: softmax(x / τ).
    Softmax(V, usize, f64),
    /// Rows of `cols`: log softmax(x).
    LogSoftmax(V, usize),
    /// Rows of `cols`: (x + ε) / Σ (x + ε).
    Normalize(V, usize, f64),
    /// Rows of `cols`: (x − μ) / √(σ² + ε) · g + b.
    LayerNorm {
        x: V,
        gb: Option<(V, V)>,
        cols: usize,
        eps: f64,
    },
}

/// The tape: values in recording order.
#[derive(Default)]
pub struct Tape {
    vals: Vec<Vec<f64>>,
    ops: Vec<Op>,
    /// The sign of every ReLU input in recording order: two forwards with equal patterns lie
    /// on one smooth piece of the function (finite differences across a kink are invalid).
    relu_signs: Vec<bool>,
}

impl Tape {
    pub fn new() -> Self {
        Self::default()
    }

    fn push(&mut self, val: Vec<f64>, op: Op) -> V {
        self.vals.push(val);
        self.ops.push(op);
        V(self.vals.len() - 1)
    }

    /// An input (parameter or constant).
    pub fn leaf(&mut self, val: Vec<f64>) -> V {
        self.push(val, Op::Leaf)
    }

    pub fn leaf_f32(&mut self, val: &[f32]) -> V {
        self.leaf(val.iter().map(|&v| v as f64).collect())
    }

    pub fn val(&self, v: V) -> &[f64] {
        &self.vals[v.0]
    }

    pub fn len(&self, v: V) -> usize {
        self.vals[v.0].len()
    }

    pub fn relu_signs(&self) -> &[bool] {
        &self.relu_signs
    }

    #[allow(clippy::too_many_arguments)]
    pub fn matmul(&mut self, a: V, b: V, m: usize, k: usize, n: usize, ta: bool, tb: bool) -> V {
        assert_eq!(self.len(a), m * k, "matmul A");
        assert_eq!(self.len(b), k * n, "matmul B");
        let (av, bv) = (self.val(a), self.val(b));
        let mut c = vec![0.0; m * n];
        for i in 0..m {
            for t in 0..k {
                let x = if ta { av[t * m + i] } else { av[i * k + t] };
                if x == 0.0 {
                    continue;
                }
                for j in 0..n {
                    let y = if tb { bv[j * k + t] } else { bv[t * n + j] };
                    c[i * n + j] += x * y;
                }
            }
        }
        self.push(
            c,
            Op::Matmul {
                a,
                b,
                m,
                k,
                n,
                ta,
                tb,
            },
        )
    }

    fn zip(&mut self, a: V, b: V, f: fn(f64, f64) -> f64, op: Op) -> V {
        assert_eq!(
            self.len(a),
            self.len(b),
            "elementwise operands differ in length"
        );
        let v = self
            .val(a)
            .iter()
            .zip(self.val(b))
            .map(|(&x, &y)| f(x, y))
            .collect();
        self.push(v, op)
    }

    pub fn add(&mut self, a: V, b: V) -> V {
        self.zip(a, b, |x, y| x + y, Op::Add(a, b))
    }

    pub fn sub(&mut self, a: V, b: V) -> V {
        self.zip(a, b, |x, y| x - y, Op::Sub(a, b))
    }

    pub fn mul(&mut self, a: V, b: V) -> V {
        self.zip(a, b, |x, y| x * y, Op::Mul(a, b))
    }

    pub fn affine(&mut self, x: V, s: f64, c: f64) -> V {
        let v = self.val(x).iter().map(|&x| s * x + c).collect();
        self.push(v, Op::Affine(x, s))
    }

    pub fn unary(&mut self, x: V, f: Unary) -> V {
        if f == Unary::Relu {
            let signs: Vec<bool> = self.val(x).iter().map(|&v| v > 0.0).collect();
            self.relu_signs.extend(signs);
        }
        let v = self
            .val(x)
            .iter()
            .map(|&x| match f {
                Unary::Relu => x.max(0.0),
                Unary::Sigmoid => 1.0 / (1.0 + (-x).exp()),
                Unary::Tanh => x.tanh(),
                Unary::Exp => x.exp(),
                Unary::Square => x * x,
            })
            .collect();
        self.push(v, Op::Unary(x, f))
    }

    /// y[i] = x[idx[i]], 0 where idx[i] is [`ZERO`].
    pub fn gather(&mut self, x: V, idx: Vec<usize>) -> V {
        let xv = self.val(x);
        let v = idx
            .iter()
            .map(|&i| if i == ZERO { 0.0 } else { xv[i] })
            .collect();
        self.push(v, Op::Gather(x, idx))
    }

    pub fn concat(&mut self, parts: &[V]) -> V {
        let v = parts.iter().flat_map(|&p| self.val(p).to_vec()).collect();
        self.push(v, Op::Concat(parts.to_vec()))
    }

    /// y [len], y[seg[i]] += x[i].
    pub fn seg_sum(&mut self, x: V, seg: Vec<usize>, len: usize) -> V {
        let mut v = vec![0.0; len];
        for (&s, &xv) in seg.iter().zip(self.val(x)) {
            v[s] += xv;
        }
        self.push(v, Op::SegSum(x, seg))
    }

    pub fn sum(&mut self, x: V) -> V {
        let n = self.len(x);
        self.seg_sum(x, vec![0; n], 1)
    }

    pub fn softmax(&mut self, x: V, cols: usize, tau: f64) -> V {
        let mut v = self.val(x).to_vec();
        for row in v.chunks_mut(cols) {
            let mx = row.iter().fold(f64::NEG_INFINITY, |a, &b| a.max(b / tau));
            let z: f64 = row.iter().map(|&b| (b / tau - mx).exp()).sum();
            for e in row.iter_mut() {
                *e = (*e / tau - mx).exp() / z;
            }
        }
        self.push(v, Op::Softmax(x, cols, tau))
    }

    pub fn log_softmax(&mut self, x: V, cols: usize) -> V {
        let mut v = self.val(x).to_vec();
        for row in v.chunks_mut(cols) {
            let mx = row.iter().fold(f64::NEG_INFINITY, |a, &b| a.max(b));
            let lz = row.iter().map(|&b| (b - mx).exp()).sum::<f64>().ln() + mx;
            for e in row.iter_mut() {
                *e -= lz;
            }
        }
        self.push(v, Op::LogSoftmax(x, cols))
    }

    pub fn normalize(&mut self, x: V, cols: usize, eps: f64) -> V {
        let mut v = self.val(x).to_vec();
        for row in v.chunks_mut(cols) {
            let s: f64 = row.iter().map(|&b| b + eps).sum();
            for e in row.iter_mut() {
                *e = (*e + eps) / s;
            }
        }
        self.push(v, Op::Normalize(x, cols, eps))
    }

    pub fn layer_norm(&mut self, x: V, gb: Option<(V, V)>, cols: usize, eps: f64) -> V {
        let mut v = self.val(x).to_vec();
        for row in v.chunks_mut(cols) {
            let (mean, inv) = moments(row, eps);
            for (i, e) in row.iter_mut().enumerate() {
                *e = (*e - mean) * inv;
                if let Some((g, b)) = gb {
                    *e = *e * self.vals[g.0][i] + self.vals[b.0][i];
                }
            }
        }
        self.push(v, Op::LayerNorm { x, gb, cols, eps })
    }

    /// The gradient of the scalar `out` with respect to every value recorded before it
    /// (empty where it does not depend on one).
    pub fn grad(&self, out: V) -> Vec<Vec<f64>> {
        assert_eq!(self.len(out), 1, "the gradient is of a scalar");
        let mut g: Vec<Vec<f64>> = vec![vec![]; self.vals.len()];
        g[out.0] = vec![1.0];
        for i in (0..=out.0).rev() {
            if g[i].is_empty() {
                continue;
            }
            let dy = std::mem::take(&mut g[i]);
            let y = &self.vals[i];
            let acc = |g: &mut Vec<Vec<f64>>, v: V, d: &dyn Fn(usize) -> f64| {
                let n = self.vals[v.0].len();
                let gv = &mut g[v.0];
                if gv.is_empty() {
                    *gv = vec![0.0; n];
                }
                for (j, e) in gv.iter_mut().enumerate() {
                    *e += d(j);
                }
            };
            match &self.ops[i] {
                Op::Leaf => {}
                &Op::Matmul {
                    a,
                    b,
                    m,
                    k,
                    n,
                    ta,
                    tb,
                } => {
                    let (av, bv) = (&self.vals[a.0], &self.vals[b.0]);
                    let aop = |i: usize, t: usize| if ta { av[t * m + i] } else { av[i * k + t] };
                    let bop = |t: usize, j: usize| if tb { bv[j * k + t] } else { bv[t * n + j] };
                    // dA_op = dC B_opᵀ, dB_op = A_opᵀ dC, scattered into each layout.
                    let mut da = vec![0.0; m * k];
                    let mut db = vec![0.0; k * n];
                    for i in 0..m {
                        for t in 0..k {
                            let mut s = 0.0;
                            let x = aop(i, t);
                            for j in 0..n {
                                let d = dy[i * n + j];
                                s += d * bop(t, j);
                                let bi = if tb { j * k + t } else { t * n + j };
                                db[bi] += x * d;
                            }
                            da[if ta { t * m + i } else { i * k + t }] += s;
                        }
                    }
                    acc(&mut g, a, &|j| da[j]);
                    acc(&mut g, b, &|j| db[j]);
                }
                &Op::Add(a, b) => {
                    acc(&mut g, a, &|j| dy[j]);
                    acc(&mut g, b, &|j| dy[j]);
                }
                &Op::Sub(a, b) => {
                    acc(&mut g, a, &|j| dy[j]);
                    acc(&mut g, b, &|j| -dy[j]);
                }
                &Op::Mul(a, b) => {
                    let (av, bv) = (&self.vals[a.0], &self.vals[b.0]);
                    acc(&mut g, a, &|j| dy[j] * bv[j]);
                    acc(&mut g, b, &|j| dy[j] * av[j]);
                }
                &Op::Affine(x, s) => acc(&mut g, x, &|j| s * dy[j]),
                &Op::Unary(x, f) => {
                    let xv = &self.vals[x.0];
                    acc(&mut g, x, &|j| {
                        dy[j]
                            * match f {
                                Unary::Relu => (xv[j] > 0.0) as u8 as f64,
                                Unary::Sigmoid => y[j] * (1.0 - y[j]),
                                Unary::Tanh => 1.0 - y[j] * y[j],
                                Unary::Exp => y[j],
                                Unary::Square => 2.0 * xv[j],
                            }
                    });
                }
                Op::Gather(x, idx) => {
                    let mut dx = vec![0.0; self.vals[x.0].len()];
                    for (o, &src) in idx.iter().enumerate() {
                        if src != ZERO {
                            dx[src] += dy[o];
                        }
                    }
                    acc(&mut g, *x, &|j| dx[j]);
                }
                Op::Concat(parts) => {
                    let mut off = 0;
                    for &p in parts {
                        let o = off;
                        acc(&mut g, p, &|j| dy[o + j]);
                        off += self.vals[p.0].len();
                    }
                }
                Op::SegSum(x, seg) => acc(&mut g, *x, &|j| dy[seg[j]]),
                &Op::Softmax(x, cols, tau) => {
                    let dx = rows_of(y, &dy, cols, |yr, dr, out| {
                        let s: f64 = yr.iter().zip(dr).map(|(a, b)| a * b).sum();
                        for j in 0..yr.len() {
                            out[j] = yr[j] * (dr[j] - s) / tau;
                        }
                    });
                    acc(&mut g, x, &|j| dx[j]);
                }
                &Op::LogSoftmax(x, cols) => {
                    let dx = rows_of(y, &dy, cols, |yr, dr, out| {
                        let s: f64 = dr.iter().sum();
                        for j in 0..yr.len() {
                            out[j] = dr[j] - yr[j].exp() * s;
                        }
                    });
                    acc(&mut g, x, &|j| dx[j]);
                }
                &Op::Normalize(x, cols, eps) => {
                    let xv = &self.vals[x.0];
                    let mut dx = vec![0.0; y.len()];
                    for r in 0..y.len() / cols {
                        let rr = r * cols..(r + 1) * cols;
                        let s: f64 = xv[rr.clone()].iter().map(|v| v + eps).sum();
                        let dot: f64 = (rr.clone()).map(|j| dy[j] * y[j]).sum();
                        for j in rr {
                            dx[j] = (dy[j] - dot) / s;
                        }
                    }
                    acc(&mut g, x, &|j| dx[j]);
                }
                &Op::LayerNorm { x, gb, cols, eps } => {
                    let xv = &self.vals[x.0];
                    let mut dx = vec![0.0; y.len()];
                    let mut dgv = vec![0.0; cols];
                    let mut dbv = vec![0.0; cols];
                    for r in 0..y.len() / cols {
                        let row = &xv[r * cols..(r + 1) * cols];
                        let (mean, inv) = moments(row, eps);
                        let xh: Vec<f64> = row.iter().map(|v| (v - mean) * inv).collect();
                        let dxh: Vec<f64> = (0..cols)
                            .map(|j| {
                                let d = dy[r * cols + j];
                                dgv[j] += d * xh[j];
                                dbv[j] += d;
                                match gb {
                                    Some((gg, _)) => d * self.vals[gg.0][j],
                                    None => d,
                                }
                            })
                            .collect();
                        let m1 = dxh.iter().sum::<f64>() / cols as f64;
                        let m2 = dxh.iter().zip(&xh).map(|(a, b)| a * b).sum::<f64>() / cols as f64;
                        for j in 0..cols {
                            dx[r * cols + j] = inv * (dxh[j] - m1 - xh[j] * m2);
                        }
                    }
                    acc(&mut g, x, &|j| dx[j]);
                    if let Some((gg, bb)) = gb {
                        acc(&mut g, gg, &|j| dgv[j]);
                        acc(&mut g, bb, &|j| dbv[j]);
                    }
                }
            }
            g[i] = dy;
        }
        g
    }
}

fn moments(row: &[f64], eps: f64) -> (f64, f64) {
    let n = row.len() as f64;
    let mean = row.iter().sum::<f64>() / n;
    let var = row.iter().map(|v| (v - mean).powi(2)).sum::<f64>() / n;
    (mean, 1.0 / (var + eps).sqrt())
}

fn rows_of(y: &[f64], dy: &[f64], cols: usize, f: impl Fn(&[f64], &[f64], &mut [f64])) -> Vec<f64> {
    let mut dx = vec![0.0; y.len()];
    for ((yr, dr), out) in y.chunks(cols).zip(dy.chunks(cols)).zip(dx.chunks_mut(cols)) {
        f(yr, dr, out);
    }
    dx
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Every op's gradient against central differences of its own f64 forward: errors of
    /// order h² · f''' ≈ 1e-10 at h = 1e-5 on these O(1) values; 1e-7 leaves room.
    const TAPE_FD_TOL: f64 = 1e-7;

    fn check(build: impl Fn(&mut Tape, V) -> V, x0: Vec<f64>) {
        let mut t = Tape::new();
        let x = t.leaf(x0.clone());
        let y = build(&mut t, x);
        let g = t.grad(y)[0].clone();
        for i in 0..x0.len() {
            let h = 1e-5;
            let at = |d: f64| {
                let mut t = Tape::new();
                let mut xv = x0.clone();
                xv[i] += d;
                let x = t.leaf(xv);
                let y = build(&mut t, x);
                t.val(y)[0]
            };
            let fd = (at(h) - at(-h)) / (2.0 * h);
            let gi = g.get(i).copied().unwrap_or(0.0);
            assert!(
                (fd - gi).abs() <= TAPE_FD_TOL * fd.abs().max(1.0),
                "x[{i}]: fd {fd} tape {gi}"
            );
        }
    }

    fn x0(n: usize) -> Vec<f64> {
        (0..n)
            .map(|i| ((i * 7 + 3) % 11) as f64 / 5.0 - 1.1)
            .collect()
    }

    /// A scalar of y that weights each element differently.
    fn weigh(t: &mut Tape, y: V) -> V {
        let n = t.len(y);
        let w = t.leaf((0..n).map(|i| 0.3 + (i % 5) as f64 * 0.7).collect());
        let p = t.mul(y, w);
        t.sum(p)
    }

    #[test]
    fn matmul_in_every_layout() {
        for (ta, tb) in [(false, false), (true, false), (false, true), (true, true)] {
            check(
                |t, x| {
                    let b = t.leaf(x0(12).iter().map(|v| v * 0.5).collect());
                    let c = t.matmul(x, b, 2, 3, 4, ta, tb);
                    let c2 = t.matmul(b, x, 4, 3, 2, !tb, !ta);
                    let s = weigh(t, c);
                    let s2 = weigh(t, c2);
                    t.add(s, s2)
                },
                x0(6),
            );
        }
    }

    #[test]
    fn elementwise_and_indexing() {
        for f in [
            Unary::Sigmoid,
            Unary::Tanh,
            Unary::Exp,
            Unary::Square,
            Unary::Relu,
        ] {
            check(
                |t, x| {
                    let u = t.unary(x, f);
                    let a = t.affine(u, 1.5, -0.25);
                    let m = t.mul(a, x);
                    let s = t.sub(m, x);
                    let gth = t.gather(s, vec![3, 0, ZERO, 3, 5, 1]);
                    let c = t.concat(&[gth, x]);
                    let seg = t.seg_sum(c, (0..12).map(|i| i % 4).collect(), 4);
                    weigh(t, seg)
                },
                x0(6),
            );
        }
    }

    #[test]
    fn row_ops() {
        check(
            |t, x| {
                let s = t.softmax(x, 3, 0.7);
                weigh(t, s)
            },
            x0(9),
        );
        check(
            |t, x| {
                let s = t.log_softmax(x, 3);
                weigh(t, s)
            },
            x0(9),
        );
        check(
            |t, x| {
                let e = t.unary(x, Unary::Exp);
                let s = t.normalize(e, 3, 1e-3);
                weigh(t, s)
            },
            x0(9),
        );
        check(
            |t, x| {
                let g = t.gather(x, vec![0, 1, 2]);
                let b = t.gather(x, vec![3, 4, 5]);
                let l = t.layer_norm(x, Some((g, b)), 3, 1e-5);
                weigh(t, l)
            },
            x0(9),
        );
        check(
            |t, x| {
                let l = t.layer_norm(x, None, 3, 1e-5);
                weigh(t, l)
            },
            x0(9),
        );
    }

    #[test]
    fn relu_signs_record_every_input() {
        let mut t = Tape::new();
        let x = t.leaf(vec![-1.0, 2.0, 0.0]);
        t.unary(x, Unary::Relu);
        assert_eq!(t.relu_signs(), &[false, true, false]);
    }
}
