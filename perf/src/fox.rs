//! `sago-bench fit-fox`: the real-photo fit of the fit issue. The fox capture (shared
//! reference data) imported at ≤ `max_size` px, colour only from random points, with
//! densification on the SPEC §4 schedule scaled to the run length (to 2/3 of it); reports
//! the training-view PSNR (target ≥ 22 dB after 3 000 iterations), the speed and the
//! Gaussian count.

use sago_tools::fit::{fit, FitConfig, FitScene, Supervision};
use serde_json::json;

type Res<T> = Result<T, Box<dyn std::error::Error>>;

/// The fit issue's real-photo target.
const PSNR_TARGET: f64 = 22.0;

pub fn run(
    data: &std::path::Path,
    max_size: u32,
    iterations: u32,
    sets: &[String],
    as_json: bool,
) -> Res<()> {
    if !data.join("transforms.json").is_file() {
        return Err(format!(
            "{}: no transforms.json (give the fox capture with --data)",
            data.display()
        )
        .into());
    }
    let opts = sago_datasets::import::ImportOptions {
        max_size: Some(max_size),
        skip_missing: true,
        threads: 0,
    };
    let (scene, report) = sago_datasets::import::nerf::import(data, &opts)?;
    let dir = std::env::temp_dir().join(format!("sago-bench-fox-{}", std::process::id()));
    std::fs::create_dir_all(&dir)?;
    let path = dir.join("fox.sago");
    sago_datasets::write_scene(&path, &scene)?;
    let file = sago_datasets::SceneFile::open(&path)?;
    let fs = FitScene::from_file(&file, "fox")?;
    // The 30 000-iteration schedule of SPEC §4 scaled to the run: densify every 100 from
    // 1/10 to 2/3 of it, opacity reset every 1/3 (so once, at 1/3), SH degree every 1/10; at
    // most 100 000 Gaussians (densifying every 10 iterations, the interval scaled too, costs
    // more in reallocation than it gains on a short run). Densifying to 2/3 rather than
    // SPEC's 1/2 scored 23.13 dB against 22.79 dB at 3 000 iterations: a short run needs the
    // Gaussians earlier in its life than a long one.
    let scale = |x: u32| ((x as u64 * iterations as u64) / 30_000).max(1) as u32;
    let cfg = FitConfig {
        iterations,
        supervision: Supervision::None,
        random_init_points: 20_000,
        densify_from: scale(3000),
        densify_until: scale(20_000),
        densify_interval: 100,
        opacity_reset_interval: scale(10_000),
        prune_size_after: scale(10_000),
        sh_degree_interval: scale(3000),
        checkpoint_interval: 0,
        max_gaussians: 100_000,
        ..FitConfig::default()
    }
    .with_overrides(sets)?;
    let ctx = sago_engine::Context::new()?;
    let never = std::sync::atomic::AtomicBool::new(false);
    let s = fit(
        &ctx,
        &fs,
        &cfg,
        &dir.join("run"),
        None,
        &never,
        |it, loss| {
            if !as_json && it % 500 == 0 {
                eprintln!("iteration {it}: loss {loss:.4}");
            }
        },
    )?;
    let line = json!({
        "bench": "fit-fox",
        "views": report.frames_imported,
        "resolution": [fs.width, fs.height],
        "iterations": iterations,
        "psnr": s.psnr,
        "ssim": s.ssim,
        "psnr_target": PSNR_TARGET,
        "reached": s.psnr >= PSNR_TARGET,
        "seconds": s.seconds,
        "iters_per_s": s.iters_per_s,
        "initial_gaussians": s.initial_gaussians,
        "gaussians": s.num_gaussians,
        "densifications": s.densifications,
        "device": ctx.info().name,
        "overrides": sets,
    });
    if as_json {
        println!("{line}");
    } else {
        println!(
            "fox ({} views of {}×{}), {iterations} iterations on {}: PSNR {:.2} dB (target {PSNR_TARGET}), SSIM {:.3}, {:.1} s ({:.2} it/s), {} → {} Gaussians",
            report.frames_imported,
            fs.width,
            fs.height,
            ctx.info().name,
            s.psnr,
            s.ssim,
            s.seconds,
            s.iters_per_s,
            s.initial_gaussians,
            s.num_gaussians
        );
    }
    let _ = std::fs::remove_dir_all(&dir);
    ctx.close()?;
    Ok(())
}
