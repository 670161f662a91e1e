//! GOLD (global object-centric slot attention), stage 1, on the nn ops: configuration,
//! weights under the official code's state_dict names (safetensors), and the forward pass
//! of one image. CPU twin: [`crate::reference::gold`].
//!
//! Data flow (SPEC §5; N = grid² patches, F feature width, K slots with slot 0 the
//! background):
//!
//! ```text
//! image [3, S, S] ─► CNN (5×5 convs) + positional embedding ─► feat [F, N]
//!   (or, without the CNN, the frozen features transposed)
//!   ├─► enc_bck (flatten, MLP) ─► s_bck_raw [bck] ─► bck_proj ─► background query
//!       (`background: false`: a zero query, and slot 0 draws nothing)
//!   └─► LN, MLP ─► X [N, F] ─► slot attention (iterations × {π = softmax(γ/τ),
//!         s_int = π ê, slots, softmax over slots, weighted mean, GRUs, γ = h êᵀ/√int})
//!         ─► γ [K−1, C], s_ext [K−1, ext], attention masks [N, K]
//! π ─► s_int = π e_glo (raw codebook); enc_ext / bck2lat means ─► decoder MLPs
//!   ─► alpha logits ─► decoder masks = softmax over slots [K, N]; F̂ = Σ_k m_k f_k
//! ```
//!
//! Inference and training record the one forward, [`GoldModel::record`] (train.rs).
//! Inference is deterministic: c_k = argmax γ_k, π = softmax(γ/τ) without Gumbel noise,
//! means instead of samples for the two posteriors, and s_ext⁰, γ⁰ drawn from their learned
//! Gaussians with the fixed seed [`INFERENCE_INIT_SEED`]. The object slots share one learned
//! mean, so started from the means they are identical and attention keeps them identical
//! (every slot gets the same mask); a fixed draw breaks the tie and stays reproducible.

/// The seed of the initial-slot draw (s_ext⁰, γ⁰) of forwards without a noise seed.
pub const INFERENCE_INIT_SEED: u32 = 0x5a60_0001;

/// The seed of the initial-slot draw of a forward: its noise seed, or the inference one.
pub fn init_seed(seed: Option<u32>) -> u32 {
    seed.unwrap_or(INFERENCE_INIT_SEED)
}

pub mod effnet;
pub mod safetensors;
pub mod step;
pub mod tape;
pub mod train;
pub mod vit;

use std::cell::RefCell;
use std::collections::BTreeMap;

use crate::error::{Error, Result};
use crate::nn::{
    upload, upload_linear, Act, Conv2d, DType, Gather, GemmShape, Graph, Gru, LayerNorm, Linear,
    ReduceOp, Tensor,
};
use crate::vk::Context;
pub use safetensors::HostTensor;

/// Feature extractor in front of the slot attention.
#[derive(Clone, Copy, Debug, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum Backbone {
    /// Offline default: the trained CNN slot-attention encoder; targets are 4×4 RGB patches
    /// of the image resized to 4·grid (48 features).
    Patch,
    /// Frozen DINO ViT features (ViT-B/8 at 224×224 by default, sizes in `vit`): the
    /// reconstruction target, and the slot-attention input unless `slot_input` is `cnn`.
    DinoVitb8,
    /// Frozen backbone features cached in the scene (`sago-gold features`, the container's
    /// `features` section) are the target. With the CNN as the slot-attention input (GOLD's
    /// CLEVR / SHOP / OCTA recipe; slot_input `default` or `cnn`) only training reads them
    /// and inference needs the image alone; with slot_input `features` they are the input
    /// too, so inference reads them from the scene. `feat` is the target's width, the grid
    /// the CNN's or `feature_grid`.
    Cached,
}

/// What the slot attention (and the background encoder) read.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum SlotInput {
    /// The backbone's choice in the official code: the CNN for `patch`, the ViT features
    /// (no positional embedding) for `dino-vitb8` (its GSO path).
    #[default]
    Default,
    /// The trained CNN encoder plus the positional embedding (the official choice for
    /// CLEVR, SHOP and OCTA data, also with the ViT target).
    Cnn,
    /// The frozen features themselves, as GOLD's GSO path and DINOSAUR: for `cached`, the
    /// view's cached features (transformed like the target) on a grid of side
    /// `feature_grid`, so neither training nor inference runs a CNN.
    Features,
}

/// Every size of the model (defaults: the official GSO configuration with the `patch`
/// backbone).
#[derive(Clone, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct GoldConfig {
    pub backbone: Backbone,
    /// Input image side S (the view is resized to S×S).
    pub image_size: usize,
    /// K_tot: slot 0 is the background.
    pub num_slots: usize,
    /// C: codebook size.
    pub num_cls: usize,
    pub int_size: usize,
    pub ext_size: usize,
    pub bck_size: usize,
    /// Hidden width of the small MLPs and the background encoder/decoder (H).
    pub mlp_hidden: usize,
    /// Channels of the CNN encoder.
    pub cnn_hidden: usize,
    /// Feature width F (48 for `patch`, 768 for DINO).
    pub feat: usize,
    pub decoder_hidden: Vec<usize>,
    pub num_iterations: usize,
    /// Gumbel-softmax temperature (the end of the official schedule).
    pub tau: f32,
    /// eps of GOLD's LayerNorms (PyTorch default).
    pub ln_eps: f32,
    /// Slot-attention input: the backbone's default or the CNN.
    pub slot_input: SlotInput,
    /// Sizes of the frozen ViT (`dino-vitb8` only; default ViT-B/8 at 224).
    pub vit: vit::VitConfig,
    /// Slot-relative decoder positions (not in the official code): the object decoder sees
    /// W_rel · (g_p − μ_k), the patch's (x, y, 1 − x, 1 − y) minus the centre of slot k's
    /// last attention, instead of the learned table `pos_embed`. Every slot then draws
    /// with one function of the offset from its own centre, as in invariant slot
    /// attention; with the table each position must be learned for each object.
    pub rel_pos: bool,
    /// Cells per patch side of the `patch` target (not in the official code, which always
    /// reconstructs the 48 raw values): each 4×4 patch of the image at 4·grid is cut into
    /// c×c cells and every value replaced by its cell's mean, so F stays 48. 4 is the
    /// official target; 1 reconstructs each patch's mean colour (its squared error counted
    /// 16 times, as the raw target would count an error shared by the patch), which leaves
    /// out the table's and wall's texture that no slot can draw.
    pub target_cells: usize,
    /// Whether the CNN's features get the positional embedding W_pos (x, y, 1 − x, 1 − y) + b
    /// (the official encoder). Without it the keys carry no absolute position, so a slot's
    /// query cannot claim a region of the view and the attention groups patches by
    /// appearance; the slot's place reaches the decoder through its attention centre
    /// (`rel_pos`, which this needs).
    pub enc_pos: bool,
    /// Strides of the six 5×5 convolutions of the CNN encoder (the official ones, `[2, 1,
    /// 1, 1, 2, 1]`, by default; each 1 or 2). A 1 in place of a 2 doubles the grid side,
    /// so the masks, which live on the grid, can follow smaller objects, for about 4× the
    /// cells to attend over and decode.
    pub cnn_strides: Vec<usize>,
    /// Grid side of the cached features when they are the slot input (`cached` with
    /// slot_input `features`; 0 otherwise): checked against each scene's features.
    pub feature_grid: usize,
    /// Whether slot 0 is GOLD's background slot, with its encoder (the flattened features
    /// through an MLP), query projection, latent and decoder. Without it (not in the official
    /// code; DINOSAUR's slots) slot 0 keeps a zero query, so its attention logit is the
    /// constant 0 and it takes the patches no object slot claims, and it draws nothing
    /// (features 0, alpha [`NO_BACKGROUND_ALPHA`]): the object slots explain the whole view.
    /// The background MLPs' two layers as wide as the feature map are most of a small
    /// model's parameters and a third of its training step.
    pub background: bool,
    /// Each slot's own learned initial Gaussian (μ and log σ [1, K, d] for the extrinsic
    /// state and the identity logits; BO-QSA's learned queries, not in the official code,
    /// whose slots all start from one Gaussian): the slots start apart, so each can take
    /// its own kind of region from the first step instead of breaking the symmetry by noise.
    pub learned_slots: bool,
    /// Training only (the forward is unchanged): the gradient passes through the last
    /// slot-attention iteration alone and from its input straight to the initial slots,
    /// as if the earlier iterations' output were the initial slots plus a constant
    /// (BO-QSA's bi-level optimisation, which its learned queries need to train stably).
    pub bilevel: bool,
}

/// The alpha logit of slot 0 without a background (`background: false`): its mask is
/// e^−30 ≈ 1e-13 of any object slot's at alpha 0, so it adds nothing to the reconstruction.
pub const NO_BACKGROUND_ALPHA: f32 = -30.0;

impl Default for GoldConfig {
    fn default() -> Self {
        GoldConfig {
            backbone: Backbone::Patch,
            image_size: 128,
            num_slots: 8,
            num_cls: 11,
            int_size: 122,
            ext_size: 6,
            bck_size: 8,
            mlp_hidden: 512,
            cnn_hidden: 64,
            feat: 48,
            decoder_hidden: vec![1024, 1024, 1024],
            num_iterations: 2,
            tau: 0.1,
            ln_eps: 1e-5,
            slot_input: SlotInput::Default,
            vit: vit::VitConfig::default(),
            rel_pos: false,
            target_cells: 4,
            enc_pos: true,
            cnn_strides: CNN_LAYERS.iter().map(|l| l.0).collect(),
            feature_grid: 0,
            background: true,
            learned_slots: false,
            bilevel: false,
        }
    }
}

/// (stride, padding) of the six 5×5 convolutions of the official CNN encoder (the strides
/// are [`GoldConfig::cnn_strides`]' default).
pub const CNN_LAYERS: [(usize, usize); 6] = [(2, 2), (1, 2), (1, 2), (1, 2), (2, 2), (1, 0)];
/// Layers of the CNN followed by a ReLU (the official `Conv2dBlock`s).
pub const CNN_RELU: usize = 3;

pub const ENC: &str = "ocl_encoder";
pub const DEC: &str = "ocl_decoder";

impl GoldConfig {
    /// Rows of the initial slots' Gaussians: one shared, or one per slot (`learned_slots`).
    pub fn init_rows(&self) -> usize {
        if self.learned_slots {
            self.num_slots
        } else {
            1
        }
    }

    /// How the initial slots [rows, d] are drawn from their Gaussians (μ, log σ): one row
    /// broadcast to every slot, or row k for slot k (`learned_slots`).
    pub fn init_reparam(&self, d: usize, seed: u32) -> crate::nn::backward::Reparam {
        let mut r = crate::nn::backward::Reparam::prior(self.num_slots, d, seed);
        if self.learned_slots {
            r.row_stride = d;
        }
        r
    }

    /// The smallest useful `patch` model (32 px, 3 slots, 4 codes, widths of 2–9): tests and
    /// smoke benchmarks, which change what they exercise (feature width, τ, decoder).
    pub fn tiny() -> Self {
        GoldConfig {
            image_size: 32,
            num_slots: 3,
            num_cls: 4,
            int_size: 5,
            ext_size: 3,
            bck_size: 2,
            mlp_hidden: 9,
            cnn_hidden: 4,
            decoder_hidden: vec![7, 5],
            ..GoldConfig::default()
        }
    }

    pub fn slot_size(&self) -> usize {
        self.int_size + self.ext_size
    }

    /// (slots K, codes C, int, ext, slot width) of the slot attention.
    pub fn slot_dims(&self) -> (usize, usize, usize, usize, usize) {
        (
            self.num_slots,
            self.num_cls,
            self.int_size,
            self.ext_size,
            self.slot_size(),
        )
    }

    /// Whether the slot attention reads the CNN encoder.
    pub fn uses_cnn(&self) -> bool {
        match self.slot_input {
            SlotInput::Cnn => true,
            SlotInput::Features => false,
            SlotInput::Default => self.backbone != Backbone::DinoVitb8,
        }
    }

    /// Whether the forward reads each view's cached features as its slot input (backbone
    /// `cached` with slot_input `features`).
    pub fn reads_features(&self) -> bool {
        self.backbone == Backbone::Cached && !self.uses_cnn()
    }

    /// Whether the CNN's features get the positional embedding (a CNN encoder with
    /// `enc_pos`).
    pub fn uses_enc_pos(&self) -> bool {
        self.uses_cnn() && self.enc_pos
    }

    /// (stride, padding) of each CNN layer: [`CNN_LAYERS`]' paddings with this
    /// configuration's strides (checked by [`Self::check`]).
    pub fn cnn_layers(&self) -> Vec<(usize, usize)> {
        CNN_LAYERS
            .iter()
            .zip(&self.cnn_strides)
            .map(|(&(_, pad), &stride)| (stride, pad))
            .collect()
    }

    /// Side of the feature grid the CNN produces from an S×S image.
    pub fn cnn_grid(&self) -> Result<usize> {
        self.check_cnn_strides()?;
        let mut s = self.image_size;
        for (i, (stride, pad)) in self.cnn_layers().into_iter().enumerate() {
            if s + 2 * pad < 5 {
                return Err(Error::Invalid(format!(
                    "GOLD config: image_size {} is too small for CNN layer {i}",
                    self.image_size
                )));
            }
            s = (s + 2 * pad - 5) / stride + 1;
        }
        Ok(s)
    }

    /// Side of the feature grid: the CNN's, or without the CNN the ViT's patch grid
    /// (`dino-vitb8`) or `feature_grid` (`cached`).
    pub fn grid(&self) -> Result<usize> {
        if self.uses_cnn() {
            self.cnn_grid()
        } else if self.backbone == Backbone::Cached {
            match self.feature_grid {
                0 => Err(Error::Invalid(
                    "GOLD config: feature_grid must be the cached features' grid side with slot_input `features`".into(),
                )),
                g => Ok(g),
            }
        } else {
            Ok(self.vit.grid())
        }
    }

    pub fn patches(&self) -> Result<usize> {
        Ok(self.grid()?.pow(2))
    }

    fn check_cnn_strides(&self) -> Result<()> {
        if self.cnn_strides.len() != CNN_LAYERS.len()
            || self.cnn_strides.iter().any(|&s| s != 1 && s != 2)
        {
            return Err(Error::Invalid(format!(
                "GOLD config: cnn_strides {:?} must be {} strides, each 1 or 2",
                self.cnn_strides,
                CNN_LAYERS.len()
            )));
        }
        Ok(())
    }

    pub fn check(&self) -> Result<()> {
        let bad = |f: &str, msg: String| Err(Error::Invalid(format!("GOLD config: {f} {msg}")));
        self.check_cnn_strides()?;
        if self.num_slots < 2 {
            return bad(
                "num_slots",
                "must be at least 2 (background + one object)".into(),
            );
        }
        if self.decoder_hidden.is_empty() {
            // The decoder's first and last layers are factorised (decoder_first_layer,
            // train::OutputLayer), so they must be two layers.
            return bad(
                "decoder_hidden",
                "must name at least one hidden layer".into(),
            );
        }
        for (f, v) in [
            ("num_cls", self.num_cls),
            ("int_size", self.int_size),
            ("ext_size", self.ext_size),
            ("bck_size", self.bck_size),
            ("mlp_hidden", self.mlp_hidden),
            ("cnn_hidden", self.cnn_hidden),
            ("feat", self.feat),
            ("num_iterations", self.num_iterations),
        ] {
            if v == 0 {
                return bad(f, "must be positive".into());
            }
        }
        if !(self.tau > 0.0 && self.tau.is_finite()) {
            return bad("tau", "must be positive".into());
        }
        if !self.enc_pos && (!self.uses_cnn() || !self.rel_pos) {
            return bad(
                "enc_pos",
                "false needs the CNN encoder and rel_pos: without either, no slot knows its place"
                    .into(),
            );
        }
        match self.backbone {
            // The patch target is no slot-attention input: the CNN either way.
            Backbone::Patch => {
                if self.slot_input == SlotInput::Features {
                    return bad(
                        "slot_input",
                        "`features` needs backbone `cached` or `dino-vitb8`: the patch target is no input".into(),
                    );
                }
                let c = self.target_cells;
                if !matches!(c, 1 | 2 | 4) {
                    return bad("target_cells", format!("{c} must be 1, 2 or 4"));
                }
            }
            // Checked against each scene's features where they are read.
            Backbone::Cached => {}
            Backbone::DinoVitb8 => {
                self.vit.check()?;
                if self.feat != self.vit.hidden {
                    return bad(
                        "feat",
                        format!(
                            "{} must equal vit.hidden {} with backbone dino-vitb8",
                            self.feat, self.vit.hidden
                        ),
                    );
                }
                if self.uses_cnn() && self.cnn_grid()? != self.vit.grid() {
                    return bad(
                        "image_size",
                        format!(
                            "{} gives a {}² CNN grid but the ViT grid is {}² (slot_input `cnn`)",
                            self.image_size,
                            self.cnn_grid()?,
                            self.vit.grid()
                        ),
                    );
                }
            }
        }
        self.grid().map(|_| ())
    }

    /// Every tensor the forward pass reads: official state_dict name and shape (the
    /// parameter table's first two columns).
    pub fn expected_tensors(&self) -> Result<Vec<(String, Vec<usize>)>> {
        Ok(self
            .param_table()?
            .into_iter()
            .map(|p| (p.name, p.shape))
            .collect())
    }

    /// The parameter table: every tensor of the model with its official name, shape,
    /// initialiser and learning-rate group, in the official state_dict's order. The weight
    /// files (`expected_tensors`), the initial weights (`train::init_weights`), the
    /// trainable parameters and their checkpoint IO (`train::GoldTrainable::params`) all
    /// read it.
    pub fn param_table(&self) -> Result<Vec<ParamSpec>> {
        let shapes = self.table_shapes()?;
        let names: Vec<String> = shapes.iter().map(|(n, _)| n.clone()).collect();
        Ok(shapes
            .into_iter()
            .map(|(name, shape)| ParamSpec {
                init: Init::of(self, &name, &shape, &names),
                group: if name.starts_with(ENC) {
                    ParamGroup::Encoder
                } else {
                    ParamGroup::Decoder
                },
                name,
                shape,
            })
            .collect())
    }

    fn table_shapes(&self) -> Result<Vec<(String, Vec<usize>)>> {
        self.check()?;
        let (f, h, c, int, ext, bck, slot) = (
            self.feat,
            self.mlp_hidden,
            self.num_cls,
            self.int_size,
            self.ext_size,
            self.bck_size,
            self.slot_size(),
        );
        let n = self.patches()?;
        let mut t: Vec<(String, Vec<usize>)> = vec![];
        let mut add = |name: String, shape: &[usize]| t.push((name, shape.to_vec()));
        let ch = self.cnn_hidden;
        let cnn_layers = if self.uses_cnn() { CNN_LAYERS.len() } else { 0 };
        for i in 0..cnn_layers {
            let cin = if i == 0 { 3 } else { ch };
            let cout = if i == CNN_LAYERS.len() - 1 { f } else { ch };
            let base = if i < CNN_RELU {
                format!("{ENC}.cnn.{i}.m")
            } else {
                format!("{ENC}.cnn.{i}")
            };
            add(format!("{base}.weight"), &[cout, cin, 5, 5]);
            add(format!("{base}.bias"), &[cout]);
        }
        if self.uses_enc_pos() {
            add(format!("{ENC}.pos.projection.weight"), &[f, 4, 1, 1]);
            add(format!("{ENC}.pos.projection.bias"), &[f]);
        }
        add(format!("{ENC}.layer_norm.weight"), &[f]);
        add(format!("{ENC}.layer_norm.bias"), &[f]);
        for i in [0, 2] {
            add(format!("{ENC}.mlp.{i}.weight"), &[f, f]);
            add(format!("{ENC}.mlp.{i}.bias"), &[f]);
        }
        let sa = format!("{ENC}.savi");
        let rows = self.init_rows();
        add(format!("{sa}.ext_mu"), &[1, rows, ext]);
        add(format!("{sa}.ext_log_sigma"), &[1, rows, ext]);
        add(format!("{sa}.int_mu"), &[1, rows, c]);
        add(format!("{sa}.int_log_sigma"), &[1, rows, c]);
        for (ln, w) in [
            ("norm_inputs", f),
            ("norm_mlp_int", int),
            ("norm_mlp_ext", ext),
            ("norm_protos", int),
        ] {
            add(format!("{sa}.{ln}.weight"), &[w]);
            add(format!("{sa}.{ln}.bias"), &[w]);
        }
        add(format!("{sa}.project_q.weight"), &[slot, slot]);
        add(format!("{sa}.project_k.weight"), &[slot, f]);
        add(format!("{sa}.project_v.weight"), &[slot, f]);
        add(format!("{sa}.project_p.weight"), &[int, int]);
        for (g, w) in [("gru_int", int), ("gru_ext", ext)] {
            add(format!("{sa}.{g}.weight_ih"), &[3 * w, w]);
            add(format!("{sa}.{g}.weight_hh"), &[3 * w, w]);
            add(format!("{sa}.{g}.bias_ih"), &[3 * w]);
            add(format!("{sa}.{g}.bias_hh"), &[3 * w]);
        }
        for (m, w) in [("mlp_int", int), ("mlp_ext", ext)] {
            add(format!("{sa}.{m}.0.weight"), &[h, w]);
            add(format!("{sa}.{m}.0.bias"), &[h]);
            add(format!("{sa}.{m}.2.weight"), &[w, h]);
            add(format!("{sa}.{m}.2.bias"), &[w]);
        }
        if self.background {
            add(format!("{ENC}.enc_bck.0.weight"), &[h, f * n]);
            add(format!("{ENC}.enc_bck.0.bias"), &[h]);
            add(format!("{ENC}.enc_bck.2.weight"), &[bck, h]);
            add(format!("{ENC}.enc_bck.2.bias"), &[bck]);
            add(format!("{ENC}.bck_proj.weight"), &[slot, bck]);
        }
        add(format!("{ENC}.protos"), &[c, int]);
        let mlps: &[(&str, usize, usize)] = match self.background {
            true => &[("bck2lat", bck, 2 * bck), ("enc_ext", ext, 2 * ext)],
            false => &[("enc_ext", ext, 2 * ext)],
        };
        for &(m, inp, out) in mlps {
            add(format!("{ENC}.{m}.0.weight"), &[h, inp]);
            add(format!("{ENC}.{m}.0.bias"), &[h]);
            add(format!("{ENC}.{m}.2.weight"), &[out, h]);
            add(format!("{ENC}.{m}.2.bias"), &[out]);
        }
        add(format!("{DEC}.slot_proj.weight"), &[f, slot]);
        add(format!("{DEC}.slot_proj.bias"), &[f]);
        if self.rel_pos {
            add(format!("{DEC}.rel_pos.weight"), &[f, 4]);
        } else {
            add(format!("{DEC}.pos_embed"), &[1, n, f]);
        }
        let mut inp = f;
        for (i, &w) in self.decoder_hidden.iter().chain([f + 1].iter()).enumerate() {
            add(format!("{DEC}.decoder_obj.{}.weight", 2 * i), &[w, inp]);
            add(format!("{DEC}.decoder_obj.{}.bias", 2 * i), &[w]);
            inp = w;
        }
        if self.background {
            add(format!("{DEC}.decoder_bck.0.weight"), &[h, bck]);
            add(format!("{DEC}.decoder_bck.0.bias"), &[h]);
            add(format!("{DEC}.decoder_bck.2.weight"), &[n * (f + 1), h]);
            add(format!("{DEC}.decoder_bck.2.bias"), &[n * (f + 1)]);
        }
        Ok(t)
    }
}

/// One row of [`GoldConfig::param_table`].
#[derive(Clone, Debug, PartialEq)]
pub struct ParamSpec {
    /// The official state_dict name.
    pub name: String,
    pub shape: Vec<usize>,
    pub init: Init,
    pub group: ParamGroup,
}

/// Which learning rate a parameter takes (`lr_encoder`, `lr_decoder`): the official
/// `ocl_encoder` / `ocl_decoder` split.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum ParamGroup {
    Encoder,
    Decoder,
}

/// How a parameter starts (`train::init_weights`).
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum Init {
    /// U(±√(gain / fan_in)), fan_in the product of the shape past its first axis.
    Uniform { gain: f32 },
    /// N(0, std²).
    Normal { std: f32 },
    /// Every value this constant (0 for biases and the Gaussians' μ, 1 for LayerNorm
    /// weights).
    Const(f32),
}

impl Init {
    /// The rules: LayerNorms (1, 0); the codebook N(0, 1) (the official randn); with
    /// `learned_slots` each slot's μ N(0, 1) and log σ [`train::LEARNED_SLOT_LOG_SIGMA`];
    /// the decoder's positional table N(0, 0.02²); other weights of two or more axes
    /// U(±√(gain/fan_in)) with `train::init_gain`; the rest (biases, μ and log σ of the
    /// shared Gaussians) 0. `names` is the whole table's, which the gains read.
    fn of(cfg: &GoldConfig, name: &str, shape: &[usize], names: &[String]) -> Init {
        let is_norm = name.contains("norm")
            || name.ends_with("layer_norm.weight")
            || name.ends_with("layer_norm.bias");
        if is_norm {
            Init::Const(if name.ends_with(".weight") { 1.0 } else { 0.0 })
        } else if name.ends_with(".protos") || (cfg.learned_slots && name.ends_with("_mu")) {
            // learned_slots: distinct starts, at the spread the shared Gaussian draws them.
            Init::Normal { std: 1.0 }
        } else if cfg.learned_slots && name.ends_with("_log_sigma") {
            Init::Const(train::LEARNED_SLOT_LOG_SIGMA)
        } else if name.ends_with("pos_embed") {
            Init::Normal { std: 0.02 }
        } else if shape.len() >= 2 && !name.contains("_mu") && !name.contains("log_sigma") {
            Init::Uniform {
                gain: train::init_gain(name, names),
            }
        } else {
            Init::Const(0.0)
        }
    }
}

/// Checks that `all` holds every tensor of `expected` (name → shape) under `prefix` + name,
/// with that shape and as many values; the error, headed by `heading`, lists every missing
/// and mis-shaped tensor by its full name. Extra tensors are ignored.
pub(crate) fn check_expected(
    all: &BTreeMap<String, HostTensor>,
    prefix: &str,
    expected: &[(String, Vec<usize>)],
    heading: &str,
) -> Result<()> {
    let (mut missing, mut wrong) = (vec![], vec![]);
    for (name, shape) in expected {
        let full = format!("{prefix}{name}");
        match all.get(&full) {
            None => missing.push(format!("{full} {shape:?}")),
            Some(t) if t.shape != *shape || t.data.len() != shape.iter().product::<usize>() => {
                wrong.push(format!("{full}: {:?}, expected {shape:?}", t.shape))
            }
            Some(_) => {}
        }
    }
    if missing.is_empty() && wrong.is_empty() {
        return Ok(());
    }
    let mut msg = heading.to_string();
    if !missing.is_empty() {
        msg += &format!("\n  missing ({}): {}", missing.len(), missing.join(", "));
    }
    if !wrong.is_empty() {
        msg += &format!("\n  mis-shaped ({}): {}", wrong.len(), wrong.join("; "));
    }
    Err(Error::Invalid(msg))
}

/// [`check_expected`], then the expected tensors of `all` copied out under their names
/// without `prefix`: the weights a backbone keeps of a file that may hold more.
pub(crate) fn take_expected(
    all: &BTreeMap<String, HostTensor>,
    prefix: &str,
    expected: Vec<(String, Vec<usize>)>,
    heading: &str,
) -> Result<BTreeMap<String, HostTensor>> {
    check_expected(all, prefix, &expected, heading)?;
    Ok(expected
        .into_iter()
        .map(|(name, _)| {
            let t = all[&format!("{prefix}{name}")].clone();
            (name, t)
        })
        .collect())
}

/// GOLD weights on the host, checked against a configuration.
#[derive(Clone, Debug)]
pub struct GoldWeights {
    pub config: GoldConfig,
    pub tensors: BTreeMap<String, HostTensor>,
}

/// Metadata key under which `sago-gold import` records the configuration.
pub const CONFIG_KEY: &str = "sago_gold_config";

impl GoldWeights {
    /// Checks that every expected tensor is present with its shape; the error lists all
    /// missing and mis-shaped tensors. Extra tensors (the DINO encoder, unused norms,
    /// buffers) are ignored.
    pub fn new(
        config: GoldConfig,
        tensors: BTreeMap<String, HostTensor>,
        what: &str,
    ) -> Result<Self> {
        check_expected(
            &tensors,
            "",
            &config.expected_tensors()?,
            &format!("{what}: weights do not match the GOLD configuration"),
        )?;
        Ok(GoldWeights { config, tensors })
    }

    /// Reads a safetensors file; the configuration comes from its metadata
    /// ([`CONFIG_KEY`]) unless given.
    pub fn read(path: &std::path::Path, config: Option<GoldConfig>) -> Result<Self> {
        let (tensors, meta) = safetensors::read(path)?;
        let what = path.display().to_string();
        let config = match config {
            Some(c) => c,
            None => {
                let s = meta.get(CONFIG_KEY).ok_or_else(|| {
                    Error::Invalid(format!(
                        "{what}: no `{CONFIG_KEY}` metadata; import the checkpoint with `sago-gold import` first"
                    ))
                })?;
                serde_json::from_str(s)
                    .map_err(|e| Error::Invalid(format!("{what}: metadata `{CONFIG_KEY}`: {e}")))?
            }
        };
        Self::new(config, tensors, &what)
    }

    pub fn get(&self, name: &str) -> &[f32] {
        self.tensors
            .get(name)
            .map(|t| t.data.as_slice())
            .unwrap_or(&[])
    }

    /// Safetensors bytes with the configuration in the metadata.
    pub fn to_safetensors(&self, extra_meta: &BTreeMap<String, String>) -> Result<Vec<u8>> {
        let mut meta = extra_meta.clone();
        meta.insert(
            CONFIG_KEY.into(),
            serde_json::to_string(&self.config).map_err(|e| Error::Invalid(e.to_string()))?,
        );
        Ok(safetensors::serialize(&self.tensors, &meta))
    }
}

/// The (x, y, 1 − x, 1 − y) grid at cell centres, [4][g][g].
pub fn position_grid(g: usize) -> Vec<f32> {
    let mut out = vec![0.0; 4 * g * g];
    for y in 0..g {
        for x in 0..g {
            let (fx, fy) = ((x as f32 + 0.5) / g as f32, (y as f32 + 0.5) / g as f32);
            let i = y * g + x;
            out[i] = fx;
            out[g * g + i] = fy;
            out[2 * g * g + i] = 1.0 - fx;
            out[3 * g * g + i] = 1.0 - fy;
        }
    }
    out
}

/// The object decoder's position term.
pub enum DecoderPos {
    /// The learned table `pos_embed`, [N, F] (the official decoder).
    Table(Tensor),
    /// `rel_pos.weight` W_rel [F, 4] applied to each patch's offset from the slot's
    /// attention centre; `grid` is the (x, y, 1 − x, 1 − y) grid, [4, N].
    Relative { weight: Tensor, grid: Tensor },
}

/// The object decoder's input, kept factorised: the input of slot k at patch p is
/// `slot[k] + pos[p]`, never formed as a [(K − 1) · N, F] tensor (see [`decoder_first_layer`]).
pub struct DecoderInput {
    /// [K − 1, F]: slot k's projection, minus W_rel μ_k with relative positions.
    pub slot: Tensor,
    /// [N, F]: the position term (the table, or W_rel g_p).
    pub pos: Tensor,
    /// Relative positions: the object slots' attention centres μ_k = Σ_p w_pk g_p, [K−1, 4].
    pub centres: Option<Tensor>,
}

/// Records the object decoder's input from the projected slots `zp` [K−1, F] and the last
/// iteration's attention weights `w` [N, K] (normalised over patches). With relative
/// positions W_rel (g_p − μ_k) = W_rel g_p − W_rel μ_k: a [N, F] table shared by all
/// slots plus a per-slot shift folded into the projection. Over a batch of `images`
/// images (a lockstep step's decoder), `zp` is the batch's object slots slot-major,
/// [(K−1) · B, F] with row j · B + b image b's slot j, and `w` the images' weights
/// [B · N, K]: the centres come out in the slots' order, and the table is shared by all.
pub fn decoder_input(
    g: &mut Graph,
    tp: &mut tape::Tape,
    pos: &DecoderPos,
    zp: &Tensor,
    w: &Tensor,
    (ko, n, f, images): (usize, usize, usize, usize),
) -> Result<DecoderInput> {
    let (table, shifted, centres) = match pos {
        DecoderPos::Table(t) => (t.clone(), zp.clone(), None),
        DecoderPos::Relative { weight, grid } => {
            let (k, rows) = (ko + 1, ko * images);
            let s = GemmShape::dense(n, f, 4, true, true);
            let table = tp.gemm_new(g, &s, grid, weight, None, &[n, f], "gold.dec.pos")?;
            // μ_(j, b) = Σ_p w_b[p, 1 + j] g_p: per image (batch entry b) the object
            // slots' columns of wᵀ times the grid, written to rows j · B + b.
            let mut s = GemmShape::dense(ko, 4, n, true, true);
            s.batch = images;
            (s.lda, s.off_a, s.stride_a) = (k, 1, n * k);
            (s.ldb, s.stride_b) = (n, 0);
            (s.ldc, s.stride_c) = (4 * images, 4);
            let centres = tp.gemm_new(g, &s, w, grid, None, &[rows, 4], "gold.dec.centres")?;
            let shifted = g.tensor("gold.dec.zq", &[rows, f])?;
            let (whole, to) = (Gather::identity(), crate::nn::Scatter::contiguous(0));
            tp.copy(g, "gold.dec.zq", (zp, whole, 1.0), rows * f, &shifted, to)?;
            let mut s = GemmShape::dense(rows, f, 4, false, true);
            s.alpha = -1.0;
            s.accumulate = true;
            tp.gemm(g, &s, &centres, weight, None, &shifted, "gold.dec.shift")?;
            (table, shifted, Some(centres))
        }
    };
    Ok(DecoderInput {
        slot: shifted,
        pos: table,
        centres,
    })
}

/// The object decoder's first layer on the factorised input: act(W (s_k + t_p) + b) =
/// act(u_k + v_p) with u = s Wᵀ + b [K − 1, H] and v = t Wᵀ [N, H], broadcast into
/// [(K − 1) · N, H]. Two products of K − 1 and N rows instead of one of (K − 1) · N rows
/// of width F: the decoder's widest GEMM and its input's broadcast go.
pub fn decoder_first_layer(
    g: &mut Graph,
    tp: &mut tape::Tape,
    input: &DecoderInput,
    l: &Linear,
    act: Act,
) -> Result<Tensor> {
    let u = tp.linear(g, "gold.decoder_obj.0.slot", &input.slot, l, Act::None)?;
    let unbiased = Linear {
        bias: None,
        ..l.clone()
    };
    let v = tp.linear(
        g,
        "gold.decoder_obj.0.pos",
        &input.pos,
        &unbiased,
        Act::None,
    )?;
    tp.broadcast_sum(g, "gold.decoder_obj.0", &u, &v, act)
}

/// The background slot's layers: encoder MLP on the flattened features, query
/// projection, posterior MLP and decoder MLP.
pub struct BackgroundLayers {
    pub enc: [Linear; 2],
    pub proj: Linear,
    pub to_lat: [Linear; 2],
    pub dec: [Linear; 2],
}

/// The slot attention's key and value projections as one weight [rows, F]: W_k in rows
/// 0..slot, W_v in rows v0..v0 + slot, zero elsewhere, so that one product x Wᵀ makes the
/// keys (columns 0..slot) and values (columns v0..) of every token, and every dimension
/// the texel GEMM reads along (the weight's rows, the output's columns) is a multiple of
/// 4. With slot = 38 the separate 38-wide products ran the storage-buffer GEMM at a third
/// of the texel one's rate. The parameters W_k and W_v are views of its rows, so Adam,
/// checkpoints and the parameter table see them as ever; their gradients are views of one
/// gradient of the same layout ([`train::GoldTrainable::grads`]).
#[derive(Clone, Debug)]
pub struct KeyValues {
    pub k: Linear,
    pub v: Linear,
    /// [rows, F], the zero rows included.
    pub weight: Tensor,
    /// The first row (and output column) of the values.
    pub v0: usize,
}

/// [`KeyValues`]' rows: the values' first row (a multiple of 4 at least slot, whose byte
/// offset meets the device's binding alignment) and the total.
pub struct KvLayout {
    pub v0: usize,
    pub rows: usize,
}

impl KeyValues {
    pub fn layout(slot: usize, fin: usize, dtype: DType, align: u64) -> KvLayout {
        let row_bytes = fin as u64 * dtype.size();
        let mut v0 = slot.next_multiple_of(4);
        while !((v0 as u64 * row_bytes).is_multiple_of(align.max(1))) {
            v0 += 4;
        }
        KvLayout {
            v0,
            rows: v0 + slot.next_multiple_of(4),
        }
    }

    /// Output columns of the keys-and-values product.
    pub fn width(&self) -> usize {
        self.weight.shape[0]
    }
}

/// Every layer of the model on the device.
pub struct GoldModel {
    pub config: GoldConfig,
    /// The frozen ViT (`dino-vitb8`).
    pub vit: Option<vit::Vit>,
    /// The CNN encoder (empty when the slot attention reads the ViT features).
    pub cnn: Vec<Conv2d>,
    /// Positional embedding projected once at upload: [F][N] (with the CNN and `enc_pos`).
    pub pos: Option<Tensor>,
    pub layer_norm: LayerNorm,
    pub mlp: [Linear; 2],
    pub ext_mu: Tensor,
    pub int_mu: Tensor,
    /// log σ of the initial-slot Gaussians (s_ext⁰, γ⁰), [ext] and [C].
    pub ext_log_sigma: Tensor,
    pub int_log_sigma: Tensor,
    pub norm_inputs: LayerNorm,
    pub norm_mlp_int: LayerNorm,
    pub norm_mlp_ext: LayerNorm,
    pub norm_protos: LayerNorm,
    pub project_q: Linear,
    /// The key and value projections, row views of [`Self::kv`].
    pub project_k: Linear,
    pub project_v: Linear,
    /// W_k and W_v stacked in one weight ([`KeyValues`]): one product makes the keys and
    /// values, 4-aligned for the texel GEMM.
    pub kv: KeyValues,
    pub project_p: Linear,
    pub gru_int: Gru,
    pub gru_ext: Gru,
    pub mlp_int: [Linear; 2],
    pub mlp_ext: [Linear; 2],
    /// The background slot's layers (None: `background: false`).
    pub bck: Option<BackgroundLayers>,
    /// Without a background: slot 0's constant decoder output [N, F+1] (features 0, alpha
    /// [`NO_BACKGROUND_ALPHA`]).
    pub bck_null: Option<Tensor>,
    pub protos: Tensor,
    pub enc_ext: [Linear; 2],
    pub slot_proj: Linear,
    pub dec_pos: DecoderPos,
    pub decoder_obj: Vec<Linear>,
    /// The 48×48 cell-averaging operator of a pooled `patch` target ([`cell_pool`];
    /// None: the raw target or a ViT one).
    pub target_pool: Option<Tensor>,
    /// The device tensor(s) of each official tensor name: (first row, tensor) per row
    /// block. The positional projection is here only when training uploads it.
    pub by_name: BTreeMap<String, Vec<(usize, Tensor)>>,
}

/// The outputs of an inference forward, and every activation of it in `acts`.
pub struct GoldForward {
    /// The ViT's activations (`dino-vitb8`).
    pub vit: Option<vit::VitForward>,
    /// Slot-attention features, [F, N] (the background encoder's input): CNN features plus
    /// positional embedding, or the frozen features transposed.
    pub feat: Tensor,
    /// Attention masks of the last iteration, softmax over slots, [N, K].
    pub attn: Tensor,
    /// Identity logits γ of the object slots, [K−1, C].
    pub logits: Tensor,
    /// argmax γ per object slot, as exact f32, [K−1].
    pub codes: Tensor,
    /// π e_glo, [K−1, int].
    pub s_int: Tensor,
    /// Extrinsic posterior means, [K−1, ext].
    pub s_ext: Tensor,
    /// Background posterior mean, [1, bck] (None: `background: false`).
    pub s_bck: Option<Tensor>,
    /// Decoder masks, softmax over slots of the alpha logits, [K, N].
    pub masks: Tensor,
    /// Reconstruction Σ_k m_k f_k, [N, F].
    pub recon: Tensor,
    /// Reconstruction target, [N, F]: 4×4 RGB patches of the image at 4·grid (`patch`), the
    /// ViT's last hidden state, CLS dropped (`dino-vitb8`), or the cached features given
    /// (`cached`); None for a `cached` model with the CNN, whose target only training reads.
    pub target: Option<Tensor>,
    /// Every activation of the forward ([`GoldModel::record`]).
    pub acts: train::TrainActs,
}

impl GoldModel {
    /// Uploads the weights; linear layers wider than one storage binding are split. The
    /// `patch` backbone only: `dino-vitb8` needs [`GoldModel::upload_with_vit`].
    pub fn upload(ctx: &Context, w: &GoldWeights, dtype: DType) -> Result<Self> {
        Self::upload_with_range(ctx, w, dtype, ctx.info().max_storage_buffer_range)
    }

    /// As [`GoldModel::upload`], splitting weights at `range` bytes per binding.
    pub fn upload_with_range(
        ctx: &Context,
        w: &GoldWeights,
        dtype: DType,
        range: u64,
    ) -> Result<Self> {
        Self::upload_with_vit(ctx, w, None, dtype, range)
    }

    /// Uploads the GOLD weights and, for `dino-vitb8`, the ViT's (which must match
    /// `config.vit`), splitting every weight at `range` bytes per binding.
    pub fn upload_with_vit(
        ctx: &Context,
        w: &GoldWeights,
        vit_weights: Option<&vit::VitWeights>,
        dtype: DType,
        range: u64,
    ) -> Result<Self> {
        let cfg = w.config.clone();
        cfg.check()?;
        let vit = match (cfg.backbone, vit_weights) {
            (Backbone::Patch | Backbone::Cached, _) => None,
            (Backbone::DinoVitb8, None) => {
                return Err(Error::Invalid(
                    "GOLD backbone dino-vitb8 needs the ViT weights (a facebook/dino-vitb8 safetensors file)"
                        .into(),
                ))
            }
            (Backbone::DinoVitb8, Some(v)) => {
                if v.config != cfg.vit {
                    return Err(Error::Invalid(format!(
                        "ViT weights are for {:?}, the GOLD config's vit is {:?}",
                        v.config, cfg.vit
                    )));
                }
                Some(vit::Vit::upload_with_range(ctx, v, dtype, range)?)
            }
        };
        let shape = |n: &str| {
            w.tensors
                .get(n)
                .map(|t| t.shape.clone())
                .unwrap_or_default()
        };
        // Every device tensor under its official name (row blocks of split weights), from
        // which training derives its parameters (`GoldConfig::param_table`).
        let by_name: RefCell<BTreeMap<String, Vec<(usize, Tensor)>>> = RefCell::default();
        let register = |name: String, row0: usize, t: &Tensor| {
            by_name
                .borrow_mut()
                .entry(name)
                .or_default()
                .push((row0, t.clone()));
        };
        let register_linear = |l: &Linear, weight: String, bias: String| {
            for (row0, t) in &l.chunks {
                register(weight.clone(), *row0, t);
            }
            if let Some(b) = &l.bias {
                register(bias, 0, b);
            }
        };
        let lin = |name: &str, bias: bool| -> Result<Linear> {
            let s = shape(&format!("{name}.weight"));
            let b = format!("{name}.bias");
            let l = upload_linear(
                ctx,
                name,
                w.get(&format!("{name}.weight")),
                if bias { Some(w.get(&b)) } else { None },
                s[0],
                s[1],
                dtype,
                range,
            )?;
            register_linear(&l, format!("{name}.weight"), b);
            Ok(l)
        };
        let f32t = |name: &str, shape: &[usize]| -> Result<Tensor> {
            let t = upload(ctx, name, shape, w.get(name), DType::F32)?;
            register(name.to_string(), 0, &t);
            Ok(t)
        };
        let ln = |name: &str| -> Result<LayerNorm> {
            let n = shape(&format!("{name}.weight"))[0];
            Ok(LayerNorm {
                name: name.into(),
                weight: f32t(&format!("{name}.weight"), &[n])?,
                bias: f32t(&format!("{name}.bias"), &[n])?,
                eps: cfg.ln_eps,
            })
        };
        let gru = |name: &str, hidden: usize| -> Result<Gru> {
            let l = |part: &str| -> Result<Linear> {
                let l = upload_linear(
                    ctx,
                    &format!("{name}.{part}"),
                    w.get(&format!("{name}.weight_{part}")),
                    Some(w.get(&format!("{name}.bias_{part}"))),
                    3 * hidden,
                    hidden,
                    DType::F32,
                    range,
                )?;
                let (wn, bn) = (
                    format!("{name}.weight_{part}"),
                    format!("{name}.bias_{part}"),
                );
                register_linear(&l, wn, bn);
                Ok(l)
            };
            Ok(Gru {
                name: name.into(),
                ih: l("ih")?,
                hh: l("hh")?,
                hidden,
            })
        };
        let mut cnn = vec![];
        let cnn_layers = if cfg.uses_cnn() { CNN_LAYERS.len() } else { 0 };
        for (i, &(stride, pad)) in cfg.cnn_layers().iter().enumerate().take(cnn_layers) {
            let base = if i < CNN_RELU {
                format!("{ENC}.cnn.{i}.m")
            } else {
                format!("{ENC}.cnn.{i}")
            };
            let s = shape(&format!("{base}.weight"));
            cnn.push(Conv2d {
                name: base.clone(),
                in_channels: s[1],
                out_channels: s[0],
                kernel: 5,
                stride,
                pad,
                weight: f32t(&format!("{base}.weight"), &[s[0], s[1] * 25])?,
                bias: Some(f32t(&format!("{base}.bias"), &[s[0]])?),
            });
        }
        // The positional embedding does not depend on the image: W_pos · grid + b, once.
        let g = cfg.grid()?;
        let n = g * g;
        let pos = if cfg.uses_enc_pos() {
            // pos[c][p] = b[c] + Σ_k W[c][k]·grid[k][p] (4 inputs per position).
            let (grid, wt) = (
                position_grid(g),
                w.get(&format!("{ENC}.pos.projection.weight")),
            );
            let b = w.get(&format!("{ENC}.pos.projection.bias"));
            let mut pos_host = vec![0.0f32; cfg.feat * n];
            for c in 0..cfg.feat {
                for p in 0..n {
                    let dot: f64 = (0..4)
                        .map(|k| wt[c * 4 + k] as f64 * grid[k * n + p] as f64)
                        .sum();
                    pos_host[c * n + p] = (dot + b[c] as f64) as f32;
                }
            }
            Some(upload(
                ctx,
                "gold.pos",
                &[cfg.feat, n],
                &pos_host,
                DType::F32,
            )?)
        } else {
            None
        };
        let sa = format!("{ENC}.savi");
        let two = |name: &str| -> Result<[Linear; 2]> {
            Ok([
                lin(&format!("{name}.0"), true)?,
                lin(&format!("{name}.2"), true)?,
            ])
        };
        let kv = {
            let (slot, fin) = (cfg.slot_size(), cfg.feat);
            let lay = KeyValues::layout(slot, fin, dtype, ctx.info().min_storage_offset_alignment);
            let name = |x: &str| format!("{sa}.project_{x}");
            let mut data = vec![0.0f32; lay.rows * fin];
            for (row0, x) in [(0, "k"), (lay.v0, "v")] {
                let src = w.get(&format!("{}.weight", name(x)));
                if src.len() != slot * fin {
                    return Err(Error::Invalid(format!(
                        "GOLD weights: `{}.weight` holds {} values, [{slot}, {fin}] expected",
                        name(x),
                        src.len()
                    )));
                }
                data[row0 * fin..][..slot * fin].copy_from_slice(src);
            }
            let all = upload(ctx, &name("kv.weight"), &[lay.rows, fin], &data, dtype)?;
            let esize = dtype.size();
            let part = |row0: usize, x: &str| -> Result<Linear> {
                let t = Tensor {
                    name: format!("{}.weight", name(x)),
                    buf: all
                        .buf
                        .view((row0 * fin) as u64 * esize, (slot * fin) as u64 * esize)?,
                    shape: vec![slot, fin],
                    dtype,
                };
                register(format!("{}.weight", name(x)), 0, &t);
                Ok(Linear {
                    name: name(x),
                    in_features: fin,
                    out_features: slot,
                    chunks: vec![(0, t)],
                    bias: None,
                })
            };
            KeyValues {
                k: part(0, "k")?,
                v: part(lay.v0, "v")?,
                weight: all,
                v0: lay.v0,
            }
        };
        let mut decoder_obj = vec![];
        for i in 0..=cfg.decoder_hidden.len() {
            decoder_obj.push(lin(&format!("{DEC}.decoder_obj.{}", 2 * i), true)?);
        }
        let model = GoldModel {
            vit,
            cnn,
            pos,
            layer_norm: ln(&format!("{ENC}.layer_norm"))?,
            mlp: two(&format!("{ENC}.mlp"))?,
            ext_mu: f32t(&format!("{sa}.ext_mu"), &[cfg.init_rows(), cfg.ext_size])?,
            int_mu: f32t(&format!("{sa}.int_mu"), &[cfg.init_rows(), cfg.num_cls])?,
            ext_log_sigma: f32t(
                &format!("{sa}.ext_log_sigma"),
                &[cfg.init_rows(), cfg.ext_size],
            )?,
            int_log_sigma: f32t(
                &format!("{sa}.int_log_sigma"),
                &[cfg.init_rows(), cfg.num_cls],
            )?,
            norm_inputs: ln(&format!("{sa}.norm_inputs"))?,
            norm_mlp_int: ln(&format!("{sa}.norm_mlp_int"))?,
            norm_mlp_ext: ln(&format!("{sa}.norm_mlp_ext"))?,
            norm_protos: ln(&format!("{sa}.norm_protos"))?,
            project_q: lin(&format!("{sa}.project_q"), false)?,
            project_k: kv.k.clone(),
            project_v: kv.v.clone(),
            kv,
            project_p: lin(&format!("{sa}.project_p"), false)?,
            gru_int: gru(&format!("{sa}.gru_int"), cfg.int_size)?,
            gru_ext: gru(&format!("{sa}.gru_ext"), cfg.ext_size)?,
            mlp_int: two(&format!("{sa}.mlp_int"))?,
            mlp_ext: two(&format!("{sa}.mlp_ext"))?,
            bck: match cfg.background {
                true => Some(BackgroundLayers {
                    enc: two(&format!("{ENC}.enc_bck"))?,
                    proj: lin(&format!("{ENC}.bck_proj"), false)?,
                    to_lat: two(&format!("{ENC}.bck2lat"))?,
                    dec: two(&format!("{DEC}.decoder_bck"))?,
                }),
                false => None,
            },
            bck_null: match cfg.background {
                true => None,
                false => {
                    let f = cfg.feat;
                    let null: Vec<f32> = (0..n * (f + 1))
                        .map(|i| {
                            if i % (f + 1) == f {
                                NO_BACKGROUND_ALPHA
                            } else {
                                0.0
                            }
                        })
                        .collect();
                    Some(upload(
                        ctx,
                        "gold.bck_null",
                        &[n, f + 1],
                        &null,
                        DType::F32,
                    )?)
                }
            },
            protos: f32t(&format!("{ENC}.protos"), &[cfg.num_cls, cfg.int_size])?,
            enc_ext: two(&format!("{ENC}.enc_ext"))?,
            slot_proj: lin(&format!("{DEC}.slot_proj"), true)?,
            dec_pos: if cfg.rel_pos {
                DecoderPos::Relative {
                    weight: f32t(&format!("{DEC}.rel_pos.weight"), &[cfg.feat, 4])?,
                    grid: upload(ctx, "gold.dec.grid", &[4, n], &position_grid(g), DType::F32)?,
                }
            } else {
                DecoderPos::Table(f32t(&format!("{DEC}.pos_embed"), &[n, cfg.feat])?)
            },
            decoder_obj,
            target_pool: match cfg.backbone {
                Backbone::Patch if cfg.target_cells < 4 => Some(upload(
                    ctx,
                    "gold.target.pool",
                    &[48, 48],
                    &cell_pool(cfg.target_cells),
                    DType::F32,
                )?),
                _ => None,
            },
            by_name: BTreeMap::new(),
            config: cfg,
        };
        Ok(GoldModel {
            by_name: by_name.into_inner(),
            ..model
        })
    }

    /// Records the deterministic forward pass of one image [1, 3, H, W] (RGB in [0, 1]).
    pub fn forward(&self, g: &mut Graph, image: &Tensor) -> Result<GoldForward> {
        self.forward_features(g, image, None)
    }

    /// [`Self::forward`] with the view's cached features [N, F] as the slot input (backbone
    /// `cached` with slot_input `features` needs them; every other model refuses them).
    pub fn forward_features(
        &self,
        g: &mut Graph,
        image: &Tensor,
        features: Option<&Tensor>,
    ) -> Result<GoldForward> {
        let cfg = &self.config;
        if features.is_some() && !cfg.reads_features() {
            return Err(Error::Invalid(
                "GOLD forward: only backbone `cached` with slot_input `features` reads cached features".into(),
            ));
        }
        if features.is_none() && cfg.reads_features() {
            return Err(Error::Invalid(
                "GOLD forward: slot_input `features` needs the view's cached features".into(),
            ));
        }
        let vit = match &self.vit {
            Some(v) => Some(v.forward(g, image)?),
            None if cfg.backbone == Backbone::DinoVitb8 => {
                return Err(Error::Invalid(
                    "GOLD forward: backbone dino-vitb8 but no ViT uploaded".into(),
                ))
            }
            None => None,
        };
        // The ViT's last hidden state (CLS dropped) or the cached features.
        let given = vit.as_ref().map(|v| &v.features).or(features);
        // Deterministic: posterior means, no Gumbel noise, the fixed initial-slot draw.
        let draws = train::Draws::Fixed {
            tau: cfg.tau,
            seed: None,
            init: None,
        };
        let acts = self.record(g, image, given, None, draws, None, None, tape::Tape::off())?;
        let codes = g.reduce("gold.codes", &acts.gamma, 1, ReduceOp::Argmax)?;
        Ok(GoldForward {
            vit,
            feat: acts.feat.clone().ok_or_else(|| {
                Error::Invalid("GOLD forward: inference keeps the slot features".into())
            })?,
            attn: acts.attn.clone(),
            logits: acts.gamma.clone(),
            codes,
            s_int: acts.s_int_f.clone(),
            s_ext: acts.s_ext.clone(),
            s_bck: acts.bck.as_ref().map(|b| b.s_bck.clone()),
            masks: acts.masks.clone(),
            recon: acts.recon.clone(),
            target: acts.target.clone(),
            acts,
        })
    }
}

/// The `patch` reconstruction target, [N, 48]: the 4×4 RGB patches of the image resized to
/// 4·grid, each pixel replaced by the mean of its cell when `pool` is the model's
/// [`GoldModel::target_pool`] (None: the raw values).
pub fn patch_target(
    g: &mut Graph,
    image: &Tensor,
    grid: usize,
    pool: Option<&Tensor>,
) -> Result<Tensor> {
    let n = grid * grid;
    let small = g.resize("gold.target.image", image, 4 * grid, 4 * grid)?;
    let cols = g.im2col("gold.target.cols", &small, 4, 4, 0, (grid, grid))?;
    let Some(pool) = pool else {
        return g.transpose("gold.target", &cols.reshape(&[48, n])?);
    };
    // target = colsᵀ P with P the (symmetric) cell-averaging operator on the 48 rows.
    let target = g.tensor("gold.target", &[n, 48])?;
    let s = GemmShape::dense(n, 48, 48, true, false);
    g.gemm(&s, &cols, pool, None, &target, "gold.target")?;
    Ok(target)
}

/// The 48×48 operator that replaces each value of a 4×4 RGB patch, rows (ch, dy, dx), by
/// the mean of its cell when the patch is cut into `cells`×`cells` cells (1, 2 or 4, as
/// [`GoldConfig::check`] requires).
fn cell_pool(cells: usize) -> Vec<f32> {
    let side = 4 / cells;
    let cell = |i: usize| (i / 16, (i / 4 % 4) / side, (i % 4) / side);
    let w = 1.0 / (side * side) as f32;
    (0..48 * 48)
        .map(|ij| {
            if cell(ij / 48) == cell(ij % 48) {
                w
            } else {
                0.0
            }
        })
        .collect()
}

/// [r][c] → [c][r] on the host.
pub fn transpose_host(x: &[f32], r: usize, c: usize) -> Vec<f32> {
    let mut y = vec![0.0; r * c];
    for i in 0..r {
        for j in 0..c {
            y[j * r + i] = x[i * c + j];
        }
    }
    y
}
