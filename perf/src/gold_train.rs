//! `sago-bench gold-train`: GOLD training images per second (forward, loss, backward and the
//! optimiser step, recording included) on views of a generated scene, with the device time
//! per kernel split into forward, backward and optimiser. Presets: `tiny` (the CI test's
//! model, 32×32), `small` (64×64 input, hidden widths 128, decoder 3 × 256) and `gso` (the
//! official sizes: 128×128, 784 patches, decoder 3 × 1024).

use rand::{Rng, SeedableRng};
use std::time::Instant;

use sago_engine::gold::GoldConfig;
use sago_engine::{Context, PerfCounters};
use sago_tools::gold_train::{PooledView, TrainOptions, Trainer};
use serde_json::json;

type Res<T> = Result<T, Box<dyn std::error::Error>>;

pub fn preset(name: &str) -> Res<GoldConfig> {
    let c = match name {
        "tiny" => GoldConfig {
            num_cls: GoldConfig::default().num_cls,
            decoder_hidden: vec![16, 16],
            ..GoldConfig::tiny()
        },
        "small" => GoldConfig {
            image_size: 64,
            mlp_hidden: 128,
            cnn_hidden: 32,
            decoder_hidden: vec![256, 256, 256],
            ..GoldConfig::default()
        },
        "gso" => GoldConfig::default(),
        other => return Err(format!("unknown preset `{other}` (tiny, small, gso)").into()),
    };
    c.check()?;
    Ok(c)
}

/// The phase a dispatch label belongs to.
fn phase(label: &str) -> &'static str {
    if label.starts_with("adam") || label.starts_with("nn_clip") {
        "opt"
    } else if label.contains("gold.d.")
        || label.contains("_bwd")
        || label.starts_with("nn_kl")
        || label.starts_with("nn_col2im")
        || label.starts_with("nn_axpy")
        || label.ends_with(".dA")
        || label.ends_with(".dB")
        || label.ends_with(".dbias")
        || label.ends_with(".dpre")
    {
        "bwd"
    } else {
        "fwd"
    }
}

/// Per-label counters folded into kernel × phase.
fn by_kernel(p: &PerfCounters) -> PerfCounters {
    p.grouped(|label| {
        let kernel = label.split(' ').next().unwrap_or(label);
        format!("{kernel} ({})", phase(label))
    })
}

pub fn run(
    preset_name: &str,
    config: Option<&std::path::Path>,
    options: Option<&std::path::Path>,
    steps: u32,
    batch: u32,
    labels: bool,
    as_json: bool,
) -> Res<()> {
    let (cfg, preset_name) = crate::gold_config(config, preset_name, preset)?;
    let preset_name = preset_name.as_str();
    let s = cfg.image_size as u32;
    let scene = sago_datasets::synth::generate_scene(
        11,
        &sago_datasets::synth::SynthConfig {
            views: batch.max(1),
            width: s,
            height: s,
            supersample: 1,
            points: 100,
            ..Default::default()
        },
    );
    let views: Vec<PooledView> = scene
        .images
        .chunks_exact((3 * s * s) as usize)
        .map(|rgb| PooledView::from_rgb(rgb, s as usize, s as usize))
        .collect();
    // Backbone `cached` reads each view's features from the scene; the cost of a step does
    // not depend on their values, so random ones of the model's grid and width stand in.
    let views = if cfg.backbone == sago_engine::gold::Backbone::Cached {
        let n = cfg.patches()? * cfg.feat;
        let mut r = rand_pcg::Pcg64::seed_from_u64(12);
        views
            .into_iter()
            .map(|mut v| {
                v.target = Some((0..n).map(|_| r.gen_range(-1.0f32..1.0)).collect());
                v
            })
            .collect()
    } else {
        views
    };
    let ctx = Context::new()?;
    // The device and its driver (a lavapipe's speed depends on its Mesa release).
    let device = format!("{} ({})", ctx.info().name, ctx.info().driver);
    // The device's FMA ceiling, measured in this run before and after the steps (the
    // better of the two: on a shared machine one may land in a slow moment, which
    // would flatter the GEMMs' share of it).
    let fma_before = crate::raster::device_fma(&ctx)?;
    let base: TrainOptions = match options {
        Some(p) => {
            let text = std::fs::read_to_string(p).map_err(|e| format!("{}: {e}", p.display()))?;
            serde_json::from_str(&text).map_err(|e| format!("{}: {e}", p.display()))?
        }
        None => TrainOptions::default(),
    };
    let opts = TrainOptions {
        steps: steps + 1,
        batch,
        ..base
    };
    let (images, secs, first, last, perf, recordings, step_bytes, lockstep) = {
        let mut t = Trainer::new(&ctx, cfg.clone(), opts)?;
        // One step to create the pipelines, then the timed steps.
        let r0 = t.step(&views)?;
        ctx.reset_perf();
        let start = Instant::now();
        let mut last = r0.loss;
        for _ in 0..steps {
            last = t.step(&views)?.loss;
        }
        let secs = start.elapsed().as_secs_f64();
        (
            steps as u64 * views.len() as u64,
            secs,
            r0.loss,
            last,
            ctx.perf(),
            t.stepper.recordings,
            t.stepper.recorded_bytes(),
            t.stepper.lockstep(),
        )
    };
    let fma_gflops = fma_before.max(crate::raster::device_fma(&ctx)?);
    ctx.close()?;
    let grouped = by_kernel(&perf);
    let device_ms = perf.total_ns() / 1e6;
    let ips = images as f64 / secs.max(1e-9);
    let params = cfg
        .expected_tensors()?
        .iter()
        .map(|(_, s)| s.iter().product::<usize>())
        .sum::<usize>();
    // The GEMMs' rate over their own device time (items are FLOPs), against the ceiling.
    let (gemm_flops, gemm_ns) = perf
        .kernels
        .iter()
        .filter(|(label, _)| label.starts_with("nn_gemm"))
        .fold((0.0, 0.0), |(f, t), (_, c)| {
            (f + c.items as f64, t + c.total_ns)
        });
    let gemm_gflops = gemm_flops / gemm_ns.max(1.0);
    let gemm_share = gemm_ns / perf.total_ns().max(1.0);
    // Dispatches per step: on lavapipe each costs a fixed ~0.1 ms beside its work
    // (`sago-bench dispatch`).
    let per_step = perf.kernels.values().map(|c| c.calls).sum::<u64>() / steps.max(1) as u64;
    // The background slot's share: every dispatch whose label names it (`bck`: its
    // encoder, posterior, decoder and mixture, and slot 0's copies and sums).
    let bck_ns: f64 = perf
        .kernels
        .iter()
        .filter(|(label, _)| label.contains("bck"))
        .map(|(_, c)| c.total_ns)
        .sum();
    let bck_share = bck_ns / perf.total_ns().max(1.0);
    if !(last.is_finite() && first.is_finite()) {
        return Err(format!("non-finite loss: {first} → {last}").into());
    }
    if as_json {
        println!(
            "{}",
            json!({"preset": preset_name, "device": device, "image_size": cfg.image_size, "parameters": params,
                "batch": views.len(), "steps": steps, "images": images, "seconds": secs,
                "images_per_second": ips, "device_ms": device_ms,
                "device_ms_per_image": device_ms / images.max(1) as f64,
                "loss_first": first, "loss_last": last, "fma_gflops": fma_gflops,
                "gemm_gflops": gemm_gflops, "gemm_of_fma": gemm_gflops / fma_gflops,
                "gemm_share_of_device_time": gemm_share, "recordings": recordings,
                "dispatches_per_step": per_step, "lockstep": lockstep,
                "background_share_of_device_time": bck_share,
                "step_program_bytes": step_bytes, "kernels": grouped.json()})
        );
    } else {
        println!(
            "gold-train `{preset_name}` ({}×{} input, {params} parameters) on {}: {steps} steps × {} images in {secs:.2} s = {ips:.2} images/s; device time {:.1} ms/image (loss {first:.3} → {last:.3})",
            cfg.image_size,
            cfg.image_size,
            device,
            views.len(),
            device_ms / images.max(1) as f64
        );
        println!(
            "GEMMs {:.1}% of device time at {gemm_gflops:.1} GFLOP/s = {:.1}% of the FMA ceiling ({fma_gflops:.1} GFLOP/s, this run); step recorded {recordings}× for {} steps ({}), {per_step} dispatches each, its program {:.1} MB",
            100.0 * gemm_share,
            100.0 * gemm_gflops / fma_gflops,
            steps + 1,
            if lockstep { "images in lockstep" } else { "image by image" },
            step_bytes as f64 / 1e6
        );
        println!(
            "background slot {:.1}% of device time ({})",
            100.0 * bck_share,
            if cfg.background {
                "on"
            } else {
                "off: slot 0's zero query and null output"
            }
        );
        print!("{}", grouped.table());
        if labels {
            print!("{}", perf.table());
        }
    }
    Ok(())
}
