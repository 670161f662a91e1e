//! One GOLD training step of a mini-batch, recorded once: every image's forward, loss and
//! backward into the gradients, then ∞-norm clipping and Adam ([`GoldOptimizer`]), as
//! [`crate::Fitter`] records a fit's view programs. The images and targets live in
//! host-visible tensors that each step overwrites, and so do the Gumbel temperature τ and
//! every image's noise seeds, in the run-time word table ([`Draws::Table`]). The program is
//! re-run as long as its structure holds (the batch size, which images draw noise, the
//! loss weights and the shapes) and recorded anew when that changes: annealed and sampled
//! recipes record once.
//!
//! Memory: the program keeps every image's activations, so a batch of B holds B images'
//! activations at once (one forward's activations each; `sago-bench gold-train` reports
//! the size). They are laid out side by side, image i's tensor as part i of one buffer
//! per tensor ([`crate::nn::stack`]), so each small layer's parameter gradients are
//! formed once over the batch's rows ([`BatchWeights`]) instead of once per image.

use std::rc::Rc;

use super::tape::{BatchWeights, Tape, BATCH_MAX_BYTES};
use super::train::{
    BatchRow, Draws, GoldGrads, GoldOptimizer, GoldTrainable, LossBreakdown, LossParts, LossValues,
    LossWeights, Param, Prefix, SlotInputs, WideGrads,
};
use crate::error::{Error, Result};
use crate::nn::{DType, Graph, ImageWords, Tensor};
use crate::recording::ReadBack;
use crate::vk::{Context, MemoryLocation, Program};

/// The largest per-image target [N, F] whose rows up to the keys and values a lockstep
/// batch step records once for the whole batch. At the bundled configuration (256 × 384,
/// 393 KB per image) the encoder MLP's forward and input-gradient products ran 1.1–1.2×
/// faster as one product over the batch's 4 096 rows than as 16 of 256, the step 1.14×
/// (25.4–26.5 against 21.4–23.5 images/s, alternating runs of `sago-bench gold-train`),
/// its weight gradients split along k (`Graph::gemm`); larger targets were not measured.
/// Image by image (a background slot) the same stacking made the step slower (11.0–11.6
/// against 13.2–14.8 images/s), so that path keeps `BATCH_MAX_BYTES`.
const STACKED_MAX_BYTES: usize = 512 << 10;

/// One image of a batch: the image [3, H, W] in [0, 1] and, for backbone `cached`, its
/// target [N, F].
#[derive(Clone, Copy, Debug)]
pub struct StepImage<'a> {
    pub image: &'a [f32],
    pub h: usize,
    pub w: usize,
    pub target: Option<&'a [f32]>,
}

/// A step's temperature, noise and loss weights.
#[derive(Clone, Debug, PartialEq)]
pub struct StepSetting {
    /// The Gumbel-softmax temperature.
    pub tau: f32,
    /// Per image: the noise seed (None: deterministic) and the initial slots' seed.
    pub draws: Vec<(Option<u32>, Option<u32>)>,
    pub loss: LossWeights,
}

/// The slot attention's inputs recorded once for a batch: the stacked targets [B · N, F],
/// the tape of the rows up to the inputs, the inputs and their gradients, N.
struct Shared {
    targets: Tensor,
    tape: Tape,
    x: SlotInputs,
    dx: SlotInputs,
    rows: usize,
}

/// The image side (H, W) and the target's rows × width of a batch's images.
type Shapes = ((usize, usize), Option<(usize, usize)>);

/// Per image, its host-written inputs (image, target) and its background flag with the
/// read-backs of its loss terms ([`LossParts::tensors`], or its target and F̂ in a
/// lockstep step), and a lockstep step's per-slot KL values ([`BatchKl`]).
type Staged = (
    Vec<(Tensor, Option<Tensor>)>,
    Vec<(bool, Vec<ReadBack>)>,
    Option<BatchKl>,
);

/// A lockstep step's KL values per object slot of the batch (extrinsic, γ), slot-major:
/// value j · B + b is image b's slot j + 1.
type BatchKl = [ReadBack; 2];

/// A read-back of the whole of t, when the program ends.
fn read_all(g: &mut Graph, t: &Tensor) -> ReadBack {
    g.rec.read_back(&t.buf.slice(0..4 * t.numel() as u64))
}

/// What a lockstep recording takes from its step's.
struct Lockstep<'a> {
    shapes: Shapes,
    /// Run-time words per image.
    per: usize,
    sampled: bool,
    /// 1 / batch.
    scale: f32,
    weights: &'a Rc<BatchWeights>,
    params: &'a [Param],
}

/// What a recorded step depends on beyond the shapes: which images draw noise, and the
/// loss weights (τ and the seeds are run-time words).
#[derive(Clone, Debug, PartialEq)]
struct Structure {
    sampled: Vec<bool>,
    loss: LossWeights,
}

impl StepSetting {
    fn structure(&self) -> Structure {
        Structure {
            sampled: self.draws.iter().map(|d| d.0.is_some()).collect(),
            loss: self.loss,
        }
    }
}

struct Recorded {
    structure: Structure,
    /// The run-time words: τ and every image's seeds ([`Draws::words`]).
    words: Tensor,
    shapes: Shapes,
    inputs: Vec<(Tensor, Option<Tensor>)>,
    /// Per image: whether it has a background, and the read-backs of
    /// [`LossParts::tensors`] (in lockstep: of its target and F̂), which the program
    /// copies out as it ends.
    reads: Vec<(bool, Vec<ReadBack>)>,
    /// In lockstep, the batch's KL values ([`BatchKl`]).
    batch_kl: Option<BatchKl>,
    /// Whether the slot attention's inputs are recorded once for the batch.
    shared_inputs: bool,
    /// Whether the images were recorded in lockstep ([`GoldStepper::lockstep`]).
    lockstep: bool,
    prog: Program,
}

/// The losses of a step and the gradients' ∞-norm before clipping.
#[derive(Clone, Debug)]
pub struct StepResult {
    pub losses: Vec<LossBreakdown>,
    /// The batch mean of every term.
    pub mean: LossBreakdown,
    pub grad_norm: f32,
}

/// The model, its gradients, the optimiser and the recorded step.
pub struct GoldStepper {
    pub model: GoldTrainable,
    pub grads: GoldGrads,
    pub opt: GoldOptimizer,
    recorded: Option<Recorded>,
    /// How many times a step was recorded (the benchmark reports it).
    pub recordings: usize,
}

fn host_tensor(ctx: &Context, name: &str, shape: &[usize]) -> Result<Tensor> {
    let n: usize = shape.iter().product();
    Ok(Tensor {
        name: name.to_string(),
        buf: ctx.buffer(name, (n * 4) as u64, MemoryLocation::Upload)?,
        shape: shape.to_vec(),
        dtype: DType::F32,
    })
}

/// A device tensor the program zeroes where it is recorded (a gradient accumulator).
fn zeroed(g: &mut Graph, name: &str, shape: &[usize]) -> Result<Tensor> {
    let d = g.tensor(name, shape)?;
    g.rec.fill(&d.buf, 0);
    Ok(d)
}

/// Image i's host-written inputs: its image [1, 3, H, W] and target (its rows of the
/// stacked targets, or its own [N, F], or none).
fn image_inputs(
    ctx: &Context,
    i: usize,
    (h, w): (usize, usize),
    shared: Option<&Shared>,
    target: Option<(usize, usize)>,
) -> Result<(Tensor, Option<Tensor>)> {
    let img = host_tensor(ctx, &format!("gold.step.{i}.image"), &[1, 3, h, w])?;
    let tgt = match (shared, target) {
        (Some(sh), _) => Some(sh.targets.rows_view(i * sh.rows, sh.rows)?),
        (None, Some((n, f))) => Some(host_tensor(ctx, &format!("gold.step.{i}.target"), &[n, f])?),
        (None, None) => None,
    };
    Ok((img, tgt))
}

impl GoldStepper {
    pub fn new(model: GoldTrainable, grads: GoldGrads, opt: GoldOptimizer) -> Self {
        GoldStepper {
            model,
            grads,
            opt,
            recorded: None,
            recordings: 0,
        }
    }

    fn shapes(&self, batch: &[StepImage]) -> Result<Shapes> {
        let first = batch
            .first()
            .ok_or_else(|| Error::Invalid("GOLD training step: an empty batch".into()))?;
        let cfg = &self.model.model.config;
        let f = cfg.feat;
        let side = |img: &StepImage| -> Result<(usize, usize)> {
            if img.image.len() != 3 * img.h * img.w || img.h * img.w == 0 {
                return Err(Error::Invalid(format!(
                    "GOLD training step: an image of {} values is not [3, {}, {}]",
                    img.image.len(),
                    img.h,
                    img.w
                )));
            }
            Ok((img.h, img.w))
        };
        let target = |img: &StepImage| -> Result<Option<(usize, usize)>> {
            match img.target {
                Some(t) if f == 0 || t.len() % f != 0 => Err(Error::Invalid(format!(
                    "GOLD training step: a target of {} values is not rows of feat = {f}",
                    t.len()
                ))),
                Some(t) => Ok(Some((t.len() / f, f))),
                None => Ok(None),
            }
        };
        let shapes = (side(first)?, target(first)?);
        for img in batch {
            if (side(img)?, target(img)?) != shapes {
                return Err(Error::Invalid(
                    "GOLD training step: the batch's images differ in size or target".into(),
                ));
            }
        }
        Ok(shapes)
    }

    fn record(&self, ctx: &Context, setting: &StepSetting, shapes: Shapes) -> Result<Recorded> {
        let b = setting.draws.len();
        let scale = 1.0 / b as f32;
        let cfg = &self.model.model.config;
        let per = Draws::len(cfg.num_iterations);
        let words = host_tensor(ctx, "gold.step.words", &[b * per])?;
        let mut g = Graph::new(ctx)?;
        g.use_words(&words);
        self.grads.zero(&mut g.rec);
        let wide = WideGrads::new(&mut g, &self.model, b)?;
        let weights = Rc::new(BatchWeights::default());
        let params = self.model.tape_params()?;
        let ((h, w), target) = shapes;
        let align = g.part_alignment();
        let n = cfg.patches()?;
        let sampled = setting
            .draws
            .iter()
            .map(|d| d.0.is_some())
            .collect::<Vec<_>>();
        // Lockstep: every image's slot attention in one recording over the batch (see
        // `record_lockstep`), where its tensors tile: no background (whose wide layers
        // order each image's commands), one noise mode, the attention's per-image rows
        // on binding boundaries.
        let lockstep = b > 1
            && self.model.model.bck.is_none()
            && sampled.iter().all(|&x| x == sampled[0])
            && (n * self.model.model.kv.width()).is_multiple_of(align)
            && (n * cfg.num_slots).is_multiple_of(align);
        // Frozen features as the slot input: the rows up to the slot attention's keys and
        // values are recorded once for the batch's stacked targets [B · N, F], where each
        // image's part starts on a binding boundary and is at most STACKED_MAX_BYTES in
        // lockstep, BATCH_MAX_BYTES image by image (whose images' decoders run between the
        // prefix and its backward, so large stacked rows go cold).
        let most = if lockstep {
            STACKED_MAX_BYTES
        } else {
            BATCH_MAX_BYTES
        };
        let stacked = match target {
            Some((n, f))
                if !cfg.uses_cnn()
                    && n * f * 4 <= most
                    && (n * f).is_multiple_of(align)
                    && (n * self.model.model.kv.width()).is_multiple_of(align) =>
            {
                Some((n, f))
            }
            _ => None,
        };
        let mut shared = None;
        if let Some((n, f)) = stacked {
            let all = host_tensor(ctx, "gold.step.targets", &[b * n, f])?;
            let mut t = Tape::training(&params).batched(weights.clone());
            let x = self.model.model.record_slot_inputs(&mut g, &mut t, &all)?;
            let zero = |g: &mut Graph, like: &Tensor| {
                zeroed(g, &format!("gold.d.{}", like.name), &like.shape)
            };
            let dx = SlotInputs {
                kv: zero(&mut g, &x.kv)?,
                protos_hat: zero(&mut g, &x.protos_hat)?,
            };
            shared = Some(Shared {
                targets: all,
                tape: t,
                x,
                dx,
                rows: n,
            });
        }
        let (mut inputs, mut reads, mut batch_kl) = (vec![], vec![], None);
        // Each image's activations are its part of one buffer per tensor, so the small
        // layers' parameter gradients are one GEMM per layer over the batch.
        g.stack_begin(b)?;
        if lockstep {
            let lock = Lockstep {
                shapes,
                per,
                sampled: sampled[0],
                scale,
                weights: &weights,
                params: &params,
            };
            (inputs, reads, batch_kl) =
                self.record_lockstep(ctx, &mut g, setting, &lock, shared.as_ref())?;
        }
        for (i, &(seed, _)) in setting.draws.iter().enumerate() {
            if lockstep {
                break;
            }
            g.stack_image(i)?;
            let (img, tgt) = image_inputs(ctx, i, (h, w), shared.as_ref(), target)?;
            let draws = Draws::table((i * per) as u32, seed.is_some());
            let part = |x: &SlotInputs, n: usize| -> Result<SlotInputs> {
                Ok(SlotInputs {
                    kv: x.kv.rows_view(i * n, n)?,
                    protos_hat: x.protos_hat.clone(),
                })
            };
            let row = BatchRow {
                row: i,
                wide: wide.as_ref(),
                weights: &weights,
                inputs: match &shared {
                    Some(sh) => Some((part(&sh.x, sh.rows)?, part(&sh.dx, sh.rows)?)),
                    None => None,
                },
            };
            if let Some(w) = &wide {
                w.begin(&g, i)?;
            }
            let a = self
                .model
                .forward_batched(&mut g, &img, tgt.as_ref(), draws, Some(&row))?;
            reads.push(self.loss_and_backward(&mut g, &a, setting, scale)?);
            inputs.push((img, tgt));
        }
        g.stack_end();
        // The images' deferred products first: some add to the shared inputs' gradients.
        weights.close(&mut g)?;
        if let Some(Shared { tape: t, x, dx, .. }) = shared {
            // The batch's gradients of the keys, values and prototypes, back through the
            // rows recorded once.
            let mut adj = t.adjoints(&params, &self.grads)?;
            adj.seed(&mut g, "gold.d.sa.kv", &x.kv, dx.kv)?;
            adj.seed(&mut g, "gold.d.sa.protos_hat", &x.protos_hat, dx.protos_hat)?;
            t.backward(&mut g, &mut adj)?;
        }
        weights.close(&mut g)?;
        if let Some(w) = &wide {
            w.close(&mut g, &self.grads)?;
        }
        let prog = ctx.build(&g.rec)?;
        Ok(Recorded {
            shared_inputs: stacked.is_some(),
            lockstep,
            structure: setting.structure(),
            words,
            shapes,
            inputs,
            reads,
            batch_kl,
            prog,
        })
    }

    /// One image's loss head and backward, and the read-backs of its loss terms (with its
    /// background flag).
    fn loss_and_backward(
        &self,
        g: &mut Graph,
        a: &super::train::TrainActs,
        setting: &StepSetting,
        scale: f32,
    ) -> Result<(bool, Vec<ReadBack>)> {
        let parts: LossParts = self
            .model
            .backward(g, a, &self.grads, &setting.loss, scale)?;
        let rb = parts.tensors(a)?.iter().map(|t| read_all(g, t)).collect();
        Ok((a.bck.is_some(), rb))
    }

    /// Records every image's forward and backward in lockstep: each image's rows up to
    /// the slot attention (its keys and values, parts of one block per tensor, or its
    /// rows of the shared inputs), then the slot attention of all images at once
    /// ([`GoldModel::record_slots`]: one dispatch per op over the batch's slots, where
    /// per image it was one per op and image), then each image's decoder, loss and
    /// backward, the slot attention's backward, and each image's rows before it. The
    /// stages meet through gradient accumulators: an image's decoder adds into its rows of
    /// the batch's logits, states and attention weights, and the slot attention into the
    /// batch's keys and values, whose image parts seed the prefixes' backward.
    fn record_lockstep(
        &self,
        ctx: &Context,
        g: &mut Graph,
        setting: &StepSetting,
        lock: &Lockstep,
        shared: Option<&Shared>,
    ) -> Result<Staged> {
        let model = &self.model.model;
        let cfg = &model.config;
        let b = setting.draws.len();
        let n = cfg.patches()?;
        let (slot, k) = (cfg.slot_size(), cfg.num_slots);
        let ((h, w), target) = lock.shapes;
        if cfg.backbone == crate::gold::Backbone::Cached && target.is_none() {
            return Err(Error::Invalid(
                "GOLD training step: backbone `cached` needs each view's cached features as the target".into(),
            ));
        }
        // Each image's rows up to its keys and values; with the slot inputs shared (frozen
        // features, no background) they are the shared rows, and the decoder is the batch's.
        let (mut inputs, mut prefixes) = (vec![], vec![]);
        for i in 0..b {
            g.stack_image(i)?;
            let (img, tgt) = image_inputs(ctx, i, (h, w), shared, target)?;
            if shared.is_none() {
                let mut t = Tape::training(lock.params).batched(lock.weights.clone());
                let pre = model.record_prefix(
                    g,
                    &mut t,
                    &img,
                    tgt.as_ref(),
                    self.model.enc_pos.as_ref(),
                    None,
                    None,
                )?;
                prefixes.push((pre, t));
            }
            inputs.push((img, tgt));
        }
        // The batch's slot attention, its tensors not parts of blocks.
        g.stack_hold(true);
        let (kv, dkv) = match shared {
            Some(sh) => (sh.x.kv.clone(), sh.dx.kv.clone()),
            None => {
                let parts: Vec<&Tensor> = prefixes.iter().map(|(p, _)| &p.kv).collect();
                let kv = g.stacked(&parts, model.kv.width()).ok_or_else(|| {
                    Error::Invalid(
                        "GOLD lockstep step: the images' keys and values do not tile one block"
                            .into(),
                    )
                })?;
                let dkv = zeroed(g, "gold.d.sa.kv.batch", &kv.shape)?;
                (kv, dkv)
            }
        };
        let mut lt = Tape::training(lock.params).with_inputs(&[(&kv, &dkv)]);
        let protos_hat = match shared {
            Some(sh) => {
                lt = lt.with_inputs(&[(&sh.x.protos_hat, &sh.dx.protos_hat)]);
                sh.x.protos_hat.clone()
            }
            None => model.record_protos(g, &mut lt)?,
        };
        let bck_q = zeroed(g, "gold.bck_q", &[b, slot])?;
        let draws = Draws::Table {
            base: 0,
            sampled: lock.sampled,
            images: ImageWords {
                count: b as u32,
                stride: lock.per as u32,
            },
        };
        let so = model.record_slots(g, &mut lt, &kv, &bck_q, &protos_hat, draws)?;
        let objs = model.record_objects(g, &mut lt, &so, draws)?;
        let dzp = zeroed(g, "gold.d.slot_proj.batch", &objs.zp.shape)?;
        let dw = zeroed(g, "gold.d.sa.attn_w.batch", &[b * n, k])?;
        let mut reads = vec![];
        let mut seeds = vec![];
        // With the batch's targets stacked, one decoder for the whole batch: its slots
        // slot-major as the slot projection has them, its pixels image-major like the
        // targets; each image's target and F̂ read back as its rows.
        if let Some(sh) = shared {
            let pre = Prefix {
                target: Some(sh.targets.clone()),
                feat: None,
                enc_bck: None,
                bck_q: bck_q.clone(),
                kv: kv.clone(),
            };
            let rt = Tape::training(lock.params).with_inputs(&[(&objs.zp, &dzp), (&so.w, &dw)]);
            let a = model.record_rest(g, pre, &objs, (None, &so.attn, &so.w), draws, None, rt)?;
            self.model
                .backward_decoder(g, &a, &self.grads, &setting.loss, lock.scale)?;
            for i in 0..b {
                let rows = |t: &Tensor| t.rows_view(i * n, n);
                let rb = [rows(a.target()?)?, rows(&a.recon)?];
                reads.push((false, rb.iter().map(|t| read_all(g, t)).collect()));
            }
        }
        g.stack_hold(false);
        // Otherwise each image's decoder, loss and backward, into its rows of the
        // accumulators (no prefixes with shared inputs).
        for (i, (pre, pt)) in prefixes.into_iter().enumerate() {
            g.stack_image(i)?;
            let (attn, wi, dwi) = (
                so.attn.rows_view(i * n, n)?,
                so.w.rows_view(i * n, n)?,
                dw.rows_view(i * n, n)?,
            );
            let rt = Tape::training(lock.params)
                .batched(lock.weights.clone())
                .with_inputs(&[(&objs.zp, &dzp), (&wi, &dwi)]);
            seeds.push((pre.kv.clone(), pt));
            let draws = Draws::table((i * lock.per) as u32, lock.sampled);
            let a = model.record_rest(g, pre, &objs, (Some(i), &attn, &wi), draws, None, rt)?;
            self.model
                .backward_decoder(g, &a, &self.grads, &setting.loss, lock.scale)?;
            let rb = [a.target()?, &a.recon].map(|t| read_all(g, t)).to_vec();
            reads.push((false, rb));
        }
        // The slot attention's backward, once for the batch, with the object slots' KL
        // terms over the batch's slots.
        g.stack_hold(true);
        let mut adj = lt.adjoints(lock.params, &self.grads)?;
        adj.seed(g, "gold.d.slot_proj", &objs.zp, dzp)?;
        adj.seed(g, "gold.d.sa.attn_w", &so.w, dw)?;
        let bkld = setting.loss.beta_kld * lock.scale;
        let (kl_ext, kl_gamma) =
            GoldTrainable::seed_object_kl(g, &mut adj, (&objs.post_ext, &objs.gamma), bkld)?;
        let kl = [read_all(g, &kl_ext), read_all(g, &kl_gamma)];
        lt.backward(g, &mut adj)?;
        g.stack_hold(false);
        // Each image's rows before it, from its parts of the keys' and values' gradients
        // (with shared inputs, their tape's backward follows the step's).
        if shared.is_none() {
            for (i, (kv_i, pt)) in seeds.into_iter().enumerate() {
                g.stack_image(i)?;
                let mut adj = pt.adjoints(lock.params, &self.grads)?;
                adj.seed(g, "gold.d.sa.kv", &kv_i, dkv.rows_view(i * n, n)?)?;
                pt.backward(g, &mut adj)?;
            }
        }
        Ok((inputs, reads, Some(kl)))
    }

    /// One optimisation step `t` (1-based) on `batch` at learning rates (encoder,
    /// decoder): the gradients of the batch mean loss, then Adam. Records the step when
    /// it has none for this setting. A non-finite loss is an error before the parameters
    /// move.
    pub fn step(
        &mut self,
        ctx: &Context,
        batch: &[StepImage],
        setting: &StepSetting,
        t: u32,
        lr: (f32, f32),
    ) -> Result<StepResult> {
        if setting.draws.len() != batch.len() {
            return Err(Error::Invalid(format!(
                "GOLD training step: {} images but {} noise draws",
                batch.len(),
                setting.draws.len()
            )));
        }
        if !(setting.tau > 0.0 && setting.tau.is_finite()) {
            return Err(Error::Invalid(format!(
                "GOLD training step: temperature {} is not positive",
                setting.tau
            )));
        }
        let shapes = self.shapes(batch)?;
        let stale = match &self.recorded {
            Some(r) => r.structure != setting.structure() || r.shapes != shapes,
            None => true,
        };
        if stale {
            // Drop the old program (and its activations) before recording the next.
            self.recorded = None;
            self.recorded = Some(self.record(ctx, setting, shapes)?);
            self.recordings += 1;
        }
        let r = self.recorded.as_ref().expect("recorded above");
        let iterations = self.model.model.config.num_iterations;
        let words: Vec<u32> = setting
            .draws
            .iter()
            .flat_map(|&(seed, init)| Draws::words(setting.tau, seed, init, iterations))
            .collect();
        r.words.buf.write_mapped(0, bytemuck::cast_slice(&words))?;
        for (img, (ti, tt)) in batch.iter().zip(&r.inputs) {
            ti.buf.write_mapped(0, bytemuck::cast_slice(img.image))?;
            if let (Some(t), Some(tt)) = (img.target, tt) {
                tt.buf.write_mapped(0, bytemuck::cast_slice(t))?;
            }
        }
        ctx.run(&r.prog)?;
        let scale = 1.0 / batch.len() as f64;
        let mut mean = LossBreakdown::default();
        let mut losses = vec![];
        let read = |b: ReadBack| -> Result<Vec<f32>> {
            Ok(bytemuck::pod_collect_to_vec(&r.prog.read(b)?))
        };
        // A lockstep step's KL values, slot-major over the batch's object slots.
        let batch_kl = match r.batch_kl {
            Some([e, g]) => Some((read(e)?, read(g)?)),
            None => None,
        };
        let images = batch.len();
        for (i, (with_bck, rb)) in r.reads.iter().enumerate() {
            let mut vals: Vec<Vec<f32>> = rb.iter().map(|&b| read(b)).collect::<Result<_>>()?;
            if let Some((e, g)) = &batch_kl {
                let mine = |v: &[f32]| v.iter().skip(i).step_by(images).copied().collect();
                vals.extend([mine(e), mine(g)]);
            }
            let (out_bck, kl) = match with_bck {
                true => (
                    Some(vals[2].as_slice()),
                    [&vals[3][..], &vals[4][..], &vals[5][..]],
                ),
                false => (None, [&vals[2][..], &[][..], &vals[3][..]]),
            };
            let values = LossValues {
                target: &vals[0],
                recon: &vals[1],
                out_bck,
                kl,
            };
            let l = LossBreakdown::of_values(&values, &setting.loss);
            mean.rec += l.rec * scale;
            mean.reg += l.reg * scale;
            mean.kl_ext += l.kl_ext * scale;
            mean.kl_bck += l.kl_bck * scale;
            mean.kl_gamma += l.kl_gamma * scale;
            mean.total += l.total * scale;
            losses.push(l);
        }
        if !mean.total.is_finite() {
            return Err(Error::Invalid(format!(
                "GOLD training step {t}: the loss is not finite ({mean:?})"
            )));
        }
        let grad_norm = self.opt.step(ctx, t, lr)?;
        Ok(StepResult {
            losses,
            mean,
            grad_norm,
        })
    }

    /// Whether the recorded step computes the slot attention's inputs (keys, values,
    /// prototypes) once for the whole batch rather than per image: frozen features as the
    /// slot input, each image's rows on a binding boundary.
    pub fn shares_slot_inputs(&self) -> bool {
        self.recorded.as_ref().is_some_and(|r| r.shared_inputs)
    }

    /// Whether the recorded step runs the slot attention once for the whole batch (its
    /// images in lockstep): without a background, every image drawing noise or none, and
    /// each image's keys, values and attention on binding boundaries. Otherwise each image
    /// records its whole forward in turn.
    pub fn lockstep(&self) -> bool {
        self.recorded.as_ref().is_some_and(|r| r.lockstep)
    }

    /// Bytes of the recorded step's activations and inputs (0 before the first step).
    pub fn recorded_bytes(&self) -> u64 {
        self.recorded.as_ref().map_or(0, |r| r.prog.kept_bytes())
    }
}
