//! GOLD training on the device: the forward of [`GoldModel::record`], whose ops keep their
//! backward on a [`Tape`] (each a forward/backward pair of [`super::tape`] over the ops of
//! [`crate::nn::backward`]), the loss of SPEC §5, and the backward pass: the loss's
//! gradients seeded, then the tape run in reverse. CPU twins: the loss
//! [`crate::reference::gold::train_loss`], its exact gradient
//! [`crate::reference::gold_grad`].
//!
//! Loss of one image (a mini-batch averages them through `scale`):
//!
//! ```text
//! L = Σ (F − F̂)² + β_kld (KL_ext + KL_bck + KL_γ) + β_reg Σ (F − f_0)²
//! ```
//!
//! with F the 4×4-patch target, F̂ the decoder's reconstruction, f_0 the background
//! decoder's features, KL_ext / KL_bck the Gaussian posteriors (enc_ext, bck2lat) against
//! N(0, I) and KL_γ = KL(softmax γ_k ‖ Uniform(C)) over the object slots.
//!
//! Sampling: π = softmax((γ + g)/τ) takes Gumbel noise g from the counter hash of a seed
//! per softmax ([`gumbel_seed`]), so a step is a deterministic function of its seed and
//! finite differences are meaningful; `None` gives the deterministic softmax(γ/τ) and
//! means. The Gaussian initialisations s_ext⁰ ~ N(μ_ext, σ_ext²), γ⁰ ~ N(μ_γ, σ_γ²) and the
//! posteriors (extrinsics, background) are reparameterised samples μ + σ ε, ε from the
//! counter hash of a seed per site ([`sample_seed`]).
//!
//! Parameter gradients are always accumulated: [`GoldGrads::zero`] clears them before the
//! first image of a mini-batch.

use std::collections::BTreeMap;
use std::rc::Rc;

use super::tape::{Adjoints, BatchWeights, Tape};
use super::{position_grid, GoldModel, GoldWeights, CNN_RELU, ENC};
use crate::error::{Error, Result};
use crate::nn::backward::{Kl, LinearGrads, MixShape, Reparam};
use crate::nn::{
    upload, Act, BiasAxis, DType, Gather, GemmShape, Graph, ImageWords, Linear, Scatter,
    SoftmaxMode, Tensor,
};
use crate::recording::Recording;
use crate::vk::Context;

/// Weights of the loss terms (SPEC §5: β_kld = 1, β_reg = 0.001).
#[derive(Clone, Copy, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct LossWeights {
    pub beta_kld: f32,
    pub beta_reg: f32,
}

impl Default for LossWeights {
    fn default() -> Self {
        LossWeights {
            beta_kld: 1.0,
            beta_reg: 0.001,
        }
    }
}

/// The Gumbel seed of the `step`-th π softmax of a forward seeded with `seed` (the slot
/// attention's iterations, then the final sample).
pub fn gumbel_seed(seed: u32, step: usize) -> u32 {
    crate::nn::random::hash(seed ^ crate::nn::random::hash(step as u32 + 0x9e37_79b9))
}

/// The seed of Gaussian sample site `site` (0: s_ext⁰, 1: γ⁰, 2: extrinsic posterior,
/// 3: background posterior) of a forward seeded with `seed`.
pub fn sample_seed(seed: u32, site: usize) -> u32 {
    gumbel_seed(seed, 1000 + site)
}

/// Where a training forward takes its temperature and noise: fixed when it is recorded,
/// or read when the program runs from words `base..` of the graph's run-time table
/// ([`Graph::use_words`], laid out by [`Draws::words`]), so that one recorded step serves
/// every τ of an annealed recipe and every draw of a sampled one.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum Draws {
    /// τ, the noise seed (None: deterministic, posterior means) and the initial slots'
    /// seed (None: [`super::init_seed`]`(seed)`).
    Fixed {
        tau: f32,
        seed: Option<u32>,
        init: Option<u32>,
    },
    /// Words `base..base + Draws::len(iterations)`; `sampled`: Gumbel noise and posterior
    /// samples (the seeds are the table's), else deterministic. With `images` a batch's
    /// slot attention ([`GoldModel::record_slots`]): image i's words lie `images.stride`
    /// words after image i − 1's.
    Table {
        base: u32,
        sampled: bool,
        images: ImageWords,
    },
}

impl Draws {
    /// Words per forward of a model with `iterations` slot-attention iterations: (1/τ, the
    /// Gumbel seed) for each π softmax (the iterations', then the final one), then the
    /// seed of each Gaussian sample site of [`sample_seed`] (0 s_ext⁰, 1 γ⁰, 2 extrinsic
    /// posterior, 3 background posterior).
    pub fn len(iterations: usize) -> usize {
        Self::site_word(iterations, 4)
    }

    /// The word of sample site `site` within a forward's words.
    fn site_word(iterations: usize, site: usize) -> usize {
        2 * (iterations + 1) + site
    }

    /// The words of [`Draws::Fixed`] `{ tau, seed, init }` in the table's layout.
    pub fn words(tau: f32, seed: Option<u32>, init: Option<u32>, iterations: usize) -> Vec<u32> {
        let sd = seed.unwrap_or(0);
        let sd0 = init.unwrap_or_else(|| super::init_seed(seed));
        let mut w = vec![];
        for step in 0..=iterations {
            w.extend([(1.0 / tau).to_bits(), gumbel_seed(sd, step)]);
        }
        w.extend([
            sample_seed(sd0, 0),
            sample_seed(sd0, 1),
            sample_seed(sd, 2),
            sample_seed(sd, 3),
        ]);
        w
    }

    /// Whether the forward draws noise.
    pub fn sampled(&self) -> bool {
        match *self {
            Draws::Fixed { seed, .. } => seed.is_some(),
            Draws::Table { sampled, .. } => sampled,
        }
    }

    /// One image's words of the run-time table: words `base..`.
    pub fn table(base: u32, sampled: bool) -> Self {
        Draws::Table {
            base,
            sampled,
            images: ImageWords::ONE,
        }
    }

    /// The images whose slot attention these draws serve (one but for a batch's).
    pub fn images(&self) -> ImageWords {
        match *self {
            Draws::Table { images, .. } => images,
            Draws::Fixed { .. } => ImageWords::ONE,
        }
    }

    /// The `step`-th π softmax (0..iterations, then the final one).
    pub fn pi(&self, step: usize) -> SoftmaxMode {
        match *self {
            Draws::Fixed { tau, seed, .. } => SoftmaxMode::Softmax {
                tau,
                gumbel: seed.map(|sd| gumbel_seed(sd, step)),
            },
            Draws::Table {
                base,
                sampled,
                images,
            } => SoftmaxMode::SoftmaxAt {
                at: base + 2 * step as u32,
                gumbel: sampled,
                images,
            },
        }
    }

    /// The posterior sample of `rows` rows of d at site 2 (extrinsic) or 3 (background),
    /// over a batch's slot-major rows for a batch's draws.
    fn posterior(&self, cfg: &super::GoldConfig, rows: usize, d: usize, site: usize) -> Reparam {
        match *self {
            Draws::Fixed { seed, .. } => {
                Reparam::posterior(rows, d, sample_seed(seed.unwrap_or(0), site))
            }
            Draws::Table { base, images, .. } => Reparam::posterior(rows, d, 0)
                .at(base + Self::site_word(cfg.num_iterations, site) as u32)
                .image_rows(images),
        }
    }

    /// The initial slots' draw of width d at site 0 (s_ext⁰) or 1 (γ⁰).
    fn init(&self, cfg: &super::GoldConfig, d: usize, site: usize) -> Reparam {
        match *self {
            Draws::Fixed { seed, init, .. } => {
                let sd0 = init.unwrap_or_else(|| super::init_seed(seed));
                cfg.init_reparam(d, sample_seed(sd0, site))
            }
            Draws::Table { base, images, .. } => {
                let mut r = cfg
                    .init_reparam(d, 0)
                    .at(base + Self::site_word(cfg.num_iterations, site) as u32)
                    .images(images);
                r.rows *= images.count as usize;
                r
            }
        }
    }
}

/// One trainable tensor: the official state_dict name and shape, the device tensor (a row
/// block `row0..` of the official tensor for split linear weights) and its group.
#[derive(Clone, Debug)]
pub struct Param {
    pub name: String,
    pub shape: Vec<usize>,
    pub row0: usize,
    pub tensor: Tensor,
    /// `ocl_encoder` (encoder learning rate) or `ocl_decoder`.
    pub encoder: bool,
}

/// The model plus what training needs beyond inference: the positional projection as
/// parameters (inference folds it into a constant; absent without `enc_pos`).
pub struct GoldTrainable {
    pub model: GoldModel,
    pub enc_pos: Option<EncoderPos>,
}

/// The encoder's positional projection W_pos [F, 4], b [F] and the grid it projects, [4, N].
pub struct EncoderPos {
    pub weight: Tensor,
    pub bias: Tensor,
    pub grid: Tensor,
}

/// Gradients of every [`Param`], by device tensor name.
pub struct GoldGrads {
    pub by_name: BTreeMap<String, Tensor>,
}

impl GoldGrads {
    fn of(&self, t: &Tensor) -> Result<Tensor> {
        self.by_name
            .get(&t.name)
            .cloned()
            .ok_or_else(|| Error::Invalid(format!("GOLD gradients: no gradient for `{}`", t.name)))
    }

    fn linear(&self, l: &Linear) -> Result<LinearGrads> {
        LinearGrads::of(l, |t| self.of(t))
    }

    /// Appends zero fills of every gradient.
    pub fn zero(&self, rec: &mut Recording) {
        for t in self.by_name.values() {
            rec.fill(&t.buf, 0);
        }
    }
}

/// The background slot's posterior rows [1, 2·bck] (its KL's) and latent [1, bck].
pub struct BackgroundActs {
    pub post: Tensor,
    pub s_bck: Tensor,
}

/// What a forward pass gives the loss, inference and the tools, and, when training, the
/// tape of its backward ([`GoldTrainable::backward`]); every other activation lives in
/// the tape, with the op that reads it.
pub struct TrainActs {
    /// Its temperature and noise.
    pub draws: Draws,
    /// The reconstruction target [N, F] (None: a `cached` model with the CNN run without
    /// its features, which inference allows and the loss refuses).
    pub target: Option<Tensor>,
    /// The slot attention's input features, [F, N]: the background encoder's input and an
    /// inference output (None when training frozen features without a background, which
    /// never read them).
    pub feat: Option<Tensor>,
    /// The background slot's (None: `background: false`).
    pub bck: Option<BackgroundActs>,
    /// The last iteration's attention [N, K].
    pub attn: Tensor,
    /// The object slots' identity logits γ [K−1, C]. In a lockstep batch step these four
    /// are the batch's ([`ObjectsOut`], [(K − 1) · B, ·]), whose KL terms the step forms
    /// once ([`GoldTrainable::backward_decoder`]).
    pub gamma: Tensor,
    pub s_int_f: Tensor,
    /// The extrinsic posterior rows [K−1, 2·ext] (its KL's).
    pub post_ext: Tensor,
    /// The extrinsic sample (posterior mean when deterministic), [K−1, ext].
    pub s_ext: Tensor,
    /// Background decoder output [N, F+1] (without a background, the constant
    /// [`GoldModel::bck_null`]).
    pub out_bck: Tensor,
    pub masks: Tensor,
    pub recon: Tensor,
    /// The backward of this forward (None: inference, or its backward already recorded).
    pub tape: std::cell::RefCell<Option<Tape>>,
}

impl TrainActs {
    /// The target, which the loss needs.
    pub fn target(&self) -> Result<&Tensor> {
        self.target.as_ref().ok_or_else(|| {
            Error::Invalid(
                "GOLD loss: the forward had no target (a `cached` model run without its features)"
                    .into(),
            )
        })
    }
}

/// Per-row KL values of a backward pass (unscaled), summed by [`LossParts::read`].
pub struct LossParts {
    pub kl_ext: Tensor,
    /// None without a background.
    pub kl_bck: Option<Tensor>,
    pub kl_gamma: Tensor,
}

/// The loss of one image, term by term.
#[derive(Clone, Copy, Debug, Default, PartialEq, serde::Serialize)]
pub struct LossBreakdown {
    pub rec: f64,
    pub kl_ext: f64,
    pub kl_bck: f64,
    pub kl_gamma: f64,
    pub reg: f64,
    pub total: f64,
}

impl LossBreakdown {
    pub fn new(rec: f64, kl: [f64; 3], reg: f64, lw: &LossWeights) -> Self {
        LossBreakdown {
            rec,
            kl_ext: kl[0],
            kl_bck: kl[1],
            kl_gamma: kl[2],
            reg,
            total: rec + lw.beta_kld as f64 * (kl[0] + kl[1] + kl[2]) + lw.beta_reg as f64 * reg,
        }
    }
}

impl LossParts {
    /// Reads the KL values and the reconstruction terms back (after the program ran).
    pub fn read(&self, ctx: &Context, acts: &TrainActs, lw: &LossWeights) -> Result<LossBreakdown> {
        let target = acts.target()?.download(ctx)?;
        let recon = acts.recon.download(ctx)?;
        let out_bck = match acts.bck {
            Some(_) => Some(acts.out_bck.download(ctx)?),
            None => None,
        };
        let kl_bck = match &self.kl_bck {
            Some(t) => Some(t.download(ctx)?),
            None => None,
        };
        Ok(LossBreakdown::of_values(
            &LossValues {
                target: &target,
                recon: &recon,
                out_bck: out_bck.as_deref(),
                kl: [
                    &self.kl_ext.download(ctx)?,
                    kl_bck.as_deref().unwrap_or(&[]),
                    &self.kl_gamma.download(ctx)?,
                ],
            },
            lw,
        ))
    }

    /// The tensors [`LossBreakdown::of_values`] reads, in the order of [`LossValues`]:
    /// the target, recon, the background output (with a background), the three KLs
    /// (kl_bck only with a background).
    pub fn tensors<'a>(&'a self, acts: &'a TrainActs) -> Result<Vec<&'a Tensor>> {
        let mut v = vec![acts.target()?, &acts.recon];
        if acts.bck.is_some() {
            v.push(&acts.out_bck);
        }
        v.push(&self.kl_ext);
        if let Some(t) = &self.kl_bck {
            v.push(t);
        }
        v.push(&self.kl_gamma);
        Ok(v)
    }
}

/// What one image's loss is computed from on the host: the target [N, F], F̂ [N, F], the
/// background decoder's output [N, F + 1] (None without a background) and the per-row
/// KL values (extrinsic, background (empty without one), identity).
pub struct LossValues<'a> {
    pub target: &'a [f32],
    pub recon: &'a [f32],
    pub out_bck: Option<&'a [f32]>,
    pub kl: [&'a [f32]; 3],
}

impl LossBreakdown {
    /// The loss of one image from its values.
    pub fn of_values(v: &LossValues, lw: &LossWeights) -> Self {
        let rec: f64 = v
            .recon
            .iter()
            .zip(v.target)
            .map(|(&a, &b)| (a as f64 - b as f64).powi(2))
            .sum();
        // The background decoder's own reconstruction; without a background there is no
        // decoder to pull (its constant output has no parameters), so no term.
        let reg: f64 = match v.out_bck {
            Some(out) => {
                // out_bck is [N, F + 1] and the target [N, F]: N = out − target.
                let n = out.len().saturating_sub(v.target.len());
                let f = v.target.len() / n.max(1);
                v.target
                    .iter()
                    .enumerate()
                    .map(|(i, &t)| (out[(i / f) * (f + 1) + i % f] as f64 - t as f64).powi(2))
                    .sum()
            }
            None => 0.0,
        };
        let sum = |x: &[f32]| -> f64 { x.iter().map(|&a| a as f64).sum() };
        LossBreakdown::new(rec, [sum(v.kl[0]), sum(v.kl[1]), sum(v.kl[2])], reg, lw)
    }
}

/// A batched wide layer of one image: the batch's product, the layer's gathered weight
/// gradient, the image's row ([`WideGrads`]).
pub(super) type Through<'w> = (&'w Product, &'w Rc<WideLayer>, usize);

/// Linear, ReLU, Linear; layer j through the batch's product `through[j]`.
pub(super) fn mlp2(
    g: &mut Graph,
    t: &mut Tape,
    name: &str,
    x: &Tensor,
    l: &[Linear; 2],
    through: [Option<Through>; 2],
) -> Result<Tensor> {
    let mut layer = |g: &mut Graph, j: usize, x: &Tensor, act: Act| {
        let label = format!("{name}.{}", 2 * j);
        match through[j] {
            Some(b) => t.linear_batched(g, &label, x, &l[j], act, b),
            None => t.linear(g, &label, x, &l[j], act),
        }
    };
    let h = layer(g, 0, x, Act::Relu)?;
    layer(g, 1, &h, Act::None)
}

/// One wide layer's inputs X [B, in] and pre-activation gradients D [B, out] over a batch,
/// and, for the decoder's, the batch's input gradients D W ([`Product`]).
pub struct WideLayer {
    layer: Linear,
    x: Tensor,
    d: Tensor,
    input_grad: Option<Product>,
}

/// A product of every image's row with a wide weight, made once for the batch: each image
/// puts its row into `x` (before a marker of the recording) and reads its result from `y`
/// (after it); [`WideGrads::assemble`] moves each image's commands between markers into
/// phases and puts the batched product between them.
pub struct Product {
    /// Forward y = act(x Wᵀ + b), or the input gradient y = x W.
    forward: Option<Act>,
    layer: Linear,
    x: Tensor,
    y: Tensor,
    /// Per image, the command index of its marker.
    marks: std::cell::RefCell<Vec<usize>>,
}

impl Product {
    fn new(
        g: &mut Graph,
        l: &Linear,
        forward: Option<Act>,
        batch: usize,
        name: &str,
    ) -> Result<Self> {
        let (xin, yout) = match forward {
            Some(_) => (l.in_features, l.out_features),
            None => (l.out_features, l.in_features),
        };
        let x = g.tensor(&format!("{name}.batch_in"), &[batch, xin])?;
        let y = g.tensor(&format!("{name}.batch_out"), &[batch, yout])?;
        g.rec.fill(&x.buf, 0);
        Ok(Product {
            forward,
            layer: l.clone(),
            x,
            y,
            marks: std::cell::RefCell::new(vec![]),
        })
    }

    /// Image `row`'s result for its row x [1, ·]: puts x, marks, and reads the row back.
    pub(super) fn through(
        &self,
        g: &mut Graph,
        row: usize,
        x: &Tensor,
        name: &str,
    ) -> Result<Tensor> {
        let n = self.x.cols();
        g.axpy(&format!("{name}.put"), n, 1.0, x, 0, &self.x, row * n)?;
        let y = g.tensor(name, &[1, self.y.cols()])?;
        self.mark_and_read(g, row, &y)?;
        Ok(y)
    }

    /// Marks image `row`'s place, then copies its result row into `y` (overwritten).
    pub(super) fn mark_and_read(&self, g: &mut Graph, row: usize, y: &Tensor) -> Result<()> {
        let mut marks = self.marks.borrow_mut();
        if marks.len() != row {
            return Err(Error::Invalid(format!(
                "GOLD batched product `{}`: image {row} after {} images",
                self.layer.name,
                marks.len()
            )));
        }
        marks.push(g.rec.cmds.len());
        let n = self.y.cols();
        g.rec.fill(&y.buf, 0);
        g.axpy(
            &format!("{}.get", self.layer.name),
            n,
            1.0,
            &self.y,
            row * n,
            y,
            0,
        )
    }

    /// Records the batched product.
    fn record(&self, g: &mut Graph) -> Result<()> {
        match self.forward {
            Some(act) => g.linear_into(&self.x, &self.layer, act, &self.y, false),
            None => {
                let (b, o, i) = (
                    self.x.rows(),
                    self.layer.out_features,
                    self.layer.in_features,
                );
                for (ci, (row0, w)) in self.layer.chunks.iter().enumerate() {
                    let mut s = GemmShape::dense(b, i, w.shape[0], false, false);
                    s.lda = o;
                    s.off_a = *row0;
                    s.accumulate = ci > 0;
                    g.gemm(
                        &s,
                        &self.x,
                        w,
                        None,
                        &self.y,
                        &format!("{}.dx_batch", self.layer.name),
                    )?;
                }
                Ok(())
            }
        }
    }
}

impl WideLayer {
    fn new(g: &mut Graph, l: &Linear, batch: usize) -> Result<Self> {
        let x = g.tensor(&format!("{}.batch_x", l.name), &[batch, l.in_features])?;
        let d = g.tensor(&format!("{}.batch_d", l.name), &[batch, l.out_features])?;
        g.rec.fill(&x.buf, 0);
        g.rec.fill(&d.buf, 0);
        Ok(WideLayer {
            layer: l.clone(),
            x,
            d,
            input_grad: None,
        })
    }

    /// Puts image `row`'s input x [1, in] and pre-activation gradient d [1, out].
    /// The batched product of the input gradient D W, for the decoder's layer.
    pub(super) fn input_grad(&self) -> Option<&Product> {
        self.input_grad.as_ref()
    }

    pub(super) fn put(&self, g: &mut Graph, row: usize, x: &Tensor, d: &Tensor) -> Result<()> {
        let (i, o) = (self.layer.in_features, self.layer.out_features);
        g.axpy(
            &format!("{}.batch_x", self.layer.name),
            i,
            1.0,
            x,
            0,
            &self.x,
            row * i,
        )?;
        g.axpy(
            &format!("{}.batch_d", self.layer.name),
            o,
            1.0,
            d,
            0,
            &self.d,
            row * o,
        )
    }

    /// dW += Dᵀ X, each row block of W from its columns of D.
    fn finish(&self, g: &mut Graph, grads: &GoldGrads) -> Result<()> {
        let lg = grads.linear(&self.layer)?;
        let (b, i, o) = (
            self.x.rows(),
            self.layer.in_features,
            self.layer.out_features,
        );
        for ((row0, w), gw) in self.layer.chunks.iter().zip(&lg.weight) {
            let mut s = GemmShape::dense(w.shape[0], i, b, true, false);
            s.lda = o;
            s.off_a = *row0;
            s.accumulate = true;
            g.gemm(
                &s,
                &self.d,
                &self.x,
                None,
                gw,
                &format!("{}.dW_batch", self.layer.name),
            )?;
        }
        Ok(())
    }
}

/// The weight gradients of the background slot's two wide layers, the encoder's first (F·N
/// inputs) and the decoder's last (N·(F+1) outputs), gathered over a batch. Per image each
/// is an outer product (k = 1) that reads and writes the whole gradient, tens of MB at the
/// bundled sizes; gathered, it is one GEMM of k = B per batch.
/// The same layers' per-image products are batched too ([`Product`]): the encoder's
/// first layer and the decoder's last forward, and the decoder's last input gradient (which
/// reads the rows the weight gradient gathers).
pub struct WideGrads {
    enc: Rc<WideLayer>,
    dec: Rc<WideLayer>,
    fwd_enc: Product,
    fwd_dec: Product,
    /// Per image, the command index where its forward starts.
    starts: std::cell::RefCell<Vec<usize>>,
}

impl WideGrads {
    /// The batch's gatherers (None without a background slot), zeroed where recorded.
    pub fn new(g: &mut Graph, model: &GoldTrainable, batch: usize) -> Result<Option<Self>> {
        let Some(b) = &model.model.bck else {
            return Ok(None);
        };
        let mut dec = WideLayer::new(g, &b.dec[1], batch)?;
        dec.input_grad = Some(Product {
            forward: None,
            layer: b.dec[1].clone(),
            // The rows the weight gradient gathers are the product's input.
            x: dec.d.clone(),
            y: g.tensor(
                "gold.decoder_bck.2.batch_dx",
                &[batch, b.dec[1].in_features],
            )?,
            marks: std::cell::RefCell::new(vec![]),
        });
        Ok(Some(WideGrads {
            enc: Rc::new(WideLayer::new(g, &b.enc[0], batch)?),
            fwd_enc: Product::new(g, &b.enc[0], Some(Act::Relu), batch, "gold.enc_bck.0")?,
            fwd_dec: Product::new(g, &b.dec[1], Some(Act::None), batch, "gold.decoder_bck.2")?,
            dec: Rc::new(dec),
            starts: std::cell::RefCell::new(vec![]),
        }))
    }

    /// Image `row`'s background encoder's first layer.
    pub(super) fn enc_first(&self, row: usize) -> Through<'_> {
        (&self.fwd_enc, &self.enc, row)
    }

    /// Image `row`'s background decoder's last layer.
    pub(super) fn dec_last(&self, row: usize) -> Through<'_> {
        (&self.fwd_dec, &self.dec, row)
    }

    /// Marks where image `row`'s commands start (before its forward).
    pub fn begin(&self, g: &Graph, row: usize) -> Result<()> {
        let mut starts = self.starts.borrow_mut();
        if starts.len() != row {
            return Err(Error::Invalid(format!(
                "GOLD batched step: image {row} begins after {} images",
                starts.len()
            )));
        }
        starts.push(g.rec.cmds.len());
        Ok(())
    }

    /// After every image's forward and backward: the batched products, the commands moved
    /// into phases ([`Self::assemble`]), then the gathered weight gradients.
    pub fn close(&self, g: &mut Graph, grads: &GoldGrads) -> Result<()> {
        self.assemble(g)?;
        self.enc.finish(g, grads)?;
        self.dec.finish(g, grads)
    }

    /// Records the batched products and moves the commands into phases. Each image's commands are cut at its markers (the
    /// encoder's product, the decoder's, the decoder's input gradient, in the order every
    /// image meets them); phase p runs every image's piece p, then product p. The images'
    /// pieces are independent (their gradients only add up), so the order is free.
    fn assemble(&self, g: &mut Graph) -> Result<()> {
        let products: Vec<&Product> = [&self.fwd_enc, &self.fwd_dec]
            .into_iter()
            .chain(self.dec.input_grad.as_ref())
            .collect();
        let starts = self.starts.borrow().clone();
        let images = starts.len();
        let end = g.rec.cmds.len();
        let marks: Vec<Vec<usize>> = products.iter().map(|p| p.marks.borrow().clone()).collect();
        if marks.iter().any(|m| m.len() != images) {
            return Err(Error::Invalid(
                "GOLD batched step: an image missed a batched product".into(),
            ));
        }
        // Per image, its cut points: start, the markers in recording order, its end.
        let mut cuts = vec![];
        for i in 0..images {
            let mut c: Vec<usize> = marks.iter().map(|m| m[i]).collect();
            c.sort_unstable();
            let stop = starts.get(i + 1).copied().unwrap_or(end);
            cuts.push((starts[i], c, stop));
        }
        // The products, in the order of the markers (the first image's).
        let mut order: Vec<usize> = (0..products.len()).collect();
        order.sort_by_key(|&p| marks[p].first().copied().unwrap_or(0));
        let mut batched = vec![];
        for &p in &order {
            let before = g.rec.cmds.len();
            products[p].record(g)?;
            batched.push(g.rec.cmds.split_off(before));
        }
        let cmds = std::mem::take(&mut g.rec.cmds);
        let first = starts.first().copied().unwrap_or(end);
        let mut out: Vec<crate::recording::Command> = cmds[..first].to_vec();
        for phase in 0..=products.len() {
            for (start, c, stop) in &cuts {
                let from = if phase == 0 { *start } else { c[phase - 1] };
                let to = c.get(phase).copied().unwrap_or(*stop);
                out.extend_from_slice(&cmds[from..to]);
            }
            if let Some(b) = batched.get(phase) {
                out.extend_from_slice(b);
            }
        }
        out.extend_from_slice(&cmds[end..]);
        g.rec.cmds = out;
        Ok(())
    }
}

impl GoldTrainable {
    /// Uploads f32 weights for training: the `patch` backbone (the training forward makes
    /// its target) or `cached` (the caller gives each view's cached features).
    pub fn upload(ctx: &Context, w: &GoldWeights) -> Result<Self> {
        let cfg = &w.config;
        if cfg.backbone == crate::gold::Backbone::DinoVitb8 {
            return Err(Error::Invalid(
                "GOLD config: backbone dino-vitb8 cannot be trained here: cache its features in the scenes (`sago-gold features`) and train backbone `cached`"
                    .into(),
            ));
        }
        if cfg.backbone == crate::gold::Backbone::Patch && cfg.feat != 48 {
            return Err(Error::Invalid(format!(
                "GOLD config: feat = {} but training reconstructs 4×4 RGB patches (48 features)",
                cfg.feat
            )));
        }
        let mut model = GoldModel::upload(ctx, w, DType::F32)?;
        let grid = cfg.grid()?;
        let f = cfg.feat;
        // Inference folds the positional projection into a constant; training learns it.
        let mut t = |name: String, shape: &[usize]| -> Result<Tensor> {
            let t = upload(ctx, &name, shape, w.get(&name), DType::F32)?;
            model.by_name.insert(name, vec![(0, t.clone())]);
            Ok(t)
        };
        let enc_pos = if cfg.uses_enc_pos() {
            Some(EncoderPos {
                weight: t(format!("{ENC}.pos.projection.weight"), &[f, 4])?,
                bias: t(format!("{ENC}.pos.projection.bias"), &[f])?,
                grid: upload(
                    ctx,
                    "gold.train.grid",
                    &[4, grid * grid],
                    &position_grid(grid),
                    DType::F32,
                )?,
            })
        } else {
            None
        };
        Ok(GoldTrainable { model, enc_pos })
    }

    /// Every trainable tensor, in the parameter table's order
    /// ([`super::GoldConfig::param_table`]): its official name, shape and group, and the
    /// device tensor of each row block. A table row the upload left without a tensor is an
    /// error naming it.
    pub fn params(&self) -> Result<Vec<Param>> {
        let mut out = vec![];
        for spec in self.model.config.param_table()? {
            let blocks = self.model.by_name.get(&spec.name).ok_or_else(|| {
                Error::Invalid(format!(
                    "GOLD parameters: `{}` {:?} of the parameter table has no device tensor",
                    spec.name, spec.shape
                ))
            })?;
            for (row0, t) in blocks {
                out.push(Param {
                    name: spec.name.clone(),
                    shape: spec.shape.clone(),
                    row0: *row0,
                    tensor: t.clone(),
                    encoder: spec.group == super::ParamGroup::Encoder,
                });
            }
        }
        Ok(out)
    }

    /// A gradient tensor for every parameter.
    pub fn grads(&self, ctx: &Context) -> Result<GoldGrads> {
        let g = Graph::new(ctx)?;
        let mut by_name = BTreeMap::new();
        // The keys' and values' weights are views of one: so are their gradients.
        let kv = &self.model.kv.weight;
        let dkv = g.tensor(&format!("grad.{}", kv.name), &kv.shape)?;
        for p in self.params()? {
            let t = match p.tensor.buf.key().0 == kv.buf.key().0 {
                true => Tensor {
                    name: format!("grad.{}", p.tensor.name),
                    buf: dkv.buf.view(p.tensor.buf.offset(), p.tensor.buf.size())?,
                    shape: p.tensor.shape.clone(),
                    dtype: DType::F32,
                },
                false => g.tensor(&format!("grad.{}", p.tensor.name), &p.tensor.shape)?,
            };
            by_name.insert(p.tensor.name.clone(), t);
        }
        by_name.insert(kv.name.clone(), dkv);
        Ok(GoldGrads { by_name })
    }

    /// What a training tape differentiates: the parameters, and the keys' and values'
    /// weight they are views of ([`super::KeyValues`], whose gradient [`Self::grads`]
    /// holds under its name; the optimiser steps the views).
    pub fn tape_params(&self) -> Result<Vec<Param>> {
        let mut p = self.params()?;
        let kv = &self.model.kv.weight;
        p.push(Param {
            name: kv.name.clone(),
            shape: kv.shape.clone(),
            row0: 0,
            tensor: kv.clone(),
            encoder: true,
        });
        Ok(p)
    }

    /// Records the training forward of one image [1, 3, H, W] at temperature τ, Gumbel
    /// noise from `seed` (None: deterministic).
    pub fn forward(
        &self,
        g: &mut Graph,
        image: &Tensor,
        tau: f32,
        seed: Option<u32>,
    ) -> Result<TrainActs> {
        self.forward_init(g, image, tau, seed, None)
    }

    /// [`Self::forward`] with the initial slots drawn from `init` instead of
    /// [`super::init_seed`]`(seed)`: a deterministic forward (no Gumbel noise, posterior
    /// means) whose object slots still start from a fresh draw.
    pub fn forward_init(
        &self,
        g: &mut Graph,
        image: &Tensor,
        tau: f32,
        seed: Option<u32>,
        init: Option<u32>,
    ) -> Result<TrainActs> {
        self.forward_target(g, image, None, tau, seed, init)
    }

    /// [`Self::forward_init`] with the reconstruction target given, [N, F]: the view's
    /// cached features, which backbone `cached` needs and `patch` refuses (it makes its own).
    pub fn forward_target(
        &self,
        g: &mut Graph,
        image: &Tensor,
        target: Option<&Tensor>,
        tau: f32,
        seed: Option<u32>,
        init: Option<u32>,
    ) -> Result<TrainActs> {
        let draws = Draws::Fixed { tau, seed, init };
        self.forward_batched(g, image, target, draws, None)
    }

    /// [`Self::forward_target`] with its temperature and noise from `draws`, as image
    /// `batch.row` of a recorded batch step ([`BatchRow`]).
    pub fn forward_batched(
        &self,
        g: &mut Graph,
        image: &Tensor,
        target: Option<&Tensor>,
        draws: Draws,
        batch: Option<&BatchRow>,
    ) -> Result<TrainActs> {
        if self.model.config.backbone == crate::gold::Backbone::Cached && target.is_none() {
            return Err(Error::Invalid(
                "GOLD training forward: backbone `cached` needs the view's cached features as the target".into(),
            ));
        }
        let mut tape = Tape::training(&self.tape_params()?);
        let (mut wide, mut inputs) = (None, None);
        if let Some(b) = batch {
            tape = tape.batched(b.weights.clone());
            wide = b.wide.map(|w| (w, b.row));
            if let Some((x, dx)) = &b.inputs {
                tape = tape.with_inputs(&[(&x.kv, &dx.kv), (&x.protos_hat, &dx.protos_hat)]);
                inputs = Some(x);
            }
        }
        self.model.record(
            g,
            image,
            target,
            self.enc_pos.as_ref(),
            draws,
            wide,
            inputs,
            tape,
        )
    }
}

/// Image `row` of a recorded batch step, and what the step shares among its images.
pub struct BatchRow<'a> {
    pub row: usize,
    /// The background's wide layers' products ([`WideGrads`]).
    pub wide: Option<&'a WideGrads>,
    /// Where the small layers leave their parameter gradients ([`BatchWeights`]).
    pub weights: &'a Rc<BatchWeights>,
    /// The slot attention's inputs, recorded once for the whole batch: this image's
    /// values, and where its backward adds their gradients.
    pub inputs: Option<(SlotInputs, SlotInputs)>,
}

/// One image's rows before the slot attention ([`GoldModel::record_prefix`]).
pub(super) struct Prefix {
    pub target: Option<Tensor>,
    pub feat: Option<Tensor>,
    /// The background encoder's output (None without a background).
    pub enc_bck: Option<Tensor>,
    /// The background slot's query [1, slot] (zero without a background).
    pub bck_q: Tensor,
    /// Keys and values [N, width] ([`super::KeyValues`]).
    pub kv: Tensor,
}

/// The slot attention's results over a batch of `images` ([`GoldModel::record_slots`]):
/// the last logits [K · B, C] and extrinsic states [K · B, ext], slot-major (row j · B + b
/// is image b's slot j), and the last attention and its weights [B · N, K], image-major.
pub(super) struct SlotsOut {
    pub logits: Tensor,
    pub s_ext: Tensor,
    pub attn: Tensor,
    pub w: Tensor,
    pub images: usize,
}

/// The object slots' latents over a batch of `images` ([`GoldModel::record_objects`]),
/// slot-major: row j · B + b is image b's object slot j + 1.
pub(super) struct ObjectsOut {
    /// The identity logits γ [(K − 1) · B, C].
    pub gamma: Tensor,
    pub s_int_f: Tensor,
    /// The extrinsic posterior rows [(K − 1) · B, 2 · ext] and their sample.
    pub post_ext: Tensor,
    pub s_ext: Tensor,
    /// The decoder's slot projection [(K − 1) · B, D].
    pub zp: Tensor,
    pub images: usize,
}

/// The slot attention's inputs: keys and values of the tokens [N, width] (one product,
/// [`super::KeyValues`]), and the projected prototypes [C, int] (the same for every
/// image).
#[derive(Clone, Debug)]
pub struct SlotInputs {
    pub kv: Tensor,
    pub protos_hat: Tensor,
}

impl GoldModel {
    /// The one GOLD forward, which inference ([`GoldModel::forward`]) and training
    /// ([`GoldTrainable::forward_target`]) both record: one image [1, 3, H, W] with its
    /// temperature and noise from `draws`. `given` is the frozen backbone's features
    /// [N, F] (`cached`, `dino-vitb8`): the target and, without the CNN, the slot input;
    /// None for `patch`, which makes its target from the image, or for a `cached` model
    /// with the CNN, which then has no target. With `enc_pos` the positional embedding is
    /// projected from its parameters (training), else the constant table of the upload is
    /// added. `wide` batches the background's wide layers as image `row` of a step
    /// ([`WideGrads`]); `inputs`, the slot attention's, recorded once for a batch. Each op
    /// goes through `tape`, which keeps its backward when training ([`Tape::training`])
    /// and nothing for inference ([`Tape::off`]). The four stages are the ones a batch
    /// step records in lockstep ([`Self::record_prefix`] per image, [`Self::record_slots`]
    /// and [`Self::record_objects`] over the batch, [`Self::record_rest`] per image); here
    /// each runs for one image.
    #[allow(clippy::too_many_arguments)]
    pub fn record(
        &self,
        g: &mut Graph,
        image: &Tensor,
        given: Option<&Tensor>,
        enc_pos: Option<&EncoderPos>,
        draws: Draws,
        wide: Option<(&WideGrads, usize)>,
        inputs: Option<&SlotInputs>,
        mut tape: Tape,
    ) -> Result<TrainActs> {
        let t = &mut tape;
        let pre = self.record_prefix(g, t, image, given, enc_pos, wide, inputs)?;
        let protos_hat = match inputs {
            Some(x) => x.protos_hat.clone(),
            None => self.record_protos(g, t)?,
        };
        let so = self.record_slots(g, t, &pre.kv, &pre.bck_q, &protos_hat, draws)?;
        let objs = self.record_objects(g, t, &so, draws)?;
        self.record_rest(g, pre, &objs, (Some(0), &so.attn, &so.w), draws, wide, tape)
    }

    /// One image's rows before the slot attention: the target, the slot input's keys and
    /// values (or `inputs`' given ones), and the background's encoding and query (a zero
    /// query without a background).
    #[allow(clippy::too_many_arguments)]
    pub(super) fn record_prefix(
        &self,
        g: &mut Graph,
        t: &mut Tape,
        image: &Tensor,
        given: Option<&Tensor>,
        enc_pos: Option<&EncoderPos>,
        wide: Option<(&WideGrads, usize)>,
        inputs: Option<&SlotInputs>,
    ) -> Result<Prefix> {
        let m = self;
        let cfg = &m.config;
        let slot = cfg.slot_size();
        let grid = cfg.grid()?;
        let n = grid * grid;
        let f = cfg.feat;
        if image.shape.len() != 4 || image.shape[0] != 1 || image.shape[1] != 3 {
            return Err(Error::Invalid(format!(
                "GOLD forward: image `{}` {:?} should be [1, 3, H, W]",
                image.name, image.shape
            )));
        }
        if cfg.num_iterations == 0 {
            return Err(Error::Invalid("GOLD config: num_iterations is 0".into()));
        }
        let target = match (cfg.backbone, given) {
            (crate::gold::Backbone::Patch, None) => Some(crate::gold::patch_target(
                g,
                image,
                grid,
                m.target_pool.as_ref(),
            )?),
            (crate::gold::Backbone::Patch, Some(_)) => {
                return Err(Error::Invalid(
                    "GOLD forward: backbone `patch` makes its own target; none may be given".into(),
                ))
            }
            (_, Some(t)) if t.shape != [n, f] => {
                return Err(Error::Invalid(format!(
                "GOLD forward: features `{}` {:?} should be [{n}, {f}] (the grid's cells × feat)",
                t.name, t.shape
            )))
            }
            (_, Some(t)) => Some(t.clone()),
            (_, None) if !cfg.uses_cnn() => {
                return Err(Error::Invalid(
                    "GOLD forward: the slot input is the backbone's features, and none were given"
                        .into(),
                ))
            }
            (_, None) => None,
        };

        let (feat, tokens) = match &target {
            // The frozen features, [N, F], are the slot input; [F, N] for the background
            // encoder's [C, H, W] flattening.
            Some(tg) if !cfg.uses_cnn() => {
                let feat = match m.bck.is_some() || !t.is_training() {
                    true => Some(t.transpose(g, "gold.feat", tg)?),
                    false => None,
                };
                (feat, tg.clone())
            }
            _ => {
                let s = cfg.image_size;
                let mut x = g.resize("gold.image", image, s, s)?;
                for (i, conv) in m.cnn.iter().enumerate() {
                    let act = if i < CNN_RELU { Act::Relu } else { Act::None };
                    x = t.conv2d(g, &format!("gold.cnn.{i}"), &x, conv, act)?;
                }
                // Positional embedding W_pos · grid + b, [F, N].
                let x = x.reshape(&[f, n])?;
                let feat = match (enc_pos, &m.pos) {
                    (Some(ep), _) if cfg.uses_enc_pos() => {
                        let mut ps = GemmShape::dense(f, n, 4, false, false);
                        ps.bias = Some(BiasAxis::Rows);
                        let pos = t.gemm_new(
                            g,
                            &ps,
                            &ep.weight,
                            &ep.grid,
                            Some(&ep.bias),
                            &[f, n],
                            "gold.pos",
                        )?;
                        t.add(g, "gold.feat", &x, &pos)?
                    }
                    (None, Some(table)) => t.add(g, "gold.feat", &x, table)?,
                    _ => x,
                };
                let tokens = t.transpose(g, "gold.tokens", &feat)?;
                (Some(feat), tokens)
            }
        };
        // Background: flatten in PyTorch's [C, H, W] order; the wide first layer from the
        // batch's product.
        let (enc_bck, bck_q) = match &m.bck {
            Some(b) => {
                let feat = feat.as_ref().ok_or_else(|| {
                    Error::Invalid("GOLD forward: the background encoder has no input".into())
                })?;
                let flat = feat.reshape(&[1, f * n])?;
                let through = [wide.map(|(w, row)| w.enc_first(row)), None];
                let enc = mlp2(g, t, "gold.enc_bck", &flat, &b.enc, through)?;
                let q = t.linear(g, "gold.bck_proj", &enc, &b.proj, Act::None)?;
                (Some(enc), q)
            }
            None => {
                let q = g.tensor("gold.bck_q", &[1, slot])?;
                g.rec.fill(&q.buf, 0);
                (None, q)
            }
        };
        let kv = match inputs {
            Some(x) if x.kv.shape == [n, m.kv.width()] => x.kv.clone(),
            Some(x) => {
                return Err(Error::Invalid(format!(
                    "GOLD forward: given keys and values {:?} should be [{n}, {}]",
                    x.kv.shape,
                    m.kv.width()
                )))
            }
            None => m.record_tokens(g, t, &tokens)?,
        };
        Ok(Prefix {
            target,
            feat,
            enc_bck,
            bck_q,
            kv,
        })
    }

    /// The projected prototypes [C, int] (the same for every image).
    pub(super) fn record_protos(&self, g: &mut Graph, t: &mut Tape) -> Result<Tensor> {
        let pn = t.layer_norm(g, "gold.sa.norm_protos", &self.protos, &self.norm_protos)?;
        t.linear(g, "gold.sa.protos_hat", &pn.y, &self.project_p, Act::None)
    }

    /// The slot attention over a batch of B = `draws.images()` images at once: keys and
    /// values [B · N, width] (image-major), the background queries [B, slot] (zero without
    /// a background), the prototypes. The slots are laid out slot-major, [K · B, ·] with
    /// row j · B + b image b's slot j: slot 0 of every image is one block of rows, so the
    /// slot assembly is three copies whatever B, and each image's rows of a per-image
    /// product are a fixed stride apart. Every slot-wise op is one dispatch over the
    /// batch's rows; the attention's two products are batched GEMMs (one per image in a
    /// single dispatch), and each image draws its own noise ([`crate::nn::ImageWords`]).
    /// With B = 1 this is one image's slot attention.
    #[allow(clippy::too_many_arguments)]
    pub(super) fn record_slots(
        &self,
        g: &mut Graph,
        t: &mut Tape,
        kv: &Tensor,
        bck_q: &Tensor,
        protos_hat: &Tensor,
        draws: Draws,
    ) -> Result<SlotsOut> {
        let m = self;
        let cfg = &m.config;
        let (k, c, int, ext, slot) = cfg.slot_dims();
        let n = cfg.patches()?;
        let b = draws.images().count as usize;
        let (width, v0) = (m.kv.width(), m.kv.v0);
        if kv.shape != [b * n, width] || bck_q.shape != [b, slot] {
            return Err(Error::Invalid(format!(
                "GOLD slot attention over {b} images: keys and values {:?} and background queries {:?} should be [{}, {width}] and [{b}, {slot}]",
                kv.shape, bck_q.shape, b * n
            )));
        }
        let rows = k * b;
        // The initial slots are always drawn (see `init_seed`).
        let ext0 = t.reparam(
            g,
            "gold.sa.ext0",
            &m.ext_mu,
            &m.ext_log_sigma,
            draws.init(cfg, ext, 0),
        )?;
        let logits0 = t.reparam(
            g,
            "gold.sa.logits0",
            &m.int_mu,
            &m.int_log_sigma,
            draws.init(cfg, c, 1),
        )?;
        let (mut s_ext, mut logits) = (ext0.clone(), logits0.clone());
        let mut last_attn = None;
        let iterations = cfg.num_iterations;
        for it in 0..iterations {
            let last = it + 1 == iterations;
            // Bi-level: the earlier iterations are not differentiated, and the last one's
            // inputs stand for the initial slots (straight through).
            if cfg.bilevel && !last {
                t.detach();
            } else if cfg.bilevel && it > 0 {
                t.attach();
                t.straight(&logits0, &logits, "gold.sa.logits0");
                t.straight(&ext0, &s_ext, "gold.sa.ext0");
            }
            let p = |s: &str| format!("gold.sa.{it}.{s}");
            let pi = t.softmax(g, &p("pi"), &logits, 1, draws.pi(it))?;
            let s_int = t.gemm_new(
                g,
                &GemmShape::dense(rows, int, c, false, false),
                &pi,
                protos_hat,
                None,
                &[rows, int],
                &p("s_int"),
            )?;
            // Slot 0 (rows 0..B) is the background query, the object slots the
            // intrinsic and extrinsic states side by side.
            let slots = g.tensor(&p("slots"), &[rows, slot])?;
            t.copy(
                g,
                &p("slots.bck"),
                (bck_q, Gather::identity(), 1.0),
                b * slot,
                &slots,
                Scatter::contiguous(0),
            )?;
            t.copy(
                g,
                &p("slots.int"),
                (&s_int, Gather::offset(b * int), 1.0),
                (rows - b) * int,
                &slots,
                Scatter::columns(int, slot, b * slot),
            )?;
            t.copy(
                g,
                &p("slots.ext"),
                (&s_ext, Gather::offset(b * ext), 1.0),
                (rows - b) * ext,
                &slots,
                Scatter::columns(ext, slot, b * slot + int),
            )?;
            let q = t.linear(g, &p("q"), &slots, &m.project_q, Act::None)?;
            // k qᵀ / √slot per image: image b's queries are rows b, B + b, ..., so B · slot
            // apart and slot from the next image's.
            let mut ls = GemmShape::dense(n, k, slot, false, true);
            ls.alpha = 1.0 / (slot as f32).sqrt();
            ls.batch = b;
            (ls.lda, ls.ldb) = (width, b * slot);
            (ls.stride_a, ls.stride_b, ls.stride_c) = (n * width, slot, n * k);
            let a_logits = t.gemm_new(g, &ls, kv, &q, None, &[b * n, k], &p("attn_logits"))?;
            let unit = SoftmaxMode::Softmax {
                tau: 1.0,
                gumbel: None,
            };
            let a = t.softmax(g, &p("attn"), &a_logits, 1, unit)?;
            // Each image's attention normalised over its own tokens.
            let w = t.softmax(
                g,
                &p("attn_w"),
                &a.reshape(&[b, n, k])?,
                1,
                SoftmaxMode::Normalize { eps: 1e-8 },
            )?;
            let w = w.reshape(&[b * n, k])?;
            let mut us = GemmShape::dense(k, slot, n, true, false);
            us.batch = b;
            (us.ldb, us.off_b, us.ldc) = (width, v0, b * slot);
            (us.stride_a, us.stride_b, us.stride_c) = (n * k, n * width, slot);
            let upd = t.gemm_new(g, &us, &w, kv, None, &[rows, slot], &p("updates"))?;
            let u_int = t.columns(g, &p("u_int"), &upd, 0, int)?;
            let u_ext = t.columns(g, &p("u_ext"), &upd, int, ext)?;
            s_ext = Stream::ext(m).forward(g, t, &p, &u_ext, &s_ext, last)?;
            let h = Stream::int(m).forward(g, t, &p, &u_int, &s_int, last)?;
            let mut sh = GemmShape::dense(rows, c, int, false, true);
            sh.alpha = 1.0 / (int as f32).sqrt();
            logits = t.gemm_new(g, &sh, &h, protos_hat, None, &[rows, c], &p("logits"))?;
            last_attn = Some((a, w));
        }
        t.attach();
        let (attn, w) =
            last_attn.ok_or_else(|| Error::Invalid("GOLD config: num_iterations is 0".into()))?;
        Ok(SlotsOut {
            logits,
            s_ext,
            attn,
            w,
            images: b,
        })
    }

    /// The object slots' latents after the slot attention, over `so`'s batch and
    /// slot-major as it is ([(K − 1) · B, ·], row j · B + b image b's object slot j + 1):
    /// the identity logits γ, their code mixture, the extrinsic posterior and its sample,
    /// and the decoder's slot projection. Every op is one dispatch over the batch's
    /// objects; `draws` are the batch's.
    pub(super) fn record_objects(
        &self,
        g: &mut Graph,
        t: &mut Tape,
        so: &SlotsOut,
        draws: Draws,
    ) -> Result<ObjectsOut> {
        let m = self;
        let cfg = &m.config;
        let (k, c, int, ext, slot) = cfg.slot_dims();
        let bs = so.images;
        let rows = (k - 1) * bs;
        // The object slots are rows B.. of the slot-major [K · B, ·].
        let gamma = g.tensor("gold.logits", &[rows, c])?;
        t.copy(
            g,
            "gold.logits",
            (&so.logits, Gather::offset(bs * c), 1.0),
            rows * c,
            &gamma,
            Scatter::contiguous(0),
        )?;
        let pi_f = t.softmax(g, "gold.pi", &gamma, 1, draws.pi(cfg.num_iterations))?;
        let s_int_f = t.gemm_new(
            g,
            &GemmShape::dense(rows, int, c, false, false),
            &pi_f,
            &m.protos,
            None,
            &[rows, int],
            "gold.s_int",
        )?;
        let ext_obj = g.tensor("gold.ext_obj", &[rows, ext])?;
        t.copy(
            g,
            "gold.ext_obj",
            (&so.s_ext, Gather::offset(bs * ext), 1.0),
            rows * ext,
            &ext_obj,
            Scatter::contiguous(0),
        )?;
        let post_ext = mlp2(g, t, "gold.enc_ext", &ext_obj, &m.enc_ext, [None, None])?;
        let s_ext = match draws.sampled() {
            true => t.reparam(
                g,
                "gold.s_ext",
                &post_ext,
                &post_ext,
                draws.posterior(cfg, rows, ext, 2),
            )?,
            false => t.columns(g, "gold.s_ext", &post_ext, 0, ext)?,
        };
        let z = g.tensor("gold.z", &[rows, slot])?;
        t.copy(
            g,
            "gold.z.int",
            (&s_int_f, Gather::identity(), 1.0),
            rows * int,
            &z,
            Scatter::columns(int, slot, 0),
        )?;
        t.copy(
            g,
            "gold.z.ext",
            (&s_ext, Gather::identity(), 1.0),
            rows * ext,
            &z,
            Scatter::columns(ext, slot, int),
        )?;
        let zp = t.linear(g, "gold.slot_proj", &z, &m.slot_proj, Act::None)?;
        Ok(ObjectsOut {
            gamma,
            s_int_f,
            post_ext,
            s_ext,
            zp,
            images: bs,
        })
    }

    /// One image's rest of the forward: image `Some(b)` of `objs`' batch, with its last
    /// attention and attention weights [N, K] (`so`'s rows of them, or views), its own
    /// `draws`, its [`Self::record_prefix`]: the background's latent, and the decoder.
    /// `None`: the decoder of the whole batch at once (no background), from the batch's
    /// attention and weights [B · N, K] and a prefix whose target is the stacked
    /// [B · N, F]; F̂ and the masks come out over the B · N pixels, image-major.
    #[allow(clippy::too_many_arguments)]
    pub(super) fn record_rest(
        &self,
        g: &mut Graph,
        pre: Prefix,
        objs: &ObjectsOut,
        (image, attn, last_w): (Option<usize>, &Tensor, &Tensor),
        draws: Draws,
        wide: Option<(&WideGrads, usize)>,
        mut tape: Tape,
    ) -> Result<TrainActs> {
        let t = &mut tape;
        let m = self;
        let cfg = &m.config;
        let k = cfg.num_slots;
        let f = cfg.feat;
        let Prefix {
            target,
            feat,
            enc_bck,
            ..
        } = pre;
        let (bs, ko) = (objs.images, k - 1);
        if bs > 1 && m.bck.is_some() {
            return Err(Error::Invalid(
                "GOLD forward: a batch's object slots with a background slot (whose latent is per image)".into(),
            ));
        }
        // One image's decoder (image b of the batch), or the whole batch's at once: its
        // slots slot-major as they come, [(K − 1) · B] slots of N patches, so the masks'
        // softmax, mixtures and sums run over B · N pixels, image-major like the stacked
        // targets.
        let (images, n) = match image {
            Some(_) => (1, cfg.patches()?),
            None => (bs, bs * cfg.patches()?),
        };
        let cells = cfg.patches()?;
        let zp = match (image, bs) {
            (None, _) | (_, 1) => objs.zp.clone(),
            (Some(b), _) => {
                let d = objs.zp.cols();
                let zp = g.tensor("gold.slot_proj.image", &[ko, d])?;
                let rows_of = Gather {
                    div: d,
                    stride: bs * d,
                    modulo: d,
                    mstride: 1,
                    off: b * d,
                };
                t.copy(
                    g,
                    "gold.slot_proj.image",
                    (&objs.zp, rows_of, 1.0),
                    ko * d,
                    &zp,
                    Scatter::contiguous(0),
                )?;
                zp
            }
        };
        // The background latent: posterior MLP, sample or mean.
        let bck = match (&m.bck, enc_bck) {
            (Some(b), Some(enc)) => {
                let post = mlp2(g, t, "gold.bck2lat", &enc, &b.to_lat, [None, None])?;
                let s_bck = match draws.sampled() {
                    true => t.reparam(
                        g,
                        "gold.s_bck",
                        &post,
                        &post,
                        draws.posterior(cfg, 1, cfg.bck_size, 3),
                    )?,
                    false => t.columns(g, "gold.s_bck", &post, 0, cfg.bck_size)?,
                };
                Some((b, BackgroundActs { post, s_bck }))
            }
            _ => None,
        };
        let dec_in = super::decoder_input(g, t, &m.dec_pos, &zp, last_w, (ko, cells, f, images))?;
        let layers = m.decoder_obj.len();
        let act_of = |i: usize| if i + 1 < layers { Act::Relu } else { Act::None };
        let first = m.decoder_obj.first().ok_or_else(|| {
            Error::Invalid("GOLD config: the object decoder has no layers".into())
        })?;
        let mut hcur = super::decoder_first_layer(g, t, &dec_in, first, act_of(0))?;
        for (i, l) in m.decoder_obj.iter().enumerate().take(layers - 1).skip(1) {
            hcur = t.linear(
                g,
                &format!("gold.decoder_obj.{}", 2 * i),
                &hcur,
                l,
                act_of(i),
            )?;
        }
        let (bck, out_bck) = match (bck, &m.bck_null) {
            (Some((b, acts)), _) => {
                // The wide last layer from the batch's product.
                let through = [None, wide.map(|(w, row)| w.dec_last(row))];
                let y = mlp2(g, t, "gold.decoder_bck", &acts.s_bck, &b.dec, through)?;
                (Some(acts), y.reshape(&[n, f + 1])?)
            }
            (None, Some(null)) => (None, null.clone()),
            (None, None) => {
                return Err(Error::Invalid(
                    "GOLD forward: the model has neither a background nor its null output".into(),
                ))
            }
        };
        let alpha = g.tensor("gold.alpha", &[k, n])?;
        // Slot 0's alpha column, the same cells for every image of the batch.
        let alpha_of = Gather {
            modulo: cells,
            mstride: f + 1,
            off: f,
            ..Gather::identity()
        };
        t.copy(
            g,
            "gold.alpha.bck",
            (&out_bck, alpha_of, 1.0),
            n,
            &alpha,
            Scatter::contiguous(0),
        )?;
        let out = OutputLayer::of(&m.decoder_obj[layers - 1], f)?;
        out.alpha(g, t, &hcur, &alpha, n)?;
        let unit = SoftmaxMode::Softmax {
            tau: 1.0,
            gumbel: None,
        };
        let masks = t.softmax(g, "gold.masks", &alpha, 0, unit)?;
        let recon = out.reconstruct(g, t, &hcur, &masks, (ko, n))?;
        // Without a background slot 0 draws nothing (its features are 0).
        if bck.is_some() {
            let sb = recon_shape(1, n, f, 0);
            t.mix(g, "gold.recon.bck", &sb, &masks, &out_bck, &recon, true)?;
        }
        let tape = tape.is_training().then_some(tape);
        Ok(TrainActs {
            draws,
            target,
            feat,
            bck,
            attn: attn.clone(),
            gamma: objs.gamma.clone(),
            s_int_f: objs.s_int_f.clone(),
            post_ext: objs.post_ext.clone(),
            s_ext: objs.s_ext.clone(),
            out_bck,
            masks,
            recon,
            tape: std::cell::RefCell::new(tape),
        })
    }

    /// The slot attention's inputs from tokens [R, F] (one image's N rows, or a batch's
    /// B · N stacked: every op here is row-wise) and the prototypes.
    pub(super) fn record_slot_inputs(
        &self,
        g: &mut Graph,
        t: &mut Tape,
        tokens: &Tensor,
    ) -> Result<SlotInputs> {
        let kv = self.record_tokens(g, t, tokens)?;
        let protos_hat = self.record_protos(g, t)?;
        Ok(SlotInputs { kv, protos_hat })
    }

    /// The keys and values of tokens [R, F]: one product with [`super::KeyValues`],
    /// [R, width], keys in columns 0..slot and values from column v0.
    fn record_tokens(&self, g: &mut Graph, t: &mut Tape, tokens: &Tensor) -> Result<Tensor> {
        let m = self;
        let ln0 = t.layer_norm(g, "gold.layer_norm", tokens, &m.layer_norm)?;
        let emb = mlp2(g, t, "gold.mlp", &ln0.y, &m.mlp, [None, None])?;
        let inputs = t.layer_norm(g, "gold.sa.norm_inputs", &emb, &m.norm_inputs)?;
        let (r, w) = (inputs.y.rows(), m.kv.width());
        let s = GemmShape::dense(r, w, m.config.feat, false, true);
        t.gemm_new(g, &s, &inputs.y, &m.kv.weight, None, &[r, w], "gold.sa.kv")
    }
}

impl GoldTrainable {
    /// Records the loss head and the backward pass of `acts` (its tape, run in reverse),
    /// adding scale · ∂L/∂θ to `grads` (scale = 1/batch for a mini-batch mean). A forward's
    /// backward is recorded once.
    pub fn backward(
        &self,
        g: &mut Graph,
        acts: &TrainActs,
        grads: &GoldGrads,
        lw: &LossWeights,
        scale: f32,
    ) -> Result<LossParts> {
        let ko = self.model.config.num_slots - 1;
        if acts.gamma.rows() != ko {
            return Err(Error::Invalid(format!(
                "GOLD backward: {} object slots where one image has {ko} (a batch's, whose KL terms its step forms)",
                acts.gamma.rows()
            )));
        }
        let (kl, kl_bck) = self.backward_terms(g, acts, grads, lw, scale, true)?;
        let (kl_ext, kl_gamma) =
            kl.ok_or_else(|| Error::Invalid("GOLD backward: no KL terms".into()))?;
        Ok(LossParts {
            kl_ext,
            kl_bck,
            kl_gamma,
        })
    }

    /// [`Self::backward`] without the object slots' KL terms: one image of a lockstep
    /// batch step, whose step forms them once over the batch's slots.
    pub fn backward_decoder(
        &self,
        g: &mut Graph,
        acts: &TrainActs,
        grads: &GoldGrads,
        lw: &LossWeights,
        scale: f32,
    ) -> Result<()> {
        self.backward_terms(g, acts, grads, lw, scale, false)?;
        Ok(())
    }

    /// The loss head (the reconstruction, the background's terms and, with `objects`,
    /// the object slots' KL terms) and the tape's backward: the KL values (ext, γ) and
    /// the background's.
    #[allow(clippy::type_complexity)]
    fn backward_terms(
        &self,
        g: &mut Graph,
        acts: &TrainActs,
        grads: &GoldGrads,
        lw: &LossWeights,
        scale: f32,
        objects: bool,
    ) -> Result<(Option<(Tensor, Tensor)>, Option<Tensor>)> {
        let tape = acts.tape.borrow_mut().take().ok_or_else(|| {
            Error::Invalid(
                "GOLD backward: the forward was not recorded for training, or its backward was already recorded"
                    .into(),
            )
        })?;
        let mut adj = tape.adjoints(&self.tape_params()?, grads)?;
        let target = acts.target()?;
        let (n, f) = (target.rows(), target.cols());
        // Σ (F̂ − F)².
        let drecon = g.tensor("gold.d.recon", &acts.recon.shape)?;
        g.eltwise(
            "gold.d.recon",
            n * f,
            (&acts.recon, Gather::identity(), 2.0 * scale),
            Some((target, Gather::identity(), -2.0 * scale)),
            Act::None,
            &drecon,
            0,
        )?;
        adj.seed(g, "gold.d.recon", &acts.recon, drecon)?;
        let bkld = lw.beta_kld * scale;
        let kl_bck = match &acts.bck {
            Some(b) => {
                // β_reg Σ (f_0 − F)² on the background decoder's features (the alpha
                // column has no such term).
                if let Some(d) = adj.dest_part(g, &acts.out_bck)? {
                    // The feature columns of [N, F + 1], read and written alike.
                    let feat_of = Gather::columns(f, f + 1, 0);
                    let cols = Scatter::columns(f, f + 1, 0);
                    let dreg = g.tensor("gold.d.reg", &[n, f])?;
                    let breg = 2.0 * lw.beta_reg * scale;
                    g.eltwise(
                        "gold.d.reg",
                        n * f,
                        (&acts.out_bck, feat_of, breg),
                        Some((target, Gather::identity(), -breg)),
                        Act::None,
                        &dreg,
                        0,
                    )?;
                    g.eltwise_to(
                        "gold.d.reg.cols",
                        n * f,
                        (&dreg, Gather::identity(), 1.0),
                        Some((&d, feat_of, 1.0)),
                        Act::None,
                        &d,
                        cols,
                    )?;
                }
                let (dpost, kl) = g.kl("gold.kl_bck", &b.post, Kl::Gaussian, bkld, None)?;
                adj.seed(g, "gold.d.kl_bck", &b.post, dpost)?;
                Some(kl)
            }
            None => None,
        };
        let kl = match objects {
            true => Some(Self::seed_object_kl(
                g,
                &mut adj,
                (&acts.post_ext, &acts.gamma),
                bkld,
            )?),
            false => None,
        };
        tape.backward(g, &mut adj)?;
        Ok((kl, kl_bck))
    }

    /// The object slots' KL terms at weight `bkld` seeded into `adj`, for the extrinsic
    /// posterior rows and the identity logits γ: their per-row values.
    pub(super) fn seed_object_kl(
        g: &mut Graph,
        adj: &mut Adjoints,
        (post_ext, gamma): (&Tensor, &Tensor),
        bkld: f32,
    ) -> Result<(Tensor, Tensor)> {
        let (dpost, kl_ext) = g.kl("gold.kl_ext", post_ext, Kl::Gaussian, bkld, None)?;
        adj.seed(g, "gold.d.kl_ext", post_ext, dpost)?;
        let (dgamma, kl_gamma) = g.kl("gold.kl_gamma", gamma, Kl::Categorical, bkld, None)?;
        adj.seed(g, "gold.d.kl_gamma", gamma, dgamma)?;
        Ok((kl_ext, kl_gamma))
    }
}

/// One of the two slot streams (intrinsic, extrinsic) of a slot-attention iteration: a GRU
/// from the attention update and the old state, then, except on the last iteration, a
/// residual MLP on the layer-normed new state. `name` tags the stream's tensors.
pub(super) struct Stream<'a> {
    name: &'static str,
    /// Label of the residual sum (the intrinsic stream's output is `h`).
    sum: &'static str,
    gru: &'a crate::nn::Gru,
    norm: &'a crate::nn::LayerNorm,
    mlp: &'a [Linear; 2],
}

impl<'a> Stream<'a> {
    pub(super) fn int(m: &'a super::GoldModel) -> Self {
        Stream {
            name: "int",
            sum: "h",
            gru: &m.gru_int,
            norm: &m.norm_mlp_int,
            mlp: &m.mlp_int,
        }
    }

    pub(super) fn ext(m: &'a super::GoldModel) -> Self {
        Stream {
            name: "ext",
            sum: "ext",
            gru: &m.gru_ext,
            norm: &m.norm_mlp_ext,
            mlp: &m.mlp_ext,
        }
    }

    /// The new state.
    pub(super) fn forward(
        &self,
        g: &mut Graph,
        t: &mut Tape,
        p: &dyn Fn(&str) -> String,
        u: &Tensor,
        s: &Tensor,
        last: bool,
    ) -> Result<Tensor> {
        let x = self.name;
        let go = t.gru(g, &p(&format!("gru_{x}")), u, s, self.gru)?;
        if last {
            return Ok(go.h);
        }
        let l = t.layer_norm(g, &p(&format!("norm_mlp_{x}")), &go.h, self.norm)?;
        let r = mlp2(g, t, &p(&format!("mlp_{x}")), &l.y, self.mlp, [None, None])?;
        t.add(g, &p(self.sum), &go.h, &r)
    }
}

/// The object decoder's output layer y = W h + b, W [F + 1, H] (F features, then the
/// alpha logit), kept factorised. Only the alpha logits are per slot; the features enter
/// the loss only through F̂ = Σ_k m_k (W_F h_k + b_F) = W_F (Σ_k m_k h_k) + (Σ_k m_k) b_F, so
/// the masks mix the H-wide hidden states and one [N, H] × [H, F] product draws F̂: the
/// [(K − 1) · N, F + 1] output, the decoder's largest product and its mixture never form.
pub struct OutputLayer<'a> {
    w: &'a Tensor,
    b: &'a Tensor,
    f: usize,
    h: usize,
}

impl<'a> OutputLayer<'a> {
    pub fn of(l: &'a Linear, f: usize) -> Result<Self> {
        let err = |what: &str| {
            Error::Invalid(format!(
                "GOLD decoder output `{}`: {what} (it should be one [F + 1 = {}, H] block with a bias)",
                l.name,
                f + 1
            ))
        };
        let [(0, w)] = l.chunks.as_slice() else {
            return Err(err("its weight is split in row blocks"));
        };
        let b = l.bias.as_ref().ok_or_else(|| err("it has no bias"))?;
        if l.out_features != f + 1 {
            return Err(err(&format!("it has {} outputs", l.out_features)));
        }
        Ok(OutputLayer {
            w,
            b,
            f,
            h: l.in_features,
        })
    }

    /// The object slots' alpha logits W_α h + b_α into rows 1.. of `alpha` [K, N].
    pub fn alpha(
        &self,
        g: &mut Graph,
        t: &mut Tape,
        h: &Tensor,
        alpha: &Tensor,
        n: usize,
    ) -> Result<()> {
        let (f, hw) = (self.f, self.h);
        let mut s = GemmShape::dense(h.rows(), 1, hw, false, true);
        s.off_b = f * hw;
        s.off_c = n;
        s.bias = Some(BiasAxis::Cols);
        s.off_bias = f;
        t.gemm(
            g,
            &s,
            h,
            self.w,
            Some(self.b),
            alpha,
            "gold.decoder_out.alpha",
        )
    }

    /// F̂ [N, F] of the object slots: the masks mix the hidden states, Σ_k m_k h_k
    /// [N, H], and their sums Σ_k m_k [N] carry the bias.
    pub fn reconstruct(
        &self,
        g: &mut Graph,
        t: &mut Tape,
        h: &Tensor,
        masks: &Tensor,
        (ko, n): (usize, usize),
    ) -> Result<Tensor> {
        let (f, hw) = (self.f, self.h);
        let mixed = g.tensor("gold.dec.mixed", &[n, hw])?;
        let mix = recon_mix(ko, n, hw);
        t.mix(g, "gold.dec.mixed", &mix, masks, h, &mixed, false)?;
        let ones = g.input("gold.dec.ones", &[ko], &vec![1.0; ko])?;
        let mut s = GemmShape::dense(1, n, ko, false, false);
        s.off_b = n;
        let mask_sum = t.gemm_new(g, &s, &ones, masks, None, &[n], "gold.dec.mask_sum")?;
        let s = GemmShape::dense(n, f, hw, false, true);
        let recon = t.gemm_new(g, &s, &mixed, self.w, None, &[n, f], "gold.decoder_out")?;
        let mut s = GemmShape::dense(n, f, 1, false, false);
        s.accumulate = true;
        t.gemm(
            g,
            &s,
            &mask_sum,
            self.b,
            None,
            &recon,
            "gold.decoder_out.bias",
        )?;
        Ok(recon)
    }
}

/// The mixture of the object slots' hidden states [K − 1, N, H] by their masks (rows 1..
/// of [K, N]).
fn recon_mix(ko: usize, n: usize, h: usize) -> MixShape {
    MixShape {
        slots: ko,
        n,
        f: h,
        ldx: h,
        off_w: n,
    }
}

/// F̂[p] = Σ_k m[k, p] f_k[p] over `slots` slots' decoder outputs [slots, N, F + 1] (the
/// alpha logit last), their masks from element `off_w` of the masks [K, N].
fn recon_shape(slots: usize, n: usize, f: usize, off_w: usize) -> MixShape {
    MixShape {
        slots,
        n,
        f,
        ldx: f + 1,
        off_w,
    }
}

/// Gradient elements one `nn_clip` invocation reads (its constant of the same name).
const CLIP_PER_INVOCATION: usize = 16;

crate::push_constants! {
    /// Mirror of `Push` in kernels/nn_clip.comp.
    pub struct ClipPush {
        pub n: u32,
    }
}

/// Adam over every [`Param`] (one fused dispatch per tensor, two learning-rate groups:
/// 0 = encoder, 1 = decoder), after clipping the gradients by their ∞-norm over the whole
/// model: one `nn_clip` pass per tensor merges the norm, and each Adam dispatch scales its
/// gradient as it reads it. One recorded program, reused every step.
pub struct GoldOptimizer {
    pub params: Vec<Param>,
    pub states: Vec<crate::optim::AdamState>,
    hyper: crate::optim::AdamHyper,
    flags: crate::vk::Buffer,
    norm: crate::vk::Buffer,
    prog: crate::vk::Program,
    pub adam: crate::optim::AdamConfig,
}

impl GoldOptimizer {
    /// `clip`: the ∞-norm bound (SPEC §5: 0.05); None: no clipping.
    pub fn new(
        ctx: &Context,
        model: &GoldTrainable,
        grads: &GoldGrads,
        adam: crate::optim::AdamConfig,
        clip: Option<f32>,
    ) -> Result<Self> {
        use crate::kernels::NN_CLIP;
        use crate::optim::{record_adam, AdamHyper, AdamState, AdamStep};
        use crate::recording::{grid, Dispatch};
        let params = model.params()?;
        let hyper = AdamHyper::new(ctx, 2)?;
        let count = params.len().max(1) as u64;
        let flags = ctx.buffer("gold.adam.flags", count * 4, crate::MemoryLocation::Device)?;
        let norm = ctx.buffer("gold.grad_norm", 4, crate::MemoryLocation::Device)?;
        let mut states = vec![];
        for p in &params {
            let n = u32::try_from(p.tensor.numel()).map_err(|_| {
                Error::Invalid(format!("`{}` has more than 2^32 elements", p.tensor.name))
            })?;
            states.push(AdamState::new(ctx, &p.tensor.name, n)?);
        }
        let mut rec = Recording::new();
        rec.fill(&flags, 0);
        if clip.is_some() {
            rec.fill(&norm, 0);
            for p in &params {
                let gt = grads.of(&p.tensor)?;
                let n = gt.numel();
                if n == 0 {
                    continue;
                }
                rec.dispatch(
                    Dispatch::new(&NN_CLIP)
                        .groups(grid(n.div_ceil(256 * CLIP_PER_INVOCATION) as u32))
                        .bind("g", &gt.buf)
                        .bind("norm", &norm)
                        .push(&ClipPush { n: n as u32 })
                        .label("nn_clip norm")
                        .items(n as u64),
                );
            }
        }
        for (i, (p, st)) in params.iter().zip(&states).enumerate() {
            let gt = grads.of(&p.tensor)?;
            record_adam(
                &mut rec,
                &AdamStep {
                    params: &p.tensor.buf,
                    grads: &gt.buf,
                    state: st,
                    hyper: &hyper,
                    group: if p.encoder { 0 } else { 1 },
                    selective: None,
                    flags: (&flags, i as u32),
                    f16_copy: None,
                    split: None,
                    clip: clip.map(|c| (&norm, c)),
                    label: "gold",
                },
                &adam,
            )?;
        }
        let prog = ctx.build(&rec)?;
        Ok(GoldOptimizer {
            params,
            states,
            hyper,
            flags,
            norm,
            prog,
            adam,
        })
    }

    /// Step `t` (1-based) at learning rates (encoder, decoder); returns the gradients'
    /// ∞-norm before clipping (0 without clipping). A parameter that became NaN or
    /// infinite is an error naming it.
    pub fn step(&self, ctx: &Context, t: u32, lr: (f32, f32)) -> Result<f32> {
        self.hyper.set(0, lr.0, t, &self.adam)?;
        self.hyper.set(1, lr.1, t, &self.adam)?;
        ctx.run(&self.prog)?;
        let flags: Vec<u32> = ctx.download_vec(&self.flags, self.params.len())?;
        if let Some(i) = flags.iter().position(|&f| f != 0) {
            return Err(Error::Invalid(format!(
                "GOLD training step {t}: `{}` became NaN or infinite",
                self.params[i].name
            )));
        }
        let bits: Vec<u32> = ctx.download_vec(&self.norm, 1)?;
        Ok(f32::from_bits(bits[0]))
    }
}

/// Reads every parameter back into official-name host tensors (row blocks reassembled).
pub fn download_params(
    ctx: &Context,
    params: &[Param],
) -> Result<BTreeMap<String, super::HostTensor>> {
    let mut out: BTreeMap<String, super::HostTensor> = BTreeMap::new();
    for p in params {
        let data = p.tensor.download(ctx)?;
        let total: usize = p.shape.iter().product();
        let e = out
            .entry(p.name.clone())
            .or_insert_with(|| super::HostTensor {
                shape: p.shape.clone(),
                data: vec![0.0; total],
            });
        let cols = if p.shape.len() >= 2 {
            total / p.shape[0].max(1)
        } else {
            0
        };
        let off = p.row0 * cols;
        e.data[off..off + data.len()].copy_from_slice(&data);
    }
    Ok(out)
}

/// Random initial weights of a configuration by its parameter table's initialisers
/// ([`super::Init`]), from a counter hash of `seed` and each tensor's place in the table
/// (no RNG state).
pub fn init_weights(cfg: &super::GoldConfig, seed: u32) -> Result<GoldWeights> {
    use super::Init;
    use crate::nn::random::{hash, normal, uniform};
    let mut tensors = BTreeMap::new();
    for (ti, p) in cfg.param_table()?.into_iter().enumerate() {
        let n: usize = p.shape.iter().product();
        let fan: usize = p.shape[1..].iter().product::<usize>().max(1);
        let s = hash(seed ^ hash(ti as u32));
        let data: Vec<f32> = match p.init {
            Init::Const(v) => vec![v; n],
            Init::Normal { std } => (0..n).map(|i| std * normal(s, i as u32) as f32).collect(),
            Init::Uniform { gain } => {
                let b = (gain / fan as f32).sqrt();
                (0..n)
                    .map(|i| b * (2.0 * uniform(s, i as u32) as f32 - 1.0))
                    .collect()
            }
        };
        tensors.insert(
            p.name,
            super::HostTensor {
                shape: p.shape,
                data,
            },
        );
    }
    GoldWeights::new(cfg.clone(), tensors, "init")
}

/// Initial log σ of each slot's own Gaussian (`learned_slots`): σ ≈ 0.1, so the learned
/// starts (spread 1) and not the noise tell the slots apart, while some noise remains for
/// training to widen (BO-QSA's queries have none).
pub(crate) const LEARNED_SLOT_LOG_SIGMA: f32 = -2.3;

/// Initial gain of the attention's query and key projections: each 5.2× the default scale,
/// so the slot-attention logits start with a spread of ~7 instead of ~0.26 (estimated from
/// the layer scales) and the object slots compete for patches from the first step. At the
/// default scale all object slots became identical within 250 steps in every run (masks and
/// codes equal across slots); with this gain (and `sampled: false`) they stayed distinct and
/// the reconstruction loss fell from ~65 to ~40 by step 500 (48 px `patch` model, 4 slots,
/// 1–3 objects per scene).
const QK_INIT_GAIN: f32 = 27.0;

/// Initial gain of the relative decoder positions W_rel [F, 4]: 12 / fan-in 4 gives
/// weights of standard deviation 1, so an offset of a quarter of the image (0.25 in x and
/// y, ±0.25 in 1 − x, 1 − y) moves each decoder input by ~0.5, the order of the slot
/// projection's own entries (estimated from the layer scales); at gain 1 the offsets start
/// at a fifth of that and the decoder first learns to ignore them.
const REL_POS_INIT_GAIN: f32 = 12.0;

/// U(±√(gain / fan_in)) weights: [`QK_INIT_GAIN`] for the attention's query and key, 6 (He,
/// variance 2 / fan-in) where a ReLU follows, 3 (variance 1 / fan-in) for the CNN's linear
/// layers, 1 (PyTorch's default) elsewhere. With the default everywhere each CNN layer shrinks
/// the variance 3–6× (estimated: the image signal reaches the slot-attention input ~100×
/// weaker than the positional embedding added to it), and training learnt to ignore the
/// image: codes and masks the same for every input.
pub(crate) fn init_gain(name: &str, names: &[String]) -> f32 {
    let layer = |stem: &str| -> Option<(String, u32)> {
        let (prefix, idx) = stem.rsplit_once('.')?;
        Some((prefix.to_string(), idx.parse().ok()?))
    };
    let Some(stem) = name.strip_suffix(".weight") else {
        return 1.0;
    };
    if name.ends_with("project_q.weight") || name.ends_with("project_k.weight") {
        return QK_INIT_GAIN;
    }
    if name.ends_with("rel_pos.weight") {
        return REL_POS_INIT_GAIN;
    }
    if name.contains(".cnn.") {
        let stem = stem.strip_suffix(".m").unwrap_or(stem);
        return match layer(stem) {
            Some((_, i)) if (i as usize) < super::CNN_RELU => 6.0,
            _ => 3.0,
        };
    }
    let Some((prefix, i)) = layer(stem) else {
        return 1.0;
    };
    let later = names.iter().any(|other| {
        other
            .strip_suffix(".weight")
            .and_then(layer)
            .is_some_and(|(p, j)| p == prefix && j > i)
    });
    if later {
        6.0
    } else {
        1.0
    }
}
