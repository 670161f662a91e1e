//! GOLD forward on the device against the CPU reference at a tiny configuration with random
//! weights under the official state_dict names, plus weight-file validation.

use std::collections::BTreeMap;

use rand::Rng;
use sago_engine::gold::{safetensors, GoldConfig, GoldModel, GoldWeights, HostTensor};
use sago_engine::nn::{DType, Graph};
use sago_engine::reference::gold as rg;
use sago_tests::{context, finish, rng};

/// Device vs reference on masks, γ, slots and the reconstruction: ~30 f32 layers deep
/// (6 convolutions, MLPs, 2 attention iterations with GRUs), each within ~1e-6 relative.
/// Worst measured on lavapipe 9.3e-7 (γ); ×20.
const GOLD_TOL: f64 = 2e-5;

pub fn tiny_config() -> GoldConfig {
    GoldConfig {
        feat: 6,
        num_iterations: 2,
        tau: 0.5,
        ..GoldConfig::tiny()
    }
}

/// A state dict with the official names and shapes (and the extras a real checkpoint
/// carries), random values scaled by 1/√fan-in.
pub fn synthetic_state_dict(cfg: &GoldConfig, seed: u64) -> BTreeMap<String, HostTensor> {
    let mut r = rng(seed);
    let mut out = BTreeMap::new();
    let mut tensors = cfg.expected_tensors().unwrap();
    tensors.push((
        "ocl_encoder.savi.norm_slots.weight".into(),
        vec![cfg.slot_size()],
    ));
    tensors.push(("prior_logits_pi".into(), vec![cfg.num_cls]));
    tensors.push(("dino_encoder.dino.layernorm.weight".into(), vec![768]));
    for (name, shape) in tensors {
        let n: usize = shape.iter().product();
        let fan: usize = shape[1..].iter().product::<usize>().max(1);
        let scale = if shape.len() >= 2 && shape[0] > 1 {
            1.5 / (fan as f32).sqrt()
        } else {
            0.5
        };
        let base = if name.ends_with("norm_inputs.weight")
            || name.contains("norm_") && name.ends_with(".weight")
        {
            1.0
        } else {
            0.0
        };
        let data = (0..n)
            .map(|_| base + scale * r.gen_range(-1.0f32..1.0))
            .collect();
        out.insert(name, HostTensor { shape, data });
    }
    out
}

/// Relative to max(1e-3, max |want|).
fn rel_err(got: &[f32], want: &[f32]) -> f64 {
    sago_tests::rel_err_floor(got, want, 1e-3)
}

/// The table decoder positions (official) and the slot-relative ones (`rel_pos`).
#[test]
fn forward_matches_reference() {
    let ctx = context();
    // And the pooled `patch` targets (`target_cells` 1 and 2) beside the raw one, and the
    // CNN features without the positional embedding (`enc_pos` false), and a CNN without
    // its second downsampling (a 12×12 grid from 32 px instead of 4×4), and no background
    // slot (`background` false).
    let official = GoldConfig::default().cnn_strides;
    let fine = vec![2, 1, 1, 1, 1, 1];
    for (rel_pos, target_cells, enc_pos, strides, background) in [
        (false, 4, true, &official, true),
        (true, 4, true, &official, true),
        (false, 1, true, &official, true),
        (true, 2, true, &official, true),
        (true, 4, false, &official, true),
        (true, 4, true, &fine, true),
        (true, 4, true, &official, false),
    ] {
        let cfg = GoldConfig {
            rel_pos,
            target_cells,
            enc_pos,
            cnn_strides: strides.clone(),
            background,
            ..tiny_config()
        };
        forward_case(&ctx, &cfg);
    }
    finish(ctx);
}

fn forward_case(ctx: &sago_engine::Context, cfg: &GoldConfig) {
    let w = GoldWeights::new(cfg.clone(), synthetic_state_dict(cfg, 1), "synthetic").unwrap();
    let mut r = rng(2);
    let (h, wd) = (40, 36);
    let image: Vec<f32> = (0..3 * h * wd).map(|_| r.gen_range(0.0f32..1.0)).collect();
    let want = rg::forward(&w, &image, h, wd);
    for (dtype, range) in [(DType::F32, u64::MAX), (DType::F32, 64 * 4 * 6)] {
        let model = GoldModel::upload_with_range(ctx, &w, dtype, range).unwrap();
        let mut g = Graph::new(ctx).unwrap();
        let img = g.input("test.image", &[1, 3, h, wd], &image).unwrap();
        let out = model.forward(&mut g, &img).unwrap();
        let prog = ctx.build(&g.rec).unwrap();
        ctx.run(&prog).unwrap();
        let d = |t: &sago_engine::nn::Tensor| t.download(ctx).unwrap();
        let codes: Vec<usize> = d(&out.codes).iter().map(|&c| c as usize).collect();
        let mut worst = 0.0f64;
        for (what, got, exp) in [
            ("feat", d(&out.feat), &want.feat),
            ("attn", d(&out.attn), &want.attn),
            ("logits", d(&out.logits), &want.logits),
            ("s_int", d(&out.s_int), &want.s_int),
            ("s_ext", d(&out.s_ext), &want.s_ext),
            (
                "s_bck",
                out.s_bck.as_ref().map(d).unwrap_or_default(),
                &want.s_bck,
            ),
            ("masks", d(&out.masks), &want.masks),
            ("recon", d(&out.recon), &want.recon),
            ("target", d(out.target.as_ref().unwrap()), &want.target),
        ] {
            assert_eq!(got.len(), exp.len(), "{what}");
            let e = rel_err(&got, exp);
            let case = format!(
                "rel_pos {}, target_cells {}, enc_pos {}, cnn_strides {:?}, background {}",
                cfg.rel_pos, cfg.target_cells, cfg.enc_pos, cfg.cnn_strides, cfg.background
            );
            eprintln!("{case}, range {range}: {what} {e:.2e}");
            assert!(e <= GOLD_TOL, "{what} ({case}): {e:.2e}");
            worst = worst.max(e);
        }
        assert_eq!(codes, want.codes);
        eprintln!("gold forward worst {worst:.2e}, codes {codes:?}");
        if range < u64::MAX {
            // enc_bck.0 is 9 × 96: split into blocks of 4 rows.
            if let Some(b) = &model.bck {
                assert!(b.enc[0].chunks.len() > 1);
            }
        }
        drop((prog, g, img, out, model));
    }
}

/// The names of the tensors a configuration's forward reads.
fn tensor_names(cfg: &GoldConfig) -> Vec<String> {
    cfg.expected_tensors()
        .unwrap()
        .into_iter()
        .map(|t| t.0)
        .collect()
}

/// `enc_pos` false is refused where no slot could learn its place, and its models carry no
/// positional projection.
#[test]
fn config_without_encoder_positions_needs_relative_decoder_positions() {
    let bad = GoldConfig {
        enc_pos: false,
        ..tiny_config()
    };
    let err = bad.check().unwrap_err().to_string();
    assert!(err.contains("enc_pos") && err.contains("rel_pos"), "{err}");
    let good = GoldConfig {
        rel_pos: true,
        ..bad
    };
    let names = tensor_names(&good);
    assert!(
        !names.iter().any(|n| n.contains("pos.projection")),
        "{names:?}"
    );
    let with = tensor_names(&GoldConfig {
        enc_pos: true,
        ..good
    });
    assert_eq!(with.len(), names.len() + 2);
}

/// The CNN strides set the grid side, and strides other than six 1s and 2s are refused.
#[test]
fn cnn_strides_set_the_grid() {
    let cfg = |image_size, cnn_strides| GoldConfig {
        image_size,
        cnn_strides,
        ..tiny_config()
    };
    // 48 → 24 (stride 2) → 24 ×3 → 12 (stride 2) → 8 (no padding); without the second
    // stride 24 → 20.
    assert_eq!(cfg(48, vec![2, 1, 1, 1, 2, 1]).grid().unwrap(), 8);
    assert_eq!(cfg(48, vec![2, 1, 1, 1, 1, 1]).grid().unwrap(), 20);
    assert_eq!(cfg(64, vec![2, 1, 1, 1, 1, 1]).grid().unwrap(), 28);
    for bad in [
        vec![2, 1, 1, 1, 2],
        vec![2, 1, 1, 1, 3, 1],
        vec![0, 1, 1, 1, 2, 1],
    ] {
        let err = cfg(48, bad.clone()).check().unwrap_err().to_string();
        assert!(err.contains("cnn_strides"), "{bad:?}: {err}");
        assert!(cfg(48, bad).grid().is_err());
    }
}

#[test]
fn weight_files_are_validated() {
    let cfg = tiny_config();
    let mut sd = synthetic_state_dict(&cfg, 3);
    // Round trip through safetensors bytes, config in the metadata, with a DDP prefix.
    let w = GoldWeights::new(cfg.clone(), sd.clone(), "synthetic").unwrap();
    let bytes = w.to_safetensors(&BTreeMap::new()).unwrap();
    let dir = std::env::temp_dir().join(format!("sago-gold-test-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let path = dir.join("model.safetensors");
    std::fs::write(&path, &bytes).unwrap();
    let back = GoldWeights::read(&path, None).unwrap();
    assert_eq!(back.config, cfg);
    assert_eq!(back.tensors, w.tensors);
    let mut prefixed = BTreeMap::new();
    for (k, v) in &sd {
        prefixed.insert(format!("module.{k}"), v.clone());
    }
    let (parsed, _) =
        safetensors::parse(&safetensors::serialize(&prefixed, &BTreeMap::new()), "p").unwrap();
    assert_eq!(parsed, sd);
    // Missing and mis-shaped tensors are all listed.
    sd.remove("ocl_encoder.protos");
    sd.remove("ocl_decoder.pos_embed");
    sd.get_mut("ocl_encoder.savi.project_q.weight")
        .unwrap()
        .shape = vec![8, 7];
    let e = GoldWeights::new(cfg, sd, "bad.safetensors")
        .unwrap_err()
        .to_string();
    assert!(e.contains("bad.safetensors"), "{e}");
    assert!(
        e.contains("missing (2)")
            && e.contains("ocl_encoder.protos")
            && e.contains("ocl_decoder.pos_embed"),
        "{e}"
    );
    assert!(
        e.contains("mis-shaped (1)") && e.contains("project_q.weight: [8, 7], expected [8, 8]"),
        "{e}"
    );
    // Truncated files are errors naming the file.
    std::fs::write(&path, &bytes[..bytes.len() - 5]).unwrap();
    let e = GoldWeights::read(&path, None).unwrap_err().to_string();
    assert!(e.contains("model.safetensors"), "{e}");
    std::fs::remove_dir_all(&dir).ok();
}

/// Random ViT weights with Hugging Face names under `prefix`, scaled by 1/√fan-in,
/// LayerNorm gains around 1.
pub fn random_vit(
    cfg: &sago_engine::gold::vit::VitConfig,
    seed: u64,
    prefix: &str,
) -> BTreeMap<String, HostTensor> {
    let mut r = rng(seed);
    let mut all = BTreeMap::new();
    for (name, shape) in cfg.expected_tensors() {
        let n: usize = shape.iter().product();
        let fan: usize = shape[1..].iter().product::<usize>().max(1);
        let scale = if shape.len() == 2 && shape[0] > 1 {
            1.5 / (fan as f32).sqrt()
        } else {
            0.5
        };
        let base = if name.contains("norm") && name.ends_with("weight") {
            1.0
        } else {
            0.0
        };
        let data = (0..n)
            .map(|_| base + scale * r.gen_range(-1.0f32..1.0))
            .collect();
        all.insert(format!("{prefix}{name}"), HostTensor { shape, data });
    }
    all
}

/// The ViT's features of an image [1, 3, H, W] on the device: their shape and values.
fn vit_on_device(
    ctx: &sago_engine::Context,
    w: &sago_engine::gold::vit::VitWeights,
    image: &[f32],
    h: usize,
    wd: usize,
) -> (Vec<usize>, Vec<f32>) {
    let vit = sago_engine::gold::vit::Vit::upload(ctx, w, DType::F32).unwrap();
    let mut g = Graph::new(ctx).unwrap();
    let img = g.input("test.image", &[1, 3, h, wd], image).unwrap();
    let out = vit.forward(&mut g, &img).unwrap();
    let prog = ctx.build(&g.rec).unwrap();
    ctx.run(&prog).unwrap();
    (
        out.features.shape.clone(),
        out.features.download(ctx).unwrap(),
    )
}

/// ViT (tiny random configuration) on the device vs the CPU reference: 2 pre-LN blocks with
/// attention and GELU MLPs, each layer within ~1e-6. Worst measured on lavapipe 1.1e-6; ×20.
const VIT_TOL: f64 = 2e-5;

#[test]
fn vit_matches_reference_and_checks_names() {
    use sago_engine::gold::vit::{VitConfig, VitWeights};
    let ctx = context();
    let cfg = VitConfig {
        image_size: 24,
        patch: 8,
        hidden: 16,
        layers: 2,
        heads: 2,
        mlp: 40,
        ln_eps: 1e-12,
        ..VitConfig::default()
    };
    // As they sit inside a GOLD checkpoint.
    let mut all = random_vit(&cfg, 9, "dino_encoder.dino.");
    let mut r = rng(10);
    let w = VitWeights::new(cfg.clone(), &all, "vit.safetensors").unwrap();
    let (h, wd) = (20, 28);
    let image: Vec<f32> = (0..3 * h * wd).map(|_| r.gen_range(0.0f32..1.0)).collect();
    let want = rg::vit_forward(&w, &image, h, wd);
    let (shape, got) = vit_on_device(&ctx, &w, &image, h, wd);
    assert_eq!(shape, vec![9, 16]);
    let e = rel_err(&got, &want);
    eprintln!("vit features {e:.2e}");
    assert!(e <= VIT_TOL, "vit: {e:.2e}");
    // Missing and mis-shaped tensors are listed.
    all.remove("dino_encoder.dino.encoder.layer.1.output.dense.bias");
    all.get_mut("dino_encoder.dino.layernorm.weight")
        .unwrap()
        .shape = vec![17];
    let e = VitWeights::new(cfg, &all, "vit.safetensors")
        .unwrap_err()
        .to_string();
    assert!(
        e.contains("vit.safetensors")
            && e.contains("missing (1)")
            && e.contains("encoder.layer.1.output.dense.bias"),
        "{e}"
    );
    assert!(
        e.contains("mis-shaped (1)") && e.contains("layernorm.weight: [17], expected [16]"),
        "{e}"
    );
    finish(ctx);
}

/// DINOv2 (Dinov2Model names, ImageNet normalisation and LayerScale folded on the device,
/// applied as written in the reference) with its position table resized bicubically: down
/// (5² → 3²), up (3² → 4²), to one token, and unresized; the output after an earlier block
/// and after the last. Worst measured on lavapipe 1.6e-6 (the DINO test's scale); same bound.
#[test]
fn dinov2_matches_reference_at_awkward_grids() {
    use sago_engine::gold::vit::{VitConfig, VitFamily, VitWeights};
    let ctx = context();
    let mut r = rng(21);
    let (h, wd) = (19, 30);
    let image: Vec<f32> = (0..3 * h * wd).map(|_| r.gen_range(0.0f32..1.0)).collect();
    for (seed, (image_size, pos_grid, out_layer)) in
        [(42, 5, 1), (56, 3, 0), (14, 4, 2), (28, 2, 0)]
            .into_iter()
            .enumerate()
    {
        let cfg = VitConfig {
            image_size,
            patch: 14,
            hidden: 12,
            layers: 2,
            heads: 2,
            mlp: 20,
            ln_eps: 1e-6,
            family: VitFamily::Dinov2,
            pos_grid,
            out_layer,
        };
        cfg.check().unwrap();
        let all = random_vit(&cfg, 30 + seed as u64, "");
        assert!(all.contains_key("encoder.layer.1.layer_scale2.lambda1"));
        let w = VitWeights::new(cfg.clone(), &all, "dinov2.safetensors").unwrap();
        let want = rg::vit_forward(&w, &image, h, wd);
        let (shape, got) = vit_on_device(&ctx, &w, &image, h, wd);
        let grid = image_size / 14;
        assert_eq!(shape, vec![grid * grid, 12]);
        let e = rel_err(&got, &want);
        eprintln!("dinov2 {image_size} px, table {pos_grid}², out_layer {out_layer}: {e:.2e}");
        assert!(e <= VIT_TOL, "dinov2 {image_size}: {e:.2e}");
    }
    // A table of the wrong side is named.
    let cfg = VitConfig {
        pos_grid: 6,
        ..VitConfig::dinov2_vits14(28, 0)
    };
    let all = random_vit(
        &VitConfig {
            pos_grid: 5,
            ..cfg.clone()
        },
        3,
        "",
    );
    let e = VitWeights::new(cfg, &all, "dinov2.safetensors")
        .unwrap_err()
        .to_string();
    assert!(
        e.contains("embeddings.position_embeddings: [1, 26, 384], expected [1, 37, 384]"),
        "{e}"
    );
    finish(ctx);
}

/// GOLD with the `dino-vitb8` backbone (tiny ViT: 2 layers, width 32, 2 heads, patch 8 on
/// 32×32 → 4×4 grid) vs the CPU reference (ViT reference features into the GOLD
/// reference): ViT features as the slot-attention input and as the target, and the
/// official CNN alternative, whole and with split weights. ~40 f32 layers deep. Worst
/// measured on lavapipe 4.8e-7 (s_bck); ×20.
const GOLD_VIT_TOL: f64 = 1e-5;

pub fn tiny_vit_config() -> GoldConfig {
    use sago_engine::gold::{vit::VitConfig, Backbone};
    GoldConfig {
        backbone: Backbone::DinoVitb8,
        feat: 32,
        vit: VitConfig {
            image_size: 32,
            patch: 8,
            hidden: 32,
            layers: 2,
            heads: 2,
            mlp: 48,
            ln_eps: 1e-12,
            ..VitConfig::default()
        },
        ..tiny_config()
    }
}

#[test]
fn vit_backbone_matches_reference_and_splits_background() {
    use sago_engine::gold::{vit::VitWeights, SlotInput};
    let ctx = context();
    let mut r = rng(12);
    let (h, wd) = (40, 36);
    let image: Vec<f32> = (0..3 * h * wd).map(|_| r.gen_range(0.0f32..1.0)).collect();
    for slot_input in [SlotInput::Default, SlotInput::Cnn] {
        let cfg = GoldConfig {
            slot_input,
            ..tiny_vit_config()
        };
        cfg.check().unwrap();
        let names = tensor_names(&cfg);
        let has_cnn = names.iter().any(|n| n.contains(".cnn."));
        assert_eq!(has_cnn, slot_input == SlotInput::Cnn);
        let w = GoldWeights::new(cfg.clone(), synthetic_state_dict(&cfg, 13), "synthetic").unwrap();
        let vw = VitWeights::new(cfg.vit.clone(), &random_vit(&cfg.vit, 14, ""), "vit").unwrap();
        let want = rg::forward_vit(&w, &vw, &image, h, wd);
        // 16 patches × 32 features: enc_bck.0 is 9 × 512 (3 rows of 2 KiB per block at this
        // range), decoder_bck.2 is 528 × 9 (170 rows per block).
        let range = 3 * 512 * 4;
        for range in [u64::MAX, range] {
            let model = GoldModel::upload_with_vit(&ctx, &w, Some(&vw), DType::F32, range).unwrap();
            let mut g = Graph::new(&ctx).unwrap();
            let img = g.input("test.image", &[1, 3, h, wd], &image).unwrap();
            let out = model.forward(&mut g, &img).unwrap();
            assert_eq!(out.target.as_ref().unwrap().shape, vec![16, 32]);
            let prog = ctx.build(&g.rec).unwrap();
            ctx.run(&prog).unwrap();
            let d = |t: &sago_engine::nn::Tensor| t.download(&ctx).unwrap();
            let codes: Vec<usize> = d(&out.codes).iter().map(|&c| c as usize).collect();
            let mut worst = 0.0f64;
            for (what, got, exp) in [
                ("target", d(out.target.as_ref().unwrap()), &want.target),
                ("feat", d(&out.feat), &want.feat),
                ("attn", d(&out.attn), &want.attn),
                ("logits", d(&out.logits), &want.logits),
                ("s_int", d(&out.s_int), &want.s_int),
                ("s_ext", d(&out.s_ext), &want.s_ext),
                ("s_bck", d(out.s_bck.as_ref().unwrap()), &want.s_bck),
                ("masks", d(&out.masks), &want.masks),
                ("recon", d(&out.recon), &want.recon),
            ] {
                let e = rel_err(&got, exp);
                eprintln!("{slot_input:?} range {range}: {what} {e:.2e}");
                assert!(e <= GOLD_VIT_TOL, "{slot_input:?} {what}: {e:.2e}");
                worst = worst.max(e);
            }
            assert_eq!(codes, want.codes);
            eprintln!("{slot_input:?} gold-vit forward worst {worst:.2e}, codes {codes:?}");
            if range < u64::MAX {
                let b = model.bck.as_ref().unwrap();
                assert_eq!(b.enc[0].chunks.len(), 3);
                assert_eq!(b.dec[1].chunks.len(), 4);
            }
            drop((prog, g, img, out, model));
        }
    }
    // Without the ViT weights the upload says what is needed.
    let cfg = tiny_vit_config();
    let w = GoldWeights::new(cfg.clone(), synthetic_state_dict(&cfg, 13), "synthetic").unwrap();
    let e = GoldModel::upload(&ctx, &w, DType::F32)
        .err()
        .unwrap()
        .to_string();
    assert!(e.contains("ViT weights"), "{e}");
    finish(ctx);
}

/// At the real sizes (ViT-B/8 features: 784 × 768) and lavapipe's 128 MiB binding, the
/// background encoder's 512 × 602 112 layer and the background decoder's 602 896 × 512
/// layer are uploaded in blocks of whole rows within one binding.
#[test]
fn real_size_background_layers_are_split() {
    use sago_engine::gold::{Backbone, DEC, ENC};
    use sago_engine::nn::rows_per_binding;
    let cfg = GoldConfig {
        backbone: Backbone::DinoVitb8,
        feat: 768,
        num_cls: 10,
        ..GoldConfig::default()
    };
    cfg.check().unwrap();
    assert_eq!(cfg.patches().unwrap(), 784);
    let t: BTreeMap<String, Vec<usize>> = cfg.expected_tensors().unwrap().into_iter().collect();
    assert_eq!(t[&format!("{ENC}.enc_bck.0.weight")], vec![512, 602_112]);
    assert_eq!(
        t[&format!("{DEC}.decoder_bck.2.weight")],
        vec![784 * 769, 512]
    );
    let range = 128u64 << 20;
    let blocks = |rows: usize, cols: usize| rows.div_ceil(rows_per_binding(cols, 4, range));
    // 55 rows of 2.3 MiB per block; 65 536 rows of 2 KiB.
    assert_eq!(rows_per_binding(602_112, 4, range), 55);
    assert_eq!(blocks(512, 602_112), 10);
    assert_eq!(blocks(784 * 769, 512), 10);
    for cols in [602_112, 512] {
        assert!(rows_per_binding(cols, 4, range) as u64 * cols as u64 * 4 <= range);
    }
}

#[test]
fn vit_file_with_missing_and_misshaped_tensors_is_refused() {
    use sago_engine::gold::vit::VitWeights;
    let cfg = tiny_vit_config();
    let mut all = random_vit(&cfg.vit, 15, "");
    all.remove("encoder.layer.0.attention.attention.key.weight");
    let pos = all.get_mut("embeddings.position_embeddings").unwrap();
    pos.shape = vec![1, 16, 32];
    pos.data.truncate(16 * 32);
    let dir = std::env::temp_dir().join(format!("sago-vit-test-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let path = dir.join("dino-bad.safetensors");
    std::fs::write(&path, safetensors::serialize(&all, &BTreeMap::new())).unwrap();
    let e = VitWeights::read(&path, cfg.vit.clone())
        .unwrap_err()
        .to_string();
    std::fs::remove_dir_all(&dir).ok();
    assert!(e.contains("dino-bad.safetensors"), "{e}");
    assert!(
        e.contains("missing (1)") && e.contains("encoder.layer.0.attention.attention.key.weight"),
        "{e}"
    );
    assert!(
        e.contains("mis-shaped (1)")
            && e.contains("embeddings.position_embeddings: [1, 16, 32], expected [1, 17, 32]"),
        "{e}"
    );
}

/// EfficientNet-Lite0 (random weights of the real shapes) on the device vs the CPU
/// reference: up to 16 blocks of GEMMs (k ≤ 1152) and depthwise convolutions, ReLU6 and
/// residual sums, each within ~1e-6 relative. Worst measured on lavapipe 1.9e-6 (stage 7,
/// all 16 blocks); ×10.
const EFFNET_TOL: f64 = 2e-5;

#[test]
fn efficientnet_matches_reference_at_every_stage() {
    use sago_engine::gold::effnet::{random_weights, EffNet, EffNetConfig, EffNetWeights};
    let ctx = context();
    let all = random_weights(5);
    let mut r = rng(6);
    let (h, wd) = (30, 37);
    let image: Vec<f32> = (0..3 * h * wd).map(|_| r.gen_range(0.0f32..1.0)).collect();
    // Even and odd sides through the stride-2 "same" paddings (36: 18, 9, 5, 3, 2; 40: 20,
    // 10, 5, 3, 2), one stage of each kind, and the last.
    for (size, stage, grid) in [(36, 1, 18), (40, 3, 5), (36, 5, 3), (33, 7, 2)] {
        let cfg = EffNetConfig::lite0(size, stage);
        assert_eq!(cfg.grid(), grid, "{size} px stage {stage}");
        let w = EffNetWeights::new(cfg.clone(), &all, "lite0.safetensors").unwrap();
        let (want, n) = sago_engine::reference::effnet::forward(&w, &image, h, wd);
        assert_eq!(n, grid);
        let net = EffNet::upload(&ctx, &w).unwrap();
        let mut g = Graph::new(&ctx).unwrap();
        let img = g.input("test.image", &[1, 3, h, wd], &image).unwrap();
        let out = net.forward(&mut g, &img).unwrap();
        let prog = ctx.build(&g.rec).unwrap();
        ctx.run(&prog).unwrap();
        assert_eq!(out.features.shape, vec![grid * grid, cfg.channels()]);
        let got = out.features.download(&ctx).unwrap();
        let e = rel_err(&got, &want);
        let live = want.iter().filter(|&&v| v != 0.0).count();
        eprintln!(
            "effnet {size} px stage {stage}: {e:.2e} ({live}/{} nonzero)",
            want.len()
        );
        assert!(live > want.len() / 4, "stage {stage}: mostly zero features");
        assert!(e <= EFFNET_TOL, "effnet {size} px stage {stage}: {e:.2e}");
        drop((net, g, img, out, prog));
    }
    // Missing and mis-shaped tensors are listed; a stage beyond 7 is refused.
    let mut bad = all.clone();
    bad.remove("blocks.9.depthwise.bias");
    bad.get_mut("blocks.2.project.weight").unwrap().shape = vec![24, 143];
    let e = EffNetWeights::new(EffNetConfig::lite0(64, 3), &bad, "lite0.safetensors")
        .unwrap_err()
        .to_string();
    assert!(
        e.contains("lite0.safetensors")
            && e.contains("missing (1): blocks.9.depthwise.bias [672]")
            && e.contains("blocks.2.project.weight: [24, 143], expected [24, 144]"),
        "{e}"
    );
    let e = EffNetWeights::new(EffNetConfig::lite0(64, 8), &all, "x")
        .unwrap_err()
        .to_string();
    assert!(e.contains("stage 8"), "{e}");
    finish(ctx);
}
