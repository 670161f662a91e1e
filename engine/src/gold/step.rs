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
    LossWeights, SlotInputs, WideGrads,
};
use crate::error::{Error, Result};
use crate::nn::{DType, Graph, Tensor};
use crate::recording::ReadBack;
use crate::vk::{Context, MemoryLocation, Program};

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
    /// [`LossParts::tensors`], which the program copies out as it ends.
    reads: Vec<(bool, Vec<ReadBack>)>,
    /// Whether the slot attention's inputs are recorded once for the batch.
    shared_inputs: bool,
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
        let params = self.model.params()?;
        let ((h, w), target) = shapes;
        // Frozen features as the slot input: the rows up to the slot attention's keys and
        // values are recorded once for the batch's stacked targets [B · N, F], where each
        // image's part starts on a binding boundary and is small enough that the batch's
        // rows stay in cache from layer to layer (see BATCH_MAX_BYTES).
        let align = g.part_alignment();
        let stacked = match target {
            Some((n, f))
                if !cfg.uses_cnn()
                    && n * f * 4 <= BATCH_MAX_BYTES
                    && (n * f).is_multiple_of(align)
                    && (n * cfg.slot_size()).is_multiple_of(align) =>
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
            let zero = |g: &mut Graph, like: &Tensor| -> Result<Tensor> {
                let d = g.tensor(&format!("gold.d.{}", like.name), &like.shape)?;
                g.rec.fill(&d.buf, 0);
                Ok(d)
            };
            let dx = SlotInputs {
                kk: zero(&mut g, &x.kk)?,
                v: zero(&mut g, &x.v)?,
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
        let (mut inputs, mut reads) = (vec![], vec![]);
        // Each image's activations are its part of one buffer per tensor, so the small
        // layers' parameter gradients are one GEMM per layer over the batch.
        g.stack_begin(b)?;
        for (i, &(seed, _)) in setting.draws.iter().enumerate() {
            g.stack_image(i)?;
            let img = host_tensor(ctx, &format!("gold.step.{i}.image"), &[1, 3, h, w])?;
            let tgt = match (&shared, target) {
                (Some(sh), _) => Some(sh.targets.rows_view(i * sh.rows, sh.rows)?),
                (None, Some((n, f))) => {
                    Some(host_tensor(ctx, &format!("gold.step.{i}.target"), &[n, f])?)
                }
                (None, None) => None,
            };
            let draws = Draws::Table {
                base: (i * per) as u32,
                sampled: seed.is_some(),
            };
            let part = |x: &SlotInputs, n: usize| -> Result<SlotInputs> {
                Ok(SlotInputs {
                    kk: x.kk.rows_view(i * n, n)?,
                    v: x.v.rows_view(i * n, n)?,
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
            let parts: LossParts =
                self.model
                    .backward(&mut g, &a, &self.grads, &setting.loss, scale)?;
            let rb = parts
                .tensors(&a)?
                .iter()
                .map(|t| g.rec.read_back(&t.buf.slice(0..4 * t.numel() as u64)))
                .collect();
            reads.push((a.bck.is_some(), rb));
            inputs.push((img, tgt));
        }
        g.stack_end();
        // The images' deferred products first: some add to the shared inputs' gradients.
        weights.close(&mut g)?;
        if let Some(Shared { tape: t, x, dx, .. }) = shared {
            // The batch's gradients of the keys, values and prototypes, back through the
            // rows recorded once.
            let mut adj = t.adjoints(&params, &self.grads)?;
            adj.seed(&mut g, "gold.d.sa.k", &x.kk, dx.kk)?;
            adj.seed(&mut g, "gold.d.sa.v", &x.v, dx.v)?;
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
            structure: setting.structure(),
            words,
            shapes,
            inputs,
            reads,
            prog,
        })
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
        for (with_bck, rb) in &r.reads {
            let vals: Vec<Vec<f32>> = rb
                .iter()
                .map(|&b| Ok(bytemuck::pod_collect_to_vec(&r.prog.read(b)?)))
                .collect::<Result<_>>()?;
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

    /// Bytes of the recorded step's activations and inputs (0 before the first step).
    pub fn recorded_bytes(&self) -> u64 {
        self.recorded.as_ref().map_or(0, |r| r.prog.kept_bytes())
    }
}
