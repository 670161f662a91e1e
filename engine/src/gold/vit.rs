//! The frozen DINO ViT backbone (Hugging Face `ViTModel` names, `facebook/dino-vitb8`):
//! bilinear resize to the ViT input size, normalisation with mean = std = 0.5, 8×8 patch
//! embedding (im2col + GEMM), CLS token and position embeddings, pre-LN blocks (multi-head
//! self-attention, GELU MLP), final LayerNorm; the CLS token is dropped. CPU twin:
//! [`crate::reference::gold::vit_forward`].

use std::collections::BTreeMap;

use crate::error::{Error, Result};
use crate::gold::HostTensor;
use crate::nn::{upload, upload_linear, Act, DType, Gather, Graph, LayerNorm, Linear, Tensor};
use crate::vk::Context;

/// ViT sizes (defaults: ViT-B/8 at 224).
#[derive(Clone, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct VitConfig {
    pub image_size: usize,
    pub patch: usize,
    pub hidden: usize,
    pub layers: usize,
    pub heads: usize,
    pub mlp: usize,
    pub ln_eps: f32,
}

impl Default for VitConfig {
    fn default() -> Self {
        VitConfig {
            image_size: 224,
            patch: 8,
            hidden: 768,
            layers: 12,
            heads: 12,
            mlp: 3072,
            ln_eps: 1e-12,
        }
    }
}

impl VitConfig {
    pub fn grid(&self) -> usize {
        self.image_size / self.patch.max(1)
    }

    pub fn tokens(&self) -> usize {
        self.grid().pow(2) + 1
    }

    /// Every size positive, the image a whole number of patches, heads dividing the width.
    pub fn check(&self) -> Result<()> {
        let bad = |f: &str, msg: String| Err(Error::Invalid(format!("GOLD config: vit.{f} {msg}")));
        for (f, v) in [
            ("image_size", self.image_size),
            ("patch", self.patch),
            ("hidden", self.hidden),
            ("layers", self.layers),
            ("heads", self.heads),
            ("mlp", self.mlp),
        ] {
            if v == 0 {
                return bad(f, "must be positive".into());
            }
        }
        if !self.image_size.is_multiple_of(self.patch) {
            return bad(
                "image_size",
                format!(
                    "{} is not a multiple of patch {}",
                    self.image_size, self.patch
                ),
            );
        }
        if !self.hidden.is_multiple_of(self.heads) {
            return bad(
                "heads",
                format!("{} does not divide hidden {}", self.heads, self.hidden),
            );
        }
        if !(self.ln_eps > 0.0 && self.ln_eps.is_finite()) {
            return bad("ln_eps", "must be positive".into());
        }
        Ok(())
    }

    /// Every tensor the forward pass reads (names without a prefix) and its shape.
    pub fn expected_tensors(&self) -> Vec<(String, Vec<usize>)> {
        let (d, m, p) = (self.hidden, self.mlp, self.patch);
        let mut t = vec![
            ("embeddings.cls_token".to_string(), vec![1, 1, d]),
            (
                "embeddings.position_embeddings".into(),
                vec![1, self.tokens(), d],
            ),
            (
                "embeddings.patch_embeddings.projection.weight".into(),
                vec![d, 3, p, p],
            ),
            (
                "embeddings.patch_embeddings.projection.bias".into(),
                vec![d],
            ),
            ("layernorm.weight".into(), vec![d]),
            ("layernorm.bias".into(), vec![d]),
        ];
        for i in 0..self.layers {
            let l = format!("encoder.layer.{i}");
            for part in ["query", "key", "value"] {
                t.push((format!("{l}.attention.attention.{part}.weight"), vec![d, d]));
                t.push((format!("{l}.attention.attention.{part}.bias"), vec![d]));
            }
            t.push((format!("{l}.attention.output.dense.weight"), vec![d, d]));
            t.push((format!("{l}.attention.output.dense.bias"), vec![d]));
            t.push((format!("{l}.intermediate.dense.weight"), vec![m, d]));
            t.push((format!("{l}.intermediate.dense.bias"), vec![m]));
            t.push((format!("{l}.output.dense.weight"), vec![d, m]));
            t.push((format!("{l}.output.dense.bias"), vec![d]));
            for ln in ["layernorm_before", "layernorm_after"] {
                t.push((format!("{l}.{ln}.weight"), vec![d]));
                t.push((format!("{l}.{ln}.bias"), vec![d]));
            }
        }
        t
    }
}

/// Prefixes under which ViT weights are found: a bare Hugging Face file, a `ViTModel`
/// inside another model, or the DINO encoder of a GOLD checkpoint.
pub const PREFIXES: [&str; 3] = ["", "vit.", "dino_encoder.dino."];

/// ViT weights checked against a configuration, names without prefix.
#[derive(Clone, Debug)]
pub struct VitWeights {
    pub config: VitConfig,
    pub tensors: BTreeMap<String, HostTensor>,
}

impl VitWeights {
    /// Finds the prefix, checks every tensor; the error lists all missing and mis-shaped.
    pub fn new(config: VitConfig, all: &BTreeMap<String, HostTensor>, what: &str) -> Result<Self> {
        let prefix = PREFIXES
            .iter()
            .find(|p| all.contains_key(&format!("{p}embeddings.cls_token")))
            .copied()
            .unwrap_or("");
        let mut tensors = BTreeMap::new();
        let (mut missing, mut wrong) = (vec![], vec![]);
        for (name, shape) in config.expected_tensors() {
            let full = format!("{prefix}{name}");
            match all.get(&full) {
                None => missing.push(format!("{full} {shape:?}")),
                Some(t) if t.shape != shape => {
                    wrong.push(format!("{full}: {:?}, expected {shape:?}", t.shape))
                }
                Some(t) => {
                    tensors.insert(name, t.clone());
                }
            }
        }
        if !missing.is_empty() || !wrong.is_empty() {
            let mut msg = format!("{what}: ViT weights do not match the configuration");
            if !missing.is_empty() {
                msg += &format!("\n  missing ({}): {}", missing.len(), missing.join(", "));
            }
            if !wrong.is_empty() {
                msg += &format!("\n  mis-shaped ({}): {}", wrong.len(), wrong.join("; "));
            }
            return Err(Error::Invalid(msg));
        }
        Ok(VitWeights { config, tensors })
    }

    /// Reads a safetensors file (any of the [`PREFIXES`]); errors name the file.
    pub fn read(path: &std::path::Path, config: VitConfig) -> Result<Self> {
        let (tensors, _) = super::safetensors::read(path)?;
        Self::new(config, &tensors, &path.display().to_string())
    }

    pub fn get(&self, name: &str) -> &[f32] {
        self.tensors
            .get(name)
            .map(|t| t.data.as_slice())
            .unwrap_or(&[])
    }
}

pub struct VitBlock {
    pub ln_before: LayerNorm,
    pub q: Linear,
    pub k: Linear,
    pub v: Linear,
    pub out: Linear,
    pub ln_after: LayerNorm,
    pub fc1: Linear,
    pub fc2: Linear,
}

/// The ViT on the device.
pub struct Vit {
    pub config: VitConfig,
    pub patch_weight: Tensor,
    pub patch_bias: Tensor,
    pub cls: Tensor,
    pub pos: Tensor,
    pub blocks: Vec<VitBlock>,
    pub ln: LayerNorm,
    minus_one: Tensor,
}

/// Activations of one ViT forward.
pub struct VitForward {
    /// Normalised input [1, 3, S, S].
    pub input: Tensor,
    /// Residual stream after each block, [T, D].
    pub stream: Vec<Tensor>,
    /// Last hidden state after the final LayerNorm, CLS dropped: [N, D].
    pub features: Tensor,
}

impl Vit {
    pub fn upload(ctx: &Context, w: &VitWeights, dtype: DType) -> Result<Self> {
        Self::upload_with_range(ctx, w, dtype, ctx.info().max_storage_buffer_range)
    }

    /// As [`Vit::upload`], splitting linear weights at `range` bytes per binding.
    pub fn upload_with_range(
        ctx: &Context,
        w: &VitWeights,
        dtype: DType,
        range: u64,
    ) -> Result<Self> {
        let cfg = w.config.clone();
        let d = cfg.hidden;
        let f32t = |n: &str, shape: &[usize]| {
            upload(ctx, &format!("vit.{n}"), shape, w.get(n), DType::F32)
        };
        let lin = |n: &str, out: usize, inp: usize| {
            upload_linear(
                ctx,
                &format!("vit.{n}"),
                w.get(&format!("{n}.weight")),
                Some(w.get(&format!("{n}.bias"))),
                out,
                inp,
                dtype,
                range,
            )
        };
        let ln = |n: &str| -> Result<LayerNorm> {
            Ok(LayerNorm {
                name: format!("vit.{n}"),
                weight: f32t(&format!("{n}.weight"), &[d])?,
                bias: f32t(&format!("{n}.bias"), &[d])?,
                eps: cfg.ln_eps,
            })
        };
        let mut blocks = vec![];
        for i in 0..cfg.layers {
            let l = format!("encoder.layer.{i}");
            blocks.push(VitBlock {
                ln_before: ln(&format!("{l}.layernorm_before"))?,
                q: lin(&format!("{l}.attention.attention.query"), d, d)?,
                k: lin(&format!("{l}.attention.attention.key"), d, d)?,
                v: lin(&format!("{l}.attention.attention.value"), d, d)?,
                out: lin(&format!("{l}.attention.output.dense"), d, d)?,
                ln_after: ln(&format!("{l}.layernorm_after"))?,
                fc1: lin(&format!("{l}.intermediate.dense"), cfg.mlp, d)?,
                fc2: lin(&format!("{l}.output.dense"), d, cfg.mlp)?,
            });
        }
        let p = cfg.patch;
        Ok(Vit {
            patch_weight: f32t(
                "embeddings.patch_embeddings.projection.weight",
                &[d, 3 * p * p],
            )?,
            patch_bias: f32t("embeddings.patch_embeddings.projection.bias", &[d])?,
            cls: f32t("embeddings.cls_token", &[d])?,
            pos: f32t("embeddings.position_embeddings", &[cfg.tokens(), d])?,
            blocks,
            ln: ln("layernorm")?,
            minus_one: upload(ctx, "vit.minus_one", &[1], &[-1.0], DType::F32)?,
            config: cfg,
        })
    }

    /// Records the forward pass of an image [1, 3, H, W] (RGB in [0, 1]).
    pub fn forward(&self, g: &mut Graph, image: &Tensor) -> Result<VitForward> {
        let cfg = &self.config;
        let (s, d, p) = (cfg.image_size, cfg.hidden, cfg.patch);
        let (grid, t) = (cfg.grid(), cfg.tokens());
        let n = grid * grid;
        let resized = g.resize("vit.resized", image, s, s)?;
        // (x − 0.5) / 0.5 = 2x − 1.
        let input = g.tensor("vit.input", &resized.shape)?;
        g.eltwise(
            "vit.normalise",
            resized.numel(),
            (&resized, Gather::identity(), 2.0),
            Some((&self.minus_one, Gather::periodic(1), 1.0)),
            Act::None,
            &input,
            0,
        )?;
        let conv = crate::nn::Conv2d {
            name: "vit.patch_embeddings".into(),
            in_channels: 3,
            out_channels: d,
            kernel: p,
            stride: p,
            pad: 0,
            weight: self.patch_weight.clone(),
            bias: Some(self.patch_bias.clone()),
        };
        let (_cols, emb) = g.conv2d("vit.patch_embed", &input, &conv, Act::None)?;
        let patches = g.transpose("vit.patches", &emb.reshape(&[d, n])?)?;
        let mut x = g.tensor("vit.tokens", &[t, d])?;
        g.eltwise(
            "vit.cls",
            d,
            (&self.cls, Gather::identity(), 1.0),
            Some((&self.pos, Gather::identity(), 1.0)),
            Act::None,
            &x,
            0,
        )?;
        g.eltwise(
            "vit.pos",
            n * d,
            (&patches, Gather::identity(), 1.0),
            Some((
                &self.pos,
                Gather {
                    off: d,
                    ..Gather::identity()
                },
                1.0,
            )),
            Act::None,
            &x,
            d,
        )?;
        let mut stream = vec![];
        for (i, b) in self.blocks.iter().enumerate() {
            let pf = |s: &str| format!("vit.{i}.{s}");
            let h = g.layer_norm(&pf("ln_before"), &x, Some(&b.ln_before), 0.0)?;
            let q = g.linear(&pf("q"), &h.y, &b.q, Act::None)?;
            let k = g.linear(&pf("k"), &h.y, &b.k, Act::None)?;
            let v = g.linear(&pf("v"), &h.y, &b.v, Act::None)?;
            let att = g.attention(&pf("attn"), &q, &k, &v, cfg.heads)?;
            let o = g.linear(&pf("attn_out"), &att.context, &b.out, Act::None)?;
            let x1 = g.add(&pf("res1"), &x, &o)?;
            let h2 = g.layer_norm(&pf("ln_after"), &x1, Some(&b.ln_after), 0.0)?;
            let m = g.linear(&pf("fc1"), &h2.y, &b.fc1, Act::Gelu)?;
            let m2 = g.linear(&pf("fc2"), &m, &b.fc2, Act::None)?;
            x = g.add(&pf("res2"), &x1, &m2)?;
            stream.push(x.clone());
        }
        let last = g.layer_norm("vit.layernorm", &x, Some(&self.ln), 0.0)?;
        let features = g.tensor("vit.features", &[n, d])?;
        g.eltwise(
            "vit.drop_cls",
            n * d,
            (
                &last.y,
                Gather {
                    off: d,
                    ..Gather::identity()
                },
                1.0,
            ),
            None,
            Act::None,
            &features,
            0,
        )?;
        Ok(VitForward {
            input,
            stream,
            features,
        })
    }
}
