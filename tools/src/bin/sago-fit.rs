//! sago-fit: fits one scene container's Gaussians with identity features on the device, or
//! with `--demo` a small synthetic scene (generated once and cached), and writes the run:
//! `point_cloud.ply`, `codebook.npy`, `config.toml` (the effective configuration),
//! `checkpoint.sagockpt` (what `--resume` continues; also written on Ctrl-C), `run.json`, `renders/rgb_*.png` and
//! `renders/id_*.png`. `--batch SPLIT_DIR` fits every scene of a split into one run folder,
//! resumably, sharded with `--shard I/N` or as a Slurm job array (`--emit-slurm`); see
//! `sago_tools::batch`.

use std::path::{Path, PathBuf};
use std::process::ExitCode;

use clap::Parser;
use sago_tools::fit::{fit_with_stats, FitConfig, FitScene, Identity, MEASURE_EVERY_S};

#[derive(Parser)]
#[command(
    name = "sago-fit",
    about = "Fit a scene's Gaussians with global-codebook identity features"
)]
#[command(
    after_help = "Examples:\n  sago-fit --demo\n  sago-fit scene.sago --out runs/scene --iterations 7000 --supervision oracle\n  \
                        sago-fit scene.sago --out runs/span --identity span\n  \
                        sago-fit --batch data/synth/train --out runs/synth --iterations 3000\n  \
                        sago-fit --batch data/synth/train --out runs/synth --shard 2/8 --quiet\n  \
                        sago-fit --batch data/synth/train --out runs/synth --shards 8 --emit-slurm fit.sbatch --sbatch=--gres=gpu:1"
)]
struct Cli {
    /// The scene container (.sago). Not needed with --demo.
    scene: Option<PathBuf>,
    /// Output folder of the run.
    #[arg(long)]
    out: Option<PathBuf>,
    /// Iterations (default: 30000; 600 with --demo).
    #[arg(long)]
    iterations: Option<u32>,
    /// `oracle`: GT instance masks and class ids with a fixed random codebook (for testing the
    /// engine; labelled "oracle" in every output). `gold`: the scene's supervision section.
    /// `none`: colour only (scenes without masks, e.g. real photos).
    /// With --demo, `gold` first labels the demo scene with the bundled GOLD model.
    #[arg(long, default_value = "oracle")]
    supervision: String,
    /// Identity parameterisation: `full` (D channels, the paper's) or `span` (C channels).
    #[arg(long)]
    identity: Option<String>,
    /// Identity feature width D.
    #[arg(long)]
    feature_dim: Option<usize>,
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// TOML configuration: any subset of the fit settings (written back in full as
    /// RUN/config.toml); command-line options override it.
    #[arg(long)]
    config: Option<PathBuf>,
    /// Override one setting, KEY=VALUE in TOML (repeatable; after --config and the other
    /// options), e.g. `--set densify_until=3000 --set loss.ssim_weight=0.2`.
    #[arg(long = "set", value_name = "KEY=VALUE")]
    set: Vec<String>,
    /// Continue the fit in --out from its checkpoint (and its config.toml unless --config).
    #[arg(long)]
    resume: bool,
    /// Fit the cached small synthetic demo scene (generated on first use).
    #[arg(long)]
    demo: bool,
    /// Print run.json on stdout instead of progress (with --batch: JSON lines of progress,
    /// scene and summary events).
    #[arg(long)]
    json: bool,
    /// Fit every scene container (*.sago) of this split directory into --out (RUN/scenes/NAME/),
    /// resumably: a rerun skips finished scenes. Exit code 3 when some scenes failed.
    #[arg(long, value_name = "SPLIT_DIR")]
    batch: Option<PathBuf>,
    /// With --batch: fit only shard I of N (scene k of the sorted split belongs to shard k mod N).
    #[arg(long, value_name = "I/N")]
    shard: Option<sago_tools::batch::Shard>,
    /// With --batch: scenes fitted at the same time on the device.
    #[arg(long, default_value_t = 1)]
    concurrent: usize,
    /// With --batch: write an sbatch job-array script (one task per shard, --shards of them)
    /// instead of fitting.
    #[arg(long, value_name = "FILE")]
    emit_slurm: Option<PathBuf>,
    /// Number of shards (array tasks) of --emit-slurm.
    #[arg(long, default_value_t = 1)]
    shards: usize,
    /// An extra `#SBATCH` option of --emit-slurm (repeatable), e.g. --sbatch=--gres=gpu:1.
    #[arg(long, value_name = "OPTION")]
    sbatch: Vec<String>,
    /// With --batch: no progress bars, only failures and the summary.
    #[arg(long)]
    quiet: bool,
    /// With --batch: keep every scene's checkpoint (parameters and Adam moments).
    #[arg(long)]
    keep_checkpoints: bool,
    /// With --batch: skip the PNG plots.
    #[arg(long)]
    no_plots: bool,
}

fn main() -> ExitCode {
    let cli = Cli::parse();
    if let Some(split) = &cli.batch {
        return match batch_main(&cli, split) {
            Ok(code) => ExitCode::from(code),
            Err(e) => {
                eprintln!("sago-fit: {e}");
                ExitCode::FAILURE
            }
        };
    }
    match run(&cli) {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("sago-fit: {e}");
            ExitCode::FAILURE
        }
    }
}

/// The demo scene, generated once into the cache folder (64×64 like the bundled GOLD
/// model's training views).
fn demo_scene() -> Result<PathBuf, String> {
    let dir = sago_tools::cache_dir();
    let path = dir.join("demo_scene_v2.sago");
    if sago_datasets::SceneFile::open(&path).is_ok() {
        return Ok(path);
    }
    std::fs::create_dir_all(&dir).map_err(|e| format!("{}: {e}", dir.display()))?;
    let cfg = sago_datasets::synth::SynthConfig {
        views: 16,
        width: 64,
        height: 64,
        points: 3000,
        // Within the bundled GOLD model's training scenes (1-3 objects, 3 object slots).
        min_objects: 1,
        max_objects: 3,
        ..sago_datasets::synth::SynthConfig::default()
    };
    let scene = sago_datasets::synth::generate_scene(7, &cfg);
    sago_datasets::write_scene(&path, &scene).map_err(|e| e.to_string())?;
    Ok(path)
}

/// Writes the bundled GOLD model's supervision into the demo scene (once per model: a
/// scene already labelled by it is left alone).
fn label_with_bundled(scene: &Path) -> Result<(), String> {
    let m = sago_tools::gold::bundled_model()?;
    let (ctx, gm) = sago_tools::gold::on_device(&m, None)?;
    // A model that reads cached features gets them first (its backbone fetched if missing).
    sago_tools::gold::cache_model_features(
        &ctx,
        m.stats.as_ref(),
        &[scene.to_path_buf()],
        &mut |l| eprintln!("sago-fit: {l}"),
    )?;
    let mut runners = std::collections::BTreeMap::new();
    let done = sago_tools::gold::label_scene(
        &ctx,
        &gm,
        m.stats.as_ref(),
        &mut runners,
        &m.id,
        scene,
        || {},
    )?;
    if done != sago_tools::gold::Labelled::Unchanged {
        eprintln!(
            "labelled the demo scene with the bundled GOLD model {}",
            m.id
        );
    }
    drop((runners, gm));
    ctx.close().map_err(|e| e.to_string())
}

fn write_json(path: &Path, v: &serde_json::Value) -> Result<(), String> {
    let text = serde_json::to_string_pretty(v).map_err(|e| e.to_string())?;
    sago_tools::write_atomic(path, text.as_bytes()).map_err(|e| format!("{}: {e}", path.display()))
}

fn run(cli: &Cli) -> Result<(), String> {
    let scene_path = match (&cli.scene, cli.demo) {
        (Some(p), false) => p.clone(),
        (None, true) => demo_scene()?,
        (Some(_), true) => return Err("give either a scene or --demo, not both".into()),
        (None, false) => return Err("give a scene container (SCENE.sago) or --demo".into()),
    };
    let out = cli
        .out
        .clone()
        .unwrap_or_else(|| PathBuf::from(if cli.demo { "runs/demo" } else { "runs/fit" }));
    if cli.demo && cli.supervision == "gold" {
        label_with_bundled(&scene_path)?;
    }
    let file = sago_datasets::SceneFile::open(&scene_path).map_err(|e| e.to_string())?;
    let supervision = match cli.supervision.as_str() {
        "oracle" => sago_tools::fit::Supervision::Oracle,
        "none" => sago_tools::fit::Supervision::None,
        "gold" => {
            if file.supervision().is_none() {
                return Err(format!(
                    "{}: has no supervision section; write one with `sago-gold label`, or use --supervision oracle",
                    scene_path.display()
                ));
            }
            sago_tools::fit::Supervision::Gold
        }
        other => {
            return Err(format!(
                "--supervision must be `gold`, `oracle` or `none`, got `{other}`"
            ))
        }
    };
    let name = scene_path
        .file_stem()
        .map(|s| s.to_string_lossy().into_owned())
        .unwrap_or_default();
    let scene = FitScene::from_file(&file, &name)?;
    let mut cfg = match (&cli.config, cli.resume) {
        (Some(p), _) => FitConfig::from_toml_file(p)?,
        (None, true) => FitConfig::from_toml_file(&out.join("config.toml"))?,
        (None, false) => FitConfig::default(),
    };
    if cli.seed != 0 {
        cfg.seed = cli.seed;
    }
    cfg.supervision = supervision;
    if cli.demo && cli.config.is_none() && !cli.resume {
        // Small enough to finish in a few minutes on a CPU Vulkan device.
        cfg.iterations = 600;
        cfg.identity = Identity::Span;
        cfg.sh_degree_max = 1;
        cfg.sh_degree_interval = 300;
        // Densify over the first three quarters of the short run, capped for speed.
        cfg.densify_from = 100;
        cfg.densify_until = 450;
        cfg.opacity_reset_interval = 0;
        cfg.max_gaussians = 12_000;
    }
    if let Some(i) = cli.iterations {
        cfg.iterations = i;
    }
    if let Some(d) = cli.feature_dim {
        if d == 0 || d > sago_engine::raster::MAX_CHANNELS {
            return Err(format!(
                "--feature-dim must be in 1..={}, got {d}",
                sago_engine::raster::MAX_CHANNELS
            ));
        }
        cfg.feature_dim = d;
    }
    match cli.identity.as_deref() {
        None => {}
        Some("full") => cfg.identity = Identity::Full,
        Some("span") => cfg.identity = Identity::Span,
        Some(o) => return Err(format!("--identity must be `full` or `span`, got `{o}`")),
    }
    let cfg = cfg.with_overrides(&cli.set)?;
    std::fs::create_dir_all(&out).map_err(|e| format!("{}: {e}", out.display()))?;
    sago_tools::write_atomic(&out.join("config.toml"), cfg.to_toml().as_bytes())
        .map_err(|e| format!("{}: {e}", out.display()))?;
    let resume = if cli.resume {
        Some(sago_tools::fit::Checkpoint::read(
            &out.join(sago_tools::fit::CHECKPOINT_FILE),
        )?)
    } else {
        None
    };
    // Ctrl-C stops after the current iteration and writes a checkpoint.
    static STOP: std::sync::atomic::AtomicBool = std::sync::atomic::AtomicBool::new(false);
    let _ = ctrlc::set_handler(|| STOP.store(true, std::sync::atomic::Ordering::Relaxed));
    let ctx = sago_engine::Context::new().map_err(|e| e.to_string())?;
    let tty = std::io::IsTerminal::is_terminal(&std::io::stderr());
    let total = cfg.iterations;
    let bar = if cli.json {
        indicatif::ProgressBar::hidden()
    } else {
        indicatif::ProgressBar::new(cfg.iterations as u64)
    };
    let mut last_line = std::time::Instant::now();
    let summary = fit_with_stats(&ctx, &scene, &cfg, &out, resume.as_ref(), &STOP, |st| {
        let it = st.iteration;
        bar.set_position(it as u64);
        if st.measured {
            bar.set_message(format!("loss {:.4}, PSNR {:.2} dB", st.loss, st.psnr));
        }
        if cli.json {
            return;
        }
        if let Some(note) = st.slow_note() {
            bar.suspend(|| eprintln!("{note}"));
        }
        // Without a terminal the bar is hidden: a log line at most every
        // MEASURE_EVERY_S (each with a fresh loss), and at the end.
        let due = last_line.elapsed().as_secs_f64() >= MEASURE_EVERY_S;
        if !tty && st.measured && (due || it == total) {
            last_line = std::time::Instant::now();
            eprintln!(
                    "iteration {it}/{total}: loss {:.4}, PSNR {:.2} dB, {} Gaussians, {} intersections, {:.2} s/iteration",
                    st.loss, st.psnr, st.gaussians, st.intersections, st.seconds
                );
        }
    })?;
    bar.finish_and_clear();
    let device = ctx.info().name.clone();
    ctx.close().map_err(|e| e.to_string())?;
    let mut record = summary.run_record(&name, &scene_path, &cfg, &scene, &device);
    record["supervision_producer"] = serde_json::json!(match cfg.supervision {
        sago_tools::fit::Supervision::Gold => scene.gold.as_ref().map(|g| g.producer.clone()),
        _ => None,
    });
    record["resumed_from"] = serde_json::json!(resume.as_ref().map(|c| c.iteration));
    write_json(&out.join("run.json"), &record)?;
    if cli.json {
        println!("{record}");
    } else {
        let f = |v: Option<f64>| v.map(|x| format!("{x:.3}")).unwrap_or_else(|| "n/a".into());
        println!(
            "fitted {} ({} views, {} Gaussians, {} supervision) in {:.1} s ({:.1} it/s): PSNR {:.2} dB, SSIM {:.3}, FG-ARI {}, mIoU {}",
            name,
            scene.cameras.len(),
            summary.num_gaussians,
            format!("{:?}", cfg.supervision).to_lowercase(),
            summary.seconds,
            summary.iters_per_s,
            summary.psnr,
            summary.ssim,
            f(summary.fg_ari),
            f(summary.miou)
        );
        println!("outputs in {}", out.display());
    }
    Ok(())
}

/// `--batch`: every scene of a split (or a shard of it), or with --emit-slurm the job-array
/// script. Returns the exit code: 0, 3 when some scenes failed, 130 when interrupted.
fn batch_main(cli: &Cli, split: &Path) -> Result<u8, String> {
    use sago_tools::batch::{self, BatchOptions, Output, Shard};
    if cli.scene.is_some() || cli.demo || cli.resume {
        return Err("--batch fits a split directory: give no SCENE, --demo or --resume (a rerun resumes by itself)".into());
    }
    let out = cli
        .out
        .clone()
        .ok_or("--batch needs --out RUN (the run folder)")?;
    if cli.concurrent == 0 {
        return Err("--concurrent must be at least 1".into());
    }
    let mut cfg = match &cli.config {
        Some(p) => FitConfig::from_toml_file(p)?,
        None => FitConfig::default(),
    };
    if cli.seed != 0 {
        cfg.seed = cli.seed;
    }
    cfg.supervision = match cli.supervision.as_str() {
        "oracle" => sago_tools::fit::Supervision::Oracle,
        "none" => sago_tools::fit::Supervision::None,
        // Scenes without a supervision section fail one by one, naming the file.
        "gold" => sago_tools::fit::Supervision::Gold,
        other => {
            return Err(format!(
                "--supervision must be `gold`, `oracle` or `none`, got `{other}`"
            ))
        }
    };
    if let Some(i) = cli.iterations {
        cfg.iterations = i;
    }
    if let Some(d) = cli.feature_dim {
        if d == 0 || d > sago_engine::raster::MAX_CHANNELS {
            return Err(format!(
                "--feature-dim must be in 1..={}, got {d}",
                sago_engine::raster::MAX_CHANNELS
            ));
        }
        cfg.feature_dim = d;
    }
    match cli.identity.as_deref() {
        None => {}
        Some("full") => cfg.identity = Identity::Full,
        Some("span") => cfg.identity = Identity::Span,
        Some(o) => return Err(format!("--identity must be `full` or `span`, got `{o}`")),
    }
    let cfg = cfg.with_overrides(&cli.set)?;
    if let Some(script) = &cli.emit_slurm {
        if cli.shard.is_some() {
            return Err(
                "--emit-slurm writes every shard's task: give --shards N, not --shard".into(),
            );
        }
        if cli.shards == 0 {
            return Err("--shards must be at least 1".into());
        }
        let abs = |p: &Path| std::path::absolute(p).map_err(|e| format!("{}: {e}", p.display()));
        let exe = std::env::current_exe().map_err(|e| format!("this executable's path: {e}"))?;
        // The effective configuration travels as a file next to the run.
        std::fs::create_dir_all(&out).map_err(|e| format!("{}: {e}", out.display()))?;
        let cfg_path = abs(&out)?.join("batch-config.toml");
        sago_tools::write_atomic(&cfg_path, cfg.to_toml().as_bytes())
            .map_err(|e| format!("{}: {e}", cfg_path.display()))?;
        let mut args = vec![
            "--config".to_string(),
            cfg_path.display().to_string(),
            "--supervision".into(),
            cli.supervision.clone(),
            "--concurrent".into(),
            cli.concurrent.to_string(),
            "--quiet".into(),
        ];
        if cli.keep_checkpoints {
            args.push("--keep-checkpoints".into());
        }
        if cli.no_plots {
            args.push("--no-plots".into());
        }
        let text = batch::slurm_script(
            &exe,
            &abs(split)?,
            &abs(&out)?,
            cli.shards,
            &args,
            &cli.sbatch,
        );
        batch::write_slurm_script(script, &text, &out)?;
        println!(
            "wrote {} ({} array task(s)); submit with: sbatch {}",
            script.display(),
            cli.shards,
            script.display()
        );
        return Ok(0);
    }
    let output = if cli.json {
        Output::Json
    } else if cli.quiet {
        Output::Quiet
    } else {
        Output::Bars
    };
    let opts = BatchOptions {
        split_dir: split.to_path_buf(),
        out: out.clone(),
        cfg,
        shard: cli.shard.unwrap_or(Shard::ALL),
        concurrent: cli.concurrent,
        output,
        keep_checkpoints: cli.keep_checkpoints,
        plots: !cli.no_plots,
    };
    static STOP: std::sync::atomic::AtomicBool = std::sync::atomic::AtomicBool::new(false);
    let _ = ctrlc::set_handler(|| STOP.store(true, std::sync::atomic::Ordering::Relaxed));
    let ctx = sago_engine::Context::new().map_err(|e| e.to_string())?;
    let summary = batch::run_batch(&ctx, &opts, &STOP, &mut |_| {});
    let closed = ctx.close().map_err(|e| e.to_string());
    let summary = summary?;
    closed?;
    batch::print_summary(&summary, &out, output);
    Ok(if summary.interrupted {
        130
    } else if !summary.failed.is_empty() {
        3
    } else {
        0
    })
}
