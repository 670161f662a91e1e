//! GOLD inference for `sago-gold`: one recorded forward program per image size, reused for
//! every view, and the scene labelling that writes supervision (object-slot decoder masks
//! upsampled to the view, γ, codebook, model id) into containers atomically.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use sago_datasets::container::{update_scene, SceneFile, Supervision};
use sago_engine::gold::vit::{VitConfig, VitWeights, PREFIXES};
use sago_engine::gold::{Backbone, GoldConfig, GoldModel, GoldWeights, HostTensor, CONFIG_KEY};
use sago_engine::nn::{DType, Graph, Tensor};
use sago_engine::{Context, Program};

use crate::gold_train::TargetStats;
use crate::open_codes::OpenCodebook;

/// Metadata key of the model id recorded by `sago-gold import`.
pub const MODEL_ID_KEY: &str = "sago_gold_model_id";
/// Metadata key of a `cached` model's target statistics (JSON [`TargetStats`]): how a
/// view's cached features become the model's input and target.
pub const TARGET_STATS_KEY: &str = "sago_gold_target_stats";

type Res<T> = Result<T, String>;

/// FNV-1a 64 of bytes, as 16 hex digits: the id of a model file's contents.
pub fn content_id(bytes: &[u8]) -> String {
    let mut h: u64 = 0xcbf2_9ce4_8422_2325;
    for &b in bytes {
        h ^= b as u64;
        h = h.wrapping_mul(0x100_0000_01b3);
    }
    format!("{h:016x}")
}

/// A model file read and checked: weights, configuration and its id.
pub struct LoadedModel {
    pub weights: GoldWeights,
    pub id: String,
    /// The training split's target statistics (`cached` models trained with them).
    pub stats: Option<TargetStats>,
}

/// Reads a model written by `sago-gold import` or `sago-gold train`.
pub fn load_model(path: &Path) -> Res<LoadedModel> {
    let bytes = std::fs::read(path).map_err(|e| format!("{}: cannot read: {e}", path.display()))?;
    parse_model(&bytes, &path.display().to_string())
}

/// The bundled model: slot attention on cached DINOv2 ViT-S/14 block-8 features (trained by
/// `sago-gold train` on a `sago-gen` dataset; its configuration, commands and held-out
/// scores are in tools/models/README.md). Labelling with it fetches the backbone when it is
/// missing and caches the features in the scenes first.
pub const BUNDLED_MODEL: &[u8] = include_bytes!("../models/gold_features384_block8.safetensors");

/// The bundled model, parsed.
pub fn bundled_model() -> Res<LoadedModel> {
    parse_model(
        BUNDLED_MODEL,
        "bundled model (tools/models/gold_features384_block8.safetensors)",
    )
}

/// The model of `path`, or the bundled one without a path.
pub fn model_or_bundled(path: Option<&Path>) -> Res<LoadedModel> {
    match path {
        Some(p) => load_model(p),
        None => bundled_model(),
    }
}

/// A model configuration JSON (GoldConfig fields; missing ones take the defaults).
pub fn read_config(path: &Path) -> Res<GoldConfig> {
    let s = std::fs::read_to_string(path).map_err(|e| format!("{}: {e}", path.display()))?;
    serde_json::from_str(&s).map_err(|e| format!("{}: {e}", path.display()))
}

/// A device context and the model uploaded to it; the host copy of the ViT weights is freed
/// once they are on the device.
pub fn on_device(m: &LoadedModel, vw: Option<VitWeights>) -> Res<(Context, GoldModel)> {
    let ctx = Context::new().map_err(|e| e.to_string())?;
    let gm = upload(&ctx, m, vw.as_ref())?;
    Ok((ctx, gm))
}

/// A model file's bytes checked: `what` names it in errors.
fn parse_model(bytes: &[u8], what: &str) -> Res<LoadedModel> {
    let (tensors, meta) =
        sago_engine::gold::safetensors::parse(bytes, what).map_err(|e| e.to_string())?;
    let cfg_json = meta.get(CONFIG_KEY).ok_or_else(|| {
        format!("{what}: no `{CONFIG_KEY}` metadata; convert the checkpoint with `sago-gold import` first")
    })?;
    let config: GoldConfig = serde_json::from_str(cfg_json)
        .map_err(|e| format!("{what}: metadata `{CONFIG_KEY}`: {e}"))?;
    let weights = GoldWeights::new(config, tensors, what).map_err(|e| e.to_string())?;
    let id = meta
        .get(MODEL_ID_KEY)
        .cloned()
        .unwrap_or_else(|| content_id(bytes));
    let stats = match meta.get(TARGET_STATS_KEY) {
        Some(j) => Some(
            serde_json::from_str::<TargetStats>(j)
                .map_err(|e| format!("{what}: metadata `{TARGET_STATS_KEY}`: {e}"))?,
        ),
        None => None,
    };
    if let Some(st) = &stats {
        if st.width() != weights.config.feat {
            return Err(format!(
                "{what}: metadata `{TARGET_STATS_KEY}` gives {} channels, the model's `feat` is {}",
                st.width(),
                weights.config.feat
            ));
        }
        let want = weights.config.num_cls * st.width();
        if !st.prototypes.is_empty() && st.prototypes.len() != want {
            return Err(format!(
                "{what}: metadata `{TARGET_STATS_KEY}` holds {} prototype values, expected {} codes × {} channels = {want}",
                st.prototypes.len(),
                weights.config.num_cls,
                st.width()
            ));
        }
        if !st.objectness.is_empty() && st.objectness.len() != 2 * st.width() {
            return Err(format!(
                "{what}: metadata `{TARGET_STATS_KEY}` holds {} objectness values, expected a mean and an axis of {} channels",
                st.objectness.len(),
                st.width()
            ));
        }
    }
    Ok(LoadedModel { weights, id, stats })
}

/// Writes an imported model: the weights with the configuration, the target statistics
/// when given and the model id in the metadata (the id is the content hash of the rest).
pub fn write_model(path: &Path, w: &GoldWeights, stats: Option<&TargetStats>) -> Res<String> {
    let mut meta = BTreeMap::new();
    if let Some(st) = stats {
        meta.insert(
            TARGET_STATS_KEY.to_string(),
            serde_json::to_string(st).map_err(|e| e.to_string())?,
        );
    }
    let bytes = w.to_safetensors(&meta).map_err(|e| e.to_string())?;
    let backbone = backbone_name(w.config.backbone);
    let id = format!("gold-{backbone}-{}", content_id(&bytes));
    meta.insert(MODEL_ID_KEY.to_string(), id.clone());
    let bytes = w.to_safetensors(&meta).map_err(|e| e.to_string())?;
    crate::write_atomic(path, &bytes).map_err(|e| format!("{}: {e}", path.display()))?;
    Ok(id)
}

/// The configuration's name of a backbone.
pub fn backbone_name(b: Backbone) -> &'static str {
    match b {
        Backbone::Patch => "patch",
        Backbone::DinoVitb8 => "dino-vitb8",
        Backbone::Cached => "cached",
    }
}

/// One image's results, masks at the requested resolution.
#[derive(Clone, Debug)]
pub struct Inference {
    /// All K slots' decoder masks [K][H][W] (slot 0 background).
    pub masks: Vec<f32>,
    /// γ of the object slots [K−1][C].
    pub logits: Vec<f32>,
    /// argmax γ per object slot.
    pub codes: Vec<u32>,
    /// With prototypes: every object slot that takes pixels, its pooled slot input and
    /// whether it is object-like (what the open codebook reads, [`crate::open_codes`]).
    pub points: Vec<SlotPoint>,
}

/// One object slot's pooled slot input ([`prototype_codes`]).
#[derive(Clone, Debug, PartialEq)]
pub struct SlotPoint {
    /// Object slot index (slot − 1).
    pub slot: usize,
    /// Unit length.
    pub features: Vec<f32>,
    /// Its pixels' mean objectness weight reaches [`OBJECT_SLOT_MIN`] (always, without an
    /// objectness axis).
    pub object: bool,
}

/// A forward program for one input size, reused across images.
pub struct Runner {
    width: u32,
    height: u32,
    grid: usize,
    slots: usize,
    input: Tensor,
    /// The cached-features input [N, F] (slot_input `features`) and the statistics that
    /// transform a view's features into it.
    features: Option<(Tensor, Option<TargetStats>)>,
    masks: Tensor,
    attn: Tensor,
    logits: Tensor,
    codes: Tensor,
    prog: Program,
    /// What is done to the masks after the forward.
    rules: MaskRules,
}

impl Runner {
    /// A runner for w×h inputs; a model that reads cached features with an objectness axis
    /// in `stats` gives its background by `rules` ([`fold_background`]), and every model's
    /// masks are guided by the view as they say ([`guided_masks`]).
    pub fn new(
        ctx: &Context,
        model: &GoldModel,
        stats: Option<&TargetStats>,
        rules: &MaskRules,
        width: u32,
        height: u32,
    ) -> Res<Runner> {
        let e = |e: sago_engine::Error| e.to_string();
        let (w, h) = (width as usize, height as usize);
        let mut g = Graph::new(ctx).map_err(e)?;
        let input = g.tensor("gold.input", &[1, 3, h, w]).map_err(e)?;
        let grid = model.config.grid().map_err(e)?;
        let features = match model.config.reads_features() {
            true => Some((
                g.tensor("gold.features", &[grid * grid, model.config.feat])
                    .map_err(e)?,
                stats.cloned(),
            )),
            false => None,
        };
        let out = model
            .forward_features(&mut g, &input, features.as_ref().map(|f| &f.0))
            .map_err(e)?;
        let k = model.config.num_slots;
        let m = out.masks.reshape(&[k, grid, grid]).map_err(e)?;
        let masks = g.resize("gold.masks.view", &m, h, w).map_err(e)?;
        // Attention is [N, K]: slots first, then resized like the masks.
        let a = g.transpose("gold.attn.slots", &out.attn).map_err(e)?;
        let a = a.reshape(&[k, grid, grid]).map_err(e)?;
        let attn = g.resize("gold.attn.view", &a, h, w).map_err(e)?;
        let prog = ctx.build(&g.rec).map_err(e)?;
        Ok(Runner {
            width,
            height,
            grid,
            slots: k,
            input,
            features,
            masks,
            attn,
            logits: out.logits,
            codes: out.codes,
            prog,
            rules: *rules,
        })
    }

    /// The runner for a w×h input from `cache`, recorded on first use.
    pub fn cached<'r>(
        cache: &'r mut BTreeMap<(u32, u32), Runner>,
        ctx: &Context,
        model: &GoldModel,
        stats: Option<&TargetStats>,
        rules: &MaskRules,
        width: u32,
        height: u32,
    ) -> Res<&'r Runner> {
        Ok(match cache.entry((width, height)) {
            std::collections::btree_map::Entry::Occupied(e) => e.into_mut(),
            std::collections::btree_map::Entry::Vacant(e) => {
                e.insert(Runner::new(ctx, model, stats, rules, width, height)?)
            }
        })
    }

    /// Runs on view `v` of a scene, whose cached features (checked against the model by
    /// [`Runner::check_scene`]) it reads when the model takes them as its input.
    pub fn run_view(
        &self,
        ctx: &Context,
        model: &GoldModel,
        f: &SceneFile,
        v: usize,
    ) -> Res<Inference> {
        let Some((_, stats)) = &self.features else {
            return self.run(ctx, f.image(v));
        };
        let x = crate::gold_train::view_target(f, &model.config, stats.as_ref(), v)?;
        self.run_features(ctx, f.image(v), &x)
    }

    /// Runs on an RGB8 image with its slot-input features [N × F], already transformed
    /// like the target (a model with slot_input `features` only).
    pub fn run_features(&self, ctx: &Context, rgb: &[u8], x: &[f32]) -> Res<Inference> {
        let Some((t, _)) = &self.features else {
            return Err("the model reads no cached features".into());
        };
        if x.len() != t.numel() {
            return Err(format!(
                "{} feature values for a {:?} slot input",
                x.len(),
                t.shape
            ));
        }
        ctx.upload(&t.buf, 0, bytemuck::cast_slice(x))
            .map_err(|e| e.to_string())?;
        let mut r = self.run_uploaded(ctx, rgb)?;
        if let Some((_, Some(st))) = &self.features {
            let (w, h) = (self.width as usize, self.height as usize);
            prototype_codes(&mut r, st, self.slots, w, h, self.grid, x);
            fold_background(&mut r, st, &self.rules, self.slots, w, h, self.grid, x);
        }
        self.guide(&mut r, rgb);
        Ok(r)
    }

    /// Whether a scene holds the cached features the model reads (an error naming the
    /// scene and the command that makes them otherwise); any scene serves a model that
    /// reads none.
    pub fn check_scene(&self, model: &GoldModel, f: &SceneFile) -> Res<()> {
        if let Some((_, stats)) = &self.features {
            let channels = stats
                .as_ref()
                .map_or(model.config.feat, TargetStats::channels);
            let x = crate::gold_train::check_features(f, &model.config, channels)?;
            // Features of the right shape from another layer or backbone would run without
            // complaint and give meaningless masks.
            if let Some(want) = stats.as_ref().map(|s| &s.features) {
                if !want.is_empty() && x.backbone != *want {
                    return Err(format!(
                        "{}: cached features are `{}`, the model was trained on `{want}`: {}",
                        f.path().display(),
                        x.backbone,
                        features_hint(want)
                    ));
                }
            }
        }
        Ok(())
    }

    /// The last run's slot-attention maps (softmax over slots), all K slots [K][H][W]:
    /// read only when asked, so labelling does not pay for them.
    pub fn attention(&self, ctx: &Context) -> Res<Vec<f32>> {
        self.attn.download(ctx).map_err(|e| e.to_string())
    }

    /// Runs on an RGB8 image [H][W][3] (not for a model that reads cached features, which
    /// needs [`Self::run_view`]).
    pub fn run(&self, ctx: &Context, rgb: &[u8]) -> Res<Inference> {
        if self.features.is_some() {
            return Err(
                "the model's slot input is the view's cached features (slot_input `features`): run it on scenes that hold them (`sago-gold features`), not on an image"
                    .into(),
            );
        }
        let mut r = self.run_uploaded(ctx, rgb)?;
        self.guide(&mut r, rgb);
        Ok(r)
    }

    /// The rules' joint bilateral filter on `r`'s masks, guided by the image (last, so
    /// that the background's edge follows the view's too).
    fn guide(&self, r: &mut Inference, rgb: &[u8]) {
        if let Some(g) = self.rules.guide {
            let (w, h) = (self.width as usize, self.height as usize);
            let f = g.at(w, self.grid);
            r.masks = guided_masks(&r.masks, self.slots, w, h, rgb, &f);
        }
    }

    fn run_uploaded(&self, ctx: &Context, rgb: &[u8]) -> Res<Inference> {
        let e = |e: sago_engine::Error| e.to_string();
        let chw = crate::rgb_to_chw_sized(rgb, self.width, self.height)?;
        ctx.upload(&self.input.buf, 0, bytemuck::cast_slice(&chw))
            .map_err(e)?;
        ctx.run(&self.prog).map_err(e)?;
        Ok(Inference {
            masks: self.masks.download(ctx).map_err(e)?,
            logits: self.logits.download(ctx).map_err(e)?,
            codes: self
                .codes
                .download(ctx)
                .map_err(e)?
                .iter()
                .map(|&c| c as u32)
                .collect(),
            points: vec![],
        })
    }
}

/// The index of the largest value (the first of equals; 0 for none): a code from its
/// logits γ or cosines.
pub fn argmax(v: &[f32]) -> usize {
    (0..v.len())
        .max_by(|&a, &b| v[a].total_cmp(&v[b]).then(b.cmp(&a)))
        .unwrap_or(0)
}

/// Each pixel's slot: the argmax of `k` masks [K][P] (the last of equals, as the scores
/// and overlays have always counted it).
pub fn argmax_slots(masks: &[f32], k: usize, p: usize) -> Vec<u32> {
    (0..p)
        .map(|i| {
            (0..k)
                .max_by(|&a, &b| masks[a * p + i].total_cmp(&masks[b * p + i]))
                .unwrap_or(0) as u32
        })
        .collect()
}

/// Where a cell's objectness starts to weigh, in spreads of the axis above the cells' mean
/// ([`cell_objectness`]). On the 60 held-out views of seed 777 the axis ranks object cells
/// above table and wall cells with AUC 0.966. Prototypes from one k-means seeding with
/// offsets 0, 0.5 and 1 (each with [`OBJECT_SLOT_MIN`] 0.05–0.6) gave held-out
/// identification accuracies of 0.50–0.81, 0.74–0.76 and 0.26–0.79 (pooling by pixels
/// alone: 0.412).
pub const OBJECTNESS_OFFSET: f32 = 0.0;

/// The least mean objectness weight over a slot's pixels for it to give a point to the
/// prototypes' k-means: background slots (wall, table) pool table features, and their
/// points took centres from the objects (with one seeding, 0.05 gave held-out
/// identification 0.503). With [`PROTOTYPE_KMEANS_RESTARTS`] 0.15, 0.3 and 0.45 (2 998,
/// 2 955 and 2 909 of 4 175 training slots) gave 0.811, 0.808 and 0.808, and 0.824, 0.824
/// and 0.821 on 60 views of a seed no choice had seen.
pub const OBJECT_SLOT_MIN: f64 = 0.3;

/// k-means seedings [`build_prototypes`] keeps the best of (least within-cluster sum of
/// squares): one seeding gave held-out identification 0.717 to 0.808 as
/// [`OBJECT_SLOT_MIN`] moved from 0.15 to 0.45, ten gave 0.808–0.811.
pub const PROTOTYPE_KMEANS_RESTARTS: u32 = 10;

/// Each cell's objectness weight (o − [`OBJECTNESS_OFFSET`])₊, o the projection of the cell's
/// slot input `x` ([g²][width]) on `st`'s objectness axis ([`TargetStats::objectness`]);
/// None when the statistics hold no axis.
pub fn cell_objectness(st: &TargetStats, x: &[f32]) -> Option<Vec<f32>> {
    Some(objectness_weights(&objectness_projection(st, x)?))
}

/// The weights (o − [`OBJECTNESS_OFFSET`])₊ of cells of projections `proj`.
fn objectness_weights(proj: &[f32]) -> Vec<f32> {
    proj.iter()
        .map(|o| (o - OBJECTNESS_OFFSET).max(0.0))
        .collect()
}

/// Each cell's projection o on `st`'s objectness axis, in spreads above the training cells'
/// mean (see [`cell_objectness`]); None when the statistics hold no axis.
pub fn objectness_projection(st: &TargetStats, x: &[f32]) -> Option<Vec<f32>> {
    let width = st.width();
    if st.objectness.len() != 2 * width || width == 0 {
        return None;
    }
    let (mean, axis) = st.objectness.split_at(width);
    Some(
        x.chunks_exact(width)
            .map(|c| {
                c.iter()
                    .zip(mean)
                    .zip(axis)
                    .map(|((v, m), a)| (v - m) * a)
                    .sum()
            })
            .collect(),
    )
}

/// What inference does to a model's decoder masks before they are labels: a model with an
/// objectness axis tells the background from the objects ([`fold_background`]: GOLD's
/// official background slot is off in the bundled model, so every table and wall pixel
/// would otherwise take some object slot's code), and every model's masks are moved to the
/// view's edges ([`guided_masks`]).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct MaskRules {
    /// An object slot whose pixels' mean objectness weight ([`cell_objectness`]) is below
    /// this is background; 0: none is.
    pub slot_min: f64,
    /// A pixel whose objectness projection (its cells' projections drawn bilinearly at the
    /// view) is below this is background, whatever slot takes it; None: no pixel rule.
    pub pixel_min: Option<f32>,
    /// The joint bilateral filter of the masks, its sizes in cells of the model's grid
    /// (so that it scales with the view); None: off.
    pub guide: Option<GuideCells>,
}

/// A [`GuideFilter`] sized in cells of the model's grid.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct GuideCells {
    pub radius: f32,
    pub sigma_space: f32,
    pub sigma_colour: f32,
}

impl GuideCells {
    /// A window of `radius` cells with σ_s half of it (every setting measured below kept
    /// that ratio), colour σ `sigma_colour`.
    pub const fn new(radius: f32, sigma_colour: f32) -> GuideCells {
        GuideCells {
            radius,
            sigma_space: radius / 2.0,
            sigma_colour,
        }
    }

    /// Its part of a labelling id.
    fn tag(&self) -> String {
        format!(
            "guide {} {} {}",
            self.radius, self.sigma_space, self.sigma_colour
        )
    }

    /// The filter at a view `width` pixels wide on a `grid`-cell grid.
    pub fn at(&self, width: usize, grid: usize) -> GuideFilter {
        let cell = width as f32 / grid.max(1) as f32;
        GuideFilter {
            radius: (self.radius * cell).round().max(0.0) as usize,
            sigma_space: (self.sigma_space * cell).max(1e-3),
            sigma_colour: self.sigma_colour.max(1e-3),
        }
    }
}

/// [`MaskRules::guide`] by default: a window of 1.5 cells, σ_s 0.75 cells, σ_c 0.05. The
/// bundled model with the default background, 60 held-out views of seed 777 (FG-ARI /
/// ARI-A / AMI-A / mIoU / identification; unguided 0.706 / 0.723 / 0.622 / 0.496 /
/// 0.811), 128 px views on its 16×16 grid (8 px cells): guiding the masks before the
/// background is folded in, radius 4 px σ 2 px σ_c 0.1 0.711 / 0.723 / 0.625 / 0.500;
/// after it (the background's edge is guided too): 8 / 4 / 0.1 0.721 / 0.807 / 0.705 /
/// 0.553 / 0.805, 8 / 4 / 0.05 0.725 / 0.806 / 0.705 / 0.553 / 0.808, **12 / 6 / 0.05 0.736
/// / 0.824 / 0.727 / 0.570 / 0.799**, 12 / 6 / 0.1 0.728 / 0.819 / 0.720 / 0.566, 16 / 8 /
/// 0.1 0.733 / 0.820 / 0.722 / 0.572 / 0.792. On 60 views of seed 9001, no choice made on
/// them: 12 / 6 / 0.05 0.761 / 0.805 / 0.721 / 0.582 / 0.809 (unguided 0.728 / 0.706 /
/// 0.619 / 0.505 / 0.821; 8 / 4 / 0.05 0.749 / 0.787 / 0.700 / 0.563). Labelling the 60
/// views took 19 s against 15 s unguided.
pub const GUIDE_DEFAULT: GuideCells = GuideCells::new(1.5, 0.05);

impl MaskRules {
    /// No background: every pixel keeps its slot.
    pub const OFF: MaskRules = MaskRules {
        slot_min: 0.0,
        pixel_min: None,
        guide: None,
    };

    /// The rule labels use unless told otherwise.
    pub const DEFAULT: MaskRules = MaskRules {
        slot_min: BACKGROUND_SLOT_MIN,
        pixel_min: Some(BACKGROUND_PIXEL_MIN),
        guide: Some(GUIDE_DEFAULT),
    };

    /// Whether no background rule applies (the guide aside).
    pub fn is_off(&self) -> bool {
        (self.slot_min <= 0.0 || self.slot_min.is_nan()) && self.pixel_min.is_none()
    }

    /// A short tag for labelling ids: labels made with other rules are other labels.
    pub fn tag(&self) -> String {
        let bg = match (self.slot_min > 0.0, self.pixel_min) {
            (false, None) => "bg off".to_string(),
            (true, None) => format!("bg slot {}", self.slot_min),
            (false, Some(p)) => format!("bg pixel {p}"),
            (true, Some(p)) => format!("bg slot {} pixel {p}", self.slot_min),
        };
        match self.guide {
            None => bg,
            Some(g) => format!("{bg} {}", g.tag()),
        }
    }
}

/// [`MaskRules::slot_min`] by default: no slot rule. The bundled model's decoder
/// masks on the 60 held-out views of seed 777 (FG-ARI / ARI-A / mIoU / identification;
/// 0.730 / 0.167 / 0.326 / 0.808 without a background; the grid's ideal masks 0.893 /
/// 0.918 / 0.850): slot rule 0.3 0.720 / 0.466 / 0.366 / 0.733, 0.5 0.711 / 0.470 / 0.362 /
/// 0.717, 0.8 0.605 / 0.474 / 0.294 / 0.519; slot 0.3 with pixel 0 0.720 / 0.593 / 0.420 /
/// 0.736. Whole slots are half object and half table, so sending them to the background
/// loses objects; the pixel rule loses fewer.
pub const BACKGROUND_SLOT_MIN: f64 = 0.0;

/// [`MaskRules::pixel_min`] by default. Same views and scores as
/// [`BACKGROUND_SLOT_MIN`], pixel rule alone: 0 0.730 / 0.464 / 0.415 / 0.814, 0.3 0.728 /
/// 0.588 / 0.450, 0.5 0.720 / 0.662 / 0.475, 0.6 0.713 / 0.694 / 0.487, **0.7 0.706 / 0.723
/// / 0.496 / 0.811**, 0.8 0.693 / 0.745 / 0.504, 1.0 0.637 / 0.760 / 0.501 / 0.786, 1.3 0.402
/// / 0.625 / 0.409. On 60 views of seed 9001, which no choice used, 0.7 gives 0.728 / 0.706
/// / 0.505 / 0.821 (without a background 0.748 / 0.155 / 0.331 / 0.824).
pub const BACKGROUND_PIXEL_MIN: f32 = 0.7;

/// Moves the masks of `r`'s background by `rule` into slot 0 (GOLD's background slot, which
/// draws nothing in a model without one): whole object slots whose mean objectness weight
/// is below the rule's, and every pixel whose own objectness is below its pixel threshold.
/// The masks then still sum to 1 at each pixel, and labels (which keep the object slots
/// only) leave the background without a mask, as the ground truth's oracle does. Nothing
/// changes without an objectness axis or with [`MaskRules::OFF`].
#[allow(clippy::too_many_arguments)]
pub fn fold_background(
    r: &mut Inference,
    st: &TargetStats,
    rule: &MaskRules,
    k: usize,
    w: usize,
    h: usize,
    g: usize,
    x: &[f32],
) {
    let p = w * h;
    if rule.is_off() || r.masks.len() != k * p || k < 2 {
        return;
    }
    let Some(proj) = objectness_projection(st, x) else {
        return;
    };
    if proj.len() != g * g {
        return;
    }
    let weights = objectness_weights(&proj);
    let mut to_background = vec![false; k];
    if rule.slot_min > 0.0 {
        for s in slot_pooled_features(&r.masks, k, w, h, g, x, Some(&weights)) {
            let s_id = s.id as usize;
            if s_id > 0 && s_id < k && s.mean_weight() < rule.slot_min {
                to_background[s_id] = true;
            }
        }
    }
    let pixel_bg: Option<Vec<bool>> = rule.pixel_min.map(|t| {
        sago_engine::reference::nn::resize(&proj, 1, g, g, h, w)
            .iter()
            .map(|&o| o < t)
            .collect()
    });
    let (bg, objects) = r.masks.split_at_mut(p);
    for (s, m) in objects.chunks_exact_mut(p).enumerate() {
        let whole = to_background[s + 1];
        for (i, v) in m.iter_mut().enumerate() {
            if whole || pixel_bg.as_ref().is_some_and(|b| b[i]) {
                bg[i] += *v;
                *v = 0.0;
            }
        }
    }
}

/// One slot's (or object's) pooled slot input.
#[derive(Clone, Debug, PartialEq)]
pub struct Pooled {
    pub id: u32,
    pub pixels: u64,
    /// Σ over its pixels of their cell's weight (the pixels without weights).
    pub weight: f64,
    /// Unit length.
    pub features: Vec<f32>,
}

impl Pooled {
    /// Its pixels' mean weight (1 without weights): what [`OBJECT_SLOT_MIN`] and
    /// [`MaskRules::slot_min`] are read against.
    pub fn mean_weight(&self) -> f64 {
        self.weight / self.pixels.max(1) as f64
    }
}

/// Cosines of the unit vector `x` to every unit row of `rows` ([C][width]): a pooled slot
/// input's to the identity prototypes.
pub fn prototype_cosines(rows: &[f32], width: usize, x: &[f32]) -> Vec<f32> {
    rows.chunks(width.max(1))
        .map(|row| row.iter().zip(x).map(|(a, b)| a * b).sum())
        .collect()
}

/// Every object slot that takes pixels (argmax of the decoder masks `masks` [K][w·h]): its
/// slot input `x` ([g²][width]) pooled over the cells of its pixels, each cell weighted by
/// its pixels times `cell_weights` when given (a slot all of whose cells weigh 0 is pooled
/// by its pixels alone).
pub fn slot_pooled_features(
    masks: &[f32],
    k: usize,
    w: usize,
    h: usize,
    g: usize,
    x: &[f32],
    cell_weights: Option<&[f32]>,
) -> Vec<Pooled> {
    let pred = argmax_slots(masks, k, w * h);
    pooled_object_features(&pred, w, h, g, x, cell_weights)
}

/// Replaces the codes (and γ) of `r`'s object slots by the nearest of `st`'s identity
/// prototypes to each slot's pooled slot input (cosine; γ becomes the C cosines), pooled by
/// objectness when `st` has its axis; slots that take no pixel keep theirs. Nothing changes
/// without prototypes.
pub fn prototype_codes(
    r: &mut Inference,
    st: &TargetStats,
    k: usize,
    w: usize,
    h: usize,
    g: usize,
    x: &[f32],
) {
    let width = st.width();
    if st.prototypes.is_empty() || width == 0 {
        return;
    }
    let c = st.prototypes.len() / width;
    let weights = cell_objectness(st, x);
    for p in slot_pooled_features(&r.masks, k, w, h, g, x, weights.as_deref()) {
        let s = p.id as usize - 1;
        if p.features.len() != width || (s + 1) * c > r.logits.len() || s >= r.codes.len() {
            continue;
        }
        let cos = prototype_cosines(&st.prototypes, width, &p.features);
        r.codes[s] = argmax(&cos) as u32;
        r.logits[s * c..(s + 1) * c].copy_from_slice(&cos);
        r.points.push(SlotPoint {
            slot: s,
            object: p.mean_weight() >= OBJECT_SLOT_MIN,
            features: p.features,
        });
    }
}

/// Joint bilateral refinement of `k` soft masks [K][w·h] guided by the view's colour `rgb`
/// ([h][w][3]): each pixel's masks become the mean of its neighbours' within `radius`
/// pixels, each weighted by exp(−d²/2σ_s²) for its distance d and by exp(−c²/2σ_c²) for its
/// colour difference c (RGB in [0, 1], Euclidean). The masks are drawn from a coarse grid
/// and bilinearly resized, so their edges fall between cells; the guide moves them to the
/// view's own edges. The same weights serve every mask, so the masks still sum to what
/// they summed to. `radius` 0 returns them unchanged.
pub fn guided_masks(
    masks: &[f32],
    k: usize,
    w: usize,
    h: usize,
    rgb: &[u8],
    guide: &GuideFilter,
) -> Vec<f32> {
    let p = w * h;
    let r = guide.radius as isize;
    if r == 0 || masks.len() != k * p || rgb.len() != 3 * p {
        return masks.to_vec();
    }
    let space: Vec<f32> = (-r..=r)
        .flat_map(|dy| (-r..=r).map(move |dx| (dx, dy)))
        .map(|(dx, dy)| {
            let d2 = (dx * dx + dy * dy) as f32;
            (-d2 / (2.0 * guide.sigma_space * guide.sigma_space)).exp()
        })
        .collect();
    let colour_scale = 1.0 / (2.0 * guide.sigma_colour * guide.sigma_colour * 255.0 * 255.0);
    let mut out = vec![0f32; k * p];
    let mut acc = vec![0f32; k];
    let side = (2 * r + 1) as usize;
    for y in 0..h as isize {
        for x in 0..w as isize {
            let i = (y as usize) * w + x as usize;
            let ci = &rgb[3 * i..3 * i + 3];
            acc.iter_mut().for_each(|a| *a = 0.0);
            let mut total = 0f32;
            for dy in -r..=r {
                let yy = y + dy;
                if yy < 0 || yy >= h as isize {
                    continue;
                }
                for dx in -r..=r {
                    let xx = x + dx;
                    if xx < 0 || xx >= w as isize {
                        continue;
                    }
                    let j = (yy as usize) * w + xx as usize;
                    let cj = &rgb[3 * j..3 * j + 3];
                    let c2: i32 = (0..3).map(|c| (ci[c] as i32 - cj[c] as i32).pow(2)).sum();
                    let wgt = space[((dy + r) as usize) * side + (dx + r) as usize]
                        * (-(c2 as f32) * colour_scale).exp();
                    total += wgt;
                    for (s, a) in acc.iter_mut().enumerate() {
                        *a += wgt * masks[s * p + j];
                    }
                }
            }
            for (s, a) in acc.iter().enumerate() {
                out[s * p + i] = a / total.max(1e-12);
            }
        }
    }
    out
}

/// The joint bilateral filter of [`guided_masks`].
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct GuideFilter {
    /// Window half-width in pixels (0: off).
    pub radius: usize,
    /// σ_s in pixels.
    pub sigma_space: f32,
    /// σ_c in RGB units of [0, 1].
    pub sigma_colour: f32,
}

impl GuideFilter {
    pub const OFF: GuideFilter = GuideFilter {
        radius: 0,
        sigma_space: 1.0,
        sigma_colour: 1.0,
    };
}

/// The sums [`objectness_axis`] needs, view by view: every cell's slot input, and the
/// image-border cells' apart.
pub struct ObjectnessMoments {
    cells: crate::gold_train::Moments,
    border: crate::gold_train::Moments,
    g: usize,
    row: Vec<f64>,
}

impl ObjectnessMoments {
    /// For slot inputs of `width` channels on a g×g grid (at least 1×1).
    pub fn new(width: usize, g: usize) -> Self {
        ObjectnessMoments {
            cells: crate::gold_train::Moments::new(width, true),
            border: crate::gold_train::Moments::new(width, false),
            g: g.max(1),
            row: vec![0.0; width],
        }
    }

    /// Adds one view's slot input [g²][width].
    pub fn add_view(&mut self, x: &[f32]) {
        let (g, width) = (self.g, self.cells.channels);
        for (i, c) in x.chunks_exact(width.max(1)).enumerate() {
            for (r, &v) in self.row.iter_mut().zip(c) {
                *r = v as f64;
            }
            self.cells.add(&self.row);
            let (cx, cy) = (i % g, i / g);
            if cx == 0 || cy == 0 || cx + 1 == g || cy + 1 == g {
                self.border.add(&self.row);
            }
        }
    }

    /// The cells' mean, and their first principal axis over the spread of the projections,
    /// signed so the border cells' mean projects below the mean.
    pub fn finish(&self) -> Res<Vec<f32>> {
        let width = self.cells.channels;
        if self.cells.count() == 0 || width == 0 {
            return Err("no cells to find the objectness axis in".into());
        }
        let (mean, mut cov) = self.cells.covariance();
        let (values, vectors) = crate::linalg::sym_eigen(&mut cov, width);
        let spread = values[0].max(0.0).sqrt();
        if spread <= 1e-12 {
            return Err("the cells' slot input does not vary: no objectness axis".into());
        }
        let axis = &vectors[..width];
        let (border, _) = self.border.covariance();
        let border_side: f64 = border
            .iter()
            .zip(&mean)
            .zip(axis)
            .map(|((b, m), a)| (b - m) * a)
            .sum();
        let sign = if border_side > 0.0 { -1.0 } else { 1.0 };
        Ok(mean
            .iter()
            .map(|&m| m as f32)
            .chain(axis.iter().map(|&a| (sign * a / spread) as f32))
            .collect())
    }
}

/// The objectness axis ([`TargetStats::objectness`]) of the cells of `views` (each view's
/// slot input [g²][width]): [`ObjectnessMoments`] over them.
pub fn objectness_axis<V: AsRef<[f32]>>(views: &[V], width: usize, g: usize) -> Res<Vec<f32>> {
    let mut m = ObjectnessMoments::new(width, g);
    for x in views {
        m.add_view(x.as_ref());
    }
    m.finish()
}

/// What [`build_prototypes`] found.
pub struct Prototypes {
    /// [C][width] ([`TargetStats::prototypes`]).
    pub rows: Vec<f32>,
    /// [`TargetStats::objectness`].
    pub objectness: Vec<f32>,
    /// Slots that took pixels, and those of them k-means pooled (the object-like ones).
    pub slots: usize,
    pub points: usize,
    /// [`TargetStats::novelty`]: the `novelty_quantile` quantile of those points' cosines
    /// to their nearest prototype.
    pub novelty: f32,
    /// The same cosines' quantiles at [`NOVELTY_REPORTED`] (to choose a quantile by).
    pub nearest_quantiles: Vec<(f64, f32)>,
}

/// The open codebook's calibration ([`TargetStats::novelty`]): an object-like slot whose
/// pooled input is farther from every code than all but this share of the training object
/// slots are from their nearest prototype is far, and clusters of far slots open codes
/// ([`crate::open_codes`]). Chosen with the 40 000-image model on 60 held-out views of
/// known kinds (seed 777), 60 of the five novel kinds (`sago-gen --kinds novel`, seed 4711)
/// and 60 of both (seed 4713); see `tools/models/README.md` ("New kinds of objects").
pub const NOVELTY_QUANTILE: f64 = 0.2;

/// Quantiles of the nearest cosines `sago-gold prototypes` reports.
pub const NOVELTY_REPORTED: [f64; 8] = [0.01, 0.05, 0.1, 0.15, 0.2, 0.25, 0.3, 0.5];

/// The `q` quantile of the ascending `v` (nearest rank).
fn quantile(v: &[f32], q: f64) -> f32 {
    if v.is_empty() {
        return 0.0;
    }
    let i = ((q * v.len() as f64).floor() as usize).min(v.len() - 1);
    v[i]
}

/// The identity prototypes of a model ([`TargetStats::prototypes`]) and its objectness axis
/// ([`TargetStats::objectness`]): the axis from the cells of every view of `scenes`
/// ([`objectness_axis`]), then `model` (its statistics `stats`, whose own prototypes and
/// axis are ignored) run on every view, every slot whose mean objectness weight reaches
/// [`OBJECT_SLOT_MIN`] one point (its slot input pooled by objectness,
/// [`slot_pooled_features`]; every slot that takes pixels when none does), k-means into
/// the model's C codes ([`kmeans`]; fewer with fewer points), each centre the mean of its
/// points made unit length (a code no point falls to keeps a zero row); the open
/// codebook's threshold is the `novelty_quantile` quantile of the points' cosines to their
/// nearest centre (0: none).
pub fn build_prototypes(
    ctx: &Context,
    model: &GoldModel,
    stats: &TargetStats,
    scenes: &[PathBuf],
    novelty_quantile: f64,
    mut on_view: impl FnMut(),
) -> Res<Prototypes> {
    if !(0.0..1.0).contains(&novelty_quantile) {
        return Err(format!(
            "the novelty quantile must be in [0, 1) (0: no open codebook), got {novelty_quantile}"
        ));
    }
    if !model.config.reads_features() {
        return Err(
            "identity prototypes pool the cached slot-input features: the model's slot input must be `features`"
                .into(),
        );
    }
    let plain = TargetStats {
        prototypes: vec![],
        objectness: vec![],
        ..stats.clone()
    };
    let grid = model.config.grid().map_err(|e| e.to_string())?;
    let k = model.config.num_slots;
    let width = plain.width();
    // The axis first, from every view's slot input (recomputed below: holding them all
    // would take memory in proportion to the training split).
    let mut moments = ObjectnessMoments::new(width, grid);
    for path in scenes {
        let f = SceneFile::open(path).map_err(|e| e.to_string())?;
        for v in 0..f.num_views() {
            let x = crate::gold_train::view_target(&f, &model.config, Some(&plain), v)
                .map_err(|e| format!("{}: view {v}: {e}", path.display()))?;
            moments.add_view(&x);
        }
    }
    let axis = moments.finish()?;
    let with_axis = TargetStats {
        objectness: axis.clone(),
        ..plain.clone()
    };
    let mut runners: BTreeMap<(u32, u32), Runner> = BTreeMap::new();
    // Every slot's point, and whether it is object-like.
    let mut pooled: Vec<(bool, Vec<f32>)> = Vec::new();
    for path in scenes {
        let f = SceneFile::open(path).map_err(|e| e.to_string())?;
        let (w, h) = (f.width(), f.height());
        let runner = Runner::cached(
            &mut runners,
            ctx,
            model,
            Some(&plain),
            &MaskRules::OFF,
            w,
            h,
        )?;
        runner.check_scene(model, &f)?;
        for v in 0..f.num_views() {
            let x = crate::gold_train::view_target(&f, &model.config, Some(&plain), v)?;
            let r = runner
                .run_features(ctx, f.image(v), &x)
                .map_err(|e| format!("{}: view {v}: {e}", path.display()))?;
            let weights = cell_objectness(&with_axis, &x);
            let (w, h) = (w as usize, h as usize);
            for p in slot_pooled_features(&r.masks, k, w, h, grid, &x, weights.as_deref()) {
                pooled.push((p.mean_weight() >= OBJECT_SLOT_MIN, p.features));
            }
            on_view();
        }
    }
    if pooled.is_empty() {
        return Err("no object slot took a pixel in these scenes: give other scenes".into());
    }
    let slots = pooled.len();
    let any_object = pooled.iter().any(|p| p.0);
    let points: Vec<f32> = pooled
        .into_iter()
        .filter(|p| p.0 || !any_object)
        .flat_map(|p| p.1)
        .collect();
    let n = points.len() / width.max(1);
    let c = model.config.num_cls;
    let labels = kmeans_restarts(&points, width, c, PROTOTYPE_KMEANS_RESTARTS);
    let mut rows = vec![0f64; c * width];
    for (i, &l) in labels.iter().enumerate() {
        for (a, &b) in rows[l as usize * width..(l as usize + 1) * width]
            .iter_mut()
            .zip(&points[i * width..(i + 1) * width])
        {
            *a += b as f64;
        }
    }
    let mut protos = vec![0f32; c * width];
    for (row, out) in rows.chunks(width).zip(protos.chunks_mut(width)) {
        let norm = row.iter().map(|a| a * a).sum::<f64>().sqrt();
        if norm > 1e-12 {
            for (o, a) in out.iter_mut().zip(row) {
                *o = (a / norm) as f32;
            }
        }
    }
    let mut nearest: Vec<f32> = points
        .chunks(width.max(1))
        .map(|x| {
            prototype_cosines(&protos, width, x)
                .into_iter()
                .fold(f32::NEG_INFINITY, f32::max)
        })
        .collect();
    nearest.sort_by(f32::total_cmp);
    let nearest_quantiles = NOVELTY_REPORTED
        .iter()
        .map(|&q| (q, quantile(&nearest, q)))
        .collect();
    let novelty = match novelty_quantile > 0.0 {
        true => quantile(&nearest, novelty_quantile),
        false => 0.0,
    };
    Ok(Prototypes {
        rows: protos,
        objectness: axis,
        slots,
        points: n,
        novelty,
        nearest_quantiles,
    })
}

/// The scene containers DATASET_OR_SPLIT names: a dataset root (both splits), a split
/// folder, or one `.sago` file.
pub fn scene_paths(data: &Path) -> Res<Vec<PathBuf>> {
    if data.is_file() {
        return Ok(vec![data.to_path_buf()]);
    }
    let mut dirs = vec![];
    if data.join("dataset.json").is_file() {
        for s in ["train", "test"] {
            if data.join(s).is_dir() {
                dirs.push(data.join(s));
            }
        }
    } else if data.is_dir() {
        dirs.push(data.to_path_buf());
    } else {
        return Err(format!(
            "{}: no such dataset, split folder or scene file",
            data.display()
        ));
    }
    let mut out = vec![];
    for d in dirs {
        let rd = std::fs::read_dir(&d).map_err(|e| format!("{}: {e}", d.display()))?;
        for entry in rd.flatten() {
            let p = entry.path();
            if p.extension().is_some_and(|x| x == "sago") {
                out.push(p);
            }
        }
    }
    out.sort();
    if out.is_empty() {
        return Err(format!(
            "{}: no .sago scene containers found",
            data.display()
        ));
    }
    Ok(out)
}

/// What labelling one scene did.
#[derive(Debug, PartialEq, Eq)]
pub enum Labelled {
    /// Already labelled by this model: nothing written.
    Unchanged,
    Written {
        views: usize,
    },
}

/// The producer id of labels made by model `model_id`: it also names the mask rules applied
/// (a model with an objectness axis: the background rule, [`fold_background`]; any model:
/// the guide, [`guided_masks`]), so labels made with other rules are made again.
pub fn labelling_id(
    model_id: &str,
    stats: Option<&TargetStats>,
    rules: &MaskRules,
    open: Option<&OpenCodebook>,
) -> String {
    let axis = stats.is_some_and(|s| !s.objectness.is_empty());
    let id = match (axis, rules.guide) {
        (true, _) => format!("{model_id} {}", rules.tag()),
        (false, Some(g)) => format!("{model_id} {}", g.tag()),
        (false, None) => model_id.to_string(),
    };
    match open {
        Some(o) => format!("{id} open {}", o.threshold),
        None => id,
    }
}

/// Labels every view of one scene with `model` (id `model_id`, its masks treated by
/// `rules`, its codes by the open codebook `open` when given, which the scene's new kinds
/// extend and which is then written where it is stored) and writes the supervision into
/// the container atomically; a container already labelled so ([`labelling_id`], and with
/// `open` only by codes it holds) is left alone.
#[allow(clippy::too_many_arguments)]
pub fn label_scene(
    ctx: &Context,
    model: &GoldModel,
    stats: Option<&TargetStats>,
    rules: &MaskRules,
    mut open: Option<&mut OpenCodebook>,
    runners: &mut BTreeMap<(u32, u32), Runner>,
    model_id: &str,
    path: &Path,
    mut on_view: impl FnMut(),
) -> Res<Labelled> {
    let f = SceneFile::open(path).map_err(|e| e.to_string())?;
    let id = labelling_id(model_id, stats, rules, open.as_deref());
    if f.supervision().is_some_and(|s| {
        s.producer == id
            && open
                .as_deref()
                .is_none_or(|o| o.holds(s.c as usize, s.codebook))
    }) {
        return Ok(Labelled::Unchanged);
    }
    let (w, h) = (f.width(), f.height());
    let runner = Runner::cached(runners, ctx, model, stats, rules, w, h)?;
    runner.check_scene(model, &f)?;
    let cfg = &model.config;
    let ko = cfg.num_slots - 1;
    let p = (w * h) as usize;
    let mut views = Vec::with_capacity(f.num_views());
    for v in 0..f.num_views() {
        views.push(
            runner
                .run_view(ctx, model, &f, v)
                .map_err(|e| format!("{}: view {v}: {e}", path.display()))?,
        );
        on_view();
    }
    let (codes, codebook) = match open.as_deref_mut() {
        Some(o) => {
            o.meet_scene(&views);
            o.code_views(&mut views);
            (o.codes(), o.rows())
        }
        None => (
            cfg.num_cls,
            model.protos.download(ctx).map_err(|e| e.to_string())?,
        ),
    };
    let mut masks = Vec::with_capacity(views.len() * ko * p);
    let mut logits = Vec::with_capacity(views.len() * ko * codes);
    for r in &views {
        masks.extend(
            r.masks[p..]
                .iter()
                .map(|&m| (m.clamp(0.0, 1.0) * 255.0).round() as u8),
        );
        logits.extend_from_slice(&r.logits);
    }
    let num_views = f.num_views();
    drop(f);
    let sup = Supervision {
        k: ko as u32,
        c: codes as u32,
        d: cfg.int_size as u32,
        producer: id,
        masks,
        logits,
        codebook,
    };
    update_scene(path, |s| s.supervision = Some(sup)).map_err(|e| e.to_string())?;
    // After the scene, so that a run stopped part-way goes on with the codes its labelled
    // scenes hold.
    if let Some(o) = open {
        o.store()?;
    }
    Ok(Labelled::Written { views: num_views })
}

/// The open codebook for labelling with `m` on `model` (its identity rows downloaded from
/// the device), read from `path` when one is stored there; None when the model has no
/// prototypes or threshold, or `novelty` (a threshold that replaces the model's) is 0.
pub fn open_codebook(
    ctx: &Context,
    m: &LoadedModel,
    model: &GoldModel,
    novelty: Option<f32>,
    path: Option<&Path>,
) -> Res<Option<OpenCodebook>> {
    let Some(st) = m.stats.as_ref() else {
        return Ok(None);
    };
    let st = match novelty {
        Some(n) => TargetStats {
            novelty: n,
            ..st.clone()
        },
        None => st.clone(),
    };
    let rows = model.protos.download(ctx).map_err(|e| e.to_string())?;
    let Some(fresh) = OpenCodebook::new(&m.id, &st, &rows) else {
        return Ok(None);
    };
    match path {
        Some(p) => OpenCodebook::load_or(p, fresh).map(Some),
        None => Ok(Some(fresh)),
    }
}

/// The command that caches the features `id` names.
fn features_hint(id: &str) -> String {
    match crate::backbone::features::parse_id(id) {
        Some((name, layer, size)) => format!(
            "cache them with `sago-gold features --backbone {name} --layer {layer} --image-size {size} --data SCENES`"
        ),
        None => "cache the model's features with `sago-gold features`".into(),
    }
}

/// Whether a model's target statistics name the features it was trained on (models made
/// before the id was kept, and models that read no cached features, do not).
pub fn records_features(stats: Option<&TargetStats>) -> bool {
    stats.is_some_and(|s| !s.features.is_empty())
}

/// Whether the scene at `path` needs the features of a model trained on the features
/// `stats` names (its slot input): true only when it holds no features at all. A scene
/// that caches other features keeps them (another model may read them) and is refused by
/// [`Runner::check_scene`], naming both; a model that records no id (made before it was
/// kept) caches nothing.
pub fn needs_features(stats: Option<&TargetStats>, path: &Path) -> Res<bool> {
    if !records_features(stats) {
        return Ok(false);
    }
    let f = SceneFile::open(path).map_err(|e| e.to_string())?;
    Ok(f.features().is_none())
}

/// Computes and caches, in every scene of `paths` that holds no features, the features the
/// model's target statistics name (the backbone is rebuilt from their id, fetched when
/// missing): labelling, scoring and inference on scenes then need no separate
/// `sago-gold features` pass. Returns the scenes written.
pub fn cache_model_features(
    ctx: &Context,
    stats: Option<&TargetStats>,
    paths: &[PathBuf],
    log: &mut dyn FnMut(&str),
) -> Res<usize> {
    let mut todo = Vec::new();
    for p in paths {
        if needs_features(stats, p)? {
            todo.push(p);
        }
    }
    let (Some(st), false) = (stats, todo.is_empty()) else {
        return Ok(0);
    };
    let spec = crate::backbone::features::FeatureSpec::from_id(&st.features, log)?;
    let mut ex = crate::backbone::features::Extractor::new(ctx, &spec)?;
    drop(spec);
    for (i, p) in todo.iter().enumerate() {
        let t = std::time::Instant::now();
        ex.scene(ctx, p, || {})?;
        log(&format!(
            "[{}/{}] {}: features `{}` cached in {:.1} s",
            i + 1,
            todo.len(),
            p.display(),
            st.features,
            t.elapsed().as_secs_f64()
        ));
    }
    Ok(todo.len())
}

/// The ViT weights a `dino-vitb8` model needs: from `vit` (a safetensors file with
/// Hugging Face `facebook/dino-vitb8` names), else from the model file itself when it
/// carries them (a converted official checkpoint keeps `dino_encoder.dino.*`). The
/// labelling id then also names the ViT file's contents. None for `patch`.
pub fn load_vit(
    m: &mut LoadedModel,
    model_path: &Path,
    vit: Option<&Path>,
) -> Res<Option<VitWeights>> {
    let cfg = m.weights.config.vit.clone();
    match (m.weights.config.backbone, vit) {
        (Backbone::Patch | Backbone::Cached, None) => Ok(None),
        (b @ (Backbone::Patch | Backbone::Cached), Some(p)) => Err(format!(
            "{}: the model's backbone is `{}`, which runs no ViT; --vit {} is for dino-vitb8 models",
            model_path.display(),
            backbone_name(b),
            p.display()
        )),
        (Backbone::DinoVitb8, Some(p)) => {
            let bytes =
                std::fs::read(p).map_err(|e| format!("{}: cannot read: {e}", p.display()))?;
            let what = p.display().to_string();
            let (tensors, _) =
                sago_engine::gold::safetensors::parse(&bytes, &what).map_err(|e| e.to_string())?;
            let w = VitWeights::new(cfg, &tensors, &what).map_err(|e| e.to_string())?;
            m.id = format!("{}+vit-{}", m.id, content_id(&bytes));
            Ok(Some(w))
        }
        (Backbone::DinoVitb8, None) => {
            let has = PREFIXES.iter().any(|p| {
                p.contains('.')
                    && m.weights
                        .tensors
                        .contains_key(&format!("{p}embeddings.cls_token"))
            });
            if !has {
                return Err(format!(
                    "{}: backbone dino-vitb8 needs the frozen ViT's weights: pass --vit VIT.safetensors (facebook/dino-vitb8 in safetensors form)",
                    model_path.display()
                ));
            }
            VitWeights::new(cfg, &m.weights.tensors, &model_path.display().to_string())
                .map(Some)
                .map_err(|e| e.to_string())
        }
    }
}

/// Uploads a loaded model (f32 weights) and its ViT (`dino-vitb8`).
pub fn upload(ctx: &Context, m: &LoadedModel, vit: Option<&VitWeights>) -> Res<GoldModel> {
    GoldModel::upload_with_vit(
        ctx,
        &m.weights,
        vit,
        DType::F32,
        ctx.info().max_storage_buffer_range,
    )
    .map_err(|e| e.to_string())
}

/// Random weights for every tensor of a configuration (uniform, scaled by √(3/fan-in);
/// norm gains 1): for smoke tests and benchmarks.
pub fn random_tensors(names: Vec<(String, Vec<usize>)>, seed: u64) -> BTreeMap<String, HostTensor> {
    use rand::{Rng, SeedableRng};
    let mut r = rand_pcg::Pcg64::seed_from_u64(seed);
    let mut tensors = BTreeMap::new();
    for (name, shape) in names {
        let n: usize = shape.iter().product();
        let fan: usize = shape[1..].iter().product::<usize>().max(1);
        let is_norm_weight = name.contains("norm") && name.ends_with(".weight");
        let data = (0..n)
            .map(|_| {
                if is_norm_weight {
                    1.0
                } else if shape.len() >= 2 && shape[0] > 1 {
                    r.gen_range(-1.0f32..1.0) * (3.0 / fan as f32).sqrt()
                } else {
                    r.gen_range(-0.5f32..0.5)
                }
            })
            .collect();
        tensors.insert(name, HostTensor { shape, data });
    }
    tensors
}

/// A random-weight GOLD model of a configuration.
pub fn random_model(cfg: GoldConfig, seed: u64) -> Res<GoldWeights> {
    let names = cfg.expected_tensors().map_err(|e| e.to_string())?;
    GoldWeights::new(cfg, random_tensors(names, seed), "random").map_err(|e| e.to_string())
}

/// A random-weight ViT of a configuration (Hugging Face names, no prefix).
pub fn random_vit(cfg: &VitConfig, seed: u64) -> Res<VitWeights> {
    let t = random_tensors(cfg.expected_tensors(), seed);
    VitWeights::new(cfg.clone(), &t, "random").map_err(|e| e.to_string())
}

/// Quality of a model's decoder masks and codes on scenes with ground truth.
#[derive(Clone, Debug, serde::Serialize)]
pub struct GoldEval {
    pub scenes: usize,
    pub views: usize,
    /// Mean over views of the decoder-mask FG-ARI (views with at least one object).
    pub fg_ari: Option<f64>,
    /// Mean over views of the decoder masks' ARI over every pixel (SPEC §7), the pixels the
    /// background slot takes one segment.
    pub ari_a: Option<f64>,
    /// The same for AMI (arithmetic normalisation).
    pub ami_a: Option<f64>,
    /// Mean over views of the Hungarian-matched mIoU of the ground-truth objects.
    pub miou: Option<f64>,
    /// The same for the last slot-attention maps (diagnostic: what the encoder separates,
    /// whether or not the decoder has learned to draw it).
    pub attn_fg_ari: Option<f64>,
    /// GOLD's identification accuracy (objects matched to slots, classes to codes).
    pub ident_accuracy: Option<f64>,
    /// The mean FG-ARI of the best masks a model at this grid can draw (see
    /// [`grid_ideal_masks`]): what the decoder FG-ARI is to be read against.
    pub grid_ceiling_fg_ari: Option<f64>,
    /// The same masks' ARI-A, AMI-A and mIoU: the ceilings of those scores at this grid.
    pub grid_ceiling_ari_a: Option<f64>,
    pub grid_ceiling_ami_a: Option<f64>,
    pub grid_ceiling_miou: Option<f64>,
    /// The identity scores of those masks with every object's pixels given its class as
    /// the code (pixels they give the background count as code C): the purity a model at
    /// this grid can reach with perfect codes.
    pub grid_ceiling_identity: Option<sago_engine::metrics::identity::IdentityScores>,
    /// Cross-scene identity over object pixels: ground-truth class × the code of the pixel's
    /// slot (a pixel taken by the background slot counts as [`NO_CODE`], an impure vote).
    pub identity: Option<sago_engine::metrics::identity::IdentityScores>,
    /// The mean FG-ARI of the colour baseline on the model's grid ([`colour_kmeans`]): what
    /// a model that finds objects must beat by far.
    pub colour_kmeans_fg_ari: Option<f64>,
    /// A model that reads cached features: the identity scores of k-means (K = the model's
    /// codes) on every object's slot-input features, pooled over its pixels' cells and
    /// scaled to unit length, one point per object and view, weighted by its pixels. What
    /// the features themselves tell apart of the classes, with the ground-truth masks: the
    /// codes' purity and NMI are to be read against it.
    pub features_identity: Option<sago_engine::metrics::identity::IdentityScores>,
    /// The same k-means on the model's own masks: every object slot's features pooled over
    /// the pixels it takes (argmax of the decoder masks), clustered over all views, the
    /// cluster standing in for the slot's code (pixels the background slot takes count as
    /// code C). What codes learned from the features could give with these masks.
    pub slot_features_identity: Option<sago_engine::metrics::identity::IdentityScores>,
    /// A model that reads cached features: the share of its target's variance within views
    /// that the ground-truth segments explain ([`segment_energy`]: each cell given the
    /// segment most of its pixels fall in, the background one segment). The reconstruction
    /// rewards finding objects by that much at most: the rest varies inside the segments
    /// and a decoder must draw it from the cell's place and the slot.
    pub target_segment_share: Option<f64>,
    /// With the open codebook: the codes it opened over these scenes (in the order
    /// evaluated), and the slots each took.
    pub open_codes: Option<usize>,
    pub open_members: Option<Vec<u64>>,
}

/// Pooled features ([`pooled_object_features`], one point each) and the object pixels'
/// votes (class, the point they fall to or None for code C, pixels).
#[derive(Default)]
struct PooledPoints {
    points: Vec<f32>,
    width: usize,
    votes: Vec<(u32, Option<usize>, u64)>,
}

impl PooledPoints {
    fn len(&self) -> usize {
        self.points.len().checked_div(self.width).unwrap_or(0)
    }

    /// The identity scores of the votes with each point's code its k-means cluster
    /// (K = `codes`), None without votes.
    fn identity(&self, codes: usize) -> Option<sago_engine::metrics::identity::IdentityScores> {
        if self.votes.is_empty() || self.width == 0 {
            return None;
        }
        let labels = kmeans(&self.points, self.width, codes);
        let mut conf = sago_engine::metrics::IdentityConfusion::default();
        for &(class, i, n) in &self.votes {
            conf.add(class, i.map_or(codes as u32, |i| labels[i]), n);
        }
        conf.scores()
    }
}

/// The code of a pixel the background slot takes, in the identity scores (an impure vote:
/// apart from every code, the open codebook's included).
pub const NO_CODE: u32 = u32::MAX;

/// Each object's slot-input features `x` ([g²][width]) pooled over the cells its pixels
/// fall in (`gt` instance ids of a w×h view, 0 = background, skipped), each cell weighted
/// by its pixels times `cell_weights` when given (an object all of whose cells weigh 0 is
/// pooled by its pixels alone), unit length.
fn pooled_object_features(
    gt: &[u32],
    w: usize,
    h: usize,
    g: usize,
    x: &[f32],
    cell_weights: Option<&[f32]>,
) -> Vec<Pooled> {
    let width = x.len() / (g * g).max(1);
    let mut cells: BTreeMap<u32, BTreeMap<usize, u64>> = BTreeMap::new();
    for (i, &inst) in gt.iter().enumerate() {
        if inst != 0 {
            let cell = crate::gold_train::pixel_cell(i, w, h, g);
            *cells.entry(inst).or_default().entry(cell).or_default() += 1;
        }
    }
    let pool = |counts: &BTreeMap<usize, u64>, cw: Option<&[f32]>| {
        let mut v = vec![0.0f64; width];
        let mut weight = 0.0;
        for (&cell, &n) in counts {
            let a = n as f64 * cw.map_or(1.0, |c| c.get(cell).copied().unwrap_or(0.0) as f64);
            weight += a;
            for (s, &b) in v.iter_mut().zip(&x[cell * width..(cell + 1) * width]) {
                *s += a * b as f64;
            }
        }
        (v, weight)
    };
    cells
        .into_iter()
        .map(|(inst, counts)| {
            let pixels = counts.values().sum();
            let (mut v, weight) = pool(&counts, cell_weights);
            if weight <= 0.0 {
                v = pool(&counts, None).0;
            }
            let norm = v.iter().map(|a| a * a).sum::<f64>().sqrt().max(1e-12);
            Pooled {
                id: inst,
                pixels,
                weight: match cell_weights {
                    Some(_) => weight,
                    None => pixels as f64,
                },
                features: v.iter().map(|a| (a / norm) as f32).collect(),
            }
        })
        .collect()
}

/// (Σ over cells of the squared distance of each cell's target to the mean of its segment,
/// the same to the view's mean) of one view's target `x` ([g²][width]), each cell given the
/// instance of `gt` (a w×h view, 0 = background) most of its pixels fall in.
fn segment_energy(gt: &[u32], w: usize, h: usize, g: usize, x: &[f32]) -> (f64, f64) {
    let n = g * g;
    let width = x.len() / n.max(1);
    let mut votes: Vec<BTreeMap<u32, u64>> = vec![BTreeMap::new(); n];
    for (i, &inst) in gt.iter().enumerate() {
        *votes[crate::gold_train::pixel_cell(i, w, h, g)]
            .entry(inst)
            .or_default() += 1;
    }
    // The first of the most voted instances; a cell no pixel falls in is background.
    let seg: Vec<u32> = votes
        .iter()
        .map(|v| {
            v.iter()
                .max_by_key(|(i, c)| (**c, std::cmp::Reverse(**i)))
                .map_or(0, |(i, _)| *i)
        })
        .collect();
    let mut means: BTreeMap<u32, (Vec<f64>, u64)> = BTreeMap::new();
    let mut all = vec![0.0f64; width];
    for (c, &sg) in seg.iter().enumerate() {
        let m = means.entry(sg).or_insert_with(|| (vec![0.0; width], 0));
        for ((a, b), &v) in
            m.0.iter_mut()
                .zip(all.iter_mut())
                .zip(&x[c * width..(c + 1) * width])
        {
            *a += v as f64;
            *b += v as f64;
        }
        m.1 += 1;
    }
    let (mut within, mut total) = (0.0, 0.0);
    for (c, &sg) in seg.iter().enumerate() {
        let (sum, count) = &means[&sg];
        for (j, &v) in x[c * width..(c + 1) * width].iter().enumerate() {
            within += (v as f64 - sum[j] / *count as f64).powi(2);
            total += (v as f64 - all[j] / n as f64).powi(2);
        }
    }
    (within, total)
}

/// Weight of a cell's position (x, y in [0, 1]) against its mean colour (RGB in [0, 1])
/// in [`colour_kmeans`]: 1, the calibration of the research notes (colour + position,
/// FG-ARI 0.434 on 16×16 cells of generated 128 px views with 3–7 objects).
pub const KMEANS_POSITION_WEIGHT: f32 = 1.0;
/// Lloyd iterations of [`colour_kmeans`] (it stops earlier once no cell moves).
const KMEANS_ITERATIONS: usize = 50;

/// The colour baseline: k-means (k-means++ seeding from a fixed seed, then Lloyd) of the
/// g×g cells of an RGB8 view on (mean colour, [`KMEANS_POSITION_WEIGHT`] · cell centre),
/// with `k` clusters (evaluation gives the view's object count + 3, as the calibration),
/// each pixel labelled with its cell's cluster, [H·W].
pub fn colour_kmeans(rgb: &[u8], w: usize, h: usize, g: usize, k: usize) -> Vec<u32> {
    let cells = crate::gold_train::cell_colours(rgb, w, h, g);
    let n = g * g;
    let pw = KMEANS_POSITION_WEIGHT / g as f32;
    let pts: Vec<f32> = (0..n)
        .flat_map(|c| {
            let (x, y) = ((c % g) as f32 + 0.5, (c / g) as f32 + 0.5);
            [
                cells[3 * c],
                cells[3 * c + 1],
                cells[3 * c + 2],
                pw * x,
                pw * y,
            ]
        })
        .collect();
    let label = kmeans(&pts, 5, k);
    (0..w * h)
        .map(|i| label[crate::gold_train::pixel_cell(i, w, h, g)])
        .collect()
}

/// k-means of the points `pts` ([n][dim], row-major) into at most `k` clusters: k-means++
/// seeding from a fixed seed (the first point first), then Lloyd iterations until no point
/// moves or [`KMEANS_ITERATIONS`]; each point's cluster.
pub fn kmeans(pts: &[f32], dim: usize, k: usize) -> Vec<u32> {
    kmeans_seeded(pts, dim, k, 0).0
}

/// [`kmeans`] from `restarts` seedings (the first [`kmeans`]'s), keeping the clustering of
/// the least within-cluster sum of squares.
pub fn kmeans_restarts(pts: &[f32], dim: usize, k: usize, restarts: u32) -> Vec<u32> {
    (0..restarts.max(1))
        .map(|r| kmeans_seeded(pts, dim, k, r))
        .min_by(|a, b| a.1.total_cmp(&b.1))
        .map(|r| r.0)
        .unwrap_or_default()
}

/// One k-means run ([`kmeans`]) whose k-means++ draws come from `seed` (after the first
/// point): the points' clusters and their within-cluster sum of squares.
fn kmeans_seeded(pts: &[f32], dim: usize, k: usize, seed: u32) -> (Vec<u32>, f64) {
    let n = pts.len().checked_div(dim).unwrap_or(0);
    let pt = |i: usize| &pts[i * dim..(i + 1) * dim];
    let d2 =
        |a: &[f32], b: &[f32]| -> f32 { a.iter().zip(b).map(|(p, q)| (p - q) * (p - q)).sum() };
    let k = k.clamp(1, n.max(1));
    let mut rng = sago_engine::nn::random::hash(0x6b6d_6561 ^ seed.wrapping_mul(0x9e37_79b9));
    let mut next = || {
        rng = sago_engine::nn::random::hash(rng);
        rng as f64 / u32::MAX as f64
    };
    let mut centres: Vec<Vec<f32>> = Vec::with_capacity(k);
    if n > 0 {
        centres.push(pt(0).to_vec());
    }
    while centres.len() < k && n > 0 {
        let dist: Vec<f64> = (0..n)
            .map(|i| {
                centres
                    .iter()
                    .map(|c| d2(pt(i), c))
                    .fold(f32::INFINITY, f32::min) as f64
            })
            .collect();
        let total: f64 = dist.iter().sum();
        if total <= 0.0 {
            break;
        }
        let mut at = next() * total;
        let mut pick = n - 1;
        for (i, &d) in dist.iter().enumerate() {
            if at < d {
                pick = i;
                break;
            }
            at -= d;
        }
        centres.push(pt(pick).to_vec());
    }
    let mut label = vec![0u32; n];
    for it in 0..KMEANS_ITERATIONS {
        let mut moved = false;
        for (i, l) in label.iter_mut().enumerate() {
            let best = (0..centres.len())
                .min_by(|&a, &b| d2(pt(i), &centres[a]).total_cmp(&d2(pt(i), &centres[b])))
                .unwrap_or(0) as u32;
            moved |= best != *l;
            *l = best;
        }
        if !moved && it > 0 {
            break;
        }
        let mut sum = vec![vec![0.0f64; dim]; centres.len()];
        let mut count = vec![0usize; centres.len()];
        for (i, &l) in label.iter().enumerate() {
            count[l as usize] += 1;
            for (s, &v) in sum[l as usize].iter_mut().zip(pt(i)) {
                *s += v as f64;
            }
        }
        for (c, (s, &m)) in centres.iter_mut().zip(sum.iter().zip(&count)) {
            if m > 0 {
                for (cj, &sj) in c.iter_mut().zip(s) {
                    *cj = (sj / m as f64) as f32;
                }
            }
        }
    }
    let inertia = label
        .iter()
        .enumerate()
        .map(|(i, &l)| d2(pt(i), &centres[l as usize]) as f64)
        .sum();
    (label, inertia)
}

/// Scores decoder masks and codes view by view against the ground truth: FG-ARI of the
/// per-pixel argmax slot, identification accuracy, and class × code counts over object
/// pixels (a pixel taken by the background slot counts as [`NO_CODE`], an impure vote).
pub struct GoldScorer {
    slots: usize,
    tally: sago_engine::metrics::IdentificationTally,
    confusion: sago_engine::metrics::IdentityConfusion,
    scores: ScoreMeans,
    views: usize,
}

/// Means over views of the label scores of [`sago_engine::metrics::label_metrics`], each
/// over the views that define it (FG scores: views with an object).
#[derive(Clone, Debug, Default)]
pub struct ScoreMeans {
    /// FG-ARI, ARI-A, FG-AMI, AMI-A, mIoU.
    sums: [f64; 5],
    counts: [usize; 5],
}

impl ScoreMeans {
    pub fn add(&mut self, m: &sago_engine::metrics::LabelMetrics) {
        let vals = [m.fg_ari, Some(m.ari_a), m.fg_ami, Some(m.ami_a), m.miou];
        for (i, v) in vals.into_iter().enumerate() {
            if let Some(v) = v {
                self.sums[i] += v;
                self.counts[i] += 1;
            }
        }
    }

    fn mean(&self, i: usize) -> Option<f64> {
        (self.counts[i] > 0).then(|| self.sums[i] / self.counts[i] as f64)
    }

    pub fn fg_ari(&self) -> Option<f64> {
        self.mean(0)
    }
    pub fn ari_a(&self) -> Option<f64> {
        self.mean(1)
    }
    pub fn fg_ami(&self) -> Option<f64> {
        self.mean(2)
    }
    pub fn ami_a(&self) -> Option<f64> {
        self.mean(3)
    }
    pub fn miou(&self) -> Option<f64> {
        self.mean(4)
    }
}

impl GoldScorer {
    /// For a model of `slots` slots (slot 0 the background).
    pub fn new(slots: usize) -> Self {
        GoldScorer {
            slots,
            tally: Default::default(),
            confusion: Default::default(),
            scores: ScoreMeans::default(),
            views: 0,
        }
    }

    /// One view: `gt` instance ids (0 = background), `masks` [K][P] at the view's size,
    /// `codes` the code of each object slot, `classes` the class of instance k + 1
    /// (`u32::MAX`: unknown); `what` names the view in errors. Returns each pixel's slot
    /// (the argmax of the masks) it scored.
    pub fn add_view(
        &mut self,
        what: &str,
        gt: &[u32],
        masks: &[f32],
        codes: &[u32],
        classes: &[u32],
    ) -> Res<Vec<u32>> {
        let (p, k) = (gt.len(), self.slots);
        if masks.len() != k * p {
            return Err(format!(
                "{what}: {} mask values for {k} slots of {p} pixels",
                masks.len()
            ));
        }
        let (pred, lm) = argmax_scores(what, gt, masks, k)?;
        self.scores.add(&lm);
        let class_of = |inst: u32| instance_class(classes, inst);
        let code_of = |slot: u32| match slot {
            0 => None,
            s => codes.get(s as usize - 1).copied(),
        };
        self.tally
            .add_view(gt, &pred, 0, class_of, code_of)
            .map_err(|e| format!("{what}: {e}"))?;
        let pixel_codes: Vec<u32> = pred
            .iter()
            .map(|&s| code_of(s).unwrap_or(NO_CODE))
            .collect();
        self.confusion.add_view(
            gt.iter().map(|&g| if g == 0 { None } else { class_of(g) }),
            &pixel_codes,
        );
        self.views += 1;
        Ok(pred)
    }

    pub fn views(&self) -> usize {
        self.views
    }

    /// Adds one view's label scores only (the attention maps' diagnostic); see [`Self::add_view`].
    pub fn add_fg_ari(&mut self, what: &str, gt: &[u32], maps: &[f32]) -> Res<()> {
        let (p, k) = (gt.len(), self.slots);
        if maps.len() != k * p {
            return Err(format!(
                "{what}: {} map values for {k} slots of {p} pixels",
                maps.len()
            ));
        }
        self.scores.add(&argmax_scores(what, gt, maps, k)?.1);
        self.views += 1;
        Ok(())
    }

    /// Mean FG-ARI over the views that define it.
    pub fn fg_ari(&self) -> Option<f64> {
        self.scores.fg_ari()
    }

    /// The means of every label score (the background slot one segment).
    pub fn scores(&self) -> &ScoreMeans {
        &self.scores
    }

    pub fn ident_accuracy(&self) -> Option<f64> {
        self.tally.accuracy()
    }

    pub fn identity(&self) -> Option<sago_engine::metrics::IdentityScores> {
        self.confusion.scores()
    }
}

/// The ideal masks of a `grid`×`grid` model on one view's instance ids `gt` [h][w]: each
/// cell holds the fraction of its pixels that every instance (the background included)
/// covers, resized to the view as the runner resizes the decoder masks, and each pixel
/// takes the argmax. Returns that instance id per pixel and its label scores (FG-ARI
/// `None` when the view has no object). A model's masks live on the grid, so its scores
/// cannot be expected above those of these masks.
pub fn grid_ideal_masks(
    what: &str,
    gt: &[u32],
    w: usize,
    h: usize,
    grid: usize,
) -> Res<(Vec<u32>, sago_engine::metrics::LabelMetrics)> {
    if gt.len() != w * h || grid == 0 {
        return Err(format!(
            "{what}: {} mask values for {w}x{h} pixels, grid {grid}",
            gt.len()
        ));
    }
    // Dense plane indices, with the background (id 0) always plane 0.
    let mut ids: Vec<u32> = gt.iter().copied().filter(|&g| g != 0).collect();
    ids.sort_unstable();
    ids.dedup();
    let dense: Vec<u32> = gt
        .iter()
        .map(|&g| match g {
            0 => 0,
            g => ids.binary_search(&g).map_or(0, |i| i as u32 + 1),
        })
        .collect();
    let planes = ids.len() + 1;
    let mut frac = vec![0.0f32; planes * grid * grid];
    let mut count = vec![0u32; grid * grid];
    for y in 0..h {
        for x in 0..w {
            let c = (y * grid / h) * grid + x * grid / w;
            frac[dense[y * w + x] as usize * grid * grid + c] += 1.0;
            count[c] += 1;
        }
    }
    for p in 0..planes {
        for (c, &n) in count.iter().enumerate() {
            frac[p * grid * grid + c] /= n.max(1) as f32;
        }
    }
    let up = sago_engine::reference::nn::resize(&frac, planes, grid, grid, h, w);
    let (pred, scores) = argmax_scores(what, &dense, &up, planes)?;
    let pred = pred
        .into_iter()
        .map(|p| match p {
            0 => 0,
            p => ids[p as usize - 1],
        })
        .collect();
    Ok((pred, scores))
}

/// The class of instance `inst` (k + 1 is `classes[k]`); `None` for the background (0), an
/// instance past the list and an unknown class (`u32::MAX`).
fn instance_class(classes: &[u32], inst: u32) -> Option<u32> {
    classes
        .get((inst as usize).wrapping_sub(1))
        .copied()
        .filter(|&c| c != u32::MAX)
}

/// The per-pixel argmax slot of `maps` [K][P] and its label scores against `gt` (slot 0,
/// the background, one segment like every other).
fn argmax_scores(
    what: &str,
    gt: &[u32],
    maps: &[f32],
    k: usize,
) -> Res<(Vec<u32>, sago_engine::metrics::LabelMetrics)> {
    use sago_engine::metrics::{label_metrics, LabelOptions};
    let pred = argmax_slots(maps, k, gt.len());
    let lm =
        label_metrics(gt, &pred, &LabelOptions::default()).map_err(|e| format!("{what}: {e}"))?;
    Ok((pred, lm))
}

/// Runs `model` on every view (at most `max_views` per scene, 0: all) of `scenes` and
/// scores the decoder masks and codes against the ground-truth masks and classes.
pub fn evaluate(
    ctx: &Context,
    model: &GoldModel,
    stats: Option<&TargetStats>,
    rules: &MaskRules,
    mut open: Option<OpenCodebook>,
    scenes: &[PathBuf],
    max_views: usize,
) -> Res<GoldEval> {
    let mut runners: BTreeMap<(u32, u32), Runner> = BTreeMap::new();
    let mut scorer = GoldScorer::new(model.config.num_slots);
    let mut attn_scorer = GoldScorer::new(model.config.num_slots);
    let grid = model.config.grid().map_err(|e| e.to_string())?;
    let mut ceiling = ScoreMeans::default();
    let (mut kmeans_sum, mut kmeans_n) = (0.0, 0usize);
    let mut ideal_identity = sago_engine::metrics::IdentityConfusion::default();
    // The pooled features of every object, and of every object slot, of every view.
    let (mut object_points, mut slot_points) = (PooledPoints::default(), PooledPoints::default());
    let mut segment_sums = (0.0f64, 0.0f64);
    for path in scenes {
        let f = SceneFile::open(path).map_err(|e| e.to_string())?;
        let name = path.display().to_string();
        let classes = f
            .instance_classes()
            .map(|c| c.to_vec())
            .ok_or_else(|| format!("{name}: no instance classes; evaluation needs ground truth"))?;
        let (w, h) = (f.width(), f.height());
        let runner = Runner::cached(&mut runners, ctx, model, stats, rules, w, h)?;
        runner.check_scene(model, &f)?;
        let nv = match max_views {
            0 => f.num_views(),
            n => f.num_views().min(n),
        };
        // The scene's views first (the open codebook codes a scene's views together).
        let mut runs = Vec::with_capacity(nv);
        let mut attention = Vec::with_capacity(nv);
        for v in 0..nv {
            runs.push(
                runner
                    .run_view(ctx, model, &f, v)
                    .map_err(|e| format!("{name}: view {v}: {e}"))?,
            );
            attention.push(runner.attention(ctx)?);
        }
        if let Some(o) = open.as_mut() {
            o.meet_scene(&runs);
            o.code_views(&mut runs);
        }
        for (v, (r, attn)) in runs.iter().zip(&attention).enumerate() {
            let mask = f.mask(v).ok_or_else(|| {
                format!("{name}: view {v} has no instance mask; evaluation needs ground truth")
            })?;
            let gt: Vec<u32> = (0..(w * h) as usize).map(|i| mask.get(i) as u32).collect();
            let what = format!("{name}: view {v}");
            let (ideal, ideal_scores) = grid_ideal_masks(&what, &gt, w as usize, h as usize, grid)?;
            ceiling.add(&ideal_scores);
            let mut objects: Vec<u32> = gt.iter().copied().filter(|&g| g != 0).collect();
            objects.sort_unstable();
            objects.dedup();
            let km = colour_kmeans(f.image(v), w as usize, h as usize, grid, objects.len() + 3);
            let lm = sago_engine::metrics::label_metrics(
                &gt,
                &km,
                &sago_engine::metrics::LabelOptions::default(),
            )
            .map_err(|e| format!("{what}: colour baseline: {e}"))?;
            if let Some(a) = lm.fg_ari {
                kmeans_sum += a;
                kmeans_n += 1;
            }
            let class_of = |inst: u32| instance_class(&classes, inst);
            let ideal_codes: Vec<u32> = ideal
                .iter()
                .map(|&i| class_of(i).unwrap_or(model.config.num_cls as u32))
                .collect();
            ideal_identity.add_view(gt.iter().map(|&g| class_of(g)), &ideal_codes);
            let pred = scorer.add_view(&what, &gt, &r.masks, &r.codes, &classes)?;
            if let Some((_, st)) = &runner.features {
                let x = crate::gold_train::view_target(&f, &model.config, st.as_ref(), v)?;
                let (w, h) = (w as usize, h as usize);
                let (within, total) = segment_energy(&gt, w, h, grid, &x);
                segment_sums.0 += within;
                segment_sums.1 += total;
                object_points.width = x.len() / (grid * grid).max(1);
                slot_points.width = object_points.width;
                for p in pooled_object_features(&gt, w, h, grid, &x, None) {
                    if let Some(c) = class_of(p.id) {
                        object_points
                            .votes
                            .push((c, Some(object_points.len()), p.pixels));
                        object_points.points.extend(p.features);
                    }
                }
                // Each object pixel votes for its slot's point (None: the background slot).
                let mut index = BTreeMap::new();
                for p in pooled_object_features(&pred, w, h, grid, &x, None) {
                    index.insert(p.id, slot_points.len());
                    slot_points.points.extend(p.features);
                }
                let mut votes: BTreeMap<(u32, Option<usize>), u64> = BTreeMap::new();
                for (&g, sl) in gt.iter().zip(&pred) {
                    if let Some(c) = class_of(g) {
                        *votes.entry((c, index.get(sl).copied())).or_default() += 1;
                    }
                }
                slot_points
                    .votes
                    .extend(votes.into_iter().map(|((c, i), n)| (c, i, n)));
            }
            attn_scorer.add_fg_ari(&format!("{name}: view {v} (attention)"), &gt, attn)?;
        }
    }
    let codes = model.config.num_cls;
    let target_segment_share =
        (segment_sums.1 > 0.0).then(|| 1.0 - segment_sums.0 / segment_sums.1);
    let features_identity = object_points.identity(codes);
    let slot_features_identity = slot_points.identity(codes);
    Ok(GoldEval {
        scenes: scenes.len(),
        target_segment_share,
        features_identity,
        slot_features_identity,
        views: scorer.views(),
        fg_ari: scorer.fg_ari(),
        ari_a: scorer.scores().ari_a(),
        ami_a: scorer.scores().ami_a(),
        miou: scorer.scores().miou(),
        attn_fg_ari: attn_scorer.fg_ari(),
        ident_accuracy: scorer.ident_accuracy(),
        grid_ceiling_fg_ari: ceiling.fg_ari(),
        grid_ceiling_ari_a: ceiling.ari_a(),
        grid_ceiling_ami_a: ceiling.ami_a(),
        grid_ceiling_miou: ceiling.miou(),
        grid_ceiling_identity: ideal_identity.scores(),
        identity: scorer.identity(),
        colour_kmeans_fg_ari: (kmeans_n > 0).then(|| kmeans_sum / kmeans_n as f64),
        open_codes: open.as_ref().map(|o| o.opened.len()),
        open_members: open
            .as_ref()
            .map(|o| o.opened.iter().map(|c| c.members).collect()),
    })
}

#[cfg(test)]
mod tests {
    use super::{
        colour_kmeans, grid_ideal_masks, kmeans, pooled_object_features, prototype_codes,
        segment_energy, Inference,
    };
    use crate::gold_train::TargetStats;

    #[test]
    fn prototype_codes_take_the_nearest_prototype_to_each_slots_pooled_input() {
        // A 2×2 view on a 2×2 grid (one pixel per cell), slot 0 the background. Slot 1
        // takes pixels 0 and 1, slot 2 pixel 2, slot 3 none; pixel 3 stays background.
        let masks = [
            0.1, 0.1, 0.1, 0.9, // slot 0
            0.8, 0.7, 0.1, 0.05, // slot 1
            0.1, 0.2, 0.8, 0.05, // slot 2
            0.0, 0.0, 0.0, 0.0, // slot 3
        ];
        let x = [2.0, 0.0, 1.0, 1.0, 0.0, -3.0, 5.0, 5.0];
        let st = TargetStats {
            mean: vec![0.0; 2],
            std: vec![1.0; 2],
            tokens: 4,
            // Three codes: +x, −y, and a zero row (no training point fell to it).
            prototypes: vec![1.0, 0.0, 0.0, -1.0, 0.0, 0.0],
            ..TargetStats::default()
        };
        let mut r = Inference {
            masks: masks.to_vec(),
            logits: vec![9.0; 9],
            codes: vec![2, 2, 2],
            points: vec![],
        };
        prototype_codes(&mut r, &st, 4, 2, 2, 2, &x);
        // Slot 1 pools (3, 1)/√10: nearest +x; slot 2 pools (0, −1): −y; slot 3 keeps its own.
        assert_eq!(r.codes, [0, 1, 2]);
        let c = 3.0 / 10f32.sqrt();
        let d = 1.0 / 10f32.sqrt();
        for (got, want) in r.logits[..6].iter().zip([c, -d, 0.0, 0.0, 1.0, 0.0]) {
            assert!((got - want).abs() < 1e-6, "{:?}", r.logits);
        }
        assert_eq!(r.logits[6..], [9.0; 3]);
        // Without prototypes nothing changes.
        let mut q = Inference {
            masks: masks.to_vec(),
            logits: vec![9.0; 9],
            codes: vec![2, 2, 2],
            points: vec![],
        };
        let plain = TargetStats {
            prototypes: vec![],
            ..st
        };
        prototype_codes(&mut q, &plain, 4, 2, 2, 2, &x);
        assert_eq!((q.codes, q.logits), (vec![2, 2, 2], vec![9.0; 9]));

        // With an objectness axis (mean 0, axis +y: cell weights (y)₊) slot 1 pools cell 1
        // alone, (0, 1): +y, where its pixels alone pool (4, 1): +x. Slot 2's one cell
        // weighs 0, so its pixels pool it: (0, −1), cosines (0, −1, 0), the first of equals.
        let x = [4.0, 0.0, 0.0, 1.0, 0.0, -3.0, 5.0, 5.0];
        let by_pixels = TargetStats {
            prototypes: vec![1.0, 0.0, 0.0, 1.0, 0.0, 0.0],
            ..plain
        };
        let by_objectness = TargetStats {
            objectness: vec![0.0, 0.0, 0.0, 1.0],
            ..by_pixels.clone()
        };
        for (st, want) in [(by_pixels, 0), (by_objectness, 1)] {
            let mut r = Inference {
                masks: masks.to_vec(),
                logits: vec![9.0; 9],
                codes: vec![2, 2, 2],
                points: vec![],
            };
            prototype_codes(&mut r, &st, 4, 2, 2, 2, &x);
            assert_eq!(r.codes, [want, 0, 2], "{:?}", st.objectness);
            assert_eq!(r.logits[3..6], [0.0, -1.0, 0.0]);
        }
    }

    #[test]
    fn the_background_takes_low_objectness_pixels_and_slots() {
        use super::{fold_background, MaskRules};
        // A 2×2 view on a 2×2 grid (one pixel per cell), one channel, the axis +x about 0:
        // the cells' objectness is their value. Slot 1 takes pixels 0-1, slot 2 pixels 2-3.
        let masks = [
            0.0, 0.0, 0.0, 0.0, // slot 0, the background (draws nothing)
            0.9, 0.8, 0.1, 0.0, // slot 1
            0.1, 0.2, 0.9, 1.0, // slot 2
        ];
        let x = [2.0, 0.1, 2.0, -1.0];
        let st = TargetStats {
            mean: vec![0.0],
            std: vec![1.0],
            tokens: 4,
            objectness: vec![0.0, 1.0],
            ..TargetStats::default()
        };
        let run = |rule: MaskRules, st: &TargetStats| {
            let mut r = Inference {
                masks: masks.to_vec(),
                logits: vec![0.0; 2],
                codes: vec![0, 1],
                points: vec![],
            };
            fold_background(&mut r, st, &rule, 3, 2, 2, 2, &x);
            r.masks
        };
        // Pixels below 0.7 (1 and 3) go wholly to slot 0; the masks still sum to 1.
        let pixel = MaskRules {
            slot_min: 0.0,
            pixel_min: Some(0.7),
            guide: None,
        };
        assert_eq!(
            run(pixel, &st),
            [0.0, 1.0, 0.0, 1.0, 0.9, 0.0, 0.1, 0.0, 0.1, 0.0, 0.9, 0.0]
        );
        // Slot 1's pixels weigh (2 + 0.1) / 2, slot 2's (2 + 0) / 2: a minimum of 1.02
        // sends slot 2, and only it, to the background.
        let slot = MaskRules {
            slot_min: 1.02,
            pixel_min: None,
            guide: None,
        };
        assert_eq!(
            run(slot, &st),
            [0.1, 0.2, 0.9, 1.0, 0.9, 0.8, 0.1, 0.0, 0.0, 0.0, 0.0, 0.0]
        );
        // Off, or without an axis, nothing moves.
        assert_eq!(run(MaskRules::OFF, &st), masks);
        let no_axis = TargetStats {
            objectness: vec![],
            ..st
        };
        assert_eq!(run(pixel, &no_axis), masks);
        assert_eq!(MaskRules::OFF.tag(), "bg off");
        assert_eq!(pixel.tag(), "bg pixel 0.7");
    }

    #[test]
    fn guided_masks_follow_the_views_edges() {
        use super::{guided_masks, GuideFilter};
        // An 8×1 view: black on the left 3 pixels, white on the right 5. Two masks split
        // the view at x = 4 (one pixel off the colour edge), softly.
        let (w, h) = (8, 1);
        let rgb: Vec<u8> = (0..w)
            .flat_map(|x| [if x < 3 { 0 } else { 255 }; 3])
            .collect();
        let a: Vec<f32> = (0..w).map(|x| if x < 4 { 0.8 } else { 0.2 }).collect();
        let masks: Vec<f32> = a.iter().copied().chain(a.iter().map(|v| 1.0 - v)).collect();
        let g = GuideFilter {
            radius: 3,
            sigma_space: 2.0,
            sigma_colour: 0.1,
        };
        let out = guided_masks(&masks, 2, w, h, &rgb, &g);
        // Pixel 3 is white: it takes its white neighbours' masks, so mask 1 now wins it.
        assert!(out[8 + 3] > out[3], "{out:?}");
        // Pixel 2 is black: it stays with the black pixels (mask 0).
        assert!(out[2] > out[8 + 2], "{out:?}");
        // The masks still sum to 1 at every pixel.
        for i in 0..w {
            assert!((out[i] + out[8 + i] - 1.0).abs() < 1e-5);
        }
        // Radius 0 changes nothing; a flat view only smooths.
        assert_eq!(
            guided_masks(&masks, 2, w, h, &rgb, &GuideFilter::OFF),
            masks
        );
        let grey = vec![128u8; 3 * w];
        let flat = guided_masks(&masks, 2, w, h, &grey, &g);
        assert!(flat[3] < 0.8 && flat[3] > 0.5, "{flat:?}");
    }

    #[test]
    fn kmeans_finds_separated_groups_and_pooling_weights_cells_by_pixels() {
        // Three groups of 3-d points around distinct centres, interleaved.
        let centres = [[0.0f32, 0.0, 0.0], [5.0, 5.0, 0.0], [0.0, 5.0, 5.0]];
        let pts: Vec<f32> = (0..30)
            .flat_map(|i| {
                let c = centres[i % 3];
                let j = 0.01 * (i / 3) as f32;
                [c[0] + j, c[1] - j, c[2] + j]
            })
            .collect();
        let l = kmeans(&pts, 3, 3);
        for i in 0..30 {
            assert_eq!(l[i], l[i % 3], "point {i}");
        }
        assert!(l[0] != l[1] && l[1] != l[2] && l[0] != l[2], "{l:?}");
        assert_eq!(kmeans(&pts, 3, 3), l);
        // Restarts keep the seeding of least within-cluster squares; one is `kmeans`.
        let spread: Vec<f32> = (0..200u32)
            .map(|i| (sago_engine::nn::random::hash(i) % 1000) as f32 / 100.0)
            .collect();
        let ss = |l: &[u32]| -> f64 {
            let mut sum = [[0f64; 2]; 8];
            let mut n = [0f64; 8];
            for (p, &c) in spread.chunks(2).zip(l) {
                sum[c as usize][0] += p[0] as f64;
                sum[c as usize][1] += p[1] as f64;
                n[c as usize] += 1.0;
            }
            let mean: Vec<[f64; 2]> = (0..8)
                .map(|c| [sum[c][0] / n[c].max(1.0), sum[c][1] / n[c].max(1.0)])
                .collect();
            spread
                .chunks(2)
                .zip(l)
                .map(|(p, &c)| {
                    let m = mean[c as usize];
                    (p[0] as f64 - m[0]).powi(2) + (p[1] as f64 - m[1]).powi(2)
                })
                .sum()
        };
        assert_eq!(
            super::kmeans_restarts(&spread, 2, 8, 1),
            kmeans(&spread, 2, 8)
        );
        let best = super::kmeans_restarts(&spread, 2, 8, 10);
        let runs: Vec<f64> = (0..10)
            .map(|r| ss(&super::kmeans_seeded(&spread, 2, 8, r).0))
            .collect();
        let least = runs.iter().copied().fold(f64::INFINITY, f64::min);
        assert!(
            (ss(&best) - least).abs() < 1e-9,
            "{} vs {runs:?}",
            ss(&best)
        );
        // More clusters than points, and no points.
        assert_eq!(kmeans(&pts[..6], 3, 5).len(), 2);
        assert!(kmeans(&[], 3, 4).is_empty());

        // A 4×4 view on a 2×2 grid: object 1 covers 3 pixels of cell 0 and 1 of cell 1.
        let mut gt = vec![0u32; 16];
        for i in [0, 1, 4, 2] {
            gt[i] = 1;
        }
        gt[15] = 2;
        // Cell c holds features (c + 1, 0).
        let x = [1.0f32, 0.0, 2.0, 0.0, 3.0, 0.0, 4.0, 0.0];
        let p = pooled_object_features(&gt, 4, 4, 2, &x, None);
        assert_eq!(p.len(), 2);
        assert_eq!((p[0].id, p[0].pixels, p[0].weight), (1, 4, 4.0));
        assert_eq!((p[1].id, p[1].pixels), (2, 1));
        // (3·1 + 1·2) / 4, scaled to unit length: (1, 0).
        assert!((p[0].features[0] - 1.0).abs() < 1e-6 && p[0].features[1].abs() < 1e-6);
        let x = [1.0f32, 1.0, 0.0, 2.0, 0.0, 0.0, 0.0, 0.0];
        let p = pooled_object_features(&gt, 4, 4, 2, &x, None);
        // (3·(1, 1) + (0, 2)) / 4 = (0.75, 1.25), unit length.
        let n = (0.75f32 * 0.75 + 1.25 * 1.25).sqrt();
        let f = &p[0].features;
        assert!((f[0] - 0.75 / n).abs() < 1e-6 && (f[1] - 1.25 / n).abs() < 1e-6);
        // Cell weights: cell 0 at 0 leaves cell 1's (0, 2) alone, weighed by its pixel and
        // 0.5; object 2's only cell weighs 0, so it is pooled by its pixels.
        let p = pooled_object_features(&gt, 4, 4, 2, &x, Some(&[0.0, 0.5, 1.0, 0.0]));
        assert_eq!((p[0].weight, p[1].weight), (0.5, 0.0));
        assert!(p[0].features[0].abs() < 1e-6 && (p[0].features[1] - 1.0).abs() < 1e-6);
        assert_eq!(p[1].features, [0.0, 0.0]);
    }

    #[test]
    fn the_objectness_axis_ranks_the_minority_away_from_the_border_above_the_mean() {
        // 4×4 grids of 2-d cells: background cells spread along y (the larger variance is
        // the objects' along x, so the first axis is x); the objects sit in the middle
        // four cells at x = +4 in one view and x = −4 in the other (the axis' own sign is
        // arbitrary: the border decides it).
        let g = 4;
        let view = |obj: f32| -> Vec<f32> {
            (0..g * g)
                .flat_map(|i| {
                    let (cx, cy) = (i % g, i / g);
                    let inner = (1..3).contains(&cx) && (1..3).contains(&cy);
                    match inner {
                        true => [obj, 0.0],
                        false => [0.0, if i % 2 == 0 { 0.5 } else { -0.5 }],
                    }
                })
                .collect()
        };
        for obj in [4.0f32, -4.0] {
            let views = [view(obj), view(obj)];
            let axis = super::objectness_axis(&views, 2, g).unwrap();
            let st = TargetStats {
                mean: vec![0.0; 2],
                std: vec![1.0; 2],
                objectness: axis,
                ..TargetStats::default()
            };
            // The x spread is √(3·obj²/16) = √3: the 12 border cells project to −1/√3
            // spreads, the 4 object cells to +√3.
            let w = super::cell_objectness(&st, &views[0]).unwrap();
            for (i, &wi) in w.iter().enumerate() {
                let (cx, cy) = (i % g, i / g);
                let inner = (1..3).contains(&cx) && (1..3).contains(&cy);
                let want = if inner {
                    (3f32.sqrt() - super::OBJECTNESS_OFFSET).max(0.0)
                } else {
                    0.0
                };
                assert!(
                    (wi - want).abs() < 1e-4,
                    "obj {obj} cell {i}: {wi} vs {want}"
                );
            }
        }
        // Cells that never vary have no axis; statistics without one give no weights.
        assert!(super::objectness_axis(&[vec![1.0f32; 32]], 2, g).is_err());
        let none: [Vec<f32>; 0] = [];
        assert!(super::objectness_axis(&none, 2, g).is_err());
        // A grid of 0 is taken as 1×1 (every cell on the border), not a division by zero.
        assert!(super::objectness_axis(&[vec![1.0f32, 2.0]], 2, 0).is_err());
    }

    #[test]
    fn colour_kmeans_separates_flat_colours_and_is_deterministic() {
        // 16×8 pixels: a red left half, a blue right half with a green 4×4 square in it; on
        // a 4×4 grid (4×2 pixel cells) with 3 clusters each colour is one cluster.
        let (w, h) = (16, 8);
        let rgb: Vec<u8> = (0..w * h)
            .flat_map(|i| {
                let (x, y) = (i % w, i / w);
                match (x, y) {
                    (12.., 2..=5) => [0, 255, 0],
                    (8.., _) => [0, 0, 255],
                    _ => [255, 0, 0],
                }
            })
            .collect();
        let l = colour_kmeans(&rgb, w, h, 4, 3);
        assert_eq!(l.len(), w * h);
        let at = |x: usize, y: usize| l[y * w + x];
        let (red, blue, green) = (at(0, 0), at(8, 0), at(12, 2));
        assert!(red != blue && blue != green && red != green, "{l:?}");
        for y in 0..h {
            for x in 0..w {
                let want = match (x, y) {
                    (12.., 2..=5) => green,
                    (8.., _) => blue,
                    _ => red,
                };
                assert_eq!(at(x, y), want, "pixel ({x}, {y})");
            }
        }
        assert_eq!(colour_kmeans(&rgb, w, h, 4, 3), l);
        // More clusters than cells, and an empty view, do not fail.
        assert_eq!(colour_kmeans(&rgb, w, h, 1, 5), vec![0; w * h]);
        assert!(colour_kmeans(&[], 0, 0, 4, 3).is_empty());
    }

    fn grid_ceiling_fg_ari(
        what: &str,
        gt: &[u32],
        w: usize,
        h: usize,
        grid: usize,
    ) -> Result<Option<f64>, String> {
        grid_ideal_masks(what, gt, w, h, grid).map(|r| r.1.fg_ari)
    }

    /// An 8×8 view: instance 1 in the left half, 2 in the top of the right half, 3 below it.
    fn halves() -> Vec<u32> {
        (0..64)
            .map(|i| match (i % 8, i / 8) {
                (x, _) if x < 4 => 1,
                (_, y) if y < 4 => 2,
                _ => 3,
            })
            .collect()
    }

    #[test]
    fn ideal_masks_at_the_view_resolution_or_on_cell_borders_are_exact() {
        let gt = halves();
        for grid in [8, 4, 2] {
            let c = grid_ceiling_fg_ari("v", &gt, 8, 8, grid).unwrap();
            assert_eq!(c, Some(1.0), "grid {grid}");
        }
        // Sparse ids: a relabelling changes nothing, the background stays plane 0.
        let sparse: Vec<u32> = gt.iter().map(|&g| [0, 9, 400, 7][g as usize]).collect();
        let (pred, m) = grid_ideal_masks("v", &sparse, 8, 8, 2).unwrap();
        assert_eq!((&pred, m.fg_ari, m.ari_a), (&sparse, Some(1.0), 1.0));
        assert_eq!(m.miou, Some(1.0));
    }

    #[test]
    fn objects_sharing_a_cell_cannot_be_told_apart() {
        // One cell for the view: instance 1 (32 pixels) takes every pixel, so the
        // foreground is one cluster against three: ARI 0, and mIoU (32/64 + 0 + 0) / 3.
        assert_eq!(
            grid_ceiling_fg_ari("v", &halves(), 8, 8, 1).unwrap(),
            Some(0.0)
        );
        let m = grid_ideal_masks("v", &halves(), 8, 8, 1).unwrap().1;
        assert_eq!((m.ari_a, m.miou), (0.0, Some(0.5 / 3.0)));
        // No object: FG-ARI is undefined.
        assert_eq!(grid_ceiling_fg_ari("v", &[0; 64], 8, 8, 2).unwrap(), None);
        let err = grid_ceiling_fg_ari("view 3", &[0; 63], 8, 8, 2).unwrap_err();
        assert!(err.contains("view 3") && err.contains("63"), "{err}");
    }

    #[test]
    fn segment_energy_splits_the_variance_by_segments() {
        // A 2×2 grid of a 4×4 view: the left column of cells is object 1, the right
        // background. One channel: cells 0 and 2 (left) take 1 and 3, cells 1 and 3 take 5
        // and 7. View mean 4: total 9 + 1 + 1 + 9 = 20; segment means 2 and 6: within
        // 1 + 1 + 1 + 1 = 4.
        let gt: Vec<u32> = (0..16).map(|i| if i % 4 < 2 { 1 } else { 0 }).collect();
        let (within, total) = segment_energy(&gt, 4, 4, 2, &[1.0, 5.0, 3.0, 7.0]);
        assert_eq!((within, total), (4.0, 20.0));
        // One segment: nothing explained.
        let (within, total) = segment_energy(&[0; 16], 4, 4, 2, &[1.0, 5.0, 3.0, 7.0]);
        assert_eq!(within, total);
    }
}
