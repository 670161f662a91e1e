//! `sago-gold features`: every view's frozen backbone features, computed once on the device
//! and cached (f16) in the scene container's `features` section, so that GOLD training and
//! labelling read them instead of running the backbone again. A scene whose section already
//! carries the same id (backbone, layer, input size, weights) is left alone.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use sago_datasets::{update_scene, Features, SceneFile};
use sago_engine::gold::vit::{Vit, VitConfig, VitWeights};
use sago_engine::nn::{DType, Graph, Tensor};
use sago_engine::{Context, Program};

type Res<T> = Result<T, String>;

/// What to extract: a ViT configuration (its layer and input size), its weights and an id.
pub struct FeatureSpec {
    pub config: VitConfig,
    pub weights: VitWeights,
    /// Names the backbone, layer, input size and the weights' contents.
    pub id: String,
}

impl FeatureSpec {
    /// `name` is `dinov2-vits14` (weights: `weights`, else the fetched file, fetched now
    /// when missing) or `dino-vitb8` (weights: `weights`, a `facebook/dino-vitb8` file);
    /// `layer` 0 is the last block; `image_size` a multiple of the patch.
    pub fn new(
        name: &str,
        layer: usize,
        image_size: usize,
        weights: Option<&Path>,
        log: &mut dyn FnMut(&str),
    ) -> Res<Self> {
        let (config, path): (VitConfig, PathBuf) = match name {
            "dinov2-vits14" => {
                let path = match weights {
                    Some(p) => p.to_path_buf(),
                    None => match super::fetch(name, None, None, log)? {
                        super::Fetched::Present(p) | super::Fetched::Written(p) => p,
                    },
                };
                (VitConfig::dinov2_vits14(image_size, layer), path)
            }
            "dino-vitb8" => {
                let path = weights.ok_or(
                    "backbone dino-vitb8 needs --weights FILE (a facebook/dino-vitb8 safetensors file); nothing is downloaded",
                )?;
                let cfg = VitConfig {
                    image_size,
                    out_layer: layer,
                    ..VitConfig::default()
                };
                (cfg, path.to_path_buf())
            }
            other => {
                return Err(format!(
                    "unknown backbone `{other}` for features (dinov2-vits14, dino-vitb8)"
                ))
            }
        };
        config
            .check()
            .map_err(|e| format!("--backbone {name}: {e}"))?;
        let bytes =
            std::fs::read(&path).map_err(|e| format!("{}: cannot read: {e}", path.display()))?;
        let id = format!(
            "{name} layer {} {image_size}px weights {}",
            config.used_layers(),
            &super::sha256_hex(&bytes)[..16]
        );
        let (tensors, _) =
            sago_engine::gold::safetensors::parse(&bytes, &path.display().to_string())
                .map_err(|e| e.to_string())?;
        let weights = VitWeights::new(config.clone(), &tensors, &path.display().to_string())
            .map_err(|e| e.to_string())?;
        Ok(FeatureSpec {
            config,
            weights,
            id,
        })
    }

    /// The spec whose id is `id` (as [`FeatureSpec::new`] writes it), rebuilt from the
    /// fetched weights: a model records the id of the features it was trained on, and
    /// labelling computes the same features for scenes that lack them. Only fetched
    /// backbones can be rebuilt; an id whose weights differ from the fetched file's is an
    /// error, not a silent change of features.
    pub fn from_id(id: &str, log: &mut dyn FnMut(&str)) -> Res<Self> {
        let Some((name, layer, size)) = parse_id(id) else {
            return Err(format!(
                "features `{id}`: not an id of the form `NAME layer N SIZEpx weights HASH`"
            ));
        };
        if name != "dinov2-vits14" {
            return Err(format!(
                "features `{id}`: backbone {name} is not fetched; cache them with `sago-gold features --backbone {name} --layer {layer} --image-size {size} --weights FILE --data SCENES`"
            ));
        }
        let spec = FeatureSpec::new(name, layer, size, None, log)?;
        if spec.id != id {
            return Err(format!(
                "features `{id}`: the fetched backbone gives `{}` (other weights); cache the model's features with the weights it was trained on (`sago-gold features --weights FILE`)",
                spec.id
            ));
        }
        Ok(spec)
    }
}

/// (backbone, layer, input size) of a features id `NAME layer N SIZEpx weights HASH`.
pub fn parse_id(id: &str) -> Option<(&str, usize, usize)> {
    let w: Vec<&str> = id.split(' ').collect();
    match w.as_slice() {
        [name, "layer", n, size, "weights", hash] if !hash.is_empty() => Some((
            name,
            n.parse().ok()?,
            size.strip_suffix("px")?.parse().ok()?,
        )),
        _ => None,
    }
}

/// The backbone on the device and one forward program per view size.
pub struct Extractor {
    pub id: String,
    vit: Vit,
    programs: BTreeMap<(u32, u32), (Tensor, Tensor, Program)>,
}

/// What [`Extractor::scene`] did.
#[derive(Debug, PartialEq, Eq)]
pub enum Extracted {
    /// The section already holds features of this id.
    Unchanged,
    Written {
        views: usize,
    },
}

impl Extractor {
    pub fn new(ctx: &Context, spec: &FeatureSpec) -> Res<Self> {
        let vit = Vit::upload(ctx, &spec.weights, DType::F32).map_err(|e| e.to_string())?;
        Ok(Extractor {
            id: spec.id.clone(),
            vit,
            programs: BTreeMap::new(),
        })
    }

    pub fn grid(&self) -> usize {
        self.vit.config.grid()
    }

    pub fn channels(&self) -> usize {
        self.vit.config.hidden
    }

    /// Features [grid, grid, F] of an RGB8 image [H][W][3].
    pub fn view(&mut self, ctx: &Context, rgb: &[u8], width: u32, height: u32) -> Res<Vec<f32>> {
        let e = |e: sago_engine::Error| e.to_string();
        let chw = crate::rgb_to_chw_sized(rgb, width, height)?;
        if !self.programs.contains_key(&(width, height)) {
            let mut g = Graph::new(ctx).map_err(e)?;
            let input = g
                .tensor("features.input", &[1, 3, height as usize, width as usize])
                .map_err(e)?;
            let out = self.vit.forward(&mut g, &input).map_err(e)?;
            let prog = ctx.build(&g.rec).map_err(e)?;
            self.programs
                .insert((width, height), (input, out.features, prog));
        }
        let (input, features, prog) = &self.programs[&(width, height)];
        ctx.upload(&input.buf, 0, bytemuck::cast_slice(&chw))
            .map_err(e)?;
        ctx.run(prog).map_err(e)?;
        features.download(ctx).map_err(e)
    }

    /// Writes the features of every view of the scene at `path` into its container
    /// (atomically), unless they are there already; `on_view` after each view.
    pub fn scene(
        &mut self,
        ctx: &Context,
        path: &Path,
        mut on_view: impl FnMut(),
    ) -> Res<Extracted> {
        let f = SceneFile::open(path).map_err(|e| e.to_string())?;
        if f.features().is_some_and(|x| x.backbone == self.id) {
            return Ok(Extracted::Unchanged);
        }
        let (w, h) = (f.width(), f.height());
        let (grid, ch) = (self.grid(), self.channels());
        let mut data = Vec::with_capacity(f.num_views() * grid * grid * ch);
        for v in 0..f.num_views() {
            let x = self
                .view(ctx, f.image(v), w, h)
                .map_err(|e| format!("{}: view {v}: {e}", path.display()))?;
            data.extend(x.iter().map(|&v| half::f16::from_f32(v).to_bits()));
            on_view();
        }
        let views = f.num_views();
        drop(f);
        let features = Features {
            backbone: self.id.clone(),
            grid_h: grid as u32,
            grid_w: grid as u32,
            channels: ch as u32,
            data,
        };
        update_scene(path, |s| s.features = Some(features)).map_err(|e| e.to_string())?;
        Ok(Extracted::Written { views })
    }
}
