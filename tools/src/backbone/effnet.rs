//! An `efficientnet_pytorch` state dict of EfficientNet-Lite0 (`_conv_stem`, `_bn0`,
//! `_blocks.N._expand_conv`/`_bn0`, `_depthwise_conv`/`_bn1`, `_project_conv`/`_bn2`,
//! `_conv_head`/`_bn1`, `_fc`) turned into the names the forward reads
//! ([`sago_engine::gold::effnet`]): every BatchNorm folded into the convolution before it,
//! W' = W · γ/√(σ² + ε) per output channel and b' = β − μ · γ/√(σ² + ε) (the convolutions
//! have no bias), 1×1 weights as [out, in] and depthwise ones as [C, k, k]. The head and the
//! classifier are kept (folded) though the features never reach them.

use std::collections::BTreeMap;

use sago_engine::gold::effnet::{EffNetConfig, EffNetWeights};
use sago_engine::gold::HostTensor;

/// BatchNorm ε of EfficientNet (TensorFlow's `batch_norm_epsilon`, efficientnet_pytorch's
/// `batch_norm_epsilon=1e-3`); a state dict does not record it.
pub const BN_EPS: f64 = 1e-3;

type Res<T> = Result<T, String>;

/// The folded tensors, checked against Lite0's shapes.
pub fn lite0_tensors(
    sd: &BTreeMap<String, HostTensor>,
    what: &str,
) -> Res<BTreeMap<String, HostTensor>> {
    if let Some(se) = sd.keys().find(|k| k.contains("_se_reduce")) {
        return Err(format!(
            "{what}: `{se}` is a squeeze-excitation layer: an EfficientNet-B model, not Lite0"
        ));
    }
    let get = |n: &str| -> Res<&HostTensor> {
        sd.get(n)
            .ok_or_else(|| format!("{what}: `{n}` missing from the state dict"))
    };
    // conv + bn → (weight with its shape as given, bias [out]).
    let fold = |conv: &str, bn: &str, shape: Vec<usize>| -> Res<(HostTensor, HostTensor)> {
        let w = get(&format!("{conv}.weight"))?;
        let out = w.shape.first().copied().unwrap_or(0);
        let per: usize = w.shape.iter().skip(1).product();
        if shape.iter().product::<usize>() != w.data.len() || shape.first() != Some(&out) {
            return Err(format!(
                "{what}: `{conv}.weight` is {:?}, {shape:?} expected",
                w.shape
            ));
        }
        let p = |n: &str| -> Res<&[f32]> {
            let t = get(&format!("{bn}.{n}"))?;
            if t.data.len() != out {
                return Err(format!(
                    "{what}: `{bn}.{n}` has {} values, {out} expected (the channels of `{conv}`)",
                    t.data.len()
                ));
            }
            Ok(&t.data)
        };
        let (g, b, m, v) = (
            p("weight")?,
            p("bias")?,
            p("running_mean")?,
            p("running_var")?,
        );
        let conv_bias = sd.get(&format!("{conv}.bias")).map(|t| &t.data);
        let mut wd = w.data.clone();
        let mut bias = vec![0.0f32; out];
        for o in 0..out {
            if v[o] < 0.0 || !v[o].is_finite() {
                return Err(format!(
                    "{what}: `{bn}.running_var[{o}]` = {}, a variance ≥ 0 expected",
                    v[o]
                ));
            }
            let scale = g[o] as f64 / (v[o] as f64 + BN_EPS).sqrt();
            for x in &mut wd[o * per..(o + 1) * per] {
                *x = (*x as f64 * scale) as f32;
            }
            let cb = conv_bias.and_then(|c| c.get(o)).copied().unwrap_or(0.0) as f64;
            bias[o] = ((cb - m[o] as f64) * scale + b[o] as f64) as f32;
        }
        Ok((
            HostTensor { shape, data: wd },
            HostTensor {
                shape: vec![out],
                data: bias,
            },
        ))
    };
    let mut t = BTreeMap::new();
    let mut put = |name: &str, (w, b): (HostTensor, HostTensor)| {
        t.insert(format!("{name}.weight"), w);
        t.insert(format!("{name}.bias"), b);
    };
    let cfg = EffNetConfig::lite0(224, 7);
    put("stem", fold("_conv_stem", "_bn0", vec![32, 3, 3, 3])?);
    let blocks = cfg.blocks();
    for (i, b) in blocks.iter().enumerate() {
        let p = format!("_blocks.{i}");
        let has_expand = sd.contains_key(&format!("{p}._expand_conv.weight"));
        if has_expand != b.expands() {
            return Err(format!(
                "{what}: block {i} {} an expansion convolution; Lite0's block {i} {}",
                if has_expand { "has" } else { "lacks" },
                if b.expands() { "has one" } else { "has none" }
            ));
        }
        if b.expands() {
            put(
                &format!("blocks.{i}.expand"),
                fold(
                    &format!("{p}._expand_conv"),
                    &format!("{p}._bn0"),
                    vec![b.mid, b.cin],
                )?,
            );
        }
        put(
            &format!("blocks.{i}.depthwise"),
            fold(
                &format!("{p}._depthwise_conv"),
                &format!("{p}._bn1"),
                vec![b.mid, b.kernel, b.kernel],
            )?,
        );
        put(
            &format!("blocks.{i}.project"),
            fold(
                &format!("{p}._project_conv"),
                &format!("{p}._bn2"),
                vec![b.cout, b.mid],
            )?,
        );
    }
    let extra = format!("_blocks.{}._project_conv.weight", blocks.len());
    if sd.contains_key(&extra) {
        return Err(format!(
            "{what}: `{extra}`: more than Lite0's {} blocks",
            blocks.len()
        ));
    }
    let last = blocks.last().map(|b| b.cout).unwrap_or(0);
    let head = get("_conv_head.weight")?
        .shape
        .first()
        .copied()
        .unwrap_or(0);
    put("head", fold("_conv_head", "_bn1", vec![head, last])?);
    for n in ["weight", "bias"] {
        t.insert(format!("classifier.{n}"), get(&format!("_fc.{n}"))?.clone());
    }
    // Every tensor the forward reads, named and shaped as it expects.
    EffNetWeights::new(cfg, &t, what).map_err(|e| e.to_string())?;
    Ok(t)
}
