//! `sago-bench fit`: iterations per second of `sago-fit` on the standard scene (60 views of
//! 128×128, ~30k Gaussians from the generator's initial points, D = 122), for the `full`
//! and `span` identity parameterisations, with the per-kernel breakdown of the perf
//! counters over the training iterations (the final evaluation renders left out) and the
//! training-view quality reached at the end.

use sago_tools::fit::{fit, FitConfig, FitScene, Identity};
use serde_json::json;

type Res<T> = Result<T, Box<dyn std::error::Error>>;

/// Quality thresholds of the fit issue's time-to-quality figure.
const PSNR_TARGET: f64 = 28.0;
const FG_ARI_TARGET: f64 = 0.85;

pub fn run(
    iterations: u32,
    identities: &[Identity],
    views: u32,
    res: u32,
    sets: &[String],
    as_json: bool,
) -> Res<()> {
    let cfg = sago_datasets::synth::SynthConfig {
        views,
        width: res,
        height: res,
        ..sago_datasets::synth::SynthConfig::standard()
    };
    let scene = sago_datasets::synth::generate_scene(sago_datasets::synth::STANDARD_SEED, &cfg);
    let dir = std::env::temp_dir().join(format!("sago-bench-fit-{}", std::process::id()));
    std::fs::create_dir_all(&dir)?;
    let path = dir.join("scene.sago");
    sago_datasets::write_scene(&path, &scene)?;
    let file = sago_datasets::SceneFile::open(&path)?;
    let fs = FitScene::from_file(&file, "standard")?;
    let ctx = sago_engine::Context::new()?;
    for &identity in identities {
        let fc = FitConfig {
            iterations,
            identity,
            ..FitConfig::default()
        }
        .with_overrides(sets)?;
        ctx.reset_perf();
        let never = std::sync::atomic::AtomicBool::new(false);
        let s = fit(
            &ctx,
            &fs,
            &fc,
            &dir.join(format!("{identity:?}")),
            None,
            &never,
            |_, _| {},
        )?;
        // The training iterations alone: the final evaluation renders every view once.
        let perf = &s.train_perf;
        let reached = s.psnr >= PSNR_TARGET && s.fg_ari.is_some_and(|a| a >= FG_ARI_TARGET);
        let line = json!({
            "bench": "fit",
            "identity": identity,
            "views": views,
            "resolution": res,
            "iterations": iterations,
            "iters_per_s": s.iters_per_s,
            "seconds_to_quality": if reached { Some(s.seconds) } else { None },
            "psnr": s.psnr,
            "fg_ari": s.fg_ari,
            "gaussians": s.num_gaussians,
            "device": ctx.info().name,
            "overrides": sets,
            "kernels": perf
                .rows()
                .into_iter()
                .map(|r| (r.kernel.clone(), serde_json::to_value(&r).unwrap_or_default()))
                .collect::<serde_json::Map<String, serde_json::Value>>(),
        });
        if as_json {
            println!("{line}");
        } else {
            println!(
                "fit {identity:?}: {views} views {res}x{res}, {} Gaussians, {iterations} iterations: {:.2} it/s; PSNR {:.2} dB, FG-ARI {} {}",
                s.num_gaussians,
                s.iters_per_s,
                s.psnr,
                s.fg_ari.map(|a| format!("{a:.3}")).unwrap_or_else(|| "n/a".into()),
                if reached { "(quality reached)" } else { "(quality targets not reached in this run)" }
            );
            print!(
                "{}",
                perf.table()
                    .lines()
                    .take(14)
                    .map(|l| format!("    {l}\n"))
                    .collect::<String>()
            );
        }
    }
    ctx.close()?;
    std::fs::remove_dir_all(&dir).ok();
    Ok(())
}
