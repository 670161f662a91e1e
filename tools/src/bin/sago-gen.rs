//! `sago-gen`: generate the synthetic multi-object dataset (SPEC §6.3).

use std::path::PathBuf;
use std::process::ExitCode;
use std::time::Instant;

use clap::Parser;
use sago_datasets::dataset::Split;
use sago_datasets::synth::{self, DatasetSpec, SynthConfig};

/// Generate a synthetic multi-object dataset: DIR/{train,test}/*.sago and DIR/dataset.json.
///
/// Eleven object prototypes of distinct shape and texture (or five novel kinds: --kinds), 1–7
/// per scene on a textured table, views on a 360° orbit with elevation jitter, 2×2
/// supersampling, GT instance masks, class ids, depth and initial points. The output depends
/// only on the seed and the options.
///
/// Examples:
///   sago-gen --out data/synth --train 3100 --test 100
///   sago-gen --out /tmp/tiny --train 4 --test 1 --views 24 --res 64 --preview
///   sago-gen --out novel --train 0 --test 10 --views 6 --kinds novel --objects 2-5
#[derive(Parser, Debug)]
#[command(version, verbatim_doc_comment)]
struct Args {
    /// Output dataset directory (created if needed).
    #[arg(long)]
    out: PathBuf,
    /// Number of training scenes.
    #[arg(long, default_value_t = 100)]
    train: u32,
    /// Number of test scenes.
    #[arg(long, default_value_t = 10)]
    test: u32,
    /// Views per scene.
    #[arg(long, default_value_t = 60)]
    views: u32,
    /// Image side in pixels (square), unless --width / --height are given.
    #[arg(long, default_value_t = 128)]
    res: u32,
    #[arg(long)]
    width: Option<u32>,
    #[arg(long)]
    height: Option<u32>,
    /// Dataset seed.
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// Sub-samples per pixel side.
    #[arg(long, default_value_t = 2)]
    supersample: u32,
    /// Objects per scene, as MIN-MAX (or one number); at most the 11 prototypes.
    #[arg(long, default_value = "1-7", value_parser = parse_objects)]
    objects: (u32, u32),
    /// Object kinds: `standard` (the 11 prototypes every training set uses), `novel` (5
    /// kinds no standard scene holds: lamp, snowman, barrel, tower, ufo; class ids 11–15) or
    /// `all` (both). Novel scenes measure what a model does with kinds it never saw.
    #[arg(long, default_value = "standard")]
    kinds: synth::Kinds,
    /// Initial points per scene.
    #[arg(long, default_value_t = 10_000)]
    points: u32,
    /// Worker threads (0: all cores).
    #[arg(long, default_value_t = 0)]
    threads: usize,
    /// Also write DIR/preview.png, a contact sheet of the first training scene (views, masks,
    /// depth).
    #[arg(long)]
    preview: bool,
    /// Print a machine-readable summary (JSON) instead of text.
    #[arg(long)]
    json: bool,
    /// Replace an existing dataset in --out (its dataset.json and train/test scenes are
    /// deleted first); without it, a folder that already holds a dataset is refused.
    #[arg(long)]
    overwrite: bool,
}

/// `MIN-MAX` or `N`, with 1 ≤ MIN ≤ MAX ≤ 11.
fn parse_objects(s: &str) -> Result<(u32, u32), String> {
    let (a, b) = s.split_once('-').unwrap_or((s, s));
    let num = |t: &str| {
        t.trim()
            .parse::<u32>()
            .map_err(|_| format!("`{s}`: expected MIN-MAX or N, e.g. 1-3"))
    };
    let (lo, hi) = (num(a)?, num(b)?);
    let most = sago_datasets::synth::PROTOTYPES.len() as u32;
    if lo == 0 || lo > hi || hi > most {
        return Err(format!("`{s}`: expected 1 ≤ MIN ≤ MAX ≤ {most}"));
    }
    Ok((lo, hi))
}

/// Refuses to mix a new dataset with an old one, or clears the old one with --overwrite.
fn prepare_out(out: &std::path::Path, overwrite: bool) -> Result<(), String> {
    let old_json = out.join(sago_datasets::dataset::DATASET_JSON);
    let mut old_scenes = Vec::new();
    for split in [Split::Train, Split::Test] {
        if let Ok(entries) = std::fs::read_dir(out.join(split.dir_name())) {
            for e in entries.flatten() {
                if e.path().extension().is_some_and(|x| x == "sago") {
                    old_scenes.push(e.path());
                }
            }
        }
    }
    if !old_json.exists() && old_scenes.is_empty() {
        return Ok(());
    }
    if !overwrite {
        return Err(format!(
            "{}: already holds a dataset ({} scenes); pass --overwrite to replace it",
            out.display(),
            old_scenes.len()
        ));
    }
    for p in old_scenes
        .iter()
        .chain(old_json.exists().then_some(&old_json))
    {
        std::fs::remove_file(p).map_err(|e| format!("{}: remove: {e}", p.display()))?;
    }
    Ok(())
}

fn main() -> ExitCode {
    let a = Args::parse();
    let scene = SynthConfig {
        views: a.views,
        width: a.width.unwrap_or(a.res),
        height: a.height.unwrap_or(a.res),
        supersample: a.supersample,
        min_objects: a.objects.0,
        max_objects: a.objects.1,
        points: a.points,
        threads: a.threads,
        kinds: a.kinds,
        ..SynthConfig::default()
    };
    let most = a.kinds.classes().len() as u32;
    if scene.max_objects > most {
        eprintln!(
            "error: --objects {}-{}: --kinds {} has {most} kinds, and a scene holds each at most once",
            scene.min_objects,
            scene.max_objects,
            a.kinds.name()
        );
        return ExitCode::FAILURE;
    }
    if scene.views == 0 || scene.width == 0 || scene.height == 0 {
        eprintln!("error: --views, --res, --width and --height must be at least 1");
        return ExitCode::FAILURE;
    }
    if let Err(e) = prepare_out(&a.out, a.overwrite) {
        eprintln!("error: {e}");
        return ExitCode::FAILURE;
    }
    let spec = DatasetSpec {
        seed: a.seed,
        train: a.train,
        test: a.test,
        scene,
    };
    let total = (a.train + a.test) as u64;
    let bar = if a.json {
        indicatif::ProgressBar::hidden()
    } else {
        indicatif::ProgressBar::new(total)
    };
    bar.set_style(
        indicatif::ProgressStyle::with_template(
            "{bar:40} {pos}/{len} scenes  {per_sec}  eta {eta}",
        )
        .unwrap_or_else(|_| indicatif::ProgressStyle::default_bar()),
    );
    let start = Instant::now();
    if let Err(e) = synth::write_dataset(&a.out, &spec, |done, _| bar.set_position(done as u64)) {
        bar.abandon();
        eprintln!("error: {e}");
        return ExitCode::FAILURE;
    }
    bar.finish_and_clear();
    let secs = start.elapsed().as_secs_f64();
    let per_min = if secs > 0.0 {
        total as f64 * 60.0 / secs
    } else {
        0.0
    };
    if a.preview && a.train + a.test > 0 {
        let (split, name) = if a.train > 0 {
            (Split::Train, synth::scene_name(Split::Train, 0))
        } else {
            (Split::Test, synth::scene_name(Split::Test, 0))
        };
        let path = a.out.join(split.dir_name()).join(format!("{name}.sago"));
        let result = sago_datasets::SceneFile::open(&path)
            .and_then(|f| synth::write_preview(&a.out.join("preview.png"), &f.to_scene(), 8));
        if let Err(e) = result {
            eprintln!("error: {e}");
            return ExitCode::FAILURE;
        }
    }
    if a.json {
        println!(
            "{}",
            serde_json::json!({
                "out": a.out, "train": a.train, "test": a.test, "views": a.views,
                "width": spec.scene.width, "height": spec.scene.height,
                "seconds": secs, "scenes_per_minute": per_min,
            })
        );
    } else {
        println!(
            "wrote {} train + {} test scenes ({} views of {}x{}) to {} in {:.1} s ({:.1} scenes/min)",
            a.train,
            a.test,
            a.views,
            spec.scene.width,
            spec.scene.height,
            a.out.display(),
            secs,
            per_min
        );
    }
    ExitCode::SUCCESS
}
