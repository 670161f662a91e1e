//! Neural-network layers on the device, without a framework: [`Tensor`]s are named buffers
//! with a shape, and every op of a [`Graph`] allocates its output tensor and appends
//! `nn_*` dispatches to the graph's [`Recording`]. The GEMM (`nn_gemm`) is the workhorse:
//! linear layers, convolutions (im2col + GEMM) and attention are all GEMMs. CPU twins of
//! every op are in [`crate::reference::nn`].
//!
//! Forward functions built on these ops keep each layer's inputs and outputs as named
//! tensors, so that a backward pass can be written per layer against them.

pub mod backward;
pub mod random;
pub mod stack;

use crate::error::{Error, Result};
use crate::kernel::KernelInfo;
use crate::kernels::{
    NN_DEPTHWISE, NN_ELTWISE, NN_GEMM, NN_GEMM_DIRECT, NN_GEMM_DIRECT_F16, NN_GEMM_DIRECT_P2,
    NN_GEMM_DIRECT_P2_R4, NN_GEMM_DIRECT_P2_TA, NN_GEMM_DIRECT_P2_TA_R4, NN_GEMM_DIRECT_P2_TA_TB,
    NN_GEMM_DIRECT_P2_TA_TB_R4, NN_GEMM_DIRECT_P2_TB, NN_GEMM_DIRECT_P2_TB_R4,
    NN_GEMM_DIRECT_TEXELS, NN_GEMM_DIRECT_TEXELS_C4, NN_GEMM_DIRECT_WF16, NN_GEMM_F16,
    NN_GEMM_GEMV, NN_GEMM_GEMV_TEXELS, NN_GEMM_ROWDOT_TEXELS, NN_GEMM_WF16, NN_GRU, NN_IM2COL,
    NN_LAYERNORM, NN_REDUCE, NN_RESIZE, NN_SOFTMAX,
};
use crate::recording::{grid, Dispatch, Recording};
use crate::vk::{Buffer, Context, MemoryLocation, TEXEL_BYTES};

crate::push_constants! {
    /// Mirror of `Push` in kernels/nn_gemm.comp.
    pub struct GemmPush {
        pub m: u32,
        pub n: u32,
        pub k: u32,
        pub lda: u32,
        pub ldb: u32,
        pub ldc: u32,
        pub stride_a: u32,
        pub stride_b: u32,
        pub stride_c: u32,
        pub off_a: u32,
        pub off_b: u32,
        pub off_c: u32,
        pub off_bias: u32,
        pub flags: u32,
        pub act: u32,
        pub alpha: f32,
    }
}

crate::push_constants! {
    /// Mirror of `Push` in kernels/nn_layernorm.comp.
    pub struct LayerNormPush {
        pub rows: u32,
        pub n: u32,
        pub eps: f32,
        pub affine: u32,
    }
}

crate::push_constants! {
    /// Mirror of `Push` in kernels/nn_softmax.comp.
    pub struct SoftmaxPush {
        pub outer: u32,
        pub axis: u32,
        pub inner: u32,
        pub mode: u32,
        pub scale: f32,
        pub eps: f32,
        pub gumbel: u32,
        pub seed: u32,
        pub word_at: u32,
        pub images: u32,
        pub word_stride: u32,
    }
}

crate::push_constants! {
    /// Mirror of `Push` in kernels/nn_eltwise.comp.
    pub struct EltwisePush {
        pub n: u32,
        pub off_y: u32,
        pub y_div: u32,
        pub y_stride: u32,
        pub a_div: u32,
        pub a_stride: u32,
        pub a_mod: u32,
        pub a_mstride: u32,
        pub a_off: u32,
        pub b_div: u32,
        pub b_stride: u32,
        pub b_mod: u32,
        pub b_mstride: u32,
        pub b_off: u32,
        pub sa: f32,
        pub sb: f32,
        pub act: u32,
        /// [`fast_div`] multipliers of y_div, a_div, a_mod, b_div, b_mod.
        pub y_div_m: u32,
        pub a_div_m: u32,
        pub a_mod_m: u32,
        pub b_div_m: u32,
        pub b_mod_m: u32,
        /// Their shifts, 5 bits each, y_div's lowest.
        pub shifts: u32,
    }
}

/// Division by a uniform d without an integer divide (which CPU devices run lane by lane):
/// i / d = umulhi(i, m) >> s when m > 0, i >> s when m = 0 (d a power of two, or d ≥ 2^31,
/// which no index reaches), exact for every i < 2^31. With l = ⌈log₂ d⌉ and m =
/// ⌈2^(31+l) / d⌉ < 2^32, the rounding error m·d − 2^(31+l) < d ≤ 2^l keeps
/// ⌊i·m / 2^(31+l)⌋ = ⌊i / d⌋ for i < 2^31. Returns (m, s).
pub fn fast_div(d: u32) -> Result<(u32, u32)> {
    if d == 0 {
        return Err(Error::Invalid("a gather or scatter divides by 0".into()));
    }
    if d >= 1 << 31 {
        return Ok((0, 31));
    }
    if d.is_power_of_two() {
        return Ok((0, d.trailing_zeros()));
    }
    let l = 32 - (d - 1).leading_zeros();
    let m = (1u64 << (31 + l)).div_ceil(d as u64);
    Ok((m as u32, l - 1))
}

crate::push_constants! {
    /// Mirror of `Push` in kernels/nn_im2col.comp.
    pub struct Im2colPush {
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
    }
}

crate::push_constants! {
    /// Mirror of `Push` in kernels/nn_depthwise.comp.
    pub struct DepthwisePush {
        pub planes: u32,
        pub channels: u32,
        pub height: u32,
        pub width: u32,
        pub kernel: u32,
        pub stride: u32,
        pub pad_top: u32,
        pub pad_left: u32,
        pub out_h: u32,
        pub out_w: u32,
        pub has_bias: u32,
        pub act: u32,
    }
}

crate::push_constants! {
    /// Mirror of `Push` in kernels/nn_gru.comp.
    pub struct GruPush {
        pub rows: u32,
        pub hidden: u32,
    }
}

crate::push_constants! {
    /// Mirror of `Push` in kernels/nn_reduce.comp.
    pub struct ReducePush {
        pub outer: u32,
        pub axis: u32,
        pub inner: u32,
        pub op: u32,
    }
}

crate::push_constants! {
    /// Mirror of `Push` in kernels/nn_resize.comp.
    pub struct ResizePush {
        pub planes: u32,
        pub height: u32,
        pub width: u32,
        pub out_h: u32,
        pub out_w: u32,
    }
}

/// Storage type of a tensor's elements.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum DType {
    F32,
    F16,
}

impl DType {
    pub fn size(self) -> u64 {
        match self {
            DType::F32 => 4,
            DType::F16 => 2,
        }
    }
}

/// A named device buffer read as a row-major array of `shape`.
#[derive(Clone, Debug)]
pub struct Tensor {
    pub name: String,
    pub buf: Buffer,
    pub shape: Vec<usize>,
    pub dtype: DType,
}

impl Tensor {
    pub fn numel(&self) -> usize {
        self.shape.iter().product()
    }

    /// The last dimension (1 for a scalar).
    pub fn cols(&self) -> usize {
        self.shape.last().copied().unwrap_or(1)
    }

    /// Product of all but the last dimension.
    pub fn rows(&self) -> usize {
        self.numel() / self.cols().max(1)
    }

    /// Rows `start .. start + count` of a row-major tensor, as a tensor of their own on a
    /// view of its buffer ([`Buffer::view`]).
    pub fn rows_view(&self, start: usize, count: usize) -> Result<Tensor> {
        let (cols, bytes) = (self.cols(), self.dtype.size());
        if start + count > self.rows() {
            return Err(Error::Invalid(format!(
                "rows {start}..{} of `{}` {:?}: it has {} rows",
                start + count,
                self.name,
                self.shape,
                self.rows()
            )));
        }
        Ok(Tensor {
            name: self.name.clone(),
            buf: self
                .buf
                .view((start * cols) as u64 * bytes, (count * cols) as u64 * bytes)?,
            shape: vec![count, cols],
            dtype: self.dtype,
        })
    }

    /// The same buffer under another shape of the same element count.
    pub fn reshape(&self, shape: &[usize]) -> Result<Tensor> {
        if shape.iter().product::<usize>() != self.numel() {
            return Err(Error::Invalid(format!(
                "reshape of `{}` {:?} to {shape:?}: element counts differ",
                self.name, self.shape
            )));
        }
        Ok(Tensor {
            shape: shape.to_vec(),
            ..self.clone()
        })
    }

    /// Reads the tensor back (f32 tensors; f16 ones are widened).
    pub fn download(&self, ctx: &Context) -> Result<Vec<f32>> {
        match self.dtype {
            DType::F32 => ctx.download_vec(&self.buf, self.numel()),
            DType::F16 => Ok(ctx
                .download_vec::<half::f16>(&self.buf, self.numel())?
                .into_iter()
                .map(f32::from)
                .collect()),
        }
    }
}

/// Activation fused into the GEMM or an element-wise op.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Default)]
pub enum Act {
    #[default]
    None,
    Relu,
    /// x · Φ(x) with the exact erf (Hugging Face ViT's "gelu").
    Gelu,
    /// min(max(x, 0), 6) (EfficientNet-Lite).
    Relu6,
}

impl Act {
    fn code(self) -> u32 {
        match self {
            Act::None => 0,
            Act::Relu => 1,
            Act::Gelu => 2,
            Act::Relu6 => 3,
        }
    }
}

/// Where a GEMM's bias vector is added.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum BiasAxis {
    /// bias[n] to every row (a linear layer).
    Cols,
    /// bias[m] to every column (a convolution's output channels).
    Rows,
}

/// One batched GEMM: C[b] = act(alpha · op(A[b]) · op(B[b]) + bias (+ C[b])), row-major
/// operands with leading dimensions, batch strides and offsets in elements.
#[derive(Clone, Copy, Debug)]
pub struct GemmShape {
    pub m: usize,
    pub n: usize,
    pub k: usize,
    pub batch: usize,
    pub trans_a: bool,
    pub trans_b: bool,
    pub lda: usize,
    pub ldb: usize,
    pub ldc: usize,
    pub stride_a: usize,
    pub stride_b: usize,
    pub stride_c: usize,
    pub off_a: usize,
    pub off_b: usize,
    pub off_c: usize,
    pub off_bias: usize,
    pub bias: Option<BiasAxis>,
    pub accumulate: bool,
    pub act: Act,
    pub alpha: f32,
}

/// Whether every value is a multiple of 4 (one RGBA32F texel's floats).
fn four(v: &[usize]) -> bool {
    v.iter().all(|x| x.is_multiple_of(4))
}

impl GemmShape {
    /// Whether the `direct_p2*` variants of nn_gemm.comp can run this shape: they read
    /// two floats per 64-bit load, so each pair must start on an 8-byte boundary and lie
    /// inside its row. k, every leading dimension, batch stride and offset of A and B,
    /// and the paired output axis of a transposed A (m) or a non-transposed B (n) must be
    /// even.
    pub fn pairs(&self) -> bool {
        let even = |v: &[usize]| v.iter().all(|x| x.is_multiple_of(2));
        self.k > 0
            && even(&[self.k, self.lda, self.stride_a, self.off_a])
            && even(&[self.ldb, self.stride_b, self.off_b])
            && (!self.trans_a || self.m.is_multiple_of(2))
            && (self.trans_b || self.n.is_multiple_of(2))
    }

    /// Whether the `direct_texels` variant of nn_gemm.comp can run this shape: it reads A
    /// and B as RGBA32F texels, so every texel it fetches must hold 4 floats of one row
    /// or column. The leading dimensions, batch strides and offsets of A and B must be
    /// multiples of 4, and so must the axis each reads along the texel: k for an
    /// untransposed A or a transposed B, m for a transposed A, n for an untransposed B.
    pub fn texels(&self) -> bool {
        self.k > 0
            && four(&[self.lda, self.stride_a, self.off_a])
            && four(&[self.ldb, self.stride_b, self.off_b])
            && four(&[if self.trans_a { self.m } else { self.k }])
            && four(&[if self.trans_b { self.k } else { self.n }])
    }

    /// Whether `direct_texels_c4` can also write C (and read a column bias) as RGBA32F
    /// texels: C's leading dimension, batch stride, offset and n, and a column bias's
    /// offset, multiples of 4, so that no texel straddles two rows.
    pub fn texels_c(&self) -> bool {
        four(&[self.ldc, self.stride_c, self.off_c, self.n])
            && (self.bias != Some(BiasAxis::Cols) || self.off_bias.is_multiple_of(4))
    }

    /// A single dense product op(A) [m×k] · op(B) [k×n] → C [m×n] with packed leading
    /// dimensions.
    pub fn dense(m: usize, n: usize, k: usize, trans_a: bool, trans_b: bool) -> Self {
        GemmShape {
            m,
            n,
            k,
            batch: 1,
            trans_a,
            trans_b,
            lda: if trans_a { m } else { k },
            ldb: if trans_b { k } else { n },
            ldc: n,
            stride_a: m * k,
            stride_b: k * n,
            stride_c: m * n,
            off_a: 0,
            off_b: 0,
            off_c: 0,
            off_bias: 0,
            bias: None,
            accumulate: false,
            act: Act::None,
            alpha: 1.0,
        }
    }

    /// The same product with each operand whose op is a single row or column of unit
    /// leading dimension read along that contiguous run: a one-row transposed A (m = 1,
    /// lda = 1) as untransposed, a one-column untransposed A (k = 1, lda = 1) as
    /// transposed, and likewise for B (n = 1 or k = 1, ldb = 1). Both forms read the same
    /// elements; the contiguous one is what `texels` and `pairs` can take (GOLD's one-row
    /// gradient products ran single-threaded in `gemv`, its k = 1 products lane by lane).
    pub fn contiguous(&self) -> GemmShape {
        let mut s = *self;
        if s.lda == 1 {
            if s.m == 1 && s.trans_a {
                s.trans_a = false;
                s.lda = s.k;
            } else if s.k == 1 && !s.trans_a {
                s.trans_a = true;
                s.lda = s.m;
            }
        }
        if s.ldb == 1 {
            if s.n == 1 && !s.trans_b {
                s.trans_b = true;
                s.ldb = s.k;
            } else if s.k == 1 && s.trans_b {
                s.trans_b = false;
                s.ldb = s.n;
            }
        }
        s
    }

    /// One past the largest element index each operand touches: (A, B, C), 0 when empty.
    pub fn extents(&self) -> (usize, usize, usize) {
        if self.m == 0 || self.n == 0 || self.batch == 0 {
            return (0, 0, 0);
        }
        let last = |off: usize, stride: usize, rows: usize, ld: usize, cols: usize| {
            if rows == 0 || cols == 0 {
                0
            } else {
                off + (self.batch - 1) * stride + (rows - 1) * ld + cols
            }
        };
        let (ar, ac) = if self.trans_a {
            (self.k, self.m)
        } else {
            (self.m, self.k)
        };
        let (br, bc) = if self.trans_b {
            (self.n, self.k)
        } else {
            (self.k, self.n)
        };
        (
            last(self.off_a, self.stride_a, ar, self.lda, ac),
            last(self.off_b, self.stride_b, br, self.ldb, bc),
            last(self.off_c, self.stride_c, self.m, self.ldc, self.n),
        )
    }

    /// Multiply-adds of the product.
    pub fn macs(&self) -> u64 {
        (self.m * self.n * self.k * self.batch) as u64
    }
}

/// Index map of one input of `nn_eltwise`: element i reads
/// `(i / div) · stride + (i % modulo) · mstride + off`.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Gather {
    pub div: usize,
    pub stride: usize,
    pub modulo: usize,
    pub mstride: usize,
    pub off: usize,
}

impl Gather {
    /// Element i reads element i.
    pub fn identity() -> Self {
        Gather {
            div: usize::MAX / 2,
            stride: 0,
            modulo: usize::MAX / 2,
            mstride: 1,
            off: 0,
        }
    }

    /// Element i reads element off + i.
    pub fn offset(off: usize) -> Self {
        Gather {
            off,
            ..Self::identity()
        }
    }

    /// Element i reads column off + i % cols of row i / cols, rows `width` wide: what
    /// [`Scatter::columns`] writes.
    pub fn columns(cols: usize, width: usize, off: usize) -> Self {
        Gather {
            div: cols.max(1),
            stride: width,
            modulo: cols.max(1),
            mstride: 1,
            off,
        }
    }

    /// Element i reads element i % period (a row vector broadcast over rows).
    pub fn periodic(period: usize) -> Self {
        Gather {
            modulo: period.max(1),
            ..Self::identity()
        }
    }

    /// Reading [rows][cols] column-major: the output is the transpose [cols][rows].
    pub fn transpose(rows: usize, cols: usize) -> Self {
        Gather {
            div: rows.max(1),
            stride: 1,
            modulo: rows.max(1),
            mstride: cols,
            off: 0,
        }
    }

    pub fn index(&self, i: usize) -> usize {
        (i / self.div) * self.stride + (i % self.modulo) * self.mstride + self.off
    }

    fn clamp_u32(v: usize) -> u32 {
        v.min(u32::MAX as usize) as u32
    }

    /// One past the largest index read for outputs 0..n (0 when n = 0).
    pub fn extent(&self, n: usize) -> usize {
        if n == 0 {
            return 0;
        }
        // The index is monotone in neither term alone; bound it by the two maxima.
        let q = (n - 1) / self.div;
        let r = (n - 1).min(self.modulo - 1);
        q * self.stride + r * self.mstride + self.off + 1
    }
}

/// Index map of the output of `nn_eltwise`: element i goes to
/// `(i / div) · stride + i % div + off` (a block of `div` columns of rows `stride` wide).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Scatter {
    pub div: usize,
    pub stride: usize,
    pub off: usize,
}

impl Scatter {
    /// Element i goes to off + i.
    pub fn contiguous(off: usize) -> Self {
        Scatter {
            div: usize::MAX / 2,
            stride: 0,
            off,
        }
    }

    /// Columns off.. off + cols of rows `width` wide.
    pub fn columns(cols: usize, width: usize, off: usize) -> Self {
        Scatter {
            div: cols.max(1),
            stride: width,
            off,
        }
    }

    pub fn index(&self, i: usize) -> usize {
        (i / self.div) * self.stride + i % self.div + self.off
    }

    /// One past the largest index written for outputs 0..n.
    pub fn extent(&self, n: usize) -> usize {
        if n == 0 {
            0
        } else {
            self.index(n - 1) + 1
        }
    }
}

/// Softmax variants of `nn_softmax`.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum SoftmaxMode {
    /// softmax(x / τ); `gumbel = Some(seed)` adds standard Gumbel noise first
    /// (Gumbel-softmax); `None` is the deterministic mode.
    Softmax { tau: f32, gumbel: Option<u32> },
    /// (x + eps) / Σ (x + eps).
    Normalize { eps: f32 },
    /// softmax(x / τ) with 1/τ and the Gumbel seed read when the program runs, from words
    /// `at` and `at + 1` of the graph's run-time table ([`Graph::use_words`]); `gumbel`:
    /// whether the noise is added; `images`: a batch's images, each with its own words
    /// (rows: the lines along the axis' outer dimension).
    SoftmaxAt {
        at: u32,
        gumbel: bool,
        images: ImageWords,
    },
}

/// `word_at` of a kernel that reads no run-time word.
pub const NO_WORD: u32 = u32::MAX;

/// The images of one op over a batch, each with its own run-time words: the op's rows are
/// laid out slot-major (row r is row r / count of image r % count), and image i's words
/// start i · stride words after the op's. Each image draws its noise by its own element
/// indices, so the batch computes what its images would one by one. `count` 1: one image.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct ImageWords {
    pub count: u32,
    pub stride: u32,
}

impl ImageWords {
    pub const ONE: ImageWords = ImageWords {
        count: 1,
        stride: 0,
    };

    /// Words from the op's first that its images read, each reading `len`.
    pub fn span(&self, len: u32) -> u32 {
        (self.count.max(1) - 1) * self.stride + len
    }

    /// Refuses a batch whose `rows` are not whole rows of every image, or that reads no
    /// run-time words (fixed seeds would give every image the same noise).
    pub fn check(&self, rows: usize, word_at: u32, op: &str) -> Result<()> {
        if self.count == 0 {
            return Err(Error::Invalid(format!("{op}: a batch of 0 images")));
        }
        if self.count > 1 && word_at == NO_WORD {
            return Err(Error::Invalid(format!(
                "{op}: a batch of {} images needs run-time words (one seed each)",
                self.count
            )));
        }
        if !rows.is_multiple_of(self.count as usize) {
            return Err(Error::Invalid(format!(
                "{op}: {rows} rows are not whole rows of {} images",
                self.count
            )));
        }
        Ok(())
    }
}

impl SoftmaxMode {
    /// The mode with its run-time words read from `words` (the table a program runs with);
    /// a batch's words are those of its image 0 ([`Self::image`] picks another).
    pub fn resolved(self, words: &[u32]) -> Self {
        match self {
            SoftmaxMode::SoftmaxAt { at, gumbel, .. } => SoftmaxMode::Softmax {
                tau: 1.0 / f32::from_bits(words[at as usize]),
                gumbel: gumbel.then(|| words[at as usize + 1]),
            },
            m => m,
        }
    }

    /// Image i's mode of a batch's (the mode itself when it is not one).
    pub fn image(self, i: u32) -> Self {
        match self {
            SoftmaxMode::SoftmaxAt { at, gumbel, images } if images.count > 1 => {
                SoftmaxMode::SoftmaxAt {
                    at: at + i * images.stride,
                    gumbel,
                    images: ImageWords::ONE,
                }
            }
            m => m,
        }
    }

    /// The batch's images (one unless run-time words per image).
    pub fn images(&self) -> ImageWords {
        match self {
            SoftmaxMode::SoftmaxAt { images, .. } => *images,
            _ => ImageWords::ONE,
        }
    }
}

/// Reductions of `nn_reduce`.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum ReduceOp {
    Sum,
    Mean,
    Max,
    /// First index of the largest value, as an exact f32.
    Argmax,
}

/// A linear layer y = x Wᵀ + b, PyTorch layout W [out][in]. Large weights are held as
/// several row blocks, each within one storage binding.
#[derive(Clone, Debug)]
pub struct Linear {
    pub name: String,
    pub in_features: usize,
    pub out_features: usize,
    /// Row blocks of W: (first output row, [rows][in]).
    pub chunks: Vec<(usize, Tensor)>,
    pub bias: Option<Tensor>,
}

/// A 2D convolution, PyTorch layout W [out][in][kh][kw] (held as [out][in·kh·kw]).
#[derive(Clone, Debug)]
pub struct Conv2d {
    pub name: String,
    pub in_channels: usize,
    pub out_channels: usize,
    pub kernel: usize,
    pub stride: usize,
    pub pad: usize,
    pub weight: Tensor,
    pub bias: Option<Tensor>,
}

impl Conv2d {
    pub fn out_size(&self, h: usize, w: usize) -> Result<(usize, usize)> {
        let (hp, wp) = (h + 2 * self.pad, w + 2 * self.pad);
        if hp < self.kernel || wp < self.kernel || self.stride == 0 {
            return Err(Error::Invalid(format!(
                "conv `{}`: a {h}x{w} input with padding {} is smaller than the {}x{} kernel",
                self.name, self.pad, self.kernel, self.kernel
            )));
        }
        Ok((
            (hp - self.kernel) / self.stride + 1,
            (wp - self.kernel) / self.stride + 1,
        ))
    }
}

/// How a convolution pads each spatial axis.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Padding {
    /// `p` zeros before and after (PyTorch `padding = p`).
    Symmetric(usize),
    /// TensorFlow's "same": ⌈n / stride⌉ outputs, the padding they need split with the
    /// larger half after (EfficientNet's `Conv2dStaticSamePadding`).
    Same,
}

impl Padding {
    /// (outputs, zeros before) of an axis of `n` inputs; None when the kernel does not fit
    /// or the stride is 0.
    pub fn resolve(self, n: usize, kernel: usize, stride: usize) -> Option<(usize, usize)> {
        if stride == 0 || kernel == 0 {
            return None;
        }
        match self {
            Padding::Symmetric(p) => {
                let np = n + 2 * p;
                (np >= kernel).then(|| ((np - kernel) / stride + 1, p))
            }
            Padding::Same => {
                let out = n.div_ceil(stride);
                let total = ((out.max(1) - 1) * stride + kernel).saturating_sub(n);
                Some((out, total / 2))
            }
        }
    }
}

/// Largest depthwise kernel side `nn_depthwise` holds in registers (`MAX_K`).
pub const DEPTHWISE_MAX_KERNEL: usize = 7;

/// A depthwise convolution (groups = channels), PyTorch layout W [C][1][k][k] held as
/// [C][k·k].
#[derive(Clone, Debug)]
pub struct Depthwise {
    pub name: String,
    pub channels: usize,
    pub kernel: usize,
    pub stride: usize,
    pub pad: Padding,
    pub weight: Tensor,
    pub bias: Option<Tensor>,
}

/// A LayerNorm's affine parameters.
#[derive(Clone, Debug)]
pub struct LayerNorm {
    pub name: String,
    pub weight: Tensor,
    pub bias: Tensor,
    pub eps: f32,
}

/// A GRU cell (PyTorch GRUCell): W_ih [3H][in], W_hh [3H][H], biases [3H].
#[derive(Clone, Debug)]
pub struct Gru {
    pub name: String,
    pub ih: Linear,
    pub hh: Linear,
    pub hidden: usize,
}

/// A LayerNorm output with the per-row (mean, 1/σ) the backward pass needs.
#[derive(Clone, Debug)]
pub struct NormOut {
    pub y: Tensor,
    pub stats: Tensor,
}

/// Activations of one GRU step: the two affine terms and the new state.
#[derive(Clone, Debug)]
pub struct GruOut {
    pub gi: Tensor,
    pub gh: Tensor,
    pub h: Tensor,
}

/// Activations of one multi-head self-attention: Q, K, V [T][H·dh], probabilities
/// [heads][T][T], the merged heads [T][H·dh] (before the output projection).
#[derive(Clone, Debug)]
pub struct AttentionOut {
    pub q: Tensor,
    pub k: Tensor,
    pub v: Tensor,
    pub probs: Tensor,
    pub context: Tensor,
}

fn u32_of(what: &str, v: usize) -> Result<u32> {
    u32::try_from(v).map_err(|_| Error::Invalid(format!("{what} = {v} does not fit in 32 bits")))
}

/// Builds a recording of nn ops, allocating every output as a named device tensor.
pub struct Graph<'c> {
    ctx: &'c Context,
    pub rec: Recording,
    dummy: Buffer,
    /// The run-time words ([`Graph::use_words`]).
    words: Option<Tensor>,
    /// The `direct` GEMM variants, resolved from a [`GemmKernel`] once.
    direct_gemm: bool,
    /// Whether `direct` f32 GEMMs of even shapes use the 64-bit-load `direct_p2`
    /// variants (they need shaderInt64).
    direct_pairs: bool,
    /// Whether `direct` f32 GEMMs of 4-aligned shapes read texel buffers
    /// (`direct_texels`).
    direct_texels: bool,
    tuning: GemmTuning,
    /// While set, per-image tensors are parts of batch-wide buffers ([`stack`]).
    stack: std::cell::RefCell<Option<stack::Stack>>,
    /// Stacked blocks with padding rows ([`Graph::stacked`]).
    padded: std::cell::RefCell<stack::Padded>,
}

/// Output tile of one `direct` GEMM workgroup (`DIRECT_ROWS` × `DIRECT_LANES · DIRECT_COLS`
/// in nn_gemm.comp).
const DIRECT_TILE_M: usize = 16;
const DIRECT_TILE_N: usize = 32;
/// n·k from which a one-row product runs `direct_p2` instead of `gemv` on `direct`
/// devices (between GOLD's 64 × 64 background layers and its 64 × 3 072 ones).
const GEMV_DIRECT_WORK: usize = 1 << 16;
/// Invocations of one `direct` workgroup (`DIRECT_LANES`).
const DIRECT_LANES: u32 = 8;
/// `gemv_texels`' texels of columns and `rowdot_texels`' rows per lane (nn_gemm.comp).
const GEMV_QUADS: usize = 8;
const ROWDOT_ROWS: usize = 8;
/// A texel GEMM with A transposed (a weight gradient, k the batch's rows) whose operands
/// exceed GEMM_SPLIT_BYTES runs as consecutive products over parts of k whose operands
/// take half that (at least GEMM_SPLIT_K values of k, a multiple of 4), added into C:
/// each workgroup reads its rows of A and columns of B along all of k, a cache line per
/// few texels of Aᵀ, and once the operands outgrow the cache every workgroup streams them
/// from memory. A batch's stacked weight gradient (384 × 384 × 4 096, 12.6 MB) ran at
/// 17–22 GFLOP/s whole, 29–33 as 16 products of k = 256 and 27–29 as the 13 parts of
/// 1 MiB kept (per label in `sago-bench gold-train --labels`); parts by bytes rather than
/// a fixed k keep the decoder's 64 × 64 × 28 672 weight gradients at 14 parts, not 112.
/// Untransposed long-k products (`sago-bench gemm`'s 1024³, the 5 × 5 convolution)
/// showed no gain above the benchmark's noise and run whole.
const GEMM_SPLIT_K: usize = 256;
const GEMM_SPLIT_BYTES: usize = 2 << 20;
/// n · k · batch from which a one-row product runs `gemv_texels`.
const GEMV_TEXELS_WORK: usize = 8192;

/// A GEMM's kernel variant, output tile (rows, columns per workgroup) and
/// specialization constants.
struct GemmPlan {
    kernel: &'static KernelInfo,
    tile: (usize, usize),
    spec: Vec<(&'static str, u32)>,
}

/// Whether the texel-buffer GEMM is the default on a driver (its `DeviceInfo::driver`
/// string): lavapipe from Mesa 25 on. There it runs GOLD training 1.1–1.3× faster and
/// compiles in milliseconds; Mesa 22.3's lavapipe compiles each of its pipelines for
/// minutes (texel fetches inlined at every site), so the storage-buffer path stays.
/// Other drivers were not measured. `SAGO_GEMM_TEXELS=1` overrides.
pub fn texels_pay(driver: &str) -> bool {
    let major = driver
        .split_once("Mesa ")
        .and_then(|(_, v)| v.split(['.', ' ', '-']).next())
        .and_then(|v| v.parse::<u32>().ok());
    driver.starts_with("llvmpipe") && major.is_some_and(|m| m >= 25)
}

/// Which `nn_gemm` family a graph records.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Default)]
pub enum GemmKernel {
    /// `direct` on CPU devices, `tiled` on GPUs; `SAGO_GEMM=direct|tiled` overrides,
    /// `SAGO_GEMM_PAIRS=0` keeps `direct` at one float per load and
    /// `SAGO_GEMM_TEXELS=0` off texel buffers.
    #[default]
    Auto,
    /// Shared-memory staging of 64×16 / 16×64 slabs (GPUs).
    Tiled,
    /// Operands read straight from the buffers (CPU devices): as RGBA32F texels where the
    /// shape is 4-aligned ([`GemmShape::texels`]), else two floats per load where it is
    /// even ([`GemmShape::pairs`]).
    Direct,
    /// `direct` with one float per load at every shape (tests and benchmarks compare).
    DirectScalar,
    /// `direct` reading storage buffers only (two floats per load where even): the
    /// texel-buffer variant off (tests and benchmarks compare).
    DirectBuffers,
}

/// The GEMM's tuning variables, read when a [`Graph`] is made; `None`: unset, the
/// device's default.
#[derive(Clone, Debug, Default, PartialEq, Eq)]
pub struct GemmTuning {
    /// `SAGO_GEMM=direct|tiled`: `Some(true)` for the direct GEMM.
    pub direct: Option<bool>,
    /// `SAGO_GEMM_PAIRS=0|1`: the direct GEMM's two-floats-per-load variants off or on
    /// (on where the device has shaderInt64).
    pub pairs: Option<bool>,
    /// `SAGO_GEMM_TEXELS=0|1`: the direct GEMM's texel-buffer variant off or on (on).
    pub texels: Option<bool>,
    /// `SAGO_GEMM_SPLIT=0|1`: long-k texel GEMMs split along k (on; see `GEMM_SPLIT_K`).
    pub split: Option<bool>,
}

impl GemmTuning {
    /// From the process environment.
    pub fn from_env() -> Result<Self> {
        Self::from_vars(&crate::process_env)
    }

    /// From any variable lookup (the tests give their own).
    pub fn from_vars(var: crate::VarLookup) -> Result<Self> {
        Ok(GemmTuning {
            direct: crate::tuning_var(var, "SAGO_GEMM", "direct or tiled", &|v| match v {
                "direct" => Some(true),
                "tiled" => Some(false),
                _ => None,
            })?,
            pairs: crate::tuning_var(var, "SAGO_GEMM_PAIRS", "0 or 1", &crate::flag_value)?,
            texels: crate::tuning_var(var, "SAGO_GEMM_TEXELS", "0 or 1", &crate::flag_value)?,
            split: crate::tuning_var(var, "SAGO_GEMM_SPLIT", "0 or 1", &crate::flag_value)?,
        })
    }
}

impl<'c> Graph<'c> {
    /// Reads the GEMM's tuning variables ([`GemmTuning`]) and refuses bad values.
    pub fn new(ctx: &'c Context) -> Result<Self> {
        let tuning = GemmTuning::from_env()?;
        Ok(Graph {
            ctx,
            rec: Recording::new(),
            dummy: ctx.buffer("nn.unused", 16, MemoryLocation::Device)?,
            words: None,
            direct_gemm: Self::resolve_gemm(ctx, &tuning, GemmKernel::Auto),
            direct_pairs: Self::resolve_pairs(ctx, &tuning, GemmKernel::Auto),
            direct_texels: Self::resolve_texels(ctx, &tuning, GemmKernel::Auto),
            tuning,
            stack: std::cell::RefCell::new(None),
            padded: Default::default(),
        })
    }

    pub fn ctx(&self) -> &'c Context {
        self.ctx
    }

    /// The table of u32 words that ops given a word index ([`SoftmaxMode::SoftmaxAt`],
    /// [`backward::Reparam::seed_at`]) read when the program runs: its owner writes the
    /// words before each run, so one recording serves every temperature and noise draw.
    pub fn use_words(&mut self, words: &Tensor) {
        self.words = Some(words.clone());
    }

    /// The buffer to bind as `words` for an op reading word `at` (the dummy for
    /// [`NO_WORD`]); `len`: the words it reads from `at`.
    pub(crate) fn words_for(&self, at: u32, len: u32, op: &str) -> Result<&Buffer> {
        if at == NO_WORD {
            return Ok(&self.dummy);
        }
        let t = self.words.as_ref().ok_or_else(|| {
            Error::Invalid(format!(
                "{op}: reads run-time word {at}, and the graph has no word table"
            ))
        })?;
        if at as usize + len as usize > t.numel() {
            return Err(Error::Invalid(format!(
                "{op}: run-time words {at}..{} lie beyond the table `{}` of {}",
                at + len,
                t.name,
                t.numel()
            )));
        }
        Ok(&t.buf)
    }

    /// A new f32 device tensor (contents undefined until written).
    pub fn tensor(&self, name: &str, shape: &[usize]) -> Result<Tensor> {
        if let Some(t) = self.stacked_part(name, shape)? {
            return Ok(t);
        }
        let n: usize = shape.iter().product();
        Ok(Tensor {
            name: name.to_string(),
            buf: self
                .ctx
                .buffer(name, n as u64 * 4, MemoryLocation::Device)?,
            shape: shape.to_vec(),
            dtype: DType::F32,
        })
    }

    /// A device tensor holding `data` (uploaded now).
    pub fn input(&self, name: &str, shape: &[usize], data: &[f32]) -> Result<Tensor> {
        upload(self.ctx, name, shape, data, DType::F32)
    }

    fn check_f32(t: &Tensor, op: &str) -> Result<()> {
        if t.dtype != DType::F32 {
            return Err(Error::Invalid(format!(
                "{op}: `{}` is {:?}, this op takes f32",
                t.name, t.dtype
            )));
        }
        Ok(())
    }

    fn check_len(t: &Tensor, need: usize, op: &str) -> Result<()> {
        if t.numel() < need {
            return Err(Error::Invalid(format!(
                "{op}: `{}` {:?} holds {} elements, {need} needed",
                t.name,
                t.shape,
                t.numel()
            )));
        }
        Ok(())
    }

    /// Chooses the GEMM kernel of the GEMMs recorded from now on (tests run both).
    pub fn set_gemm_kernel(&mut self, k: GemmKernel) {
        self.direct_gemm = Self::resolve_gemm(self.ctx, &self.tuning, k);
        self.direct_pairs = Self::resolve_pairs(self.ctx, &self.tuning, k);
        self.direct_texels = Self::resolve_texels(self.ctx, &self.tuning, k);
    }

    /// Whether `direct` f32 GEMMs of 4-aligned shapes may use `direct_texels`
    /// (RGBA32F uniform texel buffers are a format every Vulkan device supports); by
    /// default only on drivers where they were measured to pay ([`texels_pay`]).
    fn resolve_texels(ctx: &Context, t: &GemmTuning, k: GemmKernel) -> bool {
        match k {
            GemmKernel::DirectScalar | GemmKernel::DirectBuffers => false,
            _ => t.texels.unwrap_or_else(|| texels_pay(&ctx.info().driver)),
        }
    }

    /// Whether this graph's `direct` GEMMs read texel buffers where shapes allow.
    pub fn gemm_texels(&self) -> bool {
        self.direct_gemm && self.direct_texels
    }

    /// Whether `direct` f32 GEMMs of even shapes may use the `direct_p2` variants.
    fn resolve_pairs(ctx: &Context, t: &GemmTuning, k: GemmKernel) -> bool {
        ctx.info().shader_int64
            && match k {
                GemmKernel::DirectScalar => false,
                _ => t.pairs.unwrap_or(true),
            }
    }

    /// Whether `k` means the `direct` variants (no shared-memory staging) on `ctx`.
    /// `direct` shares A values by subgroup broadcast within its 8-lane workgroups, so it
    /// needs subgroups of at least 8 lanes; with smaller ones every choice means `tiled`.
    fn resolve_gemm(ctx: &Context, t: &GemmTuning, k: GemmKernel) -> bool {
        let possible = ctx.info().subgroup_size >= DIRECT_LANES;
        possible
            && match k {
                GemmKernel::Direct | GemmKernel::DirectScalar | GemmKernel::DirectBuffers => true,
                GemmKernel::Tiled => false,
                GemmKernel::Auto => t.direct.unwrap_or(ctx.info().is_cpu()),
            }
    }

    /// The kernel variant [`Graph::gemm`] records for a product (tests check which).
    pub fn gemm_kernel(
        &self,
        s: &GemmShape,
        a: &Tensor,
        b: &Tensor,
        bias: Option<&Tensor>,
        c: &Tensor,
    ) -> Result<&'static str> {
        Ok(self
            .gemm_plan(&s.contiguous(), a, b, bias, c, "gemm")?
            .kernel
            .name)
    }

    /// Chooses the GEMM's kernel variant, its output tile and specialization.
    fn gemm_plan(
        &self,
        s: &GemmShape,
        a: &Tensor,
        b: &Tensor,
        bias: Option<&Tensor>,
        c: &Tensor,
        op: &str,
    ) -> Result<GemmPlan> {
        let direct = self.direct_gemm;
        let f32s = a.dtype == DType::F32 && b.dtype == DType::F32;
        // The texel-buffer variant (f32 only), where each buffer fits a view and the
        // floats the product reads or writes lie in its whole texels (a view ends at the
        // last whole one).
        let max_texels = self.ctx.info().max_texel_buffer_elements;
        let fits = |t: &Buffer, floats: usize| {
            let texels = t.size() / TEXEL_BYTES;
            texels <= max_texels && floats as u64 <= texels * (TEXEL_BYTES / 4)
        };
        let (ea, eb, ec) = s.extents();
        let tex = direct
            && f32s
            && self.direct_texels
            && s.texels()
            && fits(&a.buf, ea)
            && fits(&b.buf, eb);
        // The two-floats-per-load `direct_p2` variants (f32 only).
        let p2 = direct && f32s && self.direct_pairs && s.pairs();
        // A single f32 output row: the GEMV variant (one invocation per column), except
        // for large products where `direct_p2` runs. GEMV's two loads per FMA and one
        // workgroup per 64 columns left the background MLPs' long-k, 64-column products
        // on one CPU thread; the 16-row tile wastes 15 rows but loads 3 times per 4
        // useful FMAs: 3× faster there (`sago-bench gold-train --labels`), a little
        // slower on 64 × 64 products, hence the size threshold.
        let gemv = s.m == 1 && f32s && !((tex || p2) && s.n * s.k >= GEMV_DIRECT_WORK);
        let tex = tex && !gemv;
        let bias_buf = bias.map(|t| &t.buf).unwrap_or(&self.dummy);
        let bias_floats = s.off_bias
            + match s.bias {
                Some(BiasAxis::Cols) => s.n,
                Some(BiasAxis::Rows) => s.m,
                None => 0,
            };
        let tex_c = tex && s.texels_c() && fits(&c.buf, ec) && fits(bias_buf, bias_floats);
        // One output row or column (see nn_gemm.comp), where the tile kernels keep one of
        // 32 rows or columns busy: the texel operand must fit a view. A row needs the
        // work to cover more than a workgroup of `gemv`'s: `gemv_texels` gives each lane
        // 32 columns, so a short one (the mask sums, n · k = 1 792) ran on one thread at
        // 1.5x `gemv`'s time; from GEMV_TEXELS_WORK on it was 1.3-2.6x faster (per label,
        // `sago-bench gold-train --labels`).
        let texv = direct && f32s && self.direct_texels;
        let batch4 = |stride: usize| s.batch == 1 || stride.is_multiple_of(4);
        let gemv_tex = texv
            && fits(&b.buf, eb)
            && s.m == 1
            && s.n * s.k * s.batch >= GEMV_TEXELS_WORK
            && s.k > 0
            && !s.trans_b
            && four(&[s.n, s.ldb, s.off_b])
            && batch4(s.stride_b);
        let rowdot = texv
            && fits(&a.buf, ea)
            && !gemv_tex
            && s.n == 1
            && s.k > 0
            && !s.trans_a
            && four(&[s.k, s.lda, s.off_a])
            && batch4(s.stride_a);
        // `direct_texels`' tile: rows per lane (4 with a transposed A, whose texels hold
        // 4 rows) and columns per lane. Fewer rows and columns waste less of short or
        // narrow products; the largest tile was fastest at GOLD's wide ones (`sago-bench
        // gemm`).
        let tex_r = if s.trans_a || s.m > 16 {
            4
        } else if s.m > 8 {
            2
        } else {
            1
        };
        let tex_cols = if s.n > 32 { 8 } else { 4 };
        // Four rows per lane halve the A loads per FMA again but waste half of a 32-row
        // tile on the short products (slots × features).
        let pair_rows = if s.m > DIRECT_TILE_M { 4 } else { 2 };
        let kernel: &'static KernelInfo = match (a.dtype, b.dtype) {
            (DType::F32, DType::F32) if gemv_tex => &NN_GEMM_GEMV_TEXELS,
            (DType::F32, DType::F32) if rowdot => &NN_GEMM_ROWDOT_TEXELS,
            (DType::F32, DType::F32) if gemv => &NN_GEMM_GEMV,
            (DType::F32, DType::F32) if tex_c => &NN_GEMM_DIRECT_TEXELS_C4,
            (DType::F32, DType::F32) if tex => &NN_GEMM_DIRECT_TEXELS,
            (DType::F32, DType::F32) if p2 => {
                match (s.trans_a, s.trans_b, pair_rows == 4) {
                    (false, false, false) => &NN_GEMM_DIRECT_P2,
                    (true, false, false) => &NN_GEMM_DIRECT_P2_TA,
                    (false, true, false) => &NN_GEMM_DIRECT_P2_TB,
                    (true, true, false) => &NN_GEMM_DIRECT_P2_TA_TB,
                    (false, false, true) => &NN_GEMM_DIRECT_P2_R4,
                    (true, false, true) => &NN_GEMM_DIRECT_P2_TA_R4,
                    (false, true, true) => &NN_GEMM_DIRECT_P2_TB_R4,
                    (true, true, true) => &NN_GEMM_DIRECT_P2_TA_TB_R4,
                }
            }
            (DType::F32, DType::F32) if direct => &NN_GEMM_DIRECT,
            (DType::F32, DType::F32) => &NN_GEMM,
            (DType::F16, DType::F16) if direct => &NN_GEMM_DIRECT_F16,
            (DType::F16, DType::F16) => &NN_GEMM_F16,
            (DType::F32, DType::F16) if direct => &NN_GEMM_DIRECT_WF16,
            (DType::F32, DType::F16) => &NN_GEMM_WF16,
            (DType::F16, DType::F32) => {
                return Err(Error::Invalid(format!(
                    "{op}: f16 A with f32 B is not a supported storage pair (f32/f32, f16/f16, f32/f16)"
                )))
            }
        };
        let lanes = DIRECT_LANES as usize;
        let (tile, spec) = if gemv_tex {
            ((1, 4 * GEMV_QUADS * lanes), vec![])
        } else if rowdot {
            ((ROWDOT_ROWS * lanes, 1), vec![])
        } else if tex {
            // The variant's DIRECT_ROWS and its columns.
            let spec = vec![
                ("TEX_TA", s.trans_a as u32),
                ("TEX_TB", s.trans_b as u32),
                ("TEX_R", tex_r as u32),
                ("TEX_C", tex_cols as u32),
            ];
            ((tex_r * lanes, tex_cols * lanes), spec)
        } else if direct && !gemv && p2 {
            ((pair_rows * lanes, DIRECT_TILE_N), vec![])
        } else if direct && !gemv {
            ((DIRECT_TILE_M, DIRECT_TILE_N), vec![])
        } else {
            // `tiled`'s 64 × 64 tile; `gemv`'s 64 columns of one row.
            ((64, 64), vec![])
        };
        Ok(GemmPlan { kernel, tile, spec })
    }

    /// The k range per dispatch where a texel GEMM's k is split ([`GEMM_SPLIT_K`]), None
    /// where it runs whole.
    fn split_k(s: &GemmShape, plan: &GemmPlan) -> Option<usize> {
        let texels = std::ptr::eq(plan.kernel, &NN_GEMM_DIRECT_TEXELS)
            || std::ptr::eq(plan.kernel, &NN_GEMM_DIRECT_TEXELS_C4);
        let operands = (s.m + s.n) * s.k * 4;
        (texels
            && s.trans_a
            && s.batch == 1
            && s.act == Act::None
            && s.k >= 2 * GEMM_SPLIT_K
            && operands > GEMM_SPLIT_BYTES)
            .then(|| (GEMM_SPLIT_BYTES / 2 / ((s.m + s.n) * 4) / 4 * 4).max(GEMM_SPLIT_K))
    }

    /// Records one batched GEMM into existing tensors.
    pub fn gemm(
        &mut self,
        s: &GemmShape,
        a: &Tensor,
        b: &Tensor,
        bias: Option<&Tensor>,
        c: &Tensor,
        label: &str,
    ) -> Result<()> {
        let op = format!("gemm `{label}`");
        let s = &s.contiguous();
        let (ea, eb, ec) = s.extents();
        if ec == 0 {
            return Ok(());
        }
        Self::check_len(a, ea, &op)?;
        Self::check_len(b, eb, &op)?;
        Self::check_len(c, ec, &op)?;
        Self::check_f32(c, &op)?;
        let plan = self.gemm_plan(s, a, b, bias, c, &op)?;
        let split = self.tuning.split.unwrap_or(true);
        if let Some(kc) = Self::split_k(s, &plan).filter(|_| split) {
            // Consecutive k ranges, each added to C (the first as the product asks).
            for k0 in (0..s.k).step_by(kc) {
                let mut part = *s;
                part.k = kc.min(s.k - k0);
                // Only Aᵀ products split: k is A's row.
                part.off_a += k0 * s.lda;
                part.off_b += if s.trans_b { k0 } else { k0 * s.ldb };
                if k0 > 0 {
                    part.accumulate = true;
                    part.bias = None;
                }
                let bias = part.bias.and(bias);
                self.gemm(&part, a, b, bias, c, label)?;
            }
            return Ok(());
        }
        if s.bias.is_some() != bias.is_some() {
            return Err(Error::Invalid(format!(
                "{op}: a bias axis needs a bias tensor and the reverse"
            )));
        }
        if let (Some(axis), Some(t)) = (s.bias, bias) {
            Self::check_f32(t, &op)?;
            let need = s.off_bias
                + match axis {
                    BiasAxis::Cols => s.n,
                    BiasAxis::Rows => s.m,
                };
            Self::check_len(t, need, &op)?;
        }
        let batch = u32_of("GEMM batch", s.batch)?;
        if batch > self.ctx.info().max_workgroup_count[2] {
            return Err(Error::Invalid(format!(
                "{op}: batch {batch} exceeds the device's workgroup count limit along z"
            )));
        }
        let flags = (s.trans_a as u32)
            | (s.trans_b as u32) << 1
            | match s.bias {
                Some(BiasAxis::Cols) => 4,
                Some(BiasAxis::Rows) => 8,
                None => 0,
            }
            | (s.accumulate as u32) << 4;
        let push = GemmPush {
            m: u32_of("m", s.m)?,
            n: u32_of("n", s.n)?,
            k: u32_of("k", s.k)?,
            lda: u32_of("lda", s.lda)?,
            ldb: u32_of("ldb", s.ldb)?,
            ldc: u32_of("ldc", s.ldc)?,
            stride_a: u32_of("stride_a", s.stride_a)?,
            stride_b: u32_of("stride_b", s.stride_b)?,
            stride_c: u32_of("stride_c", s.stride_c)?,
            off_a: u32_of("off_a", s.off_a)?,
            off_b: u32_of("off_b", s.off_b)?,
            off_c: u32_of("off_c", s.off_c)?,
            off_bias: u32_of("off_bias", s.off_bias)?,
            flags,
            act: s.act.code(),
            alpha: s.alpha,
        };
        u32_of("A extent", ea)?;
        u32_of("B extent", eb)?;
        u32_of("C extent", ec)?;
        let (gx, gy) = (
            s.n.div_ceil(plan.tile.1) as u32,
            s.m.div_ceil(plan.tile.0) as u32,
        );
        let lim = self.ctx.info().max_workgroup_count;
        if gx > lim[0] || gy > lim[1] {
            return Err(Error::Invalid(format!(
                "{op}: a {}x{} output needs {gx}x{gy} tiles, beyond the device's grid limits",
                s.m, s.n
            )));
        }
        let bias_buf = bias.map(|t| &t.buf).unwrap_or(&self.dummy);
        let mut dispatch = Dispatch::new(plan.kernel);
        for (name, v) in plan.spec {
            dispatch = dispatch.spec(name, v);
        }
        self.rec.dispatch(
            dispatch
                .groups([gx, gy, batch])
                .bind("a", &a.buf)
                .bind("b", &b.buf)
                .bind("bias", bias_buf)
                .bind("c", &c.buf)
                .push(&push)
                .label(format!("nn_gemm {label}"))
                .items(2 * s.macs()),
        );
        Ok(())
    }

    /// y = act(x Wᵀ + b) for x [.., in] into a new tensor [.., out].
    pub fn linear(&mut self, name: &str, x: &Tensor, l: &Linear, act: Act) -> Result<Tensor> {
        let mut shape = x.shape.clone();
        if shape.is_empty() {
            shape.push(1);
        }
        *shape.last_mut().unwrap_or(&mut 0) = l.out_features;
        let y = self.tensor(name, &shape)?;
        self.linear_into(x, l, act, &y, false)?;
        Ok(y)
    }

    /// y (+)= act(x Wᵀ + b) into an existing tensor; `accumulate` adds to y (residuals).
    pub fn linear_into(
        &mut self,
        x: &Tensor,
        l: &Linear,
        act: Act,
        y: &Tensor,
        accumulate: bool,
    ) -> Result<()> {
        if x.cols() != l.in_features {
            return Err(Error::Invalid(format!(
                "linear `{}`: input `{}` {:?} has {} features, the layer takes {}",
                l.name,
                x.name,
                x.shape,
                x.cols(),
                l.in_features
            )));
        }
        let m = x.rows();
        if y.cols() != l.out_features || y.rows() != m {
            return Err(Error::Invalid(format!(
                "linear `{}`: output `{}` {:?} should be [{m}, {}]",
                l.name, y.name, y.shape, l.out_features
            )));
        }
        for (row0, w) in &l.chunks {
            let rows = w.shape[0];
            let mut s = GemmShape::dense(m, rows, l.in_features, false, true);
            s.ldc = l.out_features;
            s.off_c = *row0;
            s.off_bias = *row0;
            s.bias = l.bias.as_ref().map(|_| BiasAxis::Cols);
            s.act = act;
            s.accumulate = accumulate;
            self.gemm(&s, x, w, l.bias.as_ref(), y, &l.name)?;
        }
        Ok(())
    }

    /// Records the element-wise map y[off_y + i] = act(sa · a[ga(i)] + sb · b[gb(i)]),
    /// i < n (b unused when sb = 0).
    #[allow(clippy::too_many_arguments)]
    pub fn eltwise(
        &mut self,
        label: &str,
        n: usize,
        a: (&Tensor, Gather, f32),
        b: Option<(&Tensor, Gather, f32)>,
        act: Act,
        y: &Tensor,
        off_y: usize,
    ) -> Result<()> {
        self.eltwise_to(label, n, a, b, act, y, Scatter::contiguous(off_y))
    }

    /// As [`Graph::eltwise`] with a strided output map.
    #[allow(clippy::too_many_arguments)]
    pub fn eltwise_to(
        &mut self,
        label: &str,
        n: usize,
        a: (&Tensor, Gather, f32),
        b: Option<(&Tensor, Gather, f32)>,
        act: Act,
        y: &Tensor,
        ys: Scatter,
    ) -> Result<()> {
        if n == 0 {
            return Ok(());
        }
        let op = format!("eltwise `{label}`");
        Self::check_f32(a.0, &op)?;
        Self::check_len(a.0, a.1.extent(n), &op)?;
        Self::check_len(y, ys.extent(n), &op)?;
        let (bt, gb, sb) = match b {
            Some((t, g, s)) => {
                Self::check_f32(t, &op)?;
                Self::check_len(t, g.extent(n), &op)?;
                (&t.buf, g, s)
            }
            None => (&self.dummy, Gather::identity(), 0.0),
        };
        let c = Gather::clamp_u32;
        if n >= 1 << 31 {
            return Err(Error::Invalid(format!(
                "{op}: {n} elements, at most 2^31 − 1"
            )));
        }
        let divs = [ys.div, a.1.div, a.1.modulo, gb.div, gb.modulo].map(c);
        let mut magic = [0u32; 5];
        let mut shifts = 0u32;
        for (j, &d) in divs.iter().enumerate() {
            let (m, sh) = fast_div(d)?;
            magic[j] = m;
            shifts |= sh << (5 * j);
        }
        let push = EltwisePush {
            n: u32_of("n", n)?,
            off_y: u32_of("off_y", ys.off)?,
            y_div: c(ys.div),
            y_stride: u32_of("y_stride", ys.stride)?,
            a_div: c(a.1.div),
            a_stride: c(a.1.stride),
            a_mod: c(a.1.modulo),
            a_mstride: c(a.1.mstride),
            a_off: c(a.1.off),
            b_div: c(gb.div),
            b_stride: c(gb.stride),
            b_mod: c(gb.modulo),
            b_mstride: c(gb.mstride),
            b_off: c(gb.off),
            sa: a.2,
            sb,
            act: act.code(),
            y_div_m: magic[0],
            a_div_m: magic[1],
            a_mod_m: magic[2],
            b_div_m: magic[3],
            b_mod_m: magic[4],
            shifts,
        };
        self.rec.dispatch(
            Dispatch::new(&NN_ELTWISE)
                .groups(grid(n.div_ceil(256) as u32))
                .bind("a", &a.0.buf)
                .bind("b", bt)
                .bind("y", &y.buf)
                .push(&push)
                .label(format!("nn_eltwise {label}"))
                .items(n as u64),
        );
        Ok(())
    }

    /// Copies x's columns [c0, c0 + cols) into a new tensor [rows, cols] (rows of x as
    /// [rows, width]).
    pub fn columns(&mut self, name: &str, x: &Tensor, c0: usize, cols: usize) -> Result<Tensor> {
        let (rows, width) = (x.rows(), x.cols());
        if c0 + cols > width {
            return Err(Error::Invalid(format!(
                "columns `{name}`: [{c0}, {}) outside `{}` {:?}",
                c0 + cols,
                x.name,
                x.shape
            )));
        }
        let y = self.tensor(name, &[rows, cols])?;
        let g = Gather::columns(cols, width, c0);
        self.eltwise(name, rows * cols, (x, g, 1.0), None, Act::None, &y, 0)?;
        Ok(y)
    }

    /// a + b (same shape) into a new tensor.
    pub fn add(&mut self, name: &str, a: &Tensor, b: &Tensor) -> Result<Tensor> {
        if a.numel() != b.numel() {
            return Err(Error::Invalid(format!(
                "add `{name}`: `{}` {:?} and `{}` {:?} differ in size",
                a.name, a.shape, b.name, b.shape
            )));
        }
        let y = self.tensor(name, &a.shape)?;
        let g = Gather::identity();
        self.eltwise(
            name,
            a.numel(),
            (a, g, 1.0),
            Some((b, g, 1.0)),
            Act::None,
            &y,
            0,
        )?;
        Ok(y)
    }

    /// Transpose of the last two axes of x [.., R, C] → [.., C, R].
    pub fn transpose(&mut self, name: &str, x: &Tensor) -> Result<Tensor> {
        let nd = x.shape.len();
        if nd < 2 {
            return Err(Error::Invalid(format!(
                "transpose `{name}`: `{}` {:?} has fewer than 2 axes",
                x.name, x.shape
            )));
        }
        let (r, c) = (x.shape[nd - 2], x.shape[nd - 1]);
        let batch = x.numel() / (r * c).max(1);
        let mut shape = x.shape.clone();
        shape.swap(nd - 2, nd - 1);
        let y = self.tensor(name, &shape)?;
        for b in 0..batch {
            let mut g = Gather::transpose(r, c);
            g.off = b * r * c;
            self.eltwise(name, r * c, (x, g, 1.0), None, Act::None, &y, b * r * c)?;
        }
        Ok(y)
    }

    /// LayerNorm over the last axis.
    pub fn layer_norm(
        &mut self,
        name: &str,
        x: &Tensor,
        ln: Option<&LayerNorm>,
        eps: f32,
    ) -> Result<NormOut> {
        let op = format!("layer_norm `{name}`");
        Self::check_f32(x, &op)?;
        let n = x.cols();
        if let Some(ln) = ln {
            if ln.weight.numel() != n || ln.bias.numel() != n {
                return Err(Error::Invalid(format!(
                    "{op}: `{}` normalises {} features, `{}` {:?} has {n}",
                    ln.name,
                    ln.weight.numel(),
                    x.name,
                    x.shape
                )));
            }
        }
        let rows = x.rows();
        let y = self.tensor(name, &x.shape)?;
        let stats = self.tensor(&format!("{name}.stats"), &[rows, 2])?;
        if rows > 0 && n > 0 {
            let eps = ln.map(|l| l.eps).unwrap_or(eps);
            self.rec.dispatch(
                self.row_kernel(&NN_LAYERNORM, &crate::kernels::NN_LAYERNORM_SUB)
                    .groups(grid(u32_of("rows", rows)?))
                    .bind("x", &x.buf)
                    .bind("gamma", ln.map(|l| &l.weight.buf).unwrap_or(&self.dummy))
                    .bind("beta", ln.map(|l| &l.bias.buf).unwrap_or(&self.dummy))
                    .bind("y", &y.buf)
                    .bind("stats", &stats.buf)
                    .push(&LayerNormPush {
                        rows: rows as u32,
                        n: u32_of("n", n)?,
                        eps,
                        affine: ln.is_some() as u32,
                    })
                    .label(format!("nn_layernorm {name}"))
                    .items((rows * n) as u64),
            );
        }
        Ok(NormOut { y, stats })
    }

    /// A per-row kernel's dispatch: on CPU devices its `sub` variant, one subgroup per row
    /// (no shared memory or barriers), else the 64-invocation workgroup.
    pub(crate) fn row_kernel(
        &self,
        wide: &'static crate::kernel::KernelInfo,
        sub: &'static crate::kernel::KernelInfo,
    ) -> Dispatch {
        let info = self.ctx.info();
        if info.is_cpu() {
            Dispatch::new(sub)
                .spec("local_size_x", info.subgroup_size)
                .full_subgroups()
        } else {
            Dispatch::new(wide)
        }
    }

    /// Softmax (or normalisation) of x along `axis`, into a new tensor.
    pub fn softmax(
        &mut self,
        name: &str,
        x: &Tensor,
        axis: usize,
        mode: SoftmaxMode,
    ) -> Result<Tensor> {
        let y = self.tensor(name, &x.shape)?;
        self.softmax_into(name, x, axis, mode, &y)?;
        Ok(y)
    }

    pub fn softmax_into(
        &mut self,
        name: &str,
        x: &Tensor,
        axis: usize,
        mode: SoftmaxMode,
        y: &Tensor,
    ) -> Result<()> {
        let op = format!("softmax `{name}`");
        Self::check_f32(x, &op)?;
        let (outer, len, inner) = axis_view(x, axis, &op)?;
        Self::check_len(y, x.numel(), &op)?;
        let (mode_code, scale, eps, gumbel, seed, word_at) = match mode {
            SoftmaxMode::SoftmaxAt { at, gumbel, .. } => (0, 1.0, 0.0, gumbel as u32, 0, at),
            SoftmaxMode::Softmax { tau, gumbel } => {
                if !(tau > 0.0 && tau.is_finite()) {
                    return Err(Error::Invalid(format!(
                        "{op}: temperature {tau} is not positive"
                    )));
                }
                (
                    0,
                    1.0 / tau,
                    0.0,
                    gumbel.is_some() as u32,
                    gumbel.unwrap_or(0),
                    NO_WORD,
                )
            }
            SoftmaxMode::Normalize { eps } => (1, 1.0, eps, 0, 0, NO_WORD),
        };
        let images = mode.images();
        images.check(outer, word_at, &op)?;
        let lines = outer * inner;
        if lines == 0 || len == 0 {
            return Ok(());
        }
        self.rec.dispatch(
            Dispatch::new(&NN_SOFTMAX)
                .groups(grid(u32_of("lines", lines.div_ceil(64))?))
                .bind("x", &x.buf)
                .bind("y", &y.buf)
                .bind("words", self.words_for(word_at, images.span(2), &op)?)
                .push(&SoftmaxPush {
                    outer: u32_of("outer", outer)?,
                    axis: u32_of("axis", len)?,
                    inner: u32_of("inner", inner)?,
                    mode: mode_code,
                    scale,
                    eps,
                    gumbel,
                    seed,
                    word_at,
                    images: images.count,
                    word_stride: images.stride,
                })
                .label(format!("nn_softmax {name}"))
                .items(x.numel() as u64),
        );
        Ok(())
    }

    /// Reduction of x along `axis` (the axis is removed from the shape).
    pub fn reduce(&mut self, name: &str, x: &Tensor, axis: usize, op: ReduceOp) -> Result<Tensor> {
        let what = format!("reduce `{name}`");
        Self::check_f32(x, &what)?;
        let (outer, len, inner) = axis_view(x, axis, &what)?;
        if len == 0 && matches!(op, ReduceOp::Max | ReduceOp::Argmax) {
            return Err(Error::Invalid(format!(
                "{what}: max/argmax over an empty axis"
            )));
        }
        let mut shape = x.shape.clone();
        shape.remove(axis);
        let y = self.tensor(name, &shape)?;
        let lines = outer * inner;
        if lines > 0 {
            self.rec.dispatch(
                Dispatch::new(&NN_REDUCE)
                    .groups(grid(u32_of("lines", lines.div_ceil(64))?))
                    .bind("x", &x.buf)
                    .bind("y", &y.buf)
                    .push(&ReducePush {
                        outer: u32_of("outer", outer)?,
                        axis: u32_of("axis", len)?,
                        inner: u32_of("inner", inner)?,
                        op: op as u32,
                    })
                    .label(format!("nn_reduce {name}"))
                    .items(x.numel() as u64),
            );
        }
        Ok(y)
    }

    /// Bilinear resize (half-pixel centres) of x [.., H, W] to [.., out_h, out_w].
    pub fn resize(&mut self, name: &str, x: &Tensor, out_h: usize, out_w: usize) -> Result<Tensor> {
        let op = format!("resize `{name}`");
        Self::check_f32(x, &op)?;
        let nd = x.shape.len();
        if nd < 2 {
            return Err(Error::Invalid(format!(
                "{op}: `{}` {:?} is not [.., H, W]",
                x.name, x.shape
            )));
        }
        let (h, w) = (x.shape[nd - 2], x.shape[nd - 1]);
        let planes = x.numel() / (h * w).max(1);
        let mut shape = x.shape.clone();
        shape[nd - 2] = out_h;
        shape[nd - 1] = out_w;
        let y = self.tensor(name, &shape)?;
        let n = planes * out_h * out_w;
        if n > 0 {
            if h == 0 || w == 0 {
                return Err(Error::Invalid(format!("{op}: empty source image {h}x{w}")));
            }
            self.rec.dispatch(
                Dispatch::new(&NN_RESIZE)
                    .groups(grid(u32_of("groups", n.div_ceil(256))?))
                    .bind("src", &x.buf)
                    .bind("dst", &y.buf)
                    .push(&ResizePush {
                        planes: planes as u32,
                        height: h as u32,
                        width: w as u32,
                        out_h: out_h as u32,
                        out_w: out_w as u32,
                    })
                    .label(format!("nn_resize {name}"))
                    .items(n as u64),
            );
        }
        Ok(y)
    }

    /// im2col of images x [B, C, H, W] for a kernel × kernel window: [B, C·k·k, Ho·Wo].
    pub fn im2col(
        &mut self,
        name: &str,
        x: &Tensor,
        kernel: usize,
        stride: usize,
        pad: usize,
        out: (usize, usize),
    ) -> Result<Tensor> {
        let op = format!("im2col `{name}`");
        Self::check_f32(x, &op)?;
        if x.shape.len() != 4 {
            return Err(Error::Invalid(format!(
                "{op}: `{}` {:?} is not [B, C, H, W]",
                x.name, x.shape
            )));
        }
        let (b, c, h, w) = (x.shape[0], x.shape[1], x.shape[2], x.shape[3]);
        let y = self.tensor(name, &[b, c * kernel * kernel, out.0 * out.1])?;
        let n = y.numel();
        if n > 0 {
            // One invocation per (b, row, oy) segment of Wo columns.
            let segments = b * c * kernel * kernel * out.0;
            self.rec.dispatch(
                Dispatch::new(&NN_IM2COL)
                    .groups(grid(u32_of("groups", segments.div_ceil(256))?))
                    .bind("src", &x.buf)
                    .bind("cols", &y.buf)
                    .push(&Im2colPush {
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
                    })
                    .label(format!("nn_im2col {name}"))
                    .items(n as u64),
            );
        }
        Ok(y)
    }

    /// 2D convolution of x [B, Cin, H, W] → [B, Cout, Ho, Wo] as im2col + one batched GEMM
    /// (W [Cout][Cin·k·k] · cols, bias per output row). Returns (columns, output).
    pub fn conv2d(
        &mut self,
        name: &str,
        x: &Tensor,
        conv: &Conv2d,
        act: Act,
    ) -> Result<(Tensor, Tensor)> {
        if x.shape.len() != 4 || x.shape[1] != conv.in_channels {
            return Err(Error::Invalid(format!(
                "conv `{}`: input `{}` {:?} should be [B, {}, H, W]",
                conv.name, x.name, x.shape, conv.in_channels
            )));
        }
        let (b, h, w) = (x.shape[0], x.shape[2], x.shape[3]);
        let (oh, ow) = conv.out_size(h, w)?;
        let cols = self.im2col(
            &format!("{name}.cols"),
            x,
            conv.kernel,
            conv.stride,
            conv.pad,
            (oh, ow),
        )?;
        let y = self.tensor(name, &[b, conv.out_channels, oh, ow])?;
        let kk = conv.in_channels * conv.kernel * conv.kernel;
        let mut s = GemmShape::dense(conv.out_channels, oh * ow, kk, false, false);
        s.batch = b;
        s.stride_a = 0;
        s.bias = conv.bias.as_ref().map(|_| BiasAxis::Rows);
        s.act = act;
        self.gemm(&s, &conv.weight, &cols, conv.bias.as_ref(), &y, &conv.name)?;
        Ok((cols, y))
    }

    /// Depthwise convolution of x [B, C, H, W] → [B, C, Ho, Wo] (`nn_depthwise`), the
    /// activation fused.
    pub fn depthwise(
        &mut self,
        name: &str,
        x: &Tensor,
        dw: &Depthwise,
        act: Act,
    ) -> Result<Tensor> {
        let op = format!("depthwise `{name}`");
        Self::check_f32(x, &op)?;
        if x.shape.len() != 4 || x.shape[1] != dw.channels {
            return Err(Error::Invalid(format!(
                "{op}: input `{}` {:?} should be [B, {}, H, W]",
                x.name, x.shape, dw.channels
            )));
        }
        if dw.kernel == 0 || dw.kernel > DEPTHWISE_MAX_KERNEL || dw.stride == 0 {
            return Err(Error::Invalid(format!(
                "{op}: kernel {} and stride {} (kernel 1..={DEPTHWISE_MAX_KERNEL}, stride ≥ 1)",
                dw.kernel, dw.stride
            )));
        }
        let kk = dw.kernel * dw.kernel;
        Self::check_f32(&dw.weight, &op)?;
        Self::check_len(&dw.weight, dw.channels * kk, &op)?;
        if let Some(b) = &dw.bias {
            Self::check_f32(b, &op)?;
            Self::check_len(b, dw.channels, &op)?;
        }
        let (b, c, h, w) = (x.shape[0], x.shape[1], x.shape[2], x.shape[3]);
        let axis = |n: usize| {
            dw.pad.resolve(n, dw.kernel, dw.stride).ok_or_else(|| {
                Error::Invalid(format!(
                    "{op}: a {h}x{w} input with padding {:?} is smaller than the {}x{} kernel",
                    dw.pad, dw.kernel, dw.kernel
                ))
            })
        };
        let ((oh, top), (ow, left)) = (axis(h)?, axis(w)?);
        let y = self.tensor(name, &[b, c, oh, ow])?;
        let rows = b * c * oh;
        if rows > 0 && ow > 0 {
            self.rec.dispatch(
                Dispatch::new(&NN_DEPTHWISE)
                    .groups(grid(u32_of("groups", rows.div_ceil(256))?))
                    .bind("src", &x.buf)
                    .bind("weight", &dw.weight.buf)
                    .bind("bias", dw.bias.as_ref().map_or(&self.dummy, |t| &t.buf))
                    .bind("dst", &y.buf)
                    .push(&DepthwisePush {
                        planes: u32_of("planes", b * c)?,
                        channels: u32_of("channels", c)?,
                        height: u32_of("height", h)?,
                        width: u32_of("width", w)?,
                        kernel: dw.kernel as u32,
                        stride: u32_of("stride", dw.stride)?,
                        pad_top: u32_of("pad", top)?,
                        pad_left: u32_of("pad", left)?,
                        out_h: u32_of("out_h", oh)?,
                        out_w: u32_of("out_w", ow)?,
                        has_bias: dw.bias.is_some() as u32,
                        act: act.code(),
                    })
                    .label(format!("nn_depthwise {name}"))
                    .items((rows * ow) as u64),
            );
        }
        Ok(y)
    }

    /// One GRU step h' = GRU(x, h) for rows of x [N, in] and h [N, H].
    pub fn gru(&mut self, name: &str, x: &Tensor, h: &Tensor, g: &Gru) -> Result<GruOut> {
        if h.cols() != g.hidden || h.rows() != x.rows() {
            return Err(Error::Invalid(format!(
                "gru `{}`: state `{}` {:?} should be [{}, {}]",
                g.name,
                h.name,
                h.shape,
                x.rows(),
                g.hidden
            )));
        }
        let gi = self.linear(&format!("{name}.gi"), x, &g.ih, Act::None)?;
        let gh = self.linear(&format!("{name}.gh"), h, &g.hh, Act::None)?;
        let out = self.tensor(name, &h.shape)?;
        let n = h.numel();
        if n > 0 {
            self.rec.dispatch(
                Dispatch::new(&NN_GRU)
                    .groups(grid(u32_of("groups", n.div_ceil(256))?))
                    .bind("gi", &gi.buf)
                    .bind("gh", &gh.buf)
                    .bind("h", &h.buf)
                    .bind("out_h", &out.buf)
                    .push(&GruPush {
                        rows: u32_of("rows", h.rows())?,
                        hidden: u32_of("hidden", g.hidden)?,
                    })
                    .label(format!("nn_gru {name}"))
                    .items(n as u64),
            );
        }
        Ok(GruOut { gi, gh, h: out })
    }

    /// Multi-head self-attention core on projected Q, K, V [T][heads·dh]: per head
    /// softmax(Q_h K_hᵀ / √dh) V_h, heads merged back to [T][heads·dh].
    pub fn attention(
        &mut self,
        name: &str,
        q: &Tensor,
        k: &Tensor,
        v: &Tensor,
        heads: usize,
    ) -> Result<AttentionOut> {
        let (t, width) = (q.rows(), q.cols());
        if heads == 0 || width % heads != 0 || k.shape != q.shape || v.shape != q.shape {
            return Err(Error::Invalid(format!(
                "attention `{name}`: Q {:?}, K {:?}, V {:?} must be equal [T, heads·dh] with {heads} heads",
                q.shape, k.shape, v.shape
            )));
        }
        let dh = width / heads;
        let scores = self.tensor(&format!("{name}.scores"), &[heads, t, t])?;
        let mut s = GemmShape::dense(t, t, dh, false, true);
        s.batch = heads;
        s.lda = width;
        s.ldb = width;
        s.stride_a = dh;
        s.stride_b = dh;
        s.alpha = 1.0 / (dh as f32).sqrt();
        self.gemm(&s, q, k, None, &scores, &format!("{name}.scores"))?;
        let probs = self.softmax(
            &format!("{name}.probs"),
            &scores,
            2,
            SoftmaxMode::Softmax {
                tau: 1.0,
                gumbel: None,
            },
        )?;
        let context = self.tensor(&format!("{name}.context"), &[t, width])?;
        let mut s = GemmShape::dense(t, dh, t, false, false);
        s.batch = heads;
        s.ldb = width;
        s.ldc = width;
        s.stride_b = dh;
        s.stride_c = dh;
        self.gemm(&s, &probs, v, None, &context, &format!("{name}.mix"))?;
        Ok(AttentionOut {
            q: q.clone(),
            k: k.clone(),
            v: v.clone(),
            probs,
            context,
        })
    }
}

/// (outer, axis length, inner) of x viewed around `axis`.
fn axis_view(x: &Tensor, axis: usize, op: &str) -> Result<(usize, usize, usize)> {
    if axis >= x.shape.len() {
        return Err(Error::Invalid(format!(
            "{op}: axis {axis} of `{}` {:?} does not exist",
            x.name, x.shape
        )));
    }
    let outer = x.shape[..axis].iter().product();
    let inner = x.shape[axis + 1..].iter().product();
    Ok((outer, x.shape[axis], inner))
}

/// Uploads host data as a device tensor of the given storage type.
pub fn upload(
    ctx: &Context,
    name: &str,
    shape: &[usize],
    data: &[f32],
    dtype: DType,
) -> Result<Tensor> {
    let n: usize = shape.iter().product();
    if data.len() != n {
        return Err(Error::Invalid(format!(
            "tensor `{name}`: {} values for shape {shape:?} ({n} elements)",
            data.len()
        )));
    }
    let buf = match dtype {
        DType::F32 => ctx.buffer_from(name, data)?,
        DType::F16 => {
            let h: Vec<half::f16> = data.iter().map(|&v| half::f16::from_f32(v)).collect();
            ctx.buffer_from(name, &h)?
        }
    };
    Ok(Tensor {
        name: name.to_string(),
        buf,
        shape: shape.to_vec(),
        dtype,
    })
}

/// Rows per block so that one block of `cols` elements of `elem` bytes fits `range` bytes.
pub fn rows_per_binding(cols: usize, elem: u64, range: u64) -> usize {
    let row = (cols as u64 * elem).max(1);
    ((range / row).max(1)) as usize
}

/// Uploads a linear layer's weight W [out][in] (and bias), split into row blocks that each
/// fit `max_binding` bytes.
#[allow(clippy::too_many_arguments)]
pub fn upload_linear(
    ctx: &Context,
    name: &str,
    weight: &[f32],
    bias: Option<&[f32]>,
    out_features: usize,
    in_features: usize,
    dtype: DType,
    max_binding: u64,
) -> Result<Linear> {
    if weight.len() != out_features * in_features {
        return Err(Error::Invalid(format!(
            "linear `{name}`: weight has {} values, [{out_features}, {in_features}] expected",
            weight.len()
        )));
    }
    let per = rows_per_binding(in_features, dtype.size(), max_binding);
    let mut chunks = vec![];
    let mut row0 = 0;
    while row0 < out_features || (out_features == 0 && chunks.is_empty()) {
        let rows = per.min(out_features - row0);
        let cname = if per >= out_features {
            format!("{name}.weight")
        } else {
            format!("{name}.weight[{row0}..{}]", row0 + rows)
        };
        let data = &weight[row0 * in_features..(row0 + rows) * in_features];
        chunks.push((
            row0,
            upload(ctx, &cname, &[rows, in_features], data, dtype)?,
        ));
        row0 += rows;
        if rows == 0 {
            break;
        }
    }
    let bias = match bias {
        Some(b) => Some(upload(
            ctx,
            &format!("{name}.bias"),
            &[out_features],
            b,
            DType::F32,
        )?),
        None => None,
    };
    Ok(Linear {
        name: name.to_string(),
        in_features,
        out_features,
        chunks,
        bias,
    })
}

#[cfg(test)]
mod tests {
    use super::{fast_div, texels_pay, GemmTuning};
    use crate::vk::tuning_tests::{refusals, with};

    /// The shader's division (nn_eltwise.comp `nn_div`), replayed on the host.
    fn div(i: u32, d: u32) -> u32 {
        let (m, s) = fast_div(d).unwrap();
        if m == 0 {
            i >> s
        } else {
            (((i as u64 * m as u64) >> 32) as u32) >> s
        }
    }

    #[test]
    fn fast_division_is_exact_below_2_pow_31() {
        let top = (1u32 << 31) - 1;
        let mut ds: Vec<u32> = (1..=4100).collect();
        ds.extend([
            6143,
            49_152,
            98_304,
            1_000_003,
            (1 << 30) + 1,
            top,
            1 << 31,
            u32::MAX,
        ]);
        for &d in &ds {
            // Every i near a multiple of d at the small end, and the largest indices.
            let mut is: Vec<u32> = (0..3 * d.min(5000)).collect();
            is.extend((0..64).map(|j| top - j));
            for q in [1u32, 7, 1000, top / d.max(1)] {
                let base = q.saturating_mul(d);
                let near = (0..3).filter_map(|o| base.checked_add(o)?.checked_sub(1));
                is.extend(near.filter(|&i| i <= top));
            }
            for &i in &is {
                assert_eq!(div(i, d), i / d, "{i} / {d}");
            }
        }
        assert!(fast_div(0).is_err());
    }

    #[test]
    fn texels_pay_on_lavapipe_from_mesa_25() {
        assert!(texels_pay("llvmpipe Mesa 25.0.7-2~bpo12+1 (LLVM 15.0.6)"));
        assert!(texels_pay("llvmpipe Mesa 26.1.0 (LLVM 19.1.0)"));
        assert!(!texels_pay("llvmpipe Mesa 22.3.6 (LLVM 15.0.6)"));
        assert!(!texels_pay("llvmpipe Mesa 24.2.8-1 (LLVM 17.0.6)"));
        assert!(!texels_pay("SwiftShader driver 5.0.0"));
        assert!(!texels_pay("NVIDIA 550.54"));
        assert!(!texels_pay("llvmpipe"));
    }

    #[test]
    fn gemm_variables_are_refused_by_name() {
        let t = |name, v| with(&GemmTuning::from_vars, name, v).unwrap();
        assert_eq!(t("SAGO_GEMM", "tiled").direct, Some(false));
        assert_eq!(t("SAGO_GEMM", "direct").direct, Some(true));
        assert_eq!(t("SAGO_GEMM_PAIRS", "0").pairs, Some(false));
        assert_eq!(t("SAGO_OTHER", "0"), GemmTuning::default());
        refusals(
            &GemmTuning::from_vars,
            &[
                ("SAGO_GEMM", "tiled", "fast"),
                ("SAGO_GEMM_PAIRS", "1", "on"),
            ],
        );
    }
}
