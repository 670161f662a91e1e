//! `sago-gold features`: every view's frozen backbone features, computed once on the device
//! and cached (f16) in the scene container's `features` section, so that GOLD training and
//! labelling read them instead of running the backbone again. A scene whose section already
//! carries the same id (backbone, layer, input size, weights) is left alone.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use sago_datasets::{update_scene, Features, SceneFile};
use sago_engine::gold::effnet::{EffNet, EffNetConfig, EffNetWeights};
use sago_engine::gold::vit::{Vit, VitConfig, VitWeights};
use sago_engine::nn::{DType, Graph, Tensor};
use sago_engine::{Context, Program};

type Res<T> = Result<T, String>;

/// A backbone's checked weights, with its configuration (layer and input size).
pub enum BackboneWeights {
    Vit(VitWeights),
    EffNet(EffNetWeights),
}

/// What to extract: a backbone at one layer and input size, its weights and an id.
pub struct FeatureSpec {
    pub weights: BackboneWeights,
    /// Names the backbone, layer, input size and the weights' contents.
    pub id: String,
}

/// The converted file of a fetched backbone: `weights` if given, else the cache's, fetched
/// now when missing.
fn fetched(name: &str, weights: Option<&Path>, log: &mut dyn FnMut(&str)) -> Res<PathBuf> {
    Ok(match weights {
        Some(p) => p.to_path_buf(),
        None => match super::fetch(name, None, None, log)? {
            super::Fetched::Present(p) | super::Fetched::Written(p) => p,
        },
    })
}

impl FeatureSpec {
    /// `name` is `dinov2-vits14` or `efficientnet-lite0` (weights: `weights`, else the
    /// fetched file, fetched now when missing) or `dino-vitb8` (weights: `weights`, a
    /// `facebook/dino-vitb8` file); `layer` is a ViT block or an EfficientNet stage (1–7),
    /// 0 the last; `image_size` a multiple of a ViT's patch.
    pub fn new(
        name: &str,
        layer: usize,
        image_size: usize,
        weights: Option<&Path>,
        log: &mut dyn FnMut(&str),
    ) -> Res<Self> {
        enum Cfg {
            Vit(VitConfig),
            EffNet(EffNetConfig),
        }
        let (config, path): (Cfg, PathBuf) = match name {
            "dinov2-vits14" => (
                Cfg::Vit(VitConfig::dinov2_vits14(image_size, layer)),
                fetched(name, weights, log)?,
            ),
            "efficientnet-lite0" => {
                let stage = if layer == 0 { 7 } else { layer };
                let cfg = EffNetConfig::lite0(image_size, stage);
                cfg.check()
                    .map_err(|e| format!("--backbone {name} --layer {layer}: {e}"))?;
                (Cfg::EffNet(cfg), fetched(name, weights, log)?)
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
                (Cfg::Vit(cfg), path.to_path_buf())
            }
            other => {
                return Err(format!(
                    "unknown backbone `{other}` for features (dinov2-vits14, efficientnet-lite0, dino-vitb8)"
                ))
            }
        };
        let used = match &config {
            Cfg::Vit(c) => {
                c.check().map_err(|e| format!("--backbone {name}: {e}"))?;
                c.used_layers()
            }
            Cfg::EffNet(c) => c.out_stage,
        };
        let bytes =
            std::fs::read(&path).map_err(|e| format!("{}: cannot read: {e}", path.display()))?;
        let id = format!(
            "{name} layer {used} {image_size}px weights {}",
            &super::sha256_hex(&bytes)[..16]
        );
        let what = path.display().to_string();
        let (tensors, _) =
            sago_engine::gold::safetensors::parse(&bytes, &what).map_err(|e| e.to_string())?;
        let weights = match config {
            Cfg::Vit(c) => BackboneWeights::Vit(
                VitWeights::new(c, &tensors, &what).map_err(|e| e.to_string())?,
            ),
            Cfg::EffNet(c) => BackboneWeights::EffNet(
                EffNetWeights::new(c, &tensors, &what).map_err(|e| e.to_string())?,
            ),
        };
        Ok(FeatureSpec { weights, id })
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
        if super::pinned(name).is_err() {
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

/// A backbone on the device.
enum Net {
    Vit(Box<Vit>),
    EffNet(Box<EffNet>),
}

/// The backbone on the device and one forward program per view size.
pub struct Extractor {
    pub id: String,
    net: Net,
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
        let e = |e: sago_engine::Error| e.to_string();
        let net = match &spec.weights {
            BackboneWeights::Vit(w) => {
                Net::Vit(Box::new(Vit::upload(ctx, w, DType::F32).map_err(e)?))
            }
            BackboneWeights::EffNet(w) => Net::EffNet(Box::new(EffNet::upload(ctx, w).map_err(e)?)),
        };
        Ok(Extractor {
            id: spec.id.clone(),
            net,
            programs: BTreeMap::new(),
        })
    }

    pub fn grid(&self) -> usize {
        match &self.net {
            Net::Vit(v) => v.config.grid(),
            Net::EffNet(n) => n.config.grid(),
        }
    }

    pub fn channels(&self) -> usize {
        match &self.net {
            Net::Vit(v) => v.config.hidden,
            Net::EffNet(n) => n.config.channels(),
        }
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
            let features = match &self.net {
                Net::Vit(v) => v.forward(&mut g, &input).map_err(e)?.features,
                Net::EffNet(n) => n.forward(&mut g, &input).map_err(e)?.features,
            };
            let prog = ctx.build(&g.rec).map_err(e)?;
            self.programs
                .insert((width, height), (input, features, prog));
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
