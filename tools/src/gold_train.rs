//! `sago-gold train`: GOLD stage-1 training on the engine (SPEC §5). Views stream from the
//! training scenes (one scene read ahead) into a pool from which mini-batches are drawn at
//! random, so a batch mixes scenes; each image is one recorded forward + backward program
//! (the Gumbel seed and τ change every step), gradients accumulate over the batch, then
//! one recorded optimiser program clips them by their ∞-norm and runs Adam per tensor.
//! After every pass over the training views: a validation pass (decoder-mask FG-ARI against
//! the ground truth, identification accuracy), `last.safetensors` (weights, Adam moments,
//! the training state), `best.safetensors` when identification accuracy improved (a model
//! file for `sago-gold label`), `history.json` and `curves.png`.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use rand::seq::SliceRandom;
use rand::{Rng, SeedableRng};
use sago_datasets::container::SceneFile;
use sago_datasets::stream::SceneStream;
use sago_engine::gold::safetensors::{self, HostTensor};
use sago_engine::gold::step::{GoldStepper, StepImage, StepSetting};
use sago_engine::gold::train::{
    download_params, init_weights, GoldOptimizer, GoldTrainable, LossWeights,
};
use sago_engine::gold::{GoldConfig, GoldWeights, CONFIG_KEY};
use sago_engine::nn::{Graph, Tensor};
use sago_engine::optim::AdamConfig;
use sago_engine::Context;

type Res<T> = Result<T, String>;

/// Metadata key of the training state in `last.safetensors`.
pub const STATE_KEY: &str = "sago_gold_train_state";

/// Training options. Schedule lengths are fractions of `steps`, so they scale with the run
/// (the official run's 10k warm-up, 100k half-life and τ annealing from 100k to 200k are
/// 2%, 20% and 20–40% of 500k steps).
#[derive(Clone, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct TrainOptions {
    /// Optimisation steps (mini-batches) of the whole run.
    pub steps: u32,
    pub batch: u32,
    /// Encoder side (`ocl_encoder.*`: codebook, attention, encoders, posteriors).
    pub lr_encoder: f32,
    /// Decoder side (`ocl_decoder.*`).
    pub lr_decoder: f32,
    /// Linear warm-up length, fraction of `steps`.
    pub warmup: f32,
    /// The learning rate halves every `half_life` · steps.
    pub half_life: f32,
    /// Gumbel τ: `tau_start` until `tau_hold` · steps, cosine to `tau_end` by
    /// `tau_anneal_end` · steps, then `tau_end`.
    pub tau_start: f32,
    pub tau_end: f32,
    pub tau_hold: f32,
    pub tau_anneal_end: f32,
    /// ∞-norm gradient clipping bound (0: none).
    pub clip: f32,
    pub beta_kld: f32,
    pub beta_reg: f32,
    /// Gumbel noise in π (false: the deterministic softmax).
    pub sampled: bool,
    /// With `sampled: false`, still draw each training image's initial slots (s_ext⁰, γ⁰)
    /// afresh. Off, every image starts from the one fixed draw inference uses, so each
    /// object slot begins every image from the same query and can learn a fixed role (a
    /// region of the view) instead of competing for whichever object it meets; a fresh
    /// draw makes the slots exchangeable, as slot attention assumes.
    pub init_noise: bool,
    /// Views held for drawing mixed batches (at least one batch).
    pub pool: u32,
    /// Views per validation scene (0: all).
    pub val_views: u32,
    /// Steps per epoch, i.e. between validations and checkpoints (0: one pass over the
    /// training views). The next epoch restarts the stream in a new order.
    pub epoch_steps: u32,
    pub seed: u64,
    /// Initial alpha logit of the background decoder at every patch (the bias of its
    /// alpha outputs; the official start, 0, gives the background an even share). Below 0
    /// the object slots start with most of each mask: once the background's share
    /// saturates near 1 the object slots' alpha gradients, proportional to their share,
    /// vanish and they cannot win patches back.
    pub bck_alpha_init: f32,
    /// Backbone `cached`: standardise every feature channel of the target (zero mean, unit
    /// variance over the training split's cached features, computed once when the run
    /// starts and kept in the checkpoint). A few channels of DINOv2's tokens carry much of
    /// the variance (on generated scenes, 5 of 384 carry 41% at block 5), so the raw
    /// squared error mostly rewards reconstructing them.
    pub target_norm: bool,
    /// Backbone `cached`: project the standardised target onto its `target_pca` leading
    /// principal components over the training split (0: keep every channel); the model's
    /// `feat` is then `target_pca`. Implies `target_norm`. On generated scenes the 64
    /// leading axes of DINOv2's 384 standardised block-5 channels carry 73% of their
    /// variance, and the decoder's output and background layers shrink with the target's
    /// width.
    #[serde(default)]
    pub target_pca: u32,
    /// Backbone `cached`: append each cell's mean colour (R, G, B of the view's pixels the
    /// cell covers, standardised over the training split) to the target, scaled so the three
    /// channels carry `target_colour` times the variance of the feature channels together
    /// (0: no colour). The model's `feat` is then the feature width + 3. With slot_input
    /// `features` the colour is also in the slot input, so the attention groups by
    /// appearance (colour) and by what the backbone encodes at once.
    #[serde(default)]
    pub target_colour: f32,
}

impl Default for TrainOptions {
    fn default() -> Self {
        TrainOptions {
            steps: 10_000,
            batch: 8,
            lr_encoder: 4e-5,
            lr_decoder: 4e-4,
            warmup: 0.02,
            half_life: 0.2,
            tau_start: 1.0,
            tau_end: 0.1,
            tau_hold: 0.2,
            tau_anneal_end: 0.4,
            clip: 0.05,
            beta_kld: 1.0,
            beta_reg: 0.001,
            sampled: true,
            init_noise: false,
            pool: 32,
            val_views: 0,
            epoch_steps: 0,
            seed: 0,
            bck_alpha_init: 0.0,
            target_norm: false,
            target_pca: 0,
            target_colour: 0.0,
        }
    }
}

impl TrainOptions {
    pub fn check(&self) -> Res<()> {
        let bad = |f: &str, m: &str| Err(format!("training options: `{f}` {m}"));
        if self.steps == 0 {
            return bad("steps", "must be positive");
        }
        if self.batch == 0 {
            return bad("batch", "must be positive");
        }
        for (f, v) in [
            ("lr_encoder", self.lr_encoder),
            ("lr_decoder", self.lr_decoder),
            ("clip", self.clip),
            ("beta_kld", self.beta_kld),
            ("beta_reg", self.beta_reg),
        ] {
            if !(v >= 0.0 && v.is_finite()) {
                return bad(f, "must be finite and ≥ 0");
            }
        }
        if !self.bck_alpha_init.is_finite() {
            return bad("bck_alpha_init", "must be finite");
        }
        if self.init_noise && self.sampled {
            return bad(
                "init_noise",
                "applies only with `sampled: false` (a sampled forward draws its own initial slots)",
            );
        }
        for (f, v) in [
            ("warmup", self.warmup),
            ("half_life", self.half_life),
            ("tau_hold", self.tau_hold),
            ("tau_anneal_end", self.tau_anneal_end),
        ] {
            if !(v >= 0.0 && v.is_finite()) {
                return bad(f, "must be a fraction of the steps ≥ 0");
            }
        }
        if self.tau_anneal_end < self.tau_hold {
            return bad("tau_anneal_end", "must not come before `tau_hold`");
        }
        for (f, v) in [("tau_start", self.tau_start), ("tau_end", self.tau_end)] {
            if !(v > 0.0 && v.is_finite()) {
                return bad(f, "must be positive");
            }
        }
        Ok(())
    }

    /// Learning-rate factor at `step` (0-based): min(1, (step+1)/W) · 0.5^(step/H).
    pub fn lr_factor(&self, step: u32) -> f32 {
        let s = self.steps as f64;
        let w = (self.warmup as f64 * s).max(1.0);
        let warm = ((step as f64 + 1.0) / w).min(1.0);
        let decay = if self.half_life > 0.0 {
            0.5f64.powf(step as f64 / (self.half_life as f64 * s))
        } else {
            1.0
        };
        (warm * decay) as f32
    }

    /// Gumbel temperature at `step`.
    pub fn tau(&self, step: u32) -> f32 {
        let s = self.steps as f64;
        let (a, b) = (self.tau_hold as f64 * s, self.tau_anneal_end as f64 * s);
        let t = step as f64;
        if t < a {
            self.tau_start
        } else if t >= b || b <= a {
            self.tau_end
        } else {
            let x = (t - a) / (b - a);
            let c = 0.5 * (1.0 + (std::f64::consts::PI * x).cos());
            (self.tau_end as f64 + (self.tau_start - self.tau_end) as f64 * c) as f32
        }
    }

    fn loss_weights(&self) -> LossWeights {
        LossWeights {
            beta_kld: self.beta_kld,
            beta_reg: self.beta_reg,
        }
    }
}

/// One optimisation step in the history.
#[derive(Clone, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct StepRecord {
    pub step: u32,
    pub loss: f64,
    pub rec: f64,
    pub kl: f64,
    pub reg: f64,
    pub grad_norm: f32,
    pub lr_factor: f32,
    pub tau: f32,
    /// `rec` over the training views' cell-mean loss ([`TargetStats::cell_mean_rec`]; None
    /// without target statistics): near 1, the decoder draws the cells' places only.
    #[serde(default)]
    pub rec_vs_cell_mean: Option<f64>,
}

/// One validation pass.
#[derive(Clone, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct ValRecord {
    pub step: u32,
    pub epoch: u32,
    pub fg_ari: Option<f64>,
    pub ident_accuracy: Option<f64>,
    pub views: usize,
}

/// What `last.safetensors` carries beyond weights and moments.
#[derive(Clone, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct TrainState {
    pub options: TrainOptions,
    pub step: u32,
    pub epoch: u32,
    pub best_ident: Option<f64>,
    pub steps: Vec<StepRecord>,
    pub val: Vec<ValRecord>,
    /// The target's per-channel statistics (`target_norm`).
    #[serde(default)]
    pub target_stats: Option<TargetStats>,
}

/// Per-channel mean and standard deviation of the cached features of a training split,
/// and with `target_pca` the leading principal axes of the standardised features.
#[derive(Clone, Debug, Default, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct TargetStats {
    pub mean: Vec<f32>,
    pub std: Vec<f32>,
    /// Tokens they were computed over.
    pub tokens: u64,
    /// Principal axes [k][channels], row-major, by decreasing variance (empty: none).
    #[serde(default)]
    pub components: Vec<f32>,
    /// Share of the standardised variance the axes carry.
    #[serde(default)]
    pub explained: f64,
    /// Mean and std of the cells' mean colour (R, G, B) and the factor the standardised
    /// colour is scaled by (`target_colour`; empty: no colour channels).
    #[serde(default)]
    pub colour_mean: Vec<f32>,
    #[serde(default)]
    pub colour_std: Vec<f32>,
    #[serde(default)]
    pub colour_scale: f32,
    /// The id of the cached features they were computed over (the scenes' `features`
    /// section: backbone, layer, input size, weights); empty in models made before it was
    /// recorded. Labelling checks scenes against it and can rebuild the backbone from it.
    #[serde(default)]
    pub features: String,
    /// The reconstruction loss per view (sum over cells and channels) of drawing every
    /// training view as the training views' mean target at each cell: what a decoder earns
    /// from the cell's place alone. A model whose loss stays at it draws nothing of the
    /// view itself (its slots carry nothing the decoder uses); 0: not computed.
    #[serde(default)]
    pub cell_mean_rec: f64,
    /// Identity prototypes [C][`width`] (unit rows; empty: none): with them a slot's code is
    /// the prototype nearest (by cosine) its pooled slot input, not argmax γ
    /// ([`crate::gold::prototype_codes`]; made by `sago-gold prototypes`).
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub prototypes: Vec<f32>,
    /// The slot input's objectness axis, made with the prototypes: its cells' mean
    /// [`width`] then their first principal axis [`width`] divided by the spread of the
    /// projections, signed so the image border (mostly table and wall) projects below the
    /// mean (empty: none). Prototypes pool a slot's cells weighted by it
    /// ([`crate::gold::cell_objectness`]).
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub objectness: Vec<f32>,
    /// The open codebook's threshold, made with the prototypes: an object-like slot whose
    /// pooled input is below this cosine to every code is far, and a scene's clusters of
    /// far slots whose centres are below it to every prototype are kinds the prototypes do
    /// not know, which open codes of their own ([`crate::open_codes`]). The
    /// [`crate::gold::NOVELTY_QUANTILE`] quantile of the training object slots' cosines
    /// to their nearest prototype (0: none, every slot takes the nearest prototype).
    #[serde(default, skip_serializing_if = "is_zero")]
    pub novelty: f32,
}

fn is_zero(v: &f32) -> bool {
    *v == 0.0
}

impl TargetStats {
    /// Over every view of `scenes` (f64 sums), whose features must all have the first
    /// scene's width and the grid of `cfg` ([`check_features`]); channels that never vary
    /// keep std 1. `pca` > 0 also finds that many principal axes of the standardised
    /// features (eigenvectors of their correlation matrix).
    pub fn of(scenes: &[PathBuf], cfg: &GoldConfig, pca: usize, colour: f32) -> Res<Self> {
        let mut acc: Option<Moments> = None;
        let mut col = Moments::new(3, false);
        let grid = cfg.grid().map_err(e)?;
        let mut id: Option<(String, &PathBuf)> = None;
        for p in scenes {
            let f = SceneFile::open(p).map_err(|err| err.to_string())?;
            // One split, one backbone: statistics over a mix would standardise neither.
            if let Some(x) = f.features() {
                match &id {
                    None => id = Some((x.backbone.to_string(), p)),
                    Some((first, q)) if *first != x.backbone => {
                        return Err(format!(
                            "{}: cached features are `{}`, but {} holds `{first}`: cache one backbone for the whole split",
                            p.display(),
                            x.backbone,
                            q.display()
                        ))
                    }
                    Some(_) => {}
                }
            }
            let m = match &mut acc {
                Some(m) => m,
                None => {
                    let channels = f.features().map_or(cfg.feat, |x| x.channels as usize);
                    if pca > channels {
                        return Err(format!(
                            "training options: `target_pca` {pca} exceeds the cached features' {channels} channels ({})",
                            p.display()
                        ));
                    }
                    acc.insert(Moments::new(channels, pca > 0))
                }
            };
            let x = check_features(&f, cfg, m.channels)?;
            let mut row = vec![0.0f64; m.channels];
            for r in x.data.chunks_exact(m.channels) {
                for (d, &b) in row.iter_mut().zip(r) {
                    *d = half::f16::from_bits(b).to_f64();
                }
                m.add(&row);
            }
            if colour > 0.0 {
                let (w, h) = (f.width() as usize, f.height() as usize);
                for v in 0..f.num_views() {
                    for c in cell_colours(f.image(v), w, h, grid).chunks_exact(3) {
                        col.add(&[c[0] as f64, c[1] as f64, c[2] as f64]);
                    }
                }
            }
        }
        let mut st = acc
            .unwrap_or_else(|| Moments::new(cfg.feat, false))
            .finish(pca);
        st.features = id.map(|(i, _)| i).unwrap_or_default();
        if colour > 0.0 {
            let cs = col.finish(0);
            // Standardised channels have unit variance each, the principal axes together
            // `explained` × channels.
            let feature_var = match st.components.is_empty() {
                true => st.channels() as f64,
                false => st.explained * st.channels() as f64,
            };
            st.colour_scale = (colour as f64 * feature_var / 3.0).sqrt() as f32;
            st.colour_mean = cs.mean;
            st.colour_std = cs.std;
        }
        st.cell_mean_rec = st.cell_mean_loss(scenes, cfg, grid)?;
        Ok(st)
    }

    /// [`TargetStats::cell_mean_rec`] over the views of `scenes`: Σ over cells and target
    /// channels of the variance across views (f64 sums of the transformed targets).
    fn cell_mean_loss(&self, scenes: &[PathBuf], cfg: &GoldConfig, grid: usize) -> Res<f64> {
        let n = grid * grid;
        let mut acc = CellMoments::new(n * self.width());
        for p in scenes {
            let f = SceneFile::open(p).map_err(|err| err.to_string())?;
            let x = check_features(&f, cfg, self.channels())?;
            let (w, h) = (f.width() as usize, f.height() as usize);
            for (v, fx) in x.data.chunks_exact(n * self.channels()).enumerate() {
                let cells = match self.has_colour() {
                    true => cell_colours(f.image(v), w, h, grid),
                    false => vec![],
                };
                acc.add(&self.apply(fx, &cells));
            }
        }
        Ok(acc.variance_sum())
    }

    /// Width of the features it applies to.
    pub fn channels(&self) -> usize {
        self.mean.len()
    }

    /// Width of the target it gives.
    pub fn width(&self) -> usize {
        self.feature_width() + self.colour_mean.len()
    }

    /// Width of its feature channels (without the colour).
    fn feature_width(&self) -> usize {
        match self.components.len() {
            0 => self.channels(),
            n => n / self.channels().max(1),
        }
    }

    /// One view's cached features [N × channels] (f16 bits) as the target [N × width];
    /// `cells` are the view's cell colours ([`cell_colours`], N × 3) when it has colour
    /// channels.
    pub fn apply(&self, x: &[u16], cells: &[f32]) -> Vec<f32> {
        let c = self.channels();
        let k = self.width();
        let mut out = Vec::with_capacity(x.len() / c.max(1) * k);
        let mut z = vec![0.0f32; c];
        for (p, row) in x.chunks_exact(c).enumerate() {
            for (i, &b) in row.iter().enumerate() {
                z[i] = (half::f16::from_bits(b).to_f32() - self.mean[i]) / self.std[i];
            }
            if self.components.is_empty() {
                out.extend_from_slice(&z);
            } else {
                for axis in self.components.chunks_exact(c) {
                    out.push(axis.iter().zip(&z).map(|(a, b)| a * b).sum());
                }
            }
            for (j, (m, sd)) in self.colour_mean.iter().zip(&self.colour_std).enumerate() {
                let v = cells.get(3 * p + j).copied().unwrap_or(*m);
                out.push(self.colour_scale * (v - m) / sd);
            }
        }
        out
    }

    /// Whether the target has colour channels (which [`Self::apply`] reads from the
    /// view's cells).
    pub fn has_colour(&self) -> bool {
        !self.colour_mean.is_empty()
    }
}

/// Per-entry sums over views of equal-shaped targets, for the variance across views.
struct CellMoments {
    s1: Vec<f64>,
    s2: Vec<f64>,
    views: u64,
}

impl CellMoments {
    fn new(len: usize) -> Self {
        CellMoments {
            s1: vec![0.0; len],
            s2: vec![0.0; len],
            views: 0,
        }
    }

    fn add(&mut self, target: &[f32]) {
        for ((a, b), &t) in self.s1.iter_mut().zip(self.s2.iter_mut()).zip(target) {
            *a += t as f64;
            *b += t as f64 * t as f64;
        }
        self.views += 1;
    }

    /// Σ over entries of the variance across views: the mean squared error per view of
    /// the entry-wise mean.
    fn variance_sum(&self) -> f64 {
        let nv = self.views.max(1) as f64;
        self.s1
            .iter()
            .zip(&self.s2)
            .map(|(a, b)| (b / nv - (a / nv) * (a / nv)).max(0.0))
            .sum()
    }
}

/// The cell of a g×g grid that pixel `i` (row-major) of a w×h view falls in.
pub fn pixel_cell(i: usize, w: usize, h: usize, g: usize) -> usize {
    (i / w.max(1)) * g / h.max(1) * g + (i % w.max(1)) * g / w.max(1)
}

/// Mean colour in [0, 1] of the pixels of an RGB8 image [H][W][3] each cell of a g×g grid
/// covers (pixel x falls in cell x·g / W), [g·g][3] row-major.
pub fn cell_colours(rgb: &[u8], w: usize, h: usize, g: usize) -> Vec<f32> {
    let mut sum = vec![0.0f64; g * g * 3];
    let mut count = vec![0u32; g * g];
    for i in 0..w * h {
        let cell = pixel_cell(i, w, h, g);
        count[cell] += 1;
        for j in 0..3 {
            sum[3 * cell + j] += rgb.get(3 * i + j).copied().unwrap_or(0) as f64;
        }
    }
    sum.iter()
        .enumerate()
        .map(|(i, &v)| (v / (255.0 * count[i / 3].max(1) as f64)) as f32)
        .collect()
}

/// Running first and second moments of feature rows, in f64.
pub struct Moments {
    pub channels: usize,
    s1: Vec<f64>,
    s2: Vec<f64>,
    /// Upper triangle of Σ x xᵀ (only when the principal axes are wanted).
    sxx: Vec<f64>,
    n: u64,
}

impl Moments {
    pub fn new(channels: usize, cross: bool) -> Self {
        Moments {
            channels,
            s1: vec![0.0; channels],
            s2: vec![0.0; channels],
            sxx: if cross {
                vec![0.0; channels * channels]
            } else {
                vec![]
            },
            n: 0,
        }
    }

    pub fn add(&mut self, row: &[f64]) {
        let c = self.channels;
        for (i, &v) in row.iter().enumerate() {
            self.s1[i] += v;
            self.s2[i] += v * v;
        }
        if !self.sxx.is_empty() {
            for i in 0..c {
                let (xi, dst) = (row[i], &mut self.sxx[i * c..(i + 1) * c]);
                for j in i..c {
                    dst[j] += xi * row[j];
                }
            }
        }
        self.n += 1;
    }

    /// Rows added.
    pub fn count(&self) -> u64 {
        self.n
    }

    /// The mean per channel and the covariance matrix [c][c] (all zeros without the cross
    /// moments).
    pub fn covariance(&self) -> (Vec<f64>, Vec<f64>) {
        let c = self.channels;
        let nf = self.n.max(1) as f64;
        let mean: Vec<f64> = self.s1.iter().map(|&a| a / nf).collect();
        let mut cov = vec![0.0f64; c * c];
        if !self.sxx.is_empty() {
            for i in 0..c {
                for j in i..c {
                    let v = self.sxx[i * c + j] / nf - mean[i] * mean[j];
                    cov[i * c + j] = v;
                    cov[j * c + i] = v;
                }
            }
        }
        (mean, cov)
    }

    /// Mean and std per channel (std 1 where a channel never varies) and, with `pca` > 0
    /// (which needs the cross moments), the `pca` leading eigenvectors of the
    /// correlation matrix.
    pub fn finish(&self, pca: usize) -> TargetStats {
        let c = self.channels;
        let nf = self.n.max(1) as f64;
        let mean: Vec<f64> = self.s1.iter().map(|&a| a / nf).collect();
        let std: Vec<f64> = mean
            .iter()
            .zip(&self.s2)
            .map(|(&m, &b)| {
                let var = (b / nf - m * m).max(0.0);
                if var > 1e-12 {
                    var.sqrt()
                } else {
                    1.0
                }
            })
            .collect();
        let (mut components, mut explained) = (vec![], 0.0);
        if pca > 0 && !self.sxx.is_empty() {
            let (_, mut a) = self.covariance();
            for i in 0..c {
                for j in 0..c {
                    a[i * c + j] /= std[i] * std[j];
                }
            }
            let total: f64 = (0..c).map(|i| a[i * c + i]).sum();
            let (values, vectors) = crate::linalg::sym_eigen(&mut a, c);
            let k = pca.min(c);
            explained = values[..k].iter().sum::<f64>() / total.max(1e-30);
            components = vectors[..k * c].iter().map(|&v| v as f32).collect();
        }
        TargetStats {
            mean: mean.iter().map(|&v| v as f32).collect(),
            std: std.iter().map(|&v| v as f32).collect(),
            tokens: self.n,
            components,
            explained,
            ..TargetStats::default()
        }
    }
}

/// Result of a run.
#[derive(Clone, Debug, serde::Serialize)]
pub struct TrainSummary {
    pub steps: u32,
    pub epochs: u32,
    pub images: u64,
    pub seconds: f64,
    pub images_per_second: f64,
    pub first_loss: Option<f64>,
    pub last_loss: Option<f64>,
    pub val: Vec<ValRecord>,
    pub best_ident: Option<f64>,
    /// Stopped on request before `steps` (the checkpoint is written).
    pub interrupted: bool,
}

/// A training view: the image as [1, 3, H, W] floats in [0, 1], and for backbone `cached`
/// its cached features [N, F] (the target).
pub struct PooledView {
    pub image: Vec<f32>,
    pub w: usize,
    pub h: usize,
    pub target: Option<Vec<f32>>,
}

impl PooledView {
    /// From an RGB8 image [H][W][3].
    pub fn from_rgb(rgb: &[u8], w: usize, h: usize) -> Self {
        PooledView {
            image: crate::rgb_to_chw(rgb),
            w,
            h,
            target: None,
        }
    }

    /// The view's image [1, 3, H, W] and, with a target, the target [N, F] as inputs of
    /// `g`, named `{prefix}.image` and `{prefix}.target`.
    fn inputs(&self, g: &mut Graph, prefix: &str, feat: usize) -> Res<(Tensor, Option<Tensor>)> {
        let img = g
            .input(
                &format!("{prefix}.image"),
                &[1, 3, self.h, self.w],
                &self.image,
            )
            .map_err(e)?;
        let target = match &self.target {
            Some(t) => Some(
                g.input(
                    &format!("{prefix}.target"),
                    &[t.len() / feat.max(1), feat],
                    t,
                )
                .map_err(e)?,
            ),
            None => None,
        };
        Ok((img, target))
    }
}

/// A `cached` model's target: the scene's features section, which must hold the model's
/// grid and `feat` channels (the model's `feat`, or the width a [`TargetStats`] projects
/// from), else an error naming the scene and the command that makes them.
pub(crate) fn check_features<'f>(
    f: &'f SceneFile,
    cfg: &GoldConfig,
    feat: usize,
) -> Res<sago_datasets::FeaturesRef<'f>> {
    let grid = cfg.grid().map_err(e)?;
    let Some(x) = f.features() else {
        return Err(format!(
            "{}: no cached features; the model's backbone is `cached`: run `sago-gold features --data SCENES` first",
            f.path().display()
        ));
    };
    if (x.grid_h as usize, x.grid_w as usize, x.channels as usize) != (grid, grid, feat) {
        return Err(format!(
            "{}: cached features ({}) are {}x{}x{}, the model needs {grid}x{grid}x{feat} (its {} x feat)",
            f.path().display(),
            x.backbone,
            x.grid_h,
            x.grid_w,
            x.channels,
            if cfg.uses_cnn() { "CNN grid" } else { "feature_grid" }
        ));
    }
    Ok(x)
}

/// The first `views` views of a scene for a model of `cfg`, with backbone `cached` their
/// features ([`check_features`]), standardised (and projected) by `stats` when given.
pub fn scene_views(
    f: &SceneFile,
    cfg: &GoldConfig,
    stats: Option<&TargetStats>,
    views: usize,
) -> Res<Vec<PooledView>> {
    let (w, h) = (f.width() as usize, f.height() as usize);
    let cached = cfg.backbone == sago_engine::gold::Backbone::Cached;
    if cached {
        check_features(f, cfg, stats.map_or(cfg.feat, TargetStats::channels))?;
    }
    (0..views.min(f.num_views()))
        .map(|v| {
            Ok(PooledView {
                image: crate::rgb_to_chw(f.image(v)),
                w,
                h,
                target: match cached {
                    true => Some(view_target(f, cfg, stats, v)?),
                    false => None,
                },
            })
        })
        .collect()
}

/// View `v`'s target [N × feat] for a `cached` model, whose features [`check_features`]
/// has checked: the cached features, transformed by `stats` when given.
pub fn view_target(
    f: &SceneFile,
    cfg: &GoldConfig,
    stats: Option<&TargetStats>,
    v: usize,
) -> Res<Vec<f32>> {
    let x = f.features_view(v).unwrap_or(&[]);
    let (w, h) = (f.width() as usize, f.height() as usize);
    image_target(f.image(v), w, h, cfg, stats, x)
}

/// The slot input and target of an RGB8 image [h][w][3] whose backbone features (f16 bits,
/// [grid²][channels]) are `x`: standardised, projected and with the cell colours appended
/// as `stats` says, else the features as they are.
pub fn image_target(
    rgb: &[u8],
    w: usize,
    h: usize,
    cfg: &GoldConfig,
    stats: Option<&TargetStats>,
    x: &[u16],
) -> Res<Vec<f32>> {
    Ok(match stats {
        Some(st) => {
            let cells = match st.has_colour() {
                true => cell_colours(rgb, w, h, cfg.grid().map_err(e)?),
                false => vec![],
            };
            st.apply(x, &cells)
        }
        None => x
            .iter()
            .map(|&b| half::f16::from_bits(b).to_f32())
            .collect(),
    })
}

fn e(err: sago_engine::Error) -> String {
    err.to_string()
}

/// The training session: the engine's recorded step (model, gradients, optimiser) and
/// the run's state.
pub struct Trainer<'c> {
    ctx: &'c Context,
    pub config: GoldConfig,
    pub stepper: GoldStepper,
    pub state: TrainState,
}

/// Sets the background decoder's alpha bias (every (F+1)-th output, the alpha logit of
/// each patch) to `value`.
pub fn set_bck_alpha(w: &mut GoldWeights, value: f32) -> Res<()> {
    if !w.config.background {
        return match value == 0.0 {
            true => Ok(()),
            false => Err(
                "training options: `bck_alpha_init` needs a background slot (the configuration has `background: false`)".into(),
            ),
        };
    }
    let f = w.config.feat;
    let name = format!("{}.decoder_bck.2.bias", sago_engine::gold::DEC);
    let bias = w
        .tensors
        .get_mut(&name)
        .ok_or_else(|| format!("initial weights lack `{name}`"))?;
    for a in bias.data.iter_mut().skip(f).step_by(f + 1) {
        *a = value;
    }
    Ok(())
}

impl<'c> Trainer<'c> {
    /// A fresh run from `init_weights(config, seed)`.
    pub fn new(ctx: &'c Context, config: GoldConfig, options: TrainOptions) -> Res<Self> {
        options.check()?;
        let mut w = init_weights(&config, options.seed as u32).map_err(e)?;
        set_bck_alpha(&mut w, options.bck_alpha_init)?;
        Self::from_weights(ctx, &w, options, None)
    }

    fn from_weights(
        ctx: &'c Context,
        w: &GoldWeights,
        options: TrainOptions,
        moments: Option<&BTreeMap<String, HostTensor>>,
    ) -> Res<Self> {
        let model = GoldTrainable::upload(ctx, w).map_err(e)?;
        let grads = model.grads(ctx).map_err(e)?;
        let adam = AdamConfig {
            beta1: 0.9,
            beta2: 0.999,
            eps: 1e-8,
        };
        let clip = (options.clip > 0.0).then_some(options.clip);
        let opt = GoldOptimizer::new(ctx, &model, &grads, adam, clip).map_err(e)?;
        if let Some(mm) = moments {
            for (p, st) in opt.params.iter().zip(&opt.states) {
                for (kind, buf) in [("m", &st.m), ("v", &st.v)] {
                    let key = format!("adam.{kind}.{}", p.tensor.name);
                    let t = mm
                        .get(&key)
                        .ok_or_else(|| format!("checkpoint: Adam moment `{key}` is missing"))?;
                    if t.data.len() != st.count as usize {
                        return Err(format!(
                            "checkpoint: Adam moment `{key}` has {} values, {} expected",
                            t.data.len(),
                            st.count
                        ));
                    }
                    ctx.upload(buf, 0, bytemuck::cast_slice(&t.data))
                        .map_err(e)?;
                }
            }
        }
        Ok(Trainer {
            ctx,
            config: w.config.clone(),
            stepper: GoldStepper::new(model, grads, opt),
            state: TrainState {
                options,
                step: 0,
                epoch: 0,
                best_ident: None,
                steps: vec![],
                val: vec![],
                target_stats: None,
            },
        })
    }

    /// Resumes from a `last.safetensors` checkpoint; `steps` may extend the run, `options`
    /// replace its options (of the same batch).
    pub fn resume(
        ctx: &'c Context,
        path: &Path,
        steps: Option<u32>,
        options: Option<TrainOptions>,
    ) -> Res<Self> {
        let (tensors, meta) = safetensors::read(path).map_err(e)?;
        let what = path.display().to_string();
        let cfg_json = meta
            .get(CONFIG_KEY)
            .ok_or_else(|| format!("{what}: no `{CONFIG_KEY}` metadata (not a checkpoint)"))?;
        let config: GoldConfig = serde_json::from_str(cfg_json)
            .map_err(|err| format!("{what}: metadata `{CONFIG_KEY}`: {err}"))?;
        let st_json = meta.get(STATE_KEY).ok_or_else(|| {
            format!("{what}: no `{STATE_KEY}` metadata (a model file, not a training checkpoint)")
        })?;
        let mut state: TrainState = serde_json::from_str(st_json)
            .map_err(|err| format!("{what}: metadata `{STATE_KEY}`: {err}"))?;
        if let Some(o) = options {
            if o.batch != state.options.batch {
                return Err(format!(
                    "{what}: the checkpoint trains batches of {}, the options give `batch` {}: a resumed run keeps its batch",
                    state.options.batch, o.batch
                ));
            }
            state.options = o;
        }
        if let Some(s) = steps {
            state.options.steps = s;
        }
        state.options.check()?;
        let w = GoldWeights::new(config, tensors.clone(), &what).map_err(e)?;
        let mut t = Self::from_weights(ctx, &w, state.options.clone(), Some(&tensors))
            .map_err(|err| format!("{what}: {err}"))?;
        t.state = state;
        Ok(t)
    }

    /// Current weights on the host.
    /// The model as validated at this step: the weights, with τ the schedule's Gumbel
    /// temperature at this step (what validation and training used), so that inference
    /// runs the model at the temperature it learned.
    pub fn weights(&self) -> Res<GoldWeights> {
        let tensors = download_params(self.ctx, &self.stepper.opt.params).map_err(e)?;
        let mut cfg = self.config.clone();
        cfg.tau = self.state.options.tau(self.state.step);
        GoldWeights::new(cfg, tensors, "trained").map_err(e)
    }

    /// Writes the checkpoint (weights, moments, state) atomically.
    pub fn save_checkpoint(&self, path: &Path) -> Res<()> {
        let mut tensors = download_params(self.ctx, &self.stepper.opt.params).map_err(e)?;
        for (p, st) in self.stepper.opt.params.iter().zip(&self.stepper.opt.states) {
            for (kind, buf) in [("m", &st.m), ("v", &st.v)] {
                let data: Vec<f32> = self.ctx.download_vec(buf, st.count as usize).map_err(e)?;
                tensors.insert(
                    format!("adam.{kind}.{}", p.tensor.name),
                    HostTensor {
                        shape: vec![data.len()],
                        data,
                    },
                );
            }
        }
        let mut meta = BTreeMap::new();
        meta.insert(
            CONFIG_KEY.to_string(),
            serde_json::to_string(&self.config).map_err(|err| err.to_string())?,
        );
        meta.insert(
            STATE_KEY.to_string(),
            serde_json::to_string(&self.state).map_err(|err| err.to_string())?,
        );
        let bytes = safetensors::serialize(&tensors, &meta);
        crate::write_atomic(path, &bytes).map_err(|err| format!("{}: {err}", path.display()))
    }

    /// One optimisation step on a batch of views (the engine's [`GoldStepper`]).
    pub fn step(&mut self, batch: &[PooledView]) -> Res<StepRecord> {
        let o = &self.state.options;
        let step = self.state.step;
        let tau = o.tau(step);
        let lrf = o.lr_factor(step);
        let (lr_e, lr_d) = (o.lr_encoder * lrf, o.lr_decoder * lrf);
        let base = (o.seed as u32) ^ step.wrapping_mul(0x9e37_79b9);
        let draws = (0..batch.len())
            .map(|b| {
                let draw = sago_engine::nn::random::hash(base ^ b as u32);
                // `check` allows init_noise only unsampled: a sampled forward draws its
                // initial slots from its own seed.
                (
                    o.sampled.then_some(draw),
                    o.init_noise.then_some(draw ^ 0x1d17_5eed),
                )
            })
            .collect();
        let setting = StepSetting {
            tau,
            draws,
            loss: o.loss_weights(),
        };
        let images: Vec<StepImage> = batch
            .iter()
            .map(|v| StepImage {
                image: &v.image,
                h: v.h,
                w: v.w,
                target: v.target.as_deref(),
            })
            .collect();
        let r = self
            .stepper
            .step(self.ctx, &images, &setting, step + 1, (lr_e, lr_d))
            .map_err(|err| format!("training step {step}: {err}"))?;
        let sum = r.mean;
        self.state.step += 1;
        let rec = StepRecord {
            step,
            loss: sum.total,
            rec: sum.rec,
            kl: sum.kl_ext + sum.kl_bck + sum.kl_gamma,
            reg: sum.reg,
            grad_norm: r.grad_norm,
            lr_factor: lrf,
            tau,
            rec_vs_cell_mean: self
                .state
                .target_stats
                .as_ref()
                .filter(|st| st.cell_mean_rec > 0.0)
                .map(|st| sum.rec / st.cell_mean_rec),
        };
        self.state.steps.push(rec.clone());
        Ok(rec)
    }

    /// Decoder-mask FG-ARI and identification accuracy over validation scenes.
    pub fn validate(&self, scenes: &[PathBuf]) -> Res<ValRecord> {
        let cfg = &self.config;
        let (k, grid) = (cfg.num_slots, cfg.grid().map_err(e)?);
        let tau = self.state.options.tau(self.state.step);
        let mut scorer = crate::gold::GoldScorer::new(k);
        for item in SceneStream::open(scenes.to_vec()) {
            let item = item.map_err(|err| err.to_string())?;
            let f = &item.scene;
            let name = f.path().display().to_string();
            let (w, h) = (f.width() as usize, f.height() as usize);
            let classes = f.instance_classes().map(|c| c.to_vec()).unwrap_or_default();
            let nv = match self.state.options.val_views {
                0 => f.num_views(),
                n => f.num_views().min(n as usize),
            };
            // The training forward (deterministic) needs backbone `cached`'s target too.
            let views = scene_views(f, cfg, self.state.target_stats.as_ref(), nv)?;
            for (v, pv) in views.iter().enumerate() {
                let Some(mask) = f.mask(v) else {
                    return Err(format!(
                        "{name}: view {v} has no instance mask; validation needs ground truth"
                    ));
                };
                let mut g = Graph::new(self.ctx).map_err(e)?;
                let (img, target) = pv.inputs(&mut g, "gold.val", cfg.feat)?;
                let acts = self
                    .stepper
                    .model
                    .forward_target(&mut g, &img, target.as_ref(), tau, None, None)
                    .map_err(e)?;
                let m = acts.masks.reshape(&[k, grid, grid]).map_err(e)?;
                let up = g.resize("gold.val.masks", &m, h, w).map_err(e)?;
                let prog = self.ctx.build(&g.rec).map_err(e)?;
                self.ctx.run(&prog).map_err(e)?;
                let masks = up.download(self.ctx).map_err(e)?;
                let gamma = acts.gamma.download(self.ctx).map_err(e)?;
                let c = cfg.num_cls;
                let codes: Vec<u32> = gamma
                    .chunks(c)
                    .map(|row| crate::gold::argmax(row) as u32)
                    .collect();
                let gt: Vec<u32> = (0..w * h).map(|i| mask.get(i) as u32).collect();
                scorer.add_view(&format!("{name}: view {v}"), &gt, &masks, &codes, &classes)?;
            }
        }
        Ok(ValRecord {
            step: self.state.step,
            epoch: self.state.epoch,
            fg_ari: scorer.fg_ari(),
            ident_accuracy: scorer.ident_accuracy(),
            views: scorer.views(),
        })
    }
}

/// Scene files of a split folder (or one file), sorted.
fn split_scenes(dir: &Path, what: &str) -> Res<Vec<PathBuf>> {
    let paths = crate::gold::scene_paths(dir)?;
    if paths.is_empty() {
        return Err(format!("{}: no .sago scenes for {what}", dir.display()));
    }
    Ok(paths)
}

/// Progress callbacks of [`train`].
pub trait Progress {
    fn step(&mut self, _rec: &StepRecord, _total: u32) {}
    fn val(&mut self, _rec: &ValRecord) {}
    /// A line about the run's set-up (e.g. statistics it computes before the first step).
    fn line(&mut self, _line: &str) {}
    /// Polled after every step: true stops the run after writing the checkpoint.
    fn stop(&self) -> bool {
        false
    }
}

impl Progress for () {}

/// How [`train`] starts (built once per run: its size does not matter).
#[allow(clippy::large_enum_variant)]
pub enum Start {
    Fresh {
        config: GoldConfig,
        options: TrainOptions,
    },
    /// Continue from `out/last.safetensors` (its configuration and options), optionally to
    /// another total step count, and with other options (the same batch: schedules are
    /// fractions of the steps, so a longer run may keep its rate continuous with a longer
    /// half-life).
    Resume {
        steps: Option<u32>,
        options: Option<TrainOptions>,
    },
}

/// Runs (or continues) a training run into `out`.
pub fn train(
    data: &Path,
    val: &Path,
    out: &Path,
    start: Start,
    progress: &mut dyn Progress,
) -> Res<TrainSummary> {
    if let Start::Fresh { config, options } = &start {
        config.check().map_err(e)?;
        options.check()?;
    }
    let train_scenes = split_scenes(data, "training")?;
    let val_scenes = split_scenes(val, "validation")?;
    std::fs::create_dir_all(out).map_err(|err| format!("{}: {err}", out.display()))?;
    let last = out.join("last.safetensors");
    let ctx = Context::new().map_err(e)?;
    let summary = {
        let mut t = match start {
            Start::Resume { steps, options } => {
                if !last.is_file() {
                    return Err(format!("{}: no checkpoint to resume from", last.display()));
                }
                Trainer::resume(&ctx, &last, steps, options)?
            }
            Start::Fresh { config, options } => Trainer::new(&ctx, config, options)?,
        };
        run(&mut t, &train_scenes, &val_scenes, out, progress)?
    };
    ctx.close().map_err(e)?;
    Ok(summary)
}

fn run(
    t: &mut Trainer,
    train_scenes: &[PathBuf],
    val_scenes: &[PathBuf],
    out: &Path,
    progress: &mut dyn Progress,
) -> Res<TrainSummary> {
    let start = std::time::Instant::now();
    let pca = t.state.options.target_pca as usize;
    let colour = t.state.options.target_colour;
    if !(colour >= 0.0 && colour.is_finite()) {
        return Err(format!(
            "training options: `target_colour` {colour} must be a finite share ≥ 0"
        ));
    }
    if t.state.options.target_norm || pca > 0 || colour > 0.0 {
        if t.config.backbone != sago_engine::gold::Backbone::Cached {
            return Err(
                "training options: `target_norm`, `target_pca` and `target_colour` need backbone `cached`".into(),
            );
        }
        let extra = if colour > 0.0 { 3 } else { 0 };
        if pca > 0 && pca + extra != t.config.feat {
            return Err(format!(
                "training options: `target_pca` {pca}{} needs the model's `feat` to be {} (it is {})",
                if extra > 0 { " with `target_colour`" } else { "" },
                pca + extra,
                t.config.feat
            ));
        }
        if t.state.target_stats.is_none() {
            progress.line(&format!(
                "target statistics over {} training scenes{}",
                train_scenes.len(),
                if pca > 0 {
                    format!(", {pca} principal axes")
                } else {
                    String::new()
                }
            ));
            let st = TargetStats::of(train_scenes, &t.config, pca, colour)?;
            if pca > 0 {
                progress.line(&format!(
                    "{pca} of {} standardised channels' principal axes carry {:.1}% of the variance",
                    st.channels(),
                    100.0 * st.explained
                ));
            }
            if colour > 0.0 {
                progress.line(&format!(
                    "cell colour appended, scaled by {:.2} to {colour} of the features' variance",
                    st.colour_scale
                ));
            }
            progress.line(&format!(
                "the training views' mean target at each cell scores rec {:.1} per view: a model near it draws the cells' places, not the view",
                st.cell_mean_rec
            ));
            t.state.target_stats = Some(st);
        }
        if let Some(st) = &t.state.target_stats {
            if st.width() != t.config.feat {
                return Err(format!(
                    "training options: the target is {} channels wide ({} cached{}{}), the model's `feat` is {}",
                    st.width(),
                    st.channels(),
                    if pca > 0 { format!(", {pca} principal axes") } else { String::new() },
                    if st.has_colour() { ", 3 colour" } else { "" },
                    t.config.feat
                ));
            }
        }
    }
    let steps = t.state.options.steps;
    let batch = t.state.options.batch as usize;
    let pool_target = (t.state.options.pool as usize).max(batch);
    let mut images = 0u64;
    let first_loss = t.state.steps.first().map(|s| s.loss);
    let epoch_steps = t.state.options.epoch_steps;
    let mut interrupted = false;
    while t.state.step < steps && !interrupted {
        // One pass over the training views, in a fresh random scene and view order.
        let mut rng = rand_pcg::Pcg64::seed_from_u64(
            t.state.options.seed ^ (t.state.epoch as u64).wrapping_mul(0x9e37_79b9_7f4a_7c15),
        );
        let mut order = train_scenes.to_vec();
        order.shuffle(&mut rng);
        let mut stream = SceneStream::open(order).peekable();
        let mut pool: Vec<PooledView> = vec![];
        let epoch_start = t.state.step;
        loop {
            if epoch_steps > 0 && t.state.step - epoch_start >= epoch_steps {
                break;
            }
            while pool.len() < pool_target {
                let Some(item) = stream.next() else { break };
                let item = item.map_err(|err| err.to_string())?;
                let f = &item.scene;
                let stats = t.state.target_stats.as_ref();
                pool.extend(scene_views(f, &t.config, stats, f.num_views())?);
            }
            if pool.is_empty() || t.state.step >= steps {
                break;
            }
            let mut b = vec![];
            while b.len() < batch && !pool.is_empty() {
                let i = rng.gen_range(0..pool.len());
                b.push(pool.swap_remove(i));
            }
            let rec = t.step(&b)?;
            images += b.len() as u64;
            progress.step(&rec, steps);
            if progress.stop() {
                interrupted = true;
                break;
            }
        }
        if interrupted {
            t.save_checkpoint(&out.join("last.safetensors"))?;
            write_history(out, &t.state)?;
            break;
        }
        t.state.epoch += 1;
        let v = t.validate(val_scenes)?;
        progress.val(&v);
        let better = match (v.ident_accuracy, t.state.best_ident) {
            (Some(a), Some(b)) => a > b,
            (Some(_), None) => true,
            _ => t.state.best_ident.is_none() && t.state.val.is_empty(),
        };
        t.state.val.push(v.clone());
        if better {
            t.state.best_ident = v.ident_accuracy.or(t.state.best_ident);
            let w = t.weights()?;
            crate::gold::write_model(
                &out.join("best.safetensors"),
                &w,
                t.state.target_stats.as_ref(),
            )?;
        }
        t.save_checkpoint(&out.join("last.safetensors"))?;
        write_history(out, &t.state)?;
    }
    let secs = start.elapsed().as_secs_f64();
    Ok(TrainSummary {
        steps: t.state.step,
        epochs: t.state.epoch,
        images,
        seconds: secs,
        images_per_second: images as f64 / secs.max(1e-9),
        first_loss: first_loss.or(t.state.steps.first().map(|s| s.loss)),
        last_loss: t.state.steps.last().map(|s| s.loss),
        val: t.state.val.clone(),
        best_ident: t.state.best_ident,
        interrupted,
    })
}

/// `history.json` and `curves.png` (loss per step, log scale; validation FG-ARI and
/// identification accuracy per epoch), both written atomically.
fn write_history(out: &Path, st: &TrainState) -> Res<()> {
    let json = serde_json::to_vec_pretty(&serde_json::json!({"steps": st.steps, "val": st.val}))
        .map_err(|err| err.to_string())?;
    let p = out.join("history.json");
    crate::write_atomic(&p, &json).map_err(|err| format!("{}: {err}", p.display()))?;
    let png = curves_png(st)?;
    let p = out.join("curves.png");
    crate::write_atomic(&p, &png).map_err(|err| format!("{}: {err}", p.display()))
}

/// Two panels, 480×200 each: log10 of the training loss (grey: per step, black: running
/// mean of 16), and the validation curves in [0, 1] (blue: FG-ARI, red: identification
/// accuracy), on white with a light frame.
pub fn curves_png(st: &TrainState) -> Res<Vec<u8>> {
    let (w, ph) = (480usize, 200usize);
    let h = 2 * ph;
    let mut img = vec![255u8; w * h * 3];
    let mut put = |x: usize, y: usize, c: [u8; 3]| {
        if x < w && y < h {
            img[(y * w + x) * 3..(y * w + x) * 3 + 3].copy_from_slice(&c);
        }
    };
    for x in 0..w {
        for y in [0, ph - 1, ph, h - 1] {
            put(x, y, [200, 200, 200]);
        }
    }
    for y in 0..h {
        put(0, y, [200, 200, 200]);
        put(w - 1, y, [200, 200, 200]);
    }
    let line =
        |put: &mut dyn FnMut(usize, usize, [u8; 3]), pts: &[(f64, f64)], y0: usize, c: [u8; 3]| {
            for win in pts.windows(2) {
                let (a, b) = (win[0], win[1]);
                let n = ((b.0 - a.0).abs().max((b.1 - a.1).abs()) as usize).max(1);
                for i in 0..=n {
                    let t = i as f64 / n as f64;
                    let x = a.0 + (b.0 - a.0) * t;
                    let y = a.1 + (b.1 - a.1) * t;
                    put(x.round() as usize, y0 + y.round() as usize, c);
                }
            }
        };
    let steps = st.options.steps.max(1) as f64;
    let xs = |s: u32| 4.0 + (w as f64 - 8.0) * s as f64 / steps;
    let logs: Vec<(u32, f64)> = st
        .steps
        .iter()
        .filter(|r| r.loss > 0.0 && r.loss.is_finite())
        .map(|r| (r.step, r.loss.log10()))
        .collect();
    if !logs.is_empty() {
        let lo = logs.iter().map(|p| p.1).fold(f64::INFINITY, f64::min);
        let hi = logs.iter().map(|p| p.1).fold(f64::NEG_INFINITY, f64::max);
        let span = (hi - lo).max(1e-6);
        let ys = |v: f64| 4.0 + (ph as f64 - 8.0) * (1.0 - (v - lo) / span);
        let raw: Vec<(f64, f64)> = logs.iter().map(|&(s, v)| (xs(s), ys(v))).collect();
        line(&mut put, &raw, 0, [170, 170, 170]);
        let mean: Vec<(f64, f64)> = (0..logs.len())
            .map(|i| {
                let a = i.saturating_sub(15);
                let m = logs[a..=i].iter().map(|p| p.1).sum::<f64>() / (i + 1 - a) as f64;
                (xs(logs[i].0), ys(m))
            })
            .collect();
        line(&mut put, &mean, 0, [0, 0, 0]);
    }
    let ys = |v: f64| 4.0 + (ph as f64 - 8.0) * (1.0 - v.clamp(0.0, 1.0));
    for (pick, c) in [
        (
            &(|r: &ValRecord| r.fg_ari) as &dyn Fn(&ValRecord) -> Option<f64>,
            [30, 90, 220],
        ),
        (&|r: &ValRecord| r.ident_accuracy, [220, 40, 40]),
    ] {
        let pts: Vec<(f64, f64)> = st
            .val
            .iter()
            .filter_map(|r| pick(r).map(|v| (xs(r.step), ys(v))))
            .collect();
        line(&mut put, &pts, ph, c);
        for &(x, y) in &pts {
            for dx in 0..3 {
                for dy in 0..3 {
                    put(
                        (x as usize + dx).saturating_sub(1),
                        ph + (y as usize + dy).saturating_sub(1),
                        c,
                    );
                }
            }
        }
    }
    let mut buf = vec![];
    sago_datasets::image_io::write_png_to(
        &mut buf,
        Path::new("curves.png"),
        w as u32,
        h as u32,
        3,
        &img,
    )
    .map_err(|err| err.to_string())?;
    Ok(buf)
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The rows' f16 rounding (2^-11 relative, of values up to ~6 std from the mean) leaves
    /// the plane by up to ~3e-3 std; f32 storage of the axes adds ~1e-7.
    const PCA_TOL: f32 = 5e-3;

    #[test]
    fn principal_axes_recover_a_planted_plane() {
        // Rows x = a·u + b·v + offset, 6 channels with very different scales: the
        // standardised rows lie in a plane, which two axes must carry entirely.
        let scale = [1.0, 40.0, 0.02, 3.0, 7.0, 0.5];
        let (u, v) = (
            [1.0, -0.5, 0.3, 0.0, 2.0, 1.0],
            [0.2, 1.0, -1.0, 0.7, 0.0, -0.4],
        );
        let mut m = Moments::new(6, true);
        let mut rows = vec![];
        for seed in 3u32..503 {
            let a = sago_engine::nn::random::normal(seed, 0);
            let b = sago_engine::nn::random::normal(seed, 1);
            let row: Vec<f64> = (0..6)
                .map(|i| scale[i] * (a * u[i] + b * v[i] + i as f64))
                .map(|x| half::f16::from_f64(x).to_f64())
                .collect();
            m.add(&row);
            rows.push(row);
        }
        let st = m.finish(2);
        assert_eq!((st.channels(), st.width(), st.tokens), (6, 2, 500));
        // Only the f16 rounding of the rows leaves the plane.
        assert!((st.explained - 1.0).abs() < 1e-5, "{}", st.explained);
        // Projecting onto the axes and back reproduces each standardised row.
        for row in rows.iter().take(50) {
            let bits: Vec<u16> = row
                .iter()
                .map(|&x| half::f16::from_f64(x).to_bits())
                .collect();
            let y = st.apply(&bits, &[]);
            for (i, &b) in bits.iter().enumerate() {
                let z = (half::f16::from_bits(b).to_f32() - st.mean[i]) / st.std[i];
                let back: f32 = (0..2).map(|k| y[k] * st.components[k * 6 + i]).sum();
                assert!(
                    (back - z).abs() < PCA_TOL * (1.0 + z.abs()),
                    "{back} vs {z}"
                );
            }
        }
        // Without axes, `apply` only standardises.
        let plain = m.finish(0);
        assert_eq!(plain.width(), 6);
        assert!(plain.components.is_empty());
    }

    #[test]
    fn cell_colours_average_each_cells_pixels_and_colour_channels_follow_the_features() {
        // 5×3 pixels on a 2×2 grid: columns 0–2 fall in cell column 0 (x·2/5 < 1), rows
        // 0–1 in cell row 0; each pixel's red is its x, green its y, blue 255.
        let (w, h) = (5, 3);
        let rgb: Vec<u8> = (0..w * h)
            .flat_map(|i| [(i % w) as u8, (i / w) as u8, 255])
            .collect();
        let c = cell_colours(&rgb, w, h, 2);
        let want = [
            [1.0, 0.5], // cell (0, 0): x 0..3, y 0..2
            [3.5, 0.5], // (0, 1): x 3..5
            [1.0, 2.0], // (1, 0): y 2
            [3.5, 2.0],
        ];
        for (cell, [r, g]) in want.iter().enumerate() {
            let got = &c[3 * cell..3 * cell + 3];
            let exp = [r / 255.0, g / 255.0, 1.0];
            for (a, b) in got.iter().zip(exp) {
                assert!((a - b).abs() < 1e-6, "cell {cell}: {got:?} vs {exp:?}");
            }
        }
        // The standardised colour follows the features, scaled by colour_scale.
        let st = TargetStats {
            mean: vec![1.0, 0.0],
            std: vec![2.0, 1.0],
            tokens: 4,
            components: vec![],
            explained: 0.0,
            colour_mean: vec![0.5, 0.5, 0.5],
            colour_std: vec![0.25, 0.5, 1.0],
            colour_scale: 3.0,
            features: String::new(),
            cell_mean_rec: 0.0,
            prototypes: vec![],
            objectness: vec![],
            novelty: 0.0,
        };
        assert_eq!(st.width(), 5);
        let bits: Vec<u16> = [3.0f32, 2.0, 1.0, -1.0]
            .iter()
            .map(|&v| half::f16::from_f32(v).to_bits())
            .collect();
        let y = st.apply(&bits, &[0.75, 0.0, 0.5, 0.5, 1.0, 1.5]);
        assert_eq!(y, vec![1.0, 2.0, 3.0, -3.0, 0.0, 0.0, -1.0, 0.0, 3.0, 3.0]);
    }

    #[test]
    fn cell_mean_loss_is_the_squared_error_of_the_per_entry_mean() {
        // Three views of two entries: entry 0 is always 2 (no error), entry 1 takes 0, 3
        // and 6 (mean 3, errors 9 + 0 + 9 over 3 views = 6 per view).
        let mut m = CellMoments::new(2);
        for t in [[2.0f32, 0.0], [2.0, 3.0], [2.0, 6.0]] {
            m.add(&t);
        }
        assert!(
            (m.variance_sum() - 6.0).abs() < 1e-12,
            "{}",
            m.variance_sum()
        );
        assert_eq!(CellMoments::new(3).variance_sum(), 0.0);
    }

    #[test]
    fn schedules_follow_the_official_shape() {
        let o = TrainOptions {
            steps: 500_000,
            ..TrainOptions::default()
        };
        // Warm-up over 10k steps, then halving every 100k.
        assert!((o.lr_factor(0) - 1e-4).abs() < 1e-9);
        assert!((o.lr_factor(9_999) - 0.5f32.powf(0.09999)).abs() < 1e-5);
        assert!((o.lr_factor(100_000) - 0.5).abs() < 1e-6);
        assert!((o.lr_factor(300_000) - 0.125).abs() < 1e-6);
        // τ = 1 until 100k, cosine to 0.1 by 200k, then 0.1.
        assert_eq!(o.tau(99_999), 1.0);
        assert!((o.tau(150_000) - 0.55).abs() < 1e-6);
        assert!((o.tau(200_000) - 0.1).abs() < 1e-7);
        assert!((o.tau(400_000) - 0.1).abs() < 1e-7);
        // Lengths scale with the run.
        let short = TrainOptions {
            steps: 1000,
            ..TrainOptions::default()
        };
        assert!((short.lr_factor(200) - 0.5).abs() < 1e-6);
        assert!((short.tau(300) - 0.55).abs() < 1e-6);
    }

    #[test]
    fn the_models_folders_configurations_are_valid() {
        let dir = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("models");
        for (cfg, opts) in [
            ("gold_patch.json", "gold_patch_options.json"),
            ("gold_features.json", "gold_features_options.json"),
            ("gold_features384.json", "gold_features384_options.json"),
            (
                "gold_features384_block8.json",
                "gold_features384_options.json",
            ),
        ] {
            let c = crate::gold::read_config(&dir.join(cfg)).unwrap();
            c.check().unwrap();
            let o: TrainOptions =
                serde_json::from_str(&std::fs::read_to_string(dir.join(opts)).unwrap()).unwrap();
            o.check().unwrap();
            // A features model's target: its principal axes, else every channel of the
            // DINOv2 ViT-S/14 (384), are the model's width.
            if c.reads_features() {
                let width = match o.target_pca {
                    0 => 384,
                    k => k as usize,
                };
                assert_eq!(width, c.feat, "{cfg}");
            }
        }
    }

    #[test]
    fn the_block8_model_is_its_configuration_trained_on_block_8() {
        let dir = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("models");
        let m = crate::gold::load_model(&dir.join("gold_features384_block8.safetensors")).unwrap();
        let c = crate::gold::read_config(&dir.join("gold_features384_block8.json")).unwrap();
        // The file's configuration is the committed one but for the τ it was scored at.
        assert_eq!(
            GoldConfig {
                tau: m.weights.config.tau,
                ..c
            },
            m.weights.config
        );
        let st = m.stats.expect("target statistics");
        let (name, layer, size) = crate::backbone::features::parse_id(&st.features).unwrap();
        assert_eq!(
            (name, layer, size),
            ("dinov2-vits14", 8, 224),
            "{}",
            st.features
        );
        // It codes slots by identity prototypes (`sago-gold prototypes`), one per code.
        assert_eq!(st.prototypes.len(), c.num_cls * st.width());
    }

    #[test]
    fn background_alpha_start_needs_a_background() {
        let cfg = GoldConfig {
            background: false,
            ..GoldConfig::tiny()
        };
        let mut w = init_weights(&cfg, 1).unwrap();
        assert!(!w.tensors.keys().any(|k| k.contains("bck")));
        set_bck_alpha(&mut w, 0.0).unwrap();
        let err = set_bck_alpha(&mut w, -3.0).unwrap_err();
        assert!(
            err.contains("bck_alpha_init") && err.contains("background"),
            "{err}"
        );
        let mut w = init_weights(&GoldConfig::tiny(), 1).unwrap();
        set_bck_alpha(&mut w, -3.0).unwrap();
        let f = w.config.feat;
        let bias = &w.tensors[&format!("{}.decoder_bck.2.bias", sago_engine::gold::DEC)].data;
        assert!(bias.iter().skip(f).step_by(f + 1).all(|&a| a == -3.0));
    }

    #[test]
    fn bad_options_are_named() {
        let o = TrainOptions {
            batch: 0,
            ..TrainOptions::default()
        };
        assert!(o.check().unwrap_err().contains("`batch`"));
        let o = TrainOptions {
            tau_hold: 0.5,
            tau_anneal_end: 0.3,
            ..TrainOptions::default()
        };
        assert!(o.check().unwrap_err().contains("`tau_anneal_end`"));
        let e = serde_json::from_str::<TrainOptions>(r#"{"stepz": 3}"#).unwrap_err();
        assert!(e.to_string().contains("stepz"), "{e}");
        let o = TrainOptions {
            bck_alpha_init: f32::NAN,
            ..TrainOptions::default()
        };
        assert!(o.check().unwrap_err().contains("`bck_alpha_init`"));
        let o = TrainOptions {
            init_noise: true,
            ..TrainOptions::default()
        };
        assert!(o.check().unwrap_err().contains("`init_noise`"));
        let o = TrainOptions {
            init_noise: true,
            sampled: false,
            ..TrainOptions::default()
        };
        o.check().unwrap();
    }

    /// Only the alpha logits (every (F+1)-th bias) change; the feature biases stay 0.
    #[test]
    fn background_alpha_start_sets_only_alpha_biases() {
        let cfg = GoldConfig::tiny();
        let mut w = init_weights(&cfg, 3).unwrap();
        set_bck_alpha(&mut w, -3.0).unwrap();
        let f = cfg.feat;
        let n = cfg.patches().unwrap();
        let b = &w.tensors["ocl_decoder.decoder_bck.2.bias"].data;
        assert_eq!(b.len(), n * (f + 1));
        for (i, &v) in b.iter().enumerate() {
            let want = if i % (f + 1) == f { -3.0 } else { 0.0 };
            assert_eq!(v, want, "bias {i}");
        }
    }
}
