//! sago-fit: fits one scene container's Gaussians with identity features on the device, or
//! with `--demo` a small synthetic scene (generated once and cached), and writes the run:
//! `point_cloud.ply`, `codebook.npy`, `config.toml` (the effective configuration),
//! `checkpoint.sagockpt` (what `--resume` continues; also written on Ctrl-C), `run.json`, `renders/rgb_*.png` and
//! `renders/id_*.png`. `--demo --cross-scene` fits three demo scenes that share object
//! classes, one folder each, and adds `identity_sheet.png` and `cross_scene.json` (the
//! cross-scene identity of their codes). `--batch SPLIT_DIR` fits every scene of a split into one run folder,
//! resumably, sharded with `--shard I/N` or as a Slurm job array (`--emit-slurm`); see
//! `sago_tools::batch`.

use std::path::{Path, PathBuf};
use std::process::ExitCode;

use clap::Parser;
use sago_tools::fit::{
    fit_with_stats, Checkpoint, FitConfig, FitScene, FitSummary, Identity, Supervision,
    MEASURE_EVERY_S,
};

#[derive(Parser)]
#[command(
    name = "sago-fit",
    about = "Fit a scene's Gaussians with global-codebook identity features"
)]
#[command(
    after_help = "Examples:\n  sago-fit --demo\n  sago-fit --demo --supervision oracle\n  sago-fit --demo --cross-scene\n  sago-fit scene.sago --out runs/scene --iterations 7000 --supervision oracle\n  \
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
    /// Default: the `supervision` of --config (or, with --resume, of the run's
    /// config.toml), else `gold` with --demo and `oracle` without.
    #[arg(long = "supervision", value_name = "SUPERVISION")]
    supervision_arg: Option<String>,
    /// The supervision in effect ([`resolve_supervision`]).
    #[arg(skip)]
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
    /// With --demo: fit three demo scenes that share object classes (into --out, default
    /// runs/demo-cross, one folder per scene), then write identity_sheet.png (each scene's
    /// renders beside their identity code maps, one colour per code in every scene) and
    /// cross_scene.json with the cross-scene identity purity of the codes.
    #[arg(long)]
    cross_scene: bool,
    /// With --demo: the demo scenes' size as VIEWSxPIXELS (default 16x64), for tests.
    #[arg(long, value_name = "VIEWSxPIXELS", hide = true)]
    demo_size: Option<String>,
    /// Print run.json on stdout instead of progress (with --cross-scene: cross_scene.json;
    /// with --batch: JSON lines of progress, scene and summary events).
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
    let mut cli = Cli::parse();
    cli.supervision = match resolve_supervision(&cli) {
        Ok(s) => s,
        Err(e) => {
            eprintln!("sago-fit: {e}");
            return ExitCode::FAILURE;
        }
    };
    if let Some(split) = &cli.batch {
        return match batch_main(&cli, split) {
            Ok(code) => ExitCode::from(code),
            Err(e) => {
                eprintln!("sago-fit: {e}");
                ExitCode::FAILURE
            }
        };
    }
    let result = if cli.cross_scene {
        cross_scene_main(&cli)
    } else {
        run(&cli)
    };
    match result {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("sago-fit: {e}");
            ExitCode::FAILURE
        }
    }
}

/// `--supervision`, else the `supervision` of the --config file (or, with --resume, of the
/// run's own config.toml), else `oracle`: a file's setting holds unless the flag overrides it.
fn resolve_supervision(cli: &Cli) -> Result<String, String> {
    if let Some(s) = &cli.supervision_arg {
        return Ok(s.clone());
    }
    let out = single_out(cli);
    let file = match (&cli.config, cli.resume) {
        (Some(p), _) => Some(p.clone()),
        (None, true) => Some(out.join("config.toml")).filter(|p| p.exists()),
        (None, false) => None,
    };
    Ok(match file {
        Some(p) => FitConfig::from_toml_file(&p)?.supervision.name(),
        // The demo is the paper's pipeline: labels from the bundled GOLD model.
        None if cli.demo => Supervision::Gold.name(),
        None => Supervision::Oracle.name(),
    }
    .into())
}

/// The run folder of a single fit: --out, else runs/demo or runs/fit.
fn single_out(cli: &Cli) -> PathBuf {
    cli.out
        .clone()
        .unwrap_or_else(|| PathBuf::from(if cli.demo { "runs/demo" } else { "runs/fit" }))
}

/// The demo scenes' size: views of res×res pixels.
#[derive(Clone, Copy, PartialEq)]
struct DemoSize {
    views: u32,
    res: u32,
}

/// 128×128 like the bundled GOLD model's training views.
const DEMO_SIZE: DemoSize = DemoSize {
    views: 16,
    res: 128,
};

fn demo_size(cli: &Cli) -> Result<DemoSize, String> {
    let Some(text) = &cli.demo_size else {
        return Ok(DEMO_SIZE);
    };
    if !cli.demo {
        return Err("--demo-size sizes the demo scenes: use it with --demo".into());
    }
    let bad = || {
        format!("--demo-size must be VIEWSxPIXELS with 1-64 views of 16-256 pixels, e.g. 4x32; got `{text}`")
    };
    let (v, r) = text.split_once('x').ok_or_else(bad)?;
    let views: u32 = v.parse().map_err(|_| bad())?;
    let res: u32 = r.parse().map_err(|_| bad())?;
    if !(1..=64).contains(&views) || !(16..=256).contains(&res) {
        return Err(bad());
    }
    Ok(DemoSize { views, res })
}

/// A demo scene of `objects` (fewest, most) objects, generated once into the cache folder
/// under `stem` (with the size appended when it is not the default).
fn cached_scene(
    stem: &str,
    seed: u64,
    size: DemoSize,
    objects: (u32, u32),
) -> Result<PathBuf, String> {
    let dir = sago_tools::cache_dir();
    let file = if size == DEMO_SIZE {
        format!("{stem}.sago")
    } else {
        format!("{stem}_{}x{}.sago", size.views, size.res)
    };
    let path = dir.join(file);
    if sago_datasets::SceneFile::open(&path).is_ok() {
        return Ok(path);
    }
    std::fs::create_dir_all(&dir).map_err(|e| format!("{}: {e}", dir.display()))?;
    let cfg = sago_datasets::synth::SynthConfig {
        views: size.views,
        width: size.res,
        height: size.res,
        points: 3000,
        min_objects: objects.0,
        max_objects: objects.1,
        ..sago_datasets::synth::SynthConfig::default()
    };
    let scene = sago_datasets::synth::generate_scene(seed, &cfg);
    sago_datasets::write_scene(&path, &scene).map_err(|e| e.to_string())?;
    Ok(path)
}

/// The demo scene: 5-7 objects (the pipeline targets' scenes), within the bundled GOLD
/// model's training scenes (3-7 objects, 7 object slots).
fn demo_scene(size: DemoSize) -> Result<PathBuf, String> {
    cached_scene("demo_scene_v3", 7, size, (5, 7))
}

/// `--cross-scene`'s scenes: training scenes 2, 18 and 28 of the dataset that
/// `sago-gen --seed 0 --objects 1-3` generates (a scene's objects depend on its seed alone,
/// not on the views or size): {egg, mushroom, cone}, {mushroom, cone, ball} and
/// {ball, mushroom, dumbbell}, so each shares two classes with the second. No pill: the
/// oracle's code for it is the codebook row nearest zero, the code the unsupervised table
/// renders as, so a pill would vanish into the table in the code maps.
const CROSS_SCENES: [u32; 3] = [2, 18, 28];
const CROSS_DATASET_SEED: u64 = 0;

/// Writes the bundled GOLD model's supervision into the demo scenes (once per model: a
/// scene already labelled by it is left alone), their new kinds' codes shared through the
/// open codebook stored at `codebook` (read when present).
fn label_with_bundled(scenes: &[PathBuf], codebook: &Path) -> Result<(), String> {
    let m = sago_tools::gold::bundled_model()?;
    let (ctx, gm) = sago_tools::gold::on_device(&m, None)?;
    // A model that reads cached features gets them first (its backbone fetched if missing).
    sago_tools::gold::cache_model_features(&ctx, m.stats.as_ref(), scenes, &mut |l| {
        eprintln!("sago-fit: {l}")
    })?;
    // The demo's run folder is its own: a codebook another model left there (an earlier
    // version's demo) is replaced, not an error.
    let mut open = match sago_tools::gold::open_codebook(&ctx, &m, &gm, None, Some(codebook)) {
        Ok(o) => o,
        Err(e) => {
            eprintln!("sago-fit: {e}; the demo starts a fresh open codebook");
            sago_tools::gold::open_codebook(&ctx, &m, &gm, None, None)?.map(|o| {
                sago_tools::open_codes::OpenCodebook {
                    path: Some(codebook.to_path_buf()),
                    ..o
                }
            })
        }
    };
    let mut runners = std::collections::BTreeMap::new();
    for scene in scenes {
        let done = sago_tools::gold::label_scene(
            &ctx,
            &gm,
            m.stats.as_ref(),
            &sago_tools::gold::MaskRules::DEFAULT,
            open.as_mut(),
            &mut runners,
            &m.id,
            scene,
            || {},
        )?;
        if done != sago_tools::gold::Labelled::Unchanged {
            eprintln!(
                "labelled the demo scene {} with the bundled GOLD model {}",
                scene
                    .file_stem()
                    .map(|s| s.to_string_lossy())
                    .unwrap_or_default(),
                m.id
            );
        }
    }
    if let Some(o) = open.as_ref().filter(|o| !o.opened.is_empty()) {
        eprintln!(
            "open codebook {}: {} codes beyond the model's {} prototypes",
            codebook.display(),
            o.opened.len(),
            o.base
        );
    }
    drop((runners, gm));
    ctx.close().map_err(|e| e.to_string())
}

fn write_json(path: &Path, v: &serde_json::Value) -> Result<(), String> {
    let text = serde_json::to_string_pretty(v).map_err(|e| e.to_string())?;
    sago_tools::write_atomic(path, text.as_bytes()).map_err(|e| format!("{}: {e}", path.display()))
}

/// `--supervision`, and for `gold` a check that the scene has the section to read.
fn supervision(
    cli: &Cli,
    file: &sago_datasets::SceneFile,
    path: &Path,
) -> Result<Supervision, String> {
    let s = Supervision::parse(&cli.supervision)?;
    if s == Supervision::Gold && file.supervision().is_none() {
        return Err(format!(
            "{}: has no supervision section; write one with `sago-gold label`, or use --supervision oracle",
            path.display()
        ));
    }
    Ok(s)
}

/// The fit configuration: --config (or the run's own on --resume), the demo's short
/// schedule, then the other options and the --set overrides.
fn fit_config(cli: &Cli, out: &Path, supervision: Supervision) -> Result<FitConfig, String> {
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
    cfg.with_overrides(&cli.set)
}

/// Ctrl-C stops after the current iteration and writes a checkpoint.
fn stop_flag() -> &'static std::sync::atomic::AtomicBool {
    static STOP: std::sync::atomic::AtomicBool = std::sync::atomic::AtomicBool::new(false);
    static ONCE: std::sync::Once = std::sync::Once::new();
    ONCE.call_once(|| {
        let _ = ctrlc::set_handler(|| STOP.store(true, std::sync::atomic::Ordering::Relaxed));
    });
    &STOP
}

/// One scene's fit into `out` with the progress display (a bar on a terminal, otherwise a
/// line at most every MEASURE_EVERY_S; nothing with --json), and its run.json.
fn fit_scene(
    ctx: &sago_engine::Context,
    cli: &Cli,
    (scene, scene_path): (&FitScene, &Path),
    cfg: &FitConfig,
    out: &Path,
    resume: Option<&Checkpoint>,
) -> Result<(FitSummary, serde_json::Value), String> {
    let tty = std::io::IsTerminal::is_terminal(&std::io::stderr());
    let total = cfg.iterations;
    let bar = if cli.json {
        indicatif::ProgressBar::hidden()
    } else {
        indicatif::ProgressBar::new(cfg.iterations as u64)
    };
    let mut last_line = std::time::Instant::now();
    let summary = fit_with_stats(ctx, scene, cfg, out, resume, stop_flag(), |st| {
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
    let mut record = summary.run_record(&scene.name, scene_path, cfg, scene, &device);
    record["supervision_producer"] = serde_json::json!(match cfg.supervision {
        Supervision::Gold => scene.gold.as_ref().map(|g| g.producer.clone()),
        _ => None,
    });
    record["resumed_from"] = serde_json::json!(resume.map(|c| c.iteration));
    write_json(&out.join("run.json"), &record)?;
    Ok((summary, record))
}

fn fmt_opt(v: Option<f64>) -> String {
    v.map(|x| format!("{x:.3}")).unwrap_or_else(|| "n/a".into())
}

fn run(cli: &Cli) -> Result<(), String> {
    let size = demo_size(cli)?;
    let scene_path = match (&cli.scene, cli.demo) {
        (Some(p), false) => p.clone(),
        (None, true) => demo_scene(size)?,
        (Some(_), true) => return Err("give either a scene or --demo, not both".into()),
        (None, false) => return Err("give a scene container (SCENE.sago) or --demo".into()),
    };
    let out = single_out(cli);
    if cli.demo && cli.supervision == "gold" {
        label_with_bundled(
            std::slice::from_ref(&scene_path),
            &out.join(sago_tools::open_codes::OPEN_CODEBOOK_FILE),
        )?;
    }
    let file = sago_datasets::SceneFile::open(&scene_path).map_err(|e| e.to_string())?;
    let supervision = supervision(cli, &file, &scene_path)?;
    let name = scene_path
        .file_stem()
        .map(|s| s.to_string_lossy().into_owned())
        .unwrap_or_default();
    let scene = FitScene::from_file(&file, &name)?;
    let cfg = fit_config(cli, &out, supervision)?;
    std::fs::create_dir_all(&out).map_err(|e| format!("{}: {e}", out.display()))?;
    sago_tools::write_atomic(&out.join("config.toml"), cfg.to_toml().as_bytes())
        .map_err(|e| format!("{}: {e}", out.display()))?;
    let resume = if cli.resume {
        Some(Checkpoint::read(
            &out.join(sago_tools::fit::CHECKPOINT_FILE),
        )?)
    } else {
        None
    };
    stop_flag();
    let ctx = sago_engine::Context::new().map_err(|e| e.to_string())?;
    let fitted = fit_scene(
        &ctx,
        cli,
        (&scene, &scene_path),
        &cfg,
        &out,
        resume.as_ref(),
    );
    let closed = ctx.close().map_err(|e| e.to_string());
    let (summary, record) = fitted?;
    closed?;
    if cli.json {
        println!("{record}");
    } else {
        println!(
            "fitted {} ({} views, {} Gaussians, {} supervision) in {:.1} s ({:.1} it/s): PSNR {:.2} dB, SSIM {:.3}, FG-ARI {}, ARI-A {}, AMI-A {}, mIoU {}",
            name,
            scene.cameras.len(),
            summary.num_gaussians,
            cfg.supervision.name(),
            summary.seconds,
            summary.iters_per_s,
            summary.psnr,
            summary.ssim,
            fmt_opt(summary.fg_ari),
            fmt_opt(summary.ari_a),
            fmt_opt(summary.ami_a),
            fmt_opt(summary.miou)
        );
        println!("outputs in {}", out.display());
    }
    Ok(())
}

/// Views of each scene shown in the identity sheet, evenly spaced.
const SHEET_VIEWS: usize = 4;
/// The cross-scene summary in the output folder.
const CROSS_FILE: &str = "cross_scene.json";
const SHEET_FILE: &str = "identity_sheet.png";

/// `--demo --cross-scene`: the three scenes of CROSS_SCENES fitted as the demo fits one, one
/// folder each under --out, then their cross-scene identity (as `sago-eval run OUT` computes
/// it), the identity sheet and cross_scene.json.
fn cross_scene_main(cli: &Cli) -> Result<(), String> {
    use sago_datasets::synth::{class_names, scene_seed};
    if !cli.demo {
        return Err("--cross-scene fits the demo's shared-object scenes: use it with --demo (sago-fit --demo --cross-scene)".into());
    }
    if cli.scene.is_some() {
        return Err("--demo --cross-scene fits its own scenes: give no SCENE".into());
    }
    if cli.resume {
        return Err("--cross-scene fits three scenes from the start; --resume continues one fit (give it the scene's folder as --out, without --cross-scene)".into());
    }
    match cli.supervision.as_str() {
        "oracle" | "gold" => {}
        "none" => return Err("--cross-scene compares identity codes across scenes: use --supervision oracle or gold, not none".into()),
        other => return Err(format!("--supervision must be `gold` or `oracle` with --cross-scene, got `{other}`")),
    }
    let size = demo_size(cli)?;
    let t0 = std::time::Instant::now();
    let out = cli
        .out
        .clone()
        .unwrap_or_else(|| PathBuf::from("runs/demo-cross"));
    let paths: Vec<PathBuf> = CROSS_SCENES
        .iter()
        .map(|&i| {
            let seed = scene_seed(CROSS_DATASET_SEED, sago_datasets::Split::Train, i);
            cached_scene(&format!("demo_cross_train{i:05}_v2"), seed, size, (1, 3))
        })
        .collect::<Result<_, _>>()?;
    if cli.supervision == "gold" {
        label_with_bundled(
            &paths,
            &out.join(sago_tools::open_codes::OPEN_CODEBOOK_FILE),
        )?;
    }
    let names = class_names();
    let class_name = |c: u32| {
        names
            .get(c as usize)
            .cloned()
            .unwrap_or_else(|| format!("class {c}"))
    };
    let mut scenes = Vec::new();
    for (k, path) in paths.iter().enumerate() {
        let file = sago_datasets::SceneFile::open(path).map_err(|e| e.to_string())?;
        let sup = supervision(cli, &file, path)?;
        scenes.push((
            FitScene::from_file(&file, &format!("scene_{}", k + 1))?,
            sup,
        ));
    }
    // The point of the demo: every scene meets another's objects.
    for (k, (a, _)) in scenes.iter().enumerate() {
        let shared = |b: &FitScene| {
            a.instance_classes
                .iter()
                .filter(|c| b.instance_classes.contains(c))
                .count()
        };
        if !scenes
            .iter()
            .enumerate()
            .any(|(j, (b, _))| j != k && shared(b) >= 2)
        {
            return Err(format!(
                "{}: the generator gave it classes {:?}, sharing fewer than two with the other demo scenes; CROSS_SCENES needs other scenes",
                paths[k].display(),
                a.instance_classes
            ));
        }
    }
    let cfg = fit_config(cli, &out, scenes[0].1)?;
    std::fs::create_dir_all(&out).map_err(|e| format!("{}: {e}", out.display()))?;
    sago_tools::write_atomic(&out.join("config.toml"), cfg.to_toml().as_bytes())
        .map_err(|e| format!("{}: {e}", out.display()))?;
    stop_flag();
    // One context for the three fits: the kernels' pipelines are built once.
    let ctx = sago_engine::Context::new().map_err(|e| e.to_string())?;
    let mut fitted = Vec::new();
    let mut result = Ok(());
    for (k, ((scene, _), path)) in scenes.iter().zip(&paths).enumerate() {
        let classes: Vec<String> = scene
            .instance_classes
            .iter()
            .map(|&c| class_name(c))
            .collect();
        if !cli.json {
            eprintln!(
                "scene {}/{} ({}: {}, {} views of {}x{})",
                k + 1,
                scenes.len(),
                scene.name,
                classes.join(", "),
                scene.cameras.len(),
                scene.width,
                scene.height
            );
        }
        let dir = out.join(&scene.name);
        if let Err(e) = std::fs::create_dir_all(&dir) {
            result = Err(format!("{}: {e}", dir.display()));
            break;
        }
        match fit_scene(&ctx, cli, (scene, path), &cfg, &dir, None) {
            Ok((summary, _)) => fitted.push((summary, classes, dir)),
            Err(e) => {
                result = Err(format!("{}: {e}", scene.name));
                break;
            }
        }
    }
    let closed = ctx.close().map_err(|e| e.to_string());
    result?;
    closed?;

    let dirs: Vec<PathBuf> = fitted.iter().map(|f| f.2.clone()).collect();
    let ident = sago_tools::report::cross_scene_identity(&dirs)?;
    let scores = ident
        .confusion
        .scores()
        .ok_or("the scenes' label maps hold no object pixels")?;
    // Each class's swatch: the code its pixels mostly take (confusion columns are the
    // predicted values: 0 background, c + 1 code c).
    let matching = ident.confusion.class_to_code();
    let colour = |v: u32| match v {
        0 => [0, 0, 0],
        v => sago_tools::palette(v - 1),
    };

    let mut rows = Vec::new();
    let mut sheet_views = Vec::new();
    for ((scene, _), (summary, _, dir)) in scenes.iter().zip(&fitted) {
        use sago_tools::report::{LabelPart, SheetTile};
        let nv = scene.cameras.len();
        let views: Vec<usize> = (0..SHEET_VIEWS.min(nv))
            .map(|i| i * nv / SHEET_VIEWS.min(nv))
            .collect();
        let tile = |file: String| -> Result<SheetTile, String> {
            let path = dir.join("renders").join(file);
            let img = sago_datasets::image_io::read_image(&path).map_err(|e| e.to_string())?;
            Ok(SheetTile {
                width: img.width,
                height: img.height,
                rgb: img.to_rgb(),
            })
        };
        let pairs = views
            .iter()
            .map(|v| {
                Ok(vec![
                    tile(format!("rgb_{v:04}.png"))?,
                    tile(format!("id_{v:04}.png"))?,
                ])
            })
            .collect::<Result<Vec<_>, String>>()?;
        let mut label = vec![LabelPart {
            text: format!(
                "{}: FG-ARI {}, ARI-A {}, mIoU {}, PSNR {:.1} dB;",
                scene.name,
                fmt_opt(summary.fg_ari),
                fmt_opt(summary.ari_a),
                fmt_opt(summary.miou),
                summary.psnr
            ),
            swatch: None,
        }];
        for &c in &scene.instance_classes {
            label.push(LabelPart {
                text: class_name(c),
                swatch: Some(matching.get(&c).map_or([128, 128, 128], |&v| colour(v))),
            });
        }
        rows.push(sago_tools::report::SheetRow {
            label,
            views: pairs,
        });
        sheet_views.push(views);
    }
    let sheet_path = out.join(SHEET_FILE);
    let (sw, sh) = sago_tools::report::write_identity_sheet(&sheet_path, &rows)?;

    let (cls, codes, counts) = ident.confusion.matrix();
    let code_name = |v: u32| {
        if v == 0 {
            "bg".to_string()
        } else {
            format!("c{}", v - 1)
        }
    };
    let scene_json: Vec<serde_json::Value> = scenes
        .iter()
        .zip(&fitted)
        .map(|((scene, _), (s, classes, _))| {
            serde_json::json!({
                "scene": scene.name,
                "dir": scene.name,
                "classes": scene.instance_classes,
                "class_names": classes,
                "views": scene.cameras.len(),
                "psnr": s.psnr,
                "ssim": s.ssim,
                "fg_ari": s.fg_ari,
                "ari_a": s.ari_a,
                "fg_ami": s.fg_ami,
                "ami_a": s.ami_a,
                "miou": s.miou,
                "num_gaussians": s.num_gaussians,
                "seconds": s.seconds,
            })
        })
        .collect();
    let summary = serde_json::json!({
        "supervision": cfg.supervision,
        "supervision_producer": scenes[0].0.gold.as_ref().map(|g| g.producer.clone())
            .filter(|_| cfg.supervision == Supervision::Gold),
        "iterations": cfg.iterations,
        "scenes": scene_json,
        "identity": {
            "scenes": dirs.len(),
            "views": ident.views,
            "scores": scores,
            "identification_accuracy": ident.objects.accuracy(),
            "objects": ident.objects.objects(),
            "classes": cls,
            "codes": codes.iter().map(|&c| code_name(c)).collect::<Vec<_>>(),
            "counts": counts.chunks(codes.len().max(1)).map(<[u64]>::to_vec).collect::<Vec<_>>(),
            "class_to_code": matching.iter().map(|(k, v)| (k.to_string(), serde_json::json!(code_name(*v))))
                .collect::<serde_json::Map<_, _>>(),
        },
        "sheet": {
            "file": SHEET_FILE,
            "width": sw,
            "height": sh,
            "rows": rows.len(),
            "views_per_row": SHEET_VIEWS.min(scenes[0].0.cameras.len()),
            "view_ids": sheet_views,
        },
        "seconds": t0.elapsed().as_secs_f64(),
    });
    write_json(&out.join(CROSS_FILE), &summary)?;
    if cli.json {
        println!("{summary}");
        return Ok(());
    }
    for ((scene, _), (s, classes, _)) in scenes.iter().zip(&fitted) {
        println!(
            "{} ({}): PSNR {:.2} dB, FG-ARI {}, ARI-A {}, mIoU {}, {} Gaussians, {:.1} s",
            scene.name,
            classes.join(", "),
            s.psnr,
            fmt_opt(s.fg_ari),
            fmt_opt(s.ari_a),
            fmt_opt(s.miou),
            s.num_gaussians,
            s.seconds
        );
    }
    println!(
        "cross-scene identity over {} scenes ({} supervision), {} object pixels: purity {:.4}, inverse purity {:.4}, NMI {:.4}, identification accuracy {} over {} objects",
        dirs.len(),
        cfg.supervision.name(),
        scores.pixels,
        scores.purity,
        scores.inverse_purity,
        scores.nmi,
        fmt_opt(ident.objects.accuracy()),
        ident.objects.objects()
    );
    println!(
        "identity sheet {} ({sw}x{sh}: {} scenes x {} views, render | identity codes); summary {}",
        sheet_path.display(),
        rows.len(),
        SHEET_VIEWS.min(scenes[0].0.cameras.len()),
        out.join(CROSS_FILE).display()
    );
    println!(
        "outputs in {} ({:.1} s)",
        out.display(),
        t0.elapsed().as_secs_f64()
    );
    Ok(())
}

/// `--batch`: every scene of a split (or a shard of it), or with --emit-slurm the job-array
/// script. Returns the exit code: 0, 3 when some scenes failed, 130 when interrupted.
fn batch_main(cli: &Cli, split: &Path) -> Result<u8, String> {
    use sago_tools::batch::{self, BatchOptions, Output, Shard};
    if cli.scene.is_some() || cli.demo || cli.cross_scene || cli.resume {
        return Err("--batch fits a split directory: give no SCENE, --demo, --cross-scene or --resume (a rerun resumes by itself)".into());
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
    // Scenes without a supervision section fail one by one, naming the file.
    cfg.supervision = Supervision::parse(&cli.supervision)?;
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
