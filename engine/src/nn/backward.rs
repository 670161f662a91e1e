//! Backward ops, one per forward op of [`Graph`], written explicitly: each takes the
//! forward's inputs and saved activations and the gradient of its output, and writes (or,
//! with an `accumulate` flag, adds to) the gradients of its inputs and parameters. GEMM
//! gradients are GEMMs themselves (the forward kernel with swapped transposes); LayerNorm,
//! softmax, the GRU gates, activations and col2im have their own `nn_*_bwd` kernels. CPU
//! twins: [`crate::reference::nn_bwd`].
//!
//! A gradient target is a `(tensor, accumulate)` pair: `accumulate = false` overwrites, so
//! the first contribution to a gradient needs no zeroing pass.

use super::{
    axis_view, u32_of, Act, BiasAxis, Conv2d, GemmShape, Graph, Gru, GruOut, LayerNorm, Linear,
    SoftmaxMode, Tensor,
};
use crate::error::{Error, Result};
use crate::kernels::{
    NN_ACT_BWD, NN_AXPY, NN_COL2IM, NN_GRU_BWD, NN_KL, NN_LAYERNORM_BWD, NN_LAYERNORM_PARAMS_BWD,
    NN_MIX, NN_REPARAM, NN_REPARAM_BWD, NN_SOFTMAX_BWD,
};
use crate::nn::{ImageWords, NO_WORD};
use crate::recording::{grid, Dispatch};

crate::push_constants! {
    /// Mirror of `Push` in kernels/nn_mix.comp.
    pub struct MixPush {
        pub slots: u32,
        pub n: u32,
        pub f: u32,
        pub ldx: u32,
        pub off_w: u32,
        pub mode: u32,
        pub accumulate: u32,
    }
}

/// What [`Graph::mix`] computes, for slot rows x [K, N, ldx] (the first F of each row
/// mixed) and weights w [K, N]: kernels/nn_mix.comp.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum MixMode {
    /// y [N, F] (+)= Σ_k w[k, p] x[k, p, ·].
    Mix,
    /// ∂x [K, N, ldx] (+)= w[k, p] ∂y[p, ·] (the columns past F untouched).
    SlotGrad,
    /// ∂w [K, N] (+)= Σ_j ∂y[p, j] x[k, p, j].
    WeightGrad,
}

/// The shape of a [`Graph::mix`]: K slots of N rows, F mixed features of rows ldx apart,
/// the weights from element `off_w` of their tensor.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct MixShape {
    pub slots: usize,
    pub n: usize,
    pub f: usize,
    pub ldx: usize,
    pub off_w: usize,
}

crate::push_constants! {
    /// Mirror of `Push` in kernels/nn_act_bwd.comp.
    pub struct ActBwdPush {
        pub n: u32,
        pub act: u32,
        pub accumulate: u32,
    }
}

crate::push_constants! {
    /// Mirror of `Push` in kernels/nn_layernorm_bwd.comp.
    pub struct LayerNormBwdPush {
        pub rows: u32,
        pub n: u32,
        pub affine: u32,
        pub accumulate: u32,
    }
}

crate::push_constants! {
    /// Mirror of `Push` in kernels/nn_layernorm_params_bwd.comp.
    pub struct LayerNormParamsBwdPush {
        pub rows: u32,
        pub n: u32,
        pub accumulate: u32,
    }
}

crate::push_constants! {
    /// Mirror of `Push` in kernels/nn_softmax_bwd.comp.
    pub struct SoftmaxBwdPush {
        pub outer: u32,
        pub axis: u32,
        pub inner: u32,
        pub mode: u32,
        pub scale: f32,
        pub eps: f32,
        pub accumulate: u32,
        pub word_at: u32,
        pub images: u32,
        pub word_stride: u32,
    }
}

crate::push_constants! {
    /// Mirror of `Push` in kernels/nn_gru_bwd.comp.
    pub struct GruBwdPush {
        pub rows: u32,
        pub hidden: u32,
        pub accumulate: u32,
    }
}

crate::push_constants! {
    /// Mirror of `Push` in kernels/nn_col2im.comp.
    pub struct Col2imPush {
        pub batch: u32,
        pub channels: u32,
        pub height: u32,
        pub width: u32,
        pub kh: u32,
        pub kw: u32,
        pub stride: u32,
        pub pad: u32,
        pub out_h: u32,
        pub out_w: u32,
        pub accumulate: u32,
    }
}

crate::push_constants! {
    /// Mirror of `Push` in kernels/nn_kl.comp.
    pub struct KlPush {
        pub rows: u32,
        pub d: u32,
        pub mode: u32,
        pub scale: f32,
        pub has_dmu: u32,
    }
}

crate::push_constants! {
    /// Mirror of `Push` in kernels/nn_axpy.comp.
    pub struct AxpyPush {
        pub n: u32,
        pub off_x: u32,
        pub off_y: u32,
        pub alpha: f32,
    }
}

crate::push_constants! {
    /// Mirror of `Push` in kernels/nn_reparam.comp.
    pub struct ReparamPush {
        pub rows: u32,
        pub d: u32,
        pub row_stride: u32,
        pub mu_off: u32,
        pub ls_off: u32,
        pub a: f32,
        pub seed: u32,
        pub word_at: u32,
        pub images: u32,
        pub word_stride: u32,
        pub shared_mu: u32,
    }
}

crate::push_constants! {
    /// Mirror of `Push` in kernels/nn_reparam_bwd.comp.
    pub struct ReparamBwdPush {
        pub rows: u32,
        pub d: u32,
        pub row_stride: u32,
        pub mu_off: u32,
        pub ls_off: u32,
        pub a: f32,
        pub seed: u32,
        pub accumulate: u32,
        pub word_at: u32,
        pub images: u32,
        pub word_stride: u32,
        pub shared_mu: u32,
    }
}

/// A reparameterised Gaussian sample y[r][j] = μ[r·row_stride + j + mu_off] +
/// exp(a · s[r·row_stride + j + ls_off]) · ε(seed, r·d + j) (see kernels/nn_reparam.comp).
/// Over a slot-major batch of `images`, each image draws with its own seed by its own row
/// r / count, and reads μ and s of that row (`shared`: a prior) or of row r (a posterior).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Reparam {
    pub rows: usize,
    pub d: usize,
    pub row_stride: usize,
    pub mu_off: usize,
    pub ls_off: usize,
    pub a: f32,
    pub seed: u32,
    /// The seed read when the program runs, from this word of the graph's run-time table
    /// ([`Graph::use_words`]), in place of `seed`.
    pub seed_at: Option<u32>,
    /// The batch's images, each with its own seed word ([`ImageWords`]).
    pub images: ImageWords,
    /// Whether the batch's images share μ and s ([`Self::images`]) or each row reads its
    /// own ([`Self::image_rows`]).
    pub shared: bool,
}

impl Reparam {
    /// The same draw with its seed read at run time from word `at`.
    pub fn at(self, at: u32) -> Self {
        Reparam {
            seed_at: Some(at),
            ..self
        }
    }

    /// The same draw over a slot-major batch of `images` sharing μ and s (rows: the whole
    /// batch's).
    pub fn images(self, images: ImageWords) -> Self {
        Reparam {
            images,
            shared: true,
            ..self
        }
    }

    /// The draw over a slot-major batch of `images` whose rows each read their own μ and
    /// s (posterior rows of the whole batch).
    pub fn image_rows(self, images: ImageWords) -> Self {
        Reparam {
            images,
            shared: false,
            ..self
        }
    }

    /// Image i's draw of a batch: its rows, its seed word (of a batch whose rows read
    /// their own μ and s, the image's draw from the image's rows of them).
    pub fn image(self, i: u32) -> Self {
        let c = self.images.count.max(1);
        Reparam {
            rows: self.rows / c as usize,
            seed_at: self.seed_at.map(|at| at + i * self.images.stride),
            images: ImageWords::ONE,
            ..self
        }
    }

    /// The draw with its run-time seed read from `words` (a batch's image 0's).
    pub fn resolved(self, words: &[u32]) -> Self {
        match self.seed_at {
            Some(at) => Reparam {
                seed: words[at as usize],
                seed_at: None,
                ..self
            },
            None => self,
        }
    }

    /// One (μ, log σ) row of d broadcast to `rows` samples (σ = exp(log σ)).
    pub fn prior(rows: usize, d: usize, seed: u32) -> Self {
        Reparam {
            rows,
            d,
            row_stride: 0,
            mu_off: 0,
            ls_off: 0,
            a: 1.0,
            seed,
            seed_at: None,
            images: ImageWords::ONE,
            shared: true,
        }
    }

    /// Posterior rows [rows][2d] of (μ, log σ²), one sample per row (σ = exp(½ log σ²)).
    pub fn posterior(rows: usize, d: usize, seed: u32) -> Self {
        Reparam {
            rows,
            d,
            row_stride: 2 * d,
            mu_off: 0,
            ls_off: d,
            a: 0.5,
            seed,
            seed_at: None,
            images: ImageWords::ONE,
            shared: true,
        }
    }

    fn extent(&self, off: usize) -> usize {
        if self.rows == 0 || self.d == 0 {
            0
        } else {
            (match (self.row_stride, self.shared) {
                (0, _) => 0,
                (_, true) => self.rows / self.images.count.max(1) as usize - 1,
                (_, false) => self.rows - 1,
            }) * self.row_stride
                + self.d
                + off
        }
    }
}

/// The KL term of `nn_kl`.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Kl {
    /// Diagonal Gaussian (μ, log σ²) rows [rows][2d] against N(0, I).
    Gaussian,
    /// softmax of rows [rows][d] against Uniform(d).
    Categorical,
}

/// A gradient to write (`false`) or add to (`true`).
pub type Grad<'a> = (&'a Tensor, bool);

/// Gradients of a [`Linear`]'s parameters, one tensor per weight row block.
#[derive(Clone, Debug)]
pub struct LinearGrads {
    pub weight: Vec<Tensor>,
    pub bias: Option<Tensor>,
}

impl LinearGrads {
    /// Each parameter's gradient from `of`: a new tensor, or one already held.
    pub fn of(l: &Linear, of: impl Fn(&Tensor) -> Result<Tensor>) -> Result<Self> {
        Ok(LinearGrads {
            weight: l.chunks.iter().map(|(_, w)| of(w)).collect::<Result<_>>()?,
            bias: l.bias.as_ref().map(&of).transpose()?,
        })
    }
}

/// Gradients of a [`Gru`]'s two linear maps.
#[derive(Clone, Debug)]
pub struct GruGrads {
    pub ih: LinearGrads,
    pub hh: LinearGrads,
}

/// Gradients of a [`LayerNorm`]'s affine parameters.
#[derive(Clone, Debug)]
pub struct LayerNormGrads {
    pub weight: Tensor,
    pub bias: Tensor,
}

impl LayerNormGrads {
    /// Each parameter's gradient from `of`.
    pub fn of(ln: &LayerNorm, of: impl Fn(&Tensor) -> Result<Tensor>) -> Result<Self> {
        Ok(LayerNormGrads {
            weight: of(&ln.weight)?,
            bias: of(&ln.bias)?,
        })
    }
}

/// Gradients of a [`Conv2d`]'s parameters.
#[derive(Clone, Debug)]
pub struct Conv2dGrads {
    pub weight: Tensor,
    pub bias: Option<Tensor>,
}

impl Conv2dGrads {
    /// Each parameter's gradient from `of`.
    pub fn of(c: &Conv2d, of: impl Fn(&Tensor) -> Result<Tensor>) -> Result<Self> {
        Ok(Conv2dGrads {
            weight: of(&c.weight)?,
            bias: c.bias.as_ref().map(&of).transpose()?,
        })
    }
}

impl<'c> Graph<'c> {
    /// Gradient tensors shaped like a linear layer's parameters (contents undefined).
    pub fn linear_grads(&self, l: &Linear) -> Result<LinearGrads> {
        LinearGrads::of(l, |t| self.grad_tensor(t))
    }

    /// A tensor shaped like the parameter t, for its gradient.
    fn grad_tensor(&self, t: &Tensor) -> Result<Tensor> {
        self.tensor(&format!("grad.{}", t.name), &t.shape)
    }

    pub fn gru_grads(&self, g: &Gru) -> Result<GruGrads> {
        Ok(GruGrads {
            ih: self.linear_grads(&g.ih)?,
            hh: self.linear_grads(&g.hh)?,
        })
    }

    pub fn layer_norm_grads(&self, ln: &LayerNorm) -> Result<LayerNormGrads> {
        LayerNormGrads::of(ln, |t| self.grad_tensor(t))
    }

    pub fn conv2d_grads(&self, c: &Conv2d) -> Result<Conv2dGrads> {
        Conv2dGrads::of(c, |t| self.grad_tensor(t))
    }

    /// Records GEMMs into `out` one batch entry at a time when the output's batch stride
    /// is 0 (several batch entries would write one matrix), else as one batched GEMM.
    fn gemm_reduced(
        &mut self,
        s: &GemmShape,
        a: &Tensor,
        b: &Tensor,
        out: &Tensor,
        label: &str,
    ) -> Result<()> {
        if s.stride_c == 0 && s.batch > 1 {
            for bt in 0..s.batch {
                let mut one = *s;
                one.batch = 1;
                one.off_a += bt * s.stride_a;
                one.off_b += bt * s.stride_b;
                one.accumulate = s.accumulate || bt > 0;
                self.gemm(&one, a, b, None, out, label)?;
            }
            Ok(())
        } else {
            self.gemm(s, a, b, None, out, label)
        }
    }

    /// Backward of [`Graph::gemm`] C = alpha · op(A) op(B) + bias, given dC (the gradient of
    /// the GEMM's value before any fused activation: see [`Graph::act_backward`]), laid out
    /// like C (ldc, stride_c, off_c). dA and dB are laid out like A and B; a zero batch
    /// stride (an operand shared by the batch, e.g. a convolution's weight) sums the
    /// batch's contributions. dbias is laid out like the bias (off_bias).
    #[allow(clippy::too_many_arguments)]
    pub fn gemm_backward(
        &mut self,
        s: &GemmShape,
        a: &Tensor,
        b: &Tensor,
        dc: &Tensor,
        da: Option<Grad>,
        db: Option<Grad>,
        dbias: Option<Grad>,
        label: &str,
    ) -> Result<()> {
        if s.m == 0 || s.n == 0 || s.batch == 0 {
            return Ok(());
        }
        if let Some((da, acc)) = da {
            // op(A) [m×k] gets alpha · dC op(B)ᵀ.
            let mut g = if s.trans_a {
                // A stored [k×m]: dA = alpha · op(B) dCᵀ.
                let mut g = GemmShape::dense(s.k, s.m, s.n, s.trans_b, true);
                g.lda = s.ldb;
                g.ldb = s.ldc;
                g.stride_a = s.stride_b;
                g.stride_b = s.stride_c;
                g.off_a = s.off_b;
                g.off_b = s.off_c;
                g
            } else {
                let mut g = GemmShape::dense(s.m, s.k, s.n, false, !s.trans_b);
                g.lda = s.ldc;
                g.ldb = s.ldb;
                g.stride_a = s.stride_c;
                g.stride_b = s.stride_b;
                g.off_a = s.off_c;
                g.off_b = s.off_b;
                g
            };
            g.batch = s.batch;
            g.ldc = s.lda;
            g.stride_c = s.stride_a;
            g.off_c = s.off_a;
            g.alpha = s.alpha;
            g.accumulate = acc;
            let (x, y) = if s.trans_a { (b, dc) } else { (dc, b) };
            if s.k > 0 {
                self.gemm_reduced(&g, x, y, da, &format!("{label}.dA"))?;
            }
        }
        if let Some((db, acc)) = db {
            // op(B) [k×n] gets alpha · op(A)ᵀ dC.
            let mut g = if s.trans_b {
                // B stored [n×k]: dB = alpha · dCᵀ op(A).
                let mut g = GemmShape::dense(s.n, s.k, s.m, true, s.trans_a);
                g.lda = s.ldc;
                g.ldb = s.lda;
                g.stride_a = s.stride_c;
                g.stride_b = s.stride_a;
                g.off_a = s.off_c;
                g.off_b = s.off_a;
                g
            } else {
                let mut g = GemmShape::dense(s.k, s.n, s.m, !s.trans_a, false);
                g.lda = s.lda;
                g.ldb = s.ldc;
                g.stride_a = s.stride_a;
                g.stride_b = s.stride_c;
                g.off_a = s.off_a;
                g.off_b = s.off_c;
                g
            };
            g.batch = s.batch;
            g.ldc = s.ldb;
            g.stride_c = s.stride_b;
            g.off_c = s.off_b;
            g.alpha = s.alpha;
            g.accumulate = acc;
            let (x, y) = if s.trans_b { (dc, a) } else { (a, dc) };
            if s.k > 0 {
                self.gemm_reduced(&g, x, y, db, &format!("{label}.dB"))?;
            }
        }
        if let (Some((dbias, acc)), Some(axis)) = (dbias, s.bias) {
            // Sums of dC over the batch and the other axis, as GEMMs with a ones vector.
            let len = match axis {
                BiasAxis::Cols => s.m,
                BiasAxis::Rows => s.n,
            };
            let ones = self.input(&format!("{label}.ones"), &[len], &vec![1.0; len])?;
            let mut g = match axis {
                BiasAxis::Cols => {
                    let mut g = GemmShape::dense(1, s.n, s.m, false, false);
                    g.ldb = s.ldc;
                    g.stride_b = s.stride_c;
                    g.off_b = s.off_c;
                    g
                }
                BiasAxis::Rows => {
                    let mut g = GemmShape::dense(s.m, 1, s.n, false, false);
                    g.lda = s.ldc;
                    g.stride_a = s.stride_c;
                    g.off_a = s.off_c;
                    g.ldb = 1;
                    g.ldc = 1;
                    g
                }
            };
            if axis == BiasAxis::Cols {
                g.stride_a = 0;
            } else {
                g.stride_b = 0;
            }
            g.batch = s.batch;
            g.stride_c = 0;
            g.off_c = s.off_bias;
            g.accumulate = acc;
            let (x, y) = match axis {
                BiasAxis::Cols => (&ones, dc),
                BiasAxis::Rows => (dc, &ones),
            };
            self.gemm_reduced(&g, x, y, dbias, &format!("{label}.dbias"))?;
        }
        Ok(())
    }

    /// dx (+)= dy · act'(x) over x's elements, x the pre-activation (for ReLU the output
    /// serves as well).
    pub fn act_backward(
        &mut self,
        label: &str,
        x: &Tensor,
        act: Act,
        dy: &Tensor,
        dx: Grad,
    ) -> Result<()> {
        let op = format!("act_backward `{label}`");
        let n = x.numel();
        Self::check_f32(x, &op)?;
        Self::check_len(dy, n, &op)?;
        Self::check_len(dx.0, n, &op)?;
        if n == 0 {
            return Ok(());
        }
        self.rec.dispatch(
            Dispatch::new(&NN_ACT_BWD)
                .groups(grid(u32_of("groups", n.div_ceil(256))?))
                .bind("x", &x.buf)
                .bind("dy", &dy.buf)
                .bind("dx", &dx.0.buf)
                .push(&ActBwdPush {
                    n: n as u32,
                    act: act.code(),
                    accumulate: dx.1 as u32,
                })
                .label(format!("nn_act_bwd {label}"))
                .items(n as u64),
        );
        Ok(())
    }

    /// Backward of a linear layer y = act(x Wᵀ + b) given dy: `pre` is the layer's
    /// pre-activation or, for ReLU, its output (unused with `Act::None`). Writes dx
    /// (optional) and the parameter gradients (all accumulated with `acc_params`).
    #[allow(clippy::too_many_arguments)]
    pub fn linear_backward(
        &mut self,
        x: &Tensor,
        l: &Linear,
        act: Act,
        pre: Option<&Tensor>,
        dy: &Tensor,
        dx: Option<Grad>,
        grads: &LinearGrads,
        acc_params: bool,
    ) -> Result<()> {
        self.linear_backward_with(x, l, act, pre, dy, dx, grads, acc_params, (true, true))
            .map(|_| ())
    }

    /// [`Graph::linear_backward`] without the weight gradient: dx and, with `bias`, the
    /// bias gradient (accumulated when it holds true), returning the gradient at the
    /// pre-activation, from which the caller forms the weight gradient itself (over a
    /// whole batch at once: `gold::train::WideGrads`, `gold::tape::BatchWeights`).
    #[allow(clippy::too_many_arguments)]
    pub fn linear_backward_inputs(
        &mut self,
        x: &Tensor,
        l: &Linear,
        act: Act,
        pre: Option<&Tensor>,
        dy: &Tensor,
        dx: Option<Grad>,
        grads: &LinearGrads,
        bias: Option<bool>,
    ) -> Result<Tensor> {
        let acc = bias.unwrap_or(true);
        self.linear_backward_with(x, l, act, pre, dy, dx, grads, acc, (false, bias.is_some()))
    }

    #[allow(clippy::too_many_arguments)]
    fn linear_backward_with(
        &mut self,
        x: &Tensor,
        l: &Linear,
        act: Act,
        pre: Option<&Tensor>,
        dy: &Tensor,
        dx: Option<Grad>,
        grads: &LinearGrads,
        acc_params: bool,
        (weights, bias): (bool, bool),
    ) -> Result<Tensor> {
        let m = x.rows();
        let dpre = if act == Act::None {
            dy.clone()
        } else {
            let pre = pre.ok_or_else(|| {
                Error::Invalid(format!(
                    "linear_backward `{}`: an activation needs the saved output",
                    l.name
                ))
            })?;
            let t = self.tensor(&format!("{}.dpre", l.name), &dy.shape)?;
            self.act_backward(&l.name, pre, act, dy, (&t, false))?;
            t
        };
        if grads.weight.len() != l.chunks.len() {
            return Err(Error::Invalid(format!(
                "linear_backward `{}`: {} weight gradients for {} blocks",
                l.name,
                grads.weight.len(),
                l.chunks.len()
            )));
        }
        for (ci, ((row0, w), gw)) in l.chunks.iter().zip(&grads.weight).enumerate() {
            let rows = w.shape[0];
            let mut s = GemmShape::dense(m, rows, l.in_features, false, true);
            s.ldc = l.out_features;
            s.off_c = *row0;
            s.off_bias = *row0;
            s.bias = l.bias.as_ref().map(|_| super::BiasAxis::Cols);
            let dxa = dx.map(|(t, acc)| (t, acc || ci > 0));
            let db = grads
                .bias
                .as_ref()
                .filter(|_| bias)
                .map(|t| (t, acc_params));
            let dw = weights.then_some((gw, acc_params));
            self.gemm_backward(&s, x, w, &dpre, dxa, dw, db, &l.name)?;
        }
        Ok(dpre)
    }

    /// Backward of [`Graph::layer_norm`]: dx from x, the saved stats and dy; the affine
    /// parameters' gradients when `params` is given.
    #[allow(clippy::too_many_arguments)]
    pub fn layer_norm_backward(
        &mut self,
        label: &str,
        x: &Tensor,
        stats: &Tensor,
        ln: Option<&LayerNorm>,
        dy: &Tensor,
        dx: Option<Grad>,
        params: Option<(&LayerNormGrads, bool)>,
    ) -> Result<()> {
        let op = format!("layer_norm_backward `{label}`");
        Self::check_f32(x, &op)?;
        let (rows, n) = (x.rows(), x.cols());
        Self::check_len(stats, 2 * rows, &op)?;
        Self::check_len(dy, rows * n, &op)?;
        if rows == 0 || n == 0 {
            return Ok(());
        }
        if let Some((dx, acc)) = dx {
            Self::check_len(dx, rows * n, &op)?;
            self.rec.dispatch(
                self.row_kernel(&NN_LAYERNORM_BWD, &crate::kernels::NN_LAYERNORM_BWD_SUB)
                    .groups(grid(u32_of("rows", rows)?))
                    .bind("x", &x.buf)
                    .bind("stats", &stats.buf)
                    .bind("gamma", ln.map(|l| &l.weight.buf).unwrap_or(&self.dummy))
                    .bind("dy", &dy.buf)
                    .bind("dx", &dx.buf)
                    .push(&LayerNormBwdPush {
                        rows: rows as u32,
                        n: u32_of("n", n)?,
                        affine: ln.is_some() as u32,
                        accumulate: acc as u32,
                    })
                    .label(format!("nn_layernorm_bwd {label}"))
                    .items((rows * n) as u64),
            );
        }
        if let Some((g, acc)) = params {
            Self::check_len(&g.weight, n, &op)?;
            Self::check_len(&g.bias, n, &op)?;
            self.rec.dispatch(
                Dispatch::new(&NN_LAYERNORM_PARAMS_BWD)
                    .groups(grid(u32_of("groups", n.div_ceil(64))?))
                    .bind("x", &x.buf)
                    .bind("stats", &stats.buf)
                    .bind("dy", &dy.buf)
                    .bind("dgamma", &g.weight.buf)
                    .bind("dbeta", &g.bias.buf)
                    .push(&LayerNormParamsBwdPush {
                        rows: u32_of("rows", rows)?,
                        n: n as u32,
                        accumulate: acc as u32,
                    })
                    .label(format!("nn_layernorm_params_bwd {label}"))
                    .items((rows * n) as u64),
            );
        }
        Ok(())
    }

    /// Backward of [`Graph::softmax`] along `axis` from its input x, output y and dy. The
    /// sampled (Gumbel) mode needs nothing beyond y: the noise is additive.
    #[allow(clippy::too_many_arguments)]
    pub fn softmax_backward(
        &mut self,
        label: &str,
        x: &Tensor,
        y: &Tensor,
        axis: usize,
        mode: SoftmaxMode,
        dy: &Tensor,
        dx: Grad,
    ) -> Result<()> {
        let op = format!("softmax_backward `{label}`");
        Self::check_f32(x, &op)?;
        let (outer, len, inner) = axis_view(x, axis, &op)?;
        for t in [y, dy, dx.0] {
            Self::check_len(t, x.numel(), &op)?;
        }
        let (mode_code, scale, eps, word_at) = match mode {
            SoftmaxMode::SoftmaxAt { at, .. } => (0, 1.0, 0.0, at),
            SoftmaxMode::Softmax { tau, .. } => {
                if !(tau > 0.0 && tau.is_finite()) {
                    return Err(Error::Invalid(format!(
                        "{op}: temperature {tau} is not positive"
                    )));
                }
                (0, 1.0 / tau, 0.0, NO_WORD)
            }
            SoftmaxMode::Normalize { eps } => (1, 1.0, eps, NO_WORD),
        };
        let images = mode.images();
        images.check(outer, word_at, &op)?;
        let lines = outer * inner;
        if lines == 0 || len == 0 {
            return Ok(());
        }
        self.rec.dispatch(
            Dispatch::new(&NN_SOFTMAX_BWD)
                .groups(grid(u32_of("lines", lines.div_ceil(64))?))
                .bind("x", &x.buf)
                .bind("y", &y.buf)
                .bind("dy", &dy.buf)
                .bind("dx", &dx.0.buf)
                .bind("words", self.words_for(word_at, images.span(1), &op)?)
                .push(&SoftmaxBwdPush {
                    outer: u32_of("outer", outer)?,
                    axis: u32_of("axis", len)?,
                    inner: u32_of("inner", inner)?,
                    mode: mode_code,
                    scale,
                    eps,
                    accumulate: dx.1 as u32,
                    word_at,
                    images: images.count,
                    word_stride: images.stride,
                })
                .label(format!("nn_softmax_bwd {label}"))
                .items(x.numel() as u64),
        );
        Ok(())
    }

    /// Backward of [`Graph::gru`] h' = GRU(x, h) given dh': dx (optional), dh and, with
    /// `acc_params`, the parameter gradients (accumulated when it holds true). Returns the
    /// gradients at the two linears' outputs (dgi, dgh), from which a caller passing None
    /// forms the parameters' gradients itself (over a batch's stacked rows, see
    /// `gold::tape::BatchWeights`).
    #[allow(clippy::too_many_arguments)]
    pub fn gru_backward(
        &mut self,
        label: &str,
        x: &Tensor,
        h: &Tensor,
        g: &Gru,
        out: &GruOut,
        dout: &Tensor,
        dx: Option<Grad>,
        dh: Grad,
        grads: &GruGrads,
        acc_params: Option<bool>,
    ) -> Result<(Tensor, Tensor)> {
        let op = format!("gru_backward `{label}`");
        let n = h.numel();
        Self::check_len(dout, n, &op)?;
        Self::check_len(dh.0, n, &op)?;
        let dgi = self.tensor(&format!("{label}.dgi"), &out.gi.shape)?;
        let dgh = self.tensor(&format!("{label}.dgh"), &out.gh.shape)?;
        if n > 0 {
            self.rec.dispatch(
                Dispatch::new(&NN_GRU_BWD)
                    .groups(grid(u32_of("groups", n.div_ceil(256))?))
                    .bind("gi", &out.gi.buf)
                    .bind("gh", &out.gh.buf)
                    .bind("h", &h.buf)
                    .bind("dout", &dout.buf)
                    .bind("dgi", &dgi.buf)
                    .bind("dgh", &dgh.buf)
                    .bind("dh", &dh.0.buf)
                    .push(&GruBwdPush {
                        rows: u32_of("rows", h.rows())?,
                        hidden: u32_of("hidden", g.hidden)?,
                        accumulate: dh.1 as u32,
                    })
                    .label(format!("nn_gru_bwd {label}"))
                    .items(n as u64),
            );
        }
        let dh = Some((dh.0, true));
        match acc_params {
            Some(acc) => {
                self.linear_backward(x, &g.ih, Act::None, None, &dgi, dx, &grads.ih, acc)?;
                self.linear_backward(h, &g.hh, Act::None, None, &dgh, dh, &grads.hh, acc)?;
            }
            None => {
                let (ih, hh) = (&grads.ih, &grads.hh);
                self.linear_backward_inputs(x, &g.ih, Act::None, None, &dgi, dx, ih, None)?;
                self.linear_backward_inputs(h, &g.hh, Act::None, None, &dgh, dh, hh, None)?;
            }
        }
        Ok((dgi, dgh))
    }

    /// col2im: the gradient of images [B, C, H, W] (`dx`, shape given by it) from the
    /// gradient of their im2col columns [B, C·k·k, Ho·Wo].
    #[allow(clippy::too_many_arguments)]
    pub fn col2im(
        &mut self,
        label: &str,
        dcols: &Tensor,
        kernel: usize,
        stride: usize,
        pad: usize,
        out: (usize, usize),
        dx: Grad,
    ) -> Result<()> {
        let op = format!("col2im `{label}`");
        if dx.0.shape.len() != 4 {
            return Err(Error::Invalid(format!(
                "{op}: `{}` {:?} is not [B, C, H, W]",
                dx.0.name, dx.0.shape
            )));
        }
        let (b, c, h, w) = (dx.0.shape[0], dx.0.shape[1], dx.0.shape[2], dx.0.shape[3]);
        Self::check_len(dcols, b * c * kernel * kernel * out.0 * out.1, &op)?;
        if stride == 0 {
            return Err(Error::Invalid(format!("{op}: stride 0")));
        }
        let n = dx.0.numel();
        if n == 0 {
            return Ok(());
        }
        self.rec.dispatch(
            Dispatch::new(&NN_COL2IM)
                .groups(grid(u32_of("groups", n.div_ceil(256))?))
                .bind("cols", &dcols.buf)
                .bind("dst", &dx.0.buf)
                .push(&Col2imPush {
                    batch: u32_of("batch", b)?,
                    channels: u32_of("channels", c)?,
                    height: u32_of("height", h)?,
                    width: u32_of("width", w)?,
                    kh: kernel as u32,
                    kw: kernel as u32,
                    stride: stride as u32,
                    pad: pad as u32,
                    out_h: out.0 as u32,
                    out_w: out.1 as u32,
                    accumulate: dx.1 as u32,
                })
                .label(format!("nn_col2im {label}"))
                .items(n as u64),
        );
        Ok(())
    }

    /// Backward of [`Graph::conv2d`] from x, its columns, the output y (for a fused ReLU;
    /// unused with `Act::None`) and dy: dx (optional, through col2im) and the parameter
    /// gradients (accumulated with `acc_params`).
    #[allow(clippy::too_many_arguments)]
    pub fn conv2d_backward(
        &mut self,
        x: &Tensor,
        conv: &Conv2d,
        act: Act,
        cols: &Tensor,
        y: &Tensor,
        dy: &Tensor,
        dx: Option<Grad>,
        grads: &Conv2dGrads,
        acc_params: bool,
    ) -> Result<()> {
        let (b, h, w) = (x.shape[0], x.shape[2], x.shape[3]);
        let (oh, ow) = conv.out_size(h, w)?;
        let dpre = if act == Act::None {
            dy.clone()
        } else {
            let t = self.tensor(&format!("{}.dpre", conv.name), &dy.shape)?;
            self.act_backward(&conv.name, y, act, dy, (&t, false))?;
            t
        };
        let kk = conv.in_channels * conv.kernel * conv.kernel;
        let mut s = GemmShape::dense(conv.out_channels, oh * ow, kk, false, false);
        s.batch = b;
        s.stride_a = 0;
        s.bias = conv.bias.as_ref().map(|_| BiasAxis::Rows);
        let dcols = match dx {
            Some(_) => Some(self.tensor(&format!("{}.dcols", conv.name), &cols.shape)?),
            None => None,
        };
        self.gemm_backward(
            &s,
            &conv.weight,
            cols,
            &dpre,
            Some((&grads.weight, acc_params)),
            dcols.as_ref().map(|t| (t, false)),
            grads.bias.as_ref().map(|t| (t, acc_params)),
            &conv.name,
        )?;
        if let (Some(dx), Some(dcols)) = (dx, dcols) {
            self.col2im(
                &conv.name,
                &dcols,
                conv.kernel,
                conv.stride,
                conv.pad,
                (oh, ow),
                dx,
            )?;
        }
        Ok(())
    }

    /// Backward of a sum (`scale` = 1) or mean (`scale` = 1/len) along `axis` of a tensor of
    /// shape `x_shape`: dy broadcast back along the axis, into a new tensor.
    pub fn reduce_backward(
        &mut self,
        name: &str,
        dy: &Tensor,
        x_shape: &[usize],
        axis: usize,
        scale: f32,
    ) -> Result<Tensor> {
        let dx = self.tensor(name, x_shape)?;
        let (_, len, inner) = axis_view(&dx, axis, &format!("reduce_backward `{name}`"))?;
        let g = super::Gather {
            div: (len * inner).max(1),
            stride: inner,
            modulo: inner.max(1),
            mstride: 1,
            off: 0,
        };
        self.eltwise(name, dx.numel(), (dy, g, scale), None, Act::None, &dx, 0)?;
        Ok(dx)
    }

    /// The mixture of slot rows by weights, or one of its gradients ([`MixMode`]): `w` is
    /// the weights (∂w for [`MixMode::WeightGrad`], written), `x` the rows (∂x for
    /// [`MixMode::SlotGrad`], written), `y` the mixture (read as ∂y by both gradients,
    /// written by [`MixMode::Mix`]). `accumulate` adds to the written tensor.
    #[allow(clippy::too_many_arguments)]
    pub fn mix(
        &mut self,
        label: &str,
        mode: MixMode,
        s: &MixShape,
        w: &Tensor,
        x: &Tensor,
        y: &Tensor,
        accumulate: bool,
    ) -> Result<()> {
        let op = format!("mix `{label}`");
        if s.ldx < s.f {
            return Err(Error::Invalid(format!(
                "{op}: rows {} apart cannot hold {} features",
                s.ldx, s.f
            )));
        }
        Self::check_f32(w, &op)?;
        Self::check_f32(x, &op)?;
        Self::check_f32(y, &op)?;
        Self::check_len(w, s.off_w + s.slots * s.n, &op)?;
        Self::check_len(x, s.slots * s.n * s.ldx, &op)?;
        Self::check_len(y, s.n * s.f, &op)?;
        let items = match mode {
            MixMode::Mix => s.n * s.f,
            MixMode::SlotGrad => s.slots * s.n * s.f,
            MixMode::WeightGrad => s.slots * s.n,
        };
        if items == 0 {
            return Ok(());
        }
        // The extents above bound every index, so the u32 conversions of the sizes suffice.
        u32_of("mix extent", s.slots * s.n * s.ldx)?;
        self.rec.dispatch(
            Dispatch::new(&NN_MIX)
                .groups(grid(u32_of("groups", items.div_ceil(256))?))
                .bind("w", &w.buf)
                .bind("x", &x.buf)
                .bind("y", &y.buf)
                .push(&MixPush {
                    slots: s.slots as u32,
                    n: s.n as u32,
                    f: s.f as u32,
                    ldx: s.ldx as u32,
                    off_w: u32_of("off_w", s.off_w)?,
                    mode: mode as u32,
                    accumulate: accumulate as u32,
                })
                .label(format!("nn_mix {label}"))
                .items((s.slots * s.n * s.f) as u64),
        );
        Ok(())
    }

    /// y[off_y + i] += alpha · x[off_x + i], i < n, in place.
    #[allow(clippy::too_many_arguments)]
    pub fn axpy(
        &mut self,
        label: &str,
        n: usize,
        alpha: f32,
        x: &Tensor,
        off_x: usize,
        y: &Tensor,
        off_y: usize,
    ) -> Result<()> {
        let op = format!("axpy `{label}`");
        Self::check_len(x, off_x + n, &op)?;
        Self::check_len(y, off_y + n, &op)?;
        if n == 0 {
            return Ok(());
        }
        self.rec.dispatch(
            Dispatch::new(&NN_AXPY)
                .groups(grid(u32_of("groups", n.div_ceil(256))?))
                .bind("x", &x.buf)
                .bind("y", &y.buf)
                .push(&AxpyPush {
                    n: u32_of("n", n)?,
                    off_x: u32_of("off_x", off_x)?,
                    off_y: u32_of("off_y", off_y)?,
                    alpha,
                })
                .label(format!("nn_axpy {label}"))
                .items(n as u64),
        );
        Ok(())
    }

    /// A KL term of rows of x (see [`Kl`]) times `scale`: its gradient into a new tensor
    /// shaped like x (plus `dmu` on the Gaussian means) and the per-row values [rows].
    pub fn kl(
        &mut self,
        name: &str,
        x: &Tensor,
        kind: Kl,
        scale: f32,
        dmu: Option<&Tensor>,
    ) -> Result<(Tensor, Tensor)> {
        let op = format!("kl `{name}`");
        Self::check_f32(x, &op)?;
        let rows = x.rows();
        let d = match kind {
            Kl::Gaussian => {
                if !x.cols().is_multiple_of(2) {
                    return Err(Error::Invalid(format!(
                        "{op}: `{}` {:?} should hold (μ, log σ²) pairs of columns",
                        x.name, x.shape
                    )));
                }
                x.cols() / 2
            }
            Kl::Categorical => x.cols(),
        };
        if let Some(t) = dmu {
            Self::check_len(t, rows * d, &op)?;
        }
        let dx = self.tensor(&format!("{name}.grad"), &x.shape)?;
        let loss = self.tensor(&format!("{name}.loss"), &[rows])?;
        if rows > 0 {
            self.rec.dispatch(
                Dispatch::new(&NN_KL)
                    .groups(grid(u32_of("groups", rows.div_ceil(64))?))
                    .bind("x", &x.buf)
                    .bind("dmu", dmu.map(|t| &t.buf).unwrap_or(&self.dummy))
                    .bind("dx", &dx.buf)
                    .bind("loss", &loss.buf)
                    .push(&KlPush {
                        rows: rows as u32,
                        d: u32_of("d", d)?,
                        mode: (kind == Kl::Categorical) as u32,
                        scale,
                        has_dmu: dmu.is_some() as u32,
                    })
                    .label(format!("nn_kl {name}"))
                    .items(x.numel() as u64),
            );
        }
        Ok((dx, loss))
    }

    /// out (+)= Σ over the rows of x [rows, cols] → [cols], as a GEMM with a ones vector;
    /// `batch` groups of rows (x [batch, rows, cols]) give out [batch, cols].
    pub fn sum_rows(
        &mut self,
        label: &str,
        x: &Tensor,
        batch: usize,
        rows: usize,
        cols: usize,
        out: Grad,
    ) -> Result<()> {
        let ones = self.input(
            &format!("{label}.ones"),
            &[rows.max(1)],
            &vec![1.0; rows.max(1)],
        )?;
        let mut s = GemmShape::dense(1, cols, rows, false, false);
        s.batch = batch;
        s.stride_a = 0;
        s.stride_b = rows * cols;
        s.stride_c = cols;
        s.accumulate = out.1;
        self.gemm(&s, &ones, x, None, out.0, label)
    }

    /// Samples [`Reparam`] from μ and the log-scale s into a new tensor [rows, d].
    pub fn reparam(&mut self, name: &str, mu: &Tensor, ls: &Tensor, r: Reparam) -> Result<Tensor> {
        let op = format!("reparam `{name}`");
        let word_at = r.seed_at.unwrap_or(NO_WORD);
        r.images.check(r.rows, word_at, &op)?;
        Self::check_len(mu, r.extent(r.mu_off), &op)?;
        Self::check_len(ls, r.extent(r.ls_off), &op)?;
        let y = self.tensor(name, &[r.rows, r.d])?;
        let n = r.rows * r.d;
        if n > 0 {
            self.rec.dispatch(
                Dispatch::new(&NN_REPARAM)
                    .groups(grid(u32_of("groups", n.div_ceil(256))?))
                    .bind("mu", &mu.buf)
                    .bind("ls", &ls.buf)
                    .bind("y", &y.buf)
                    .bind("words", self.words_for(word_at, r.images.span(1), &op)?)
                    .push(&ReparamPush {
                        rows: u32_of("rows", r.rows)?,
                        d: u32_of("d", r.d)?,
                        row_stride: u32_of("row_stride", r.row_stride)?,
                        mu_off: u32_of("mu_off", r.mu_off)?,
                        ls_off: u32_of("ls_off", r.ls_off)?,
                        a: r.a,
                        seed: r.seed,
                        word_at,
                        images: r.images.count,
                        word_stride: r.images.stride,
                        shared_mu: r.shared as u32,
                    })
                    .label(format!("nn_reparam {name}"))
                    .items(n as u64),
            );
        }
        Ok(y)
    }

    /// Backward of [`Graph::reparam`]: dμ and d s (laid out like μ and s; they may be one
    /// tensor) from dy, written or accumulated together.
    #[allow(clippy::too_many_arguments)]
    pub fn reparam_backward(
        &mut self,
        label: &str,
        ls: &Tensor,
        r: Reparam,
        dy: &Tensor,
        dmu: &Tensor,
        dls: &Tensor,
        accumulate: bool,
    ) -> Result<()> {
        let op = format!("reparam_backward `{label}`");
        let word_at = r.seed_at.unwrap_or(NO_WORD);
        r.images.check(r.rows, word_at, &op)?;
        Self::check_len(ls, r.extent(r.ls_off), &op)?;
        Self::check_len(dls, r.extent(r.ls_off), &op)?;
        Self::check_len(dmu, r.extent(r.mu_off), &op)?;
        Self::check_len(dy, r.rows * r.d, &op)?;
        let grows = match (r.row_stride, r.shared) {
            (0, _) => 1,
            (_, true) => r.rows / r.images.count as usize,
            (_, false) => r.rows,
        };
        let n = grows * r.d;
        if n == 0 || r.rows == 0 {
            return Ok(());
        }
        self.rec.dispatch(
            Dispatch::new(&NN_REPARAM_BWD)
                .groups(grid(u32_of("groups", n.div_ceil(64))?))
                .bind("ls", &ls.buf)
                .bind("dy", &dy.buf)
                .bind("dmu", &dmu.buf)
                .bind("dls", &dls.buf)
                .bind("words", self.words_for(word_at, r.images.span(1), &op)?)
                .push(&ReparamBwdPush {
                    rows: u32_of("rows", r.rows)?,
                    d: u32_of("d", r.d)?,
                    row_stride: u32_of("row_stride", r.row_stride)?,
                    mu_off: u32_of("mu_off", r.mu_off)?,
                    ls_off: u32_of("ls_off", r.ls_off)?,
                    a: r.a,
                    seed: r.seed,
                    accumulate: accumulate as u32,
                    word_at,
                    images: r.images.count,
                    word_stride: r.images.stride,
                    shared_mu: r.shared as u32,
                })
                .label(format!("nn_reparam_bwd {label}"))
                .items((r.rows * r.d) as u64),
        );
        Ok(())
    }
}
