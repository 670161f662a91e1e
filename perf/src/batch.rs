//! `sago-bench batch`: scenes per hour of `sago-fit --batch` on standard scenes (60 views of
//! 128×128 from the generator, a fixed iteration count), through the real batch path (scene
//! stream, one context, outputs, manifest, reports), and the process's resident memory after
//! every scene: peak (`VmHWM`) and current (`VmRSS`), which must stay flat over the batch.
//!
//! `--distinct` scenes are generated once; the split holds `--scenes` hard links to them, so
//! long batches need no long generation (every scene is still opened, verified, converted,
//! uploaded, fitted and written on its own).

use std::path::PathBuf;
use std::sync::atomic::AtomicBool;
use std::time::Instant;

use sago_tools::batch::{rss_kib, run_batch, BatchOptions, Output, Shard};
use sago_tools::fit::{FitConfig, Identity};
use serde_json::json;

type Res<T> = Result<T, Box<dyn std::error::Error>>;

pub struct Args {
    pub scenes: usize,
    pub distinct: usize,
    pub iterations: u32,
    pub views: u32,
    pub res: u32,
    pub points: u32,
    pub concurrent: usize,
    pub identity: Identity,
    pub keep: Option<PathBuf>,
    pub json: bool,
}

/// Least-squares slope of `y` against its index.
fn slope(y: &[f64]) -> f64 {
    let n = y.len() as f64;
    if y.len() < 2 {
        return 0.0;
    }
    let mx = (n - 1.0) / 2.0;
    let my = y.iter().sum::<f64>() / n;
    let (mut sxy, mut sxx) = (0.0, 0.0);
    for (i, v) in y.iter().enumerate() {
        let dx = i as f64 - mx;
        sxy += dx * (v - my);
        sxx += dx * dx;
    }
    sxy / sxx
}

pub fn run(a: &Args) -> Res<()> {
    if a.scenes == 0 || a.distinct == 0 || a.concurrent == 0 {
        return Err("--scenes, --distinct and --concurrent must be at least 1".into());
    }
    let root = std::env::temp_dir().join(format!("sago-bench-batch-{}", std::process::id()));
    let split = root.join("split");
    std::fs::create_dir_all(&split)?;
    let cfg = sago_datasets::synth::SynthConfig {
        views: a.views,
        width: a.res,
        height: a.res,
        points: a.points,
        ..Default::default()
    };
    let tg = Instant::now();
    let distinct = a.distinct.min(a.scenes);
    for d in 0..distinct {
        let scene = sago_datasets::synth::generate_scene(1000 + d as u64, &cfg);
        sago_datasets::write_scene(&root.join(format!("distinct_{d:03}.sago")), &scene)?;
    }
    for k in 0..a.scenes {
        std::fs::hard_link(
            root.join(format!("distinct_{:03}.sago", k % distinct)),
            split.join(format!("scene_{k:04}.sago")),
        )?;
    }
    let gen_s = tg.elapsed().as_secs_f64();
    let out = a.keep.clone().unwrap_or_else(|| root.join("run"));
    let opts = BatchOptions {
        split_dir: split,
        out: out.clone(),
        cfg: FitConfig {
            iterations: a.iterations,
            identity: a.identity,
            ..FitConfig::default()
        },
        shard: Shard::ALL,
        concurrent: a.concurrent,
        output: Output::Quiet,
        keep_checkpoints: false,
        plots: true,
    };
    let ctx = sago_engine::Context::new()?;
    let rss0 = rss_kib().unwrap_or((0, 0));
    let t0 = Instant::now();
    let mut samples: Vec<(f64, u64, u64, f64)> = vec![];
    let never = AtomicBool::new(false);
    let summary = run_batch(&ctx, &opts, &never, &mut |o| {
        let (hwm, rss) = rss_kib().unwrap_or((0, 0));
        let wall = t0.elapsed().as_secs_f64();
        samples.push((wall, hwm, rss, o.seconds.unwrap_or(f64::NAN)));
        if a.json {
            println!(
                "{}",
                json!({"bench": "batch.scene", "index": samples.len() - 1, "scene": o.scene,
                       "status": o.status, "fit_s": o.seconds, "wall_s": wall,
                       "vm_hwm_kib": hwm, "vm_rss_kib": rss, "psnr": o.psnr})
            );
        } else if samples.len() == 1
            || samples.len().is_multiple_of(10)
            || samples.len() == a.scenes
        {
            println!(
                "  scene {:>4}: {:>6.1} s wall, fit {:>5.2} s, VmHWM {:>7} KiB, VmRSS {:>7} KiB",
                samples.len(),
                wall,
                o.seconds.unwrap_or(f64::NAN),
                hwm,
                rss
            );
        }
    })?;
    let wall = t0.elapsed().as_secs_f64();
    let device = ctx.info().name.clone();
    ctx.close()?;
    let rss: Vec<f64> = samples.iter().map(|s| s.2 as f64).collect();
    let hwm: Vec<u64> = samples.iter().map(|s| s.1).collect();
    let half = &rss[rss.len() / 2..];
    let after = |i: usize| hwm.get(i).copied();
    let fit_s: Vec<f64> = samples
        .iter()
        .map(|s| s.3)
        .filter(|x| x.is_finite())
        .collect();
    let threads = std::thread::available_parallelism().map_or(0, |n| n.get());
    let line = json!({
        "bench": "batch",
        "scenes": a.scenes,
        "distinct_scenes": distinct,
        "views": a.views,
        "resolution": a.res,
        "points": a.points,
        "iterations": a.iterations,
        "identity": a.identity,
        "concurrent": a.concurrent,
        "fitted": summary.fitted,
        "failed": summary.failed.len(),
        "wall_s": wall,
        "scenes_per_hour": summary.fitted as f64 / wall * 3600.0,
        "fit_s_mean": fit_s.iter().sum::<f64>() / fit_s.len().max(1) as f64,
        "generation_s": gen_s,
        "vm_hwm_kib": {"before": rss0.0, "after_1": after(0), "after_10": after(9),
                       "after_half": after(hwm.len() / 2), "last": hwm.last()},
        "vm_rss_kib": {"before": rss0.1, "min": rss.iter().copied().fold(f64::INFINITY, f64::min),
                       "max": rss.iter().copied().fold(0.0, f64::max), "last": rss.last()},
        "vm_rss_slope_kib_per_scene_second_half": slope(half),
        "device": device,
        "host_threads": threads,
    });
    if a.json {
        println!("{line}");
    } else {
        println!(
            "batch: {} scenes ({} distinct) of {} views {}x{}, {} points, {} iterations, {:?} identity, concurrent {} on {device} ({threads} host threads)",
            a.scenes, distinct, a.views, a.res, a.res, a.points, a.iterations, a.identity, a.concurrent
        );
        println!(
            "  {} fitted, {} failed in {:.1} s: {:.1} scenes/hour (mean fit {:.2} s per scene)",
            summary.fitted,
            summary.failed.len(),
            wall,
            line["scenes_per_hour"].as_f64().unwrap_or(0.0),
            line["fit_s_mean"].as_f64().unwrap_or(0.0)
        );
        println!(
            "  VmHWM KiB: before {}, after scene 1 {:?}, 10 {:?}, half {:?}, last {:?}; VmRSS slope over the second half {:.1} KiB/scene",
            rss0.0,
            after(0),
            after(9),
            after(hwm.len() / 2),
            hwm.last(),
            slope(half)
        );
    }
    if a.keep.is_none() {
        std::fs::remove_dir_all(&root).ok();
    }
    Ok(())
}
