//! `sago-bench fit`: iterations per second of `sago-fit` on the standard scene (60 views of
//! 128×128, ~30k Gaussians from the generator's initial points, D = 122), for the `full`
//! and `span` identity parameterisations, with the per-kernel breakdown of the perf
//! counters over the training iterations (the final evaluation renders left out) and the
//! training-view quality reached at the end.

use sago_tools::fit::{fit, fit_with_stats, FitConfig, FitScene, Identity};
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

/// What a scaling cell fits: colour only, or colour with span / full identity.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Mode {
    Colour,
    Span,
    Full,
}

impl Mode {
    pub fn parse(s: &str) -> Result<Vec<Mode>, String> {
        s.split(',')
            .map(str::trim)
            .filter(|p| !p.is_empty())
            .map(|p| match p {
                "colour" | "color" => Ok(Mode::Colour),
                "span" => Ok(Mode::Span),
                "full" => Ok(Mode::Full),
                _ => Err(format!("mode `{p}`: expected colour, span or full")),
            })
            .collect()
    }

    fn name(self) -> &'static str {
        match self {
            Mode::Colour => "colour",
            Mode::Span => "span",
            Mode::Full => "full",
        }
    }
}

/// The scaling grid and how each cell is measured.
pub struct Scaling {
    pub res: Vec<u32>,
    pub gaussians: Vec<usize>,
    pub modes: Vec<Mode>,
    pub views: u32,
    /// Iterations timed per cell, after the warm-up.
    pub measure: u32,
    pub plot: Option<std::path::PathBuf>,
    pub sets: Vec<String>,
    pub json: bool,
}

/// `sago-bench fit --scaling`: iterations per second over resolution × Gaussian count ×
/// identity mode on the standard scene's layout, each cell a fixed count of random
/// Gaussians (densification off, SH degree 3 from the fourth iteration). The first
/// views + 3 iterations build every view's program at the final SH degree and are not
/// timed; the next `measure` are, by wall clock per iteration. Per-kernel shares are the
/// perf counters over the whole cell.
pub fn scaling(o: &Scaling) -> Res<()> {
    let ctx = sago_engine::Context::new()?;
    let dir = std::env::temp_dir().join(format!("sago-bench-scaling-{}", std::process::id()));
    std::fs::create_dir_all(&dir)?;
    let warm = o.views + 3;
    let mut series: Vec<(String, Vec<(f64, f64)>)> = o
        .modes
        .iter()
        .map(|m| (m.name().to_string(), vec![]))
        .collect();
    if !o.json {
        println!(
            "fit scaling on {}: {} views per scene, {warm} warm-up + {} timed iterations per cell",
            ctx.info().name,
            o.views,
            o.measure
        );
        println!(
            "{:>5} {:>8} {:>7} {:>9} {:>9}  top kernels (share of device time)",
            "px", "gaussians", "mode", "it/s", "ms/it"
        );
    }
    for &res in &o.res {
        let cfg = sago_datasets::synth::SynthConfig {
            views: o.views,
            width: res,
            height: res,
            ..sago_datasets::synth::SynthConfig::standard()
        };
        let scene = sago_datasets::synth::generate_scene(sago_datasets::synth::STANDARD_SEED, &cfg);
        let path = dir.join(format!("scene{res}.sago"));
        sago_datasets::write_scene(&path, &scene)?;
        let file = sago_datasets::SceneFile::open(&path)?;
        let fs = FitScene::from_file(&file, "standard")?;
        for &n in &o.gaussians {
            for (mi, &mode) in o.modes.iter().enumerate() {
                let base = FitConfig {
                    iterations: warm + o.measure,
                    supervision: if mode == Mode::Colour {
                        sago_tools::fit::Supervision::None
                    } else {
                        sago_tools::fit::Supervision::Oracle
                    },
                    identity: if mode == Mode::Full {
                        Identity::Full
                    } else {
                        Identity::Span
                    },
                    init_points: false,
                    random_init_points: n,
                    densify_interval: 0,
                    sh_degree_interval: 1,
                    checkpoint_interval: 0,
                    ..FitConfig::default()
                };
                let fc = base.with_overrides(&o.sets)?;
                ctx.reset_perf();
                let never = std::sync::atomic::AtomicBool::new(false);
                let mut timed = 0.0f64;
                let mut isects = 0u64;
                let s = fit_with_stats(&ctx, &fs, &fc, &dir.join("run"), None, &never, |st| {
                    if st.iteration > warm {
                        timed += st.seconds;
                        isects += st.intersections as u64;
                    }
                })?;
                let its = timed.max(1e-9);
                let ips = o.measure as f64 / its;
                let perf = &s.train_perf;
                let total: f64 = perf
                    .rows()
                    .iter()
                    .map(|r| r.total_ms)
                    .sum::<f64>()
                    .max(1e-9);
                let shares: Vec<(String, f64)> = perf
                    .rows()
                    .into_iter()
                    .map(|r| (r.kernel.clone(), r.total_ms / total))
                    .collect();
                let pixels = res as f64 * res as f64;
                series[mi].1.push((pixels * n as f64, ips));
                if o.json {
                    println!(
                        "{}",
                        json!({
                            "bench": "fit-scaling",
                            "resolution": res,
                            "gaussians": n,
                            "mode": mode.name(),
                            "views": o.views,
                            "iterations_timed": o.measure,
                            "iters_per_s": ips,
                            "ms_per_iteration": 1e3 / ips,
                            "intersections_per_view": isects as f64 / o.measure.max(1) as f64,
                            "device": ctx.info().name,
                            "overrides": o.sets,
                            "kernel_share": shares
                                .iter()
                                .map(|(k, v)| (k.clone(), json!(v)))
                                .collect::<serde_json::Map<String, serde_json::Value>>(),
                        })
                    );
                } else {
                    let top: Vec<String> = shares
                        .iter()
                        .take(4)
                        .map(|(k, v)| format!("{k} {:.0}%", 100.0 * v))
                        .collect();
                    println!(
                        "{res:>5} {n:>8} {:>7} {ips:>9.3} {:>9.1}  {}",
                        mode.name(),
                        1e3 / ips,
                        top.join(", ")
                    );
                }
            }
        }
    }
    ctx.close()?;
    std::fs::remove_dir_all(&dir).ok();
    if let Some(p) = &o.plot {
        let refs: Vec<(&str, &[(f64, f64)])> =
            series.iter().map(|(n, v)| (n.as_str(), &v[..])).collect();
        sago_tools::report::plot_scaling(p, &refs)?;
        if !o.json {
            println!("plot: {}", p.display());
        }
    }
    Ok(())
}
