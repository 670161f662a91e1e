//! `sago-bench gold-label`: views labelled per second by GOLD inference (one recorded
//! forward program reused per view, image upload and mask read-back included) with random
//! weights generated in memory, and the device time per kernel split into the ViT backbone
//! and the GOLD model. Presets: `patch` (the official sizes with the `patch` backbone),
//! `dino` (DINO ViT-B/8 at 224 + GOLD with 768 features: 784 × 768 targets, the 602 112 ×
//! 512 background layer) and `tiny-vit` (the test's tiny ViT configuration).

use std::time::Instant;

use sago_engine::gold::vit::VitConfig;
use sago_engine::gold::{Backbone, GoldConfig, GoldModel};
use sago_engine::nn::DType;
use sago_engine::{Context, PerfCounters};
use sago_tools::gold::{random_model, random_vit, Runner};
use serde_json::json;

type Res<T> = Result<T, Box<dyn std::error::Error>>;

pub fn preset(name: &str) -> Res<GoldConfig> {
    let c = match name {
        "patch" => GoldConfig {
            num_cls: 10,
            ..GoldConfig::default()
        },
        "dino" => GoldConfig {
            backbone: Backbone::DinoVitb8,
            num_cls: 10,
            feat: 768,
            ..GoldConfig::default()
        },
        "tiny-vit" => GoldConfig {
            backbone: Backbone::DinoVitb8,
            num_slots: 3,
            num_cls: 4,
            int_size: 5,
            ext_size: 3,
            bck_size: 2,
            mlp_hidden: 9,
            feat: 32,
            decoder_hidden: vec![7, 5],
            vit: VitConfig {
                image_size: 32,
                hidden: 32,
                layers: 2,
                heads: 2,
                mlp: 48,
                ..VitConfig::default()
            },
            ..GoldConfig::default()
        },
        other => return Err(format!("unknown preset `{other}` (patch, dino, tiny-vit)").into()),
    };
    c.check()?;
    Ok(c)
}

/// Per-label counters folded into kernel × part (ViT or GOLD).
fn by_kernel(p: &PerfCounters) -> PerfCounters {
    p.grouped(|label| {
        let kernel = label.split(' ').next().unwrap_or(label);
        let part = if label.contains("vit.") {
            "vit"
        } else {
            "gold"
        };
        format!("{kernel} ({part})")
    })
}

fn part_ms(p: &PerfCounters, vit: bool) -> f64 {
    p.kernels
        .iter()
        .filter(|(l, _)| l.contains("vit.") == vit)
        .map(|(_, c)| c.total_ns)
        // A fold from +0: an empty f64 `sum` is −0, printed "-0.0" for the patch backbone.
        .fold(0.0, |a, b| a + b)
        / 1e6
}

pub fn run(
    preset_name: &str,
    config: Option<&std::path::Path>,
    views: u32,
    labels: bool,
    as_json: bool,
) -> Res<()> {
    let (cfg, preset_name) = crate::gold_config(config, preset_name, preset)?;
    let preset_name = preset_name.as_str();
    let (w, h) = (128u32, 128u32);
    let t0 = Instant::now();
    let gw = random_model(cfg.clone(), 1)?;
    let vw = match cfg.backbone {
        Backbone::DinoVitb8 => Some(random_vit(&cfg.vit, 2)?),
        Backbone::Patch | Backbone::Cached => None,
    };
    let params = gw.tensors.values().map(|t| t.data.len()).sum::<usize>()
        + vw.as_ref()
            .map_or(0, |v| v.tensors.values().map(|t| t.data.len()).sum());
    let gen_s = t0.elapsed().as_secs_f64();
    let ctx = Context::new()?;
    let device = ctx.info().name.clone();
    let t1 = Instant::now();
    let model = GoldModel::upload_with_vit(
        &ctx,
        &gw,
        vw.as_ref(),
        DType::F32,
        ctx.info().max_storage_buffer_range,
    )?;
    drop((gw, vw));
    let upload_s = t1.elapsed().as_secs_f64();
    let chunks = model
        .bck
        .as_ref()
        .map_or((0, 0), |b| (b.enc[0].chunks.len(), b.dec[1].chunks.len()));
    let t2 = Instant::now();
    let runner = Runner::new(&ctx, &model, None, &sago_tools::gold::MaskRules::OFF, w, h)?;
    let build_s = t2.elapsed().as_secs_f64();
    let mut rng = 0x2545_f491_4f6c_dd1du64;
    let rgb: Vec<u8> = (0..3 * w * h)
        .map(|_| {
            rng ^= rng << 13;
            rng ^= rng >> 7;
            rng ^= rng << 17;
            (rng >> 56) as u8
        })
        .collect();
    // A model whose slot input is the cached features reads random ones of their shape.
    let features: Option<Vec<f32>> = model.config.reads_features().then(|| {
        let n = model.config.patches().unwrap_or(0) * model.config.feat;
        (0..n)
            .map(|_| {
                rng ^= rng << 13;
                rng ^= rng >> 7;
                rng ^= rng << 17;
                (rng >> 40) as f32 / (1u64 << 24) as f32 - 0.5
            })
            .collect()
    });
    let mut times = vec![];
    let mut codes = vec![];
    for _ in 0..views.max(1) {
        let t = Instant::now();
        codes = match &features {
            Some(x) => runner.run_features(&ctx, &rgb, x)?.codes,
            None => runner.run(&ctx, &rgb)?.codes,
        };
        times.push(t.elapsed().as_secs_f64());
    }
    let perf = ctx.perf();
    drop((runner, model));
    ctx.close()?;
    let n = times.len() as f64;
    let total: f64 = times.iter().sum();
    let vps = n / total.max(1e-9);
    let (vit_ms, gold_ms) = (part_ms(&perf, true) / n, part_ms(&perf, false) / n);
    let grouped = by_kernel(&perf);
    if as_json {
        println!(
            "{}",
            json!({"preset": preset_name, "device": device, "parameters": params,
                "view": [w, h], "views": times.len(), "seconds_per_view": times,
                "views_per_second": vps, "generate_s": gen_s, "upload_s": upload_s,
                "build_s": build_s, "device_ms_per_view": {"vit": vit_ms, "gold": gold_ms},
                "background_blocks": {"enc_bck.0": chunks.0, "decoder_bck.2": chunks.1},
                "codes": codes, "kernels": grouped.json()})
        );
    } else {
        println!(
            "gold-label `{preset_name}` ({params} parameters, {w}×{h} views) on {device}: {} view(s) in {total:.2} s = {vps:.3} views/s; device time per view: ViT {vit_ms:.1} ms, GOLD {gold_ms:.1} ms; random weights {gen_s:.1} s, upload {upload_s:.1} s, recording {build_s:.1} s; background layers in {} and {} blocks",
            times.len(),
            chunks.0,
            chunks.1
        );
        print!("{}", grouped.table());
        if labels {
            print!("{}", perf.table());
        }
    }
    Ok(())
}
