//! `sago-import`: convert published dataset layouts into scene containers, and inspect
//! containers.

use std::path::{Path, PathBuf};
use std::process::ExitCode;
use std::time::Duration;

use clap::{Args, Parser, Subcommand};
use sago_datasets::dataset::{Dataset, Split};
use sago_datasets::import::{self, ImportOptions, ImportReport};
use sago_datasets::{Scene, SceneFile};

/// Convert NeRF / instant-ngp, COLMAP, Kubric and OCTScenes data into `.sago` scene containers,
/// and inspect containers.
///
/// DST is either a `.sago` file, or a dataset directory: the scene then goes to
/// DST/SPLIT/NAME.sago and DST/dataset.json is created or updated (instance names such as
/// Kubric asset ids become class ids shared by every scene of the dataset).
///
/// Examples:
///   sago-import inspect scene.sago
///   sago-import nerf data/fox fox.sago --max-size 512 --skip-missing
///   sago-import colmap data/garden garden.sago --max-size 800
///   sago-import kubric movi/scene_0001 data/movi --split train
///   sago-import octscenes octscenes/images data/oct --scene 12 --poses colmap/12/sparse/0
#[derive(Parser, Debug)]
#[command(version, verbatim_doc_comment)]
struct Cli {
    #[command(subcommand)]
    cmd: Cmd,
}

#[derive(Subcommand, Debug)]
enum Cmd {
    /// Print a container's summary (views, resolution, sections, sizes) and verify every
    /// checksum; exits non-zero on any problem. A dataset directory checks every scene.
    Inspect {
        /// `.sago` files or dataset directories.
        #[arg(required = true)]
        files: Vec<PathBuf>,
        /// Machine-readable output.
        #[arg(long)]
        json: bool,
        /// Also write a contact sheet (views, masks, depth) of the first file to this PNG.
        #[arg(long)]
        preview: Option<PathBuf>,
    },
    /// NeRF-synthetic / instant-ngp `transforms.json` (the file or its folder).
    Nerf {
        src: PathBuf,
        dst: PathBuf,
        #[command(flatten)]
        common: Common,
    },
    /// COLMAP model (`sparse/0` with cameras/images/points3D as .bin or .txt).
    Colmap {
        src: PathBuf,
        dst: PathBuf,
        /// Image folder (default SRC/images).
        #[arg(long)]
        images: Option<PathBuf>,
        #[command(flatten)]
        common: Common,
    },
    /// One Kubric (MOVi-style) scene folder.
    Kubric {
        src: PathBuf,
        dst: PathBuf,
        #[command(flatten)]
        common: Common,
    },
    /// OCTScenes-A images `[scene]_[frame].png` with poses from a transforms.json or COLMAP model.
    Octscenes {
        src: PathBuf,
        dst: PathBuf,
        /// Scene id (the part before `_` in the file names).
        #[arg(long)]
        scene: String,
        /// transforms.json or COLMAP model with the poses.
        #[arg(long)]
        poses: PathBuf,
        /// Segmentation folder (default SRC/segmentations or SRC/../segmentations).
        #[arg(long)]
        segmentations: Option<PathBuf>,
        #[command(flatten)]
        common: Common,
    },
}

#[derive(Args, Debug)]
struct Common {
    /// Downscale so that the longer side is at most this many pixels.
    #[arg(long)]
    max_size: Option<u32>,
    /// Import the frames whose images exist and list the others, instead of failing.
    #[arg(long)]
    skip_missing: bool,
    /// Split when DST is a dataset directory.
    #[arg(long, default_value = "train")]
    split: Split,
    /// Scene name (default: the source folder's name).
    #[arg(long)]
    name: Option<String>,
    /// Decoding threads (0: all cores).
    #[arg(long, default_value_t = 0)]
    threads: usize,
}

/// Inspects one file; returns whether it is sound.
fn inspect_file(path: &Path, json: bool, dataset: Option<&Dataset>) -> bool {
    let report = sago_datasets::container::inspect(path, dataset);
    if json {
        println!("{}", report.to_json());
    } else {
        print!("{}", report.to_text());
    }
    report.ok()
}

fn inspect(paths: &[PathBuf], json: bool) -> bool {
    let mut ok = true;
    for p in paths {
        if p.is_dir() {
            let d = match Dataset::open(p) {
                Ok(d) => d,
                Err(e) => {
                    eprintln!("error: {e}");
                    ok = false;
                    continue;
                }
            };
            if !json {
                println!(
                    "dataset {}: {} classes, {}x{}, {} train + {} test scenes",
                    p.display(),
                    d.meta.num_classes,
                    d.meta.resolution[0],
                    d.meta.resolution[1],
                    d.train.len(),
                    d.test.len()
                );
            }
            for s in d.train.iter().chain(&d.test) {
                ok &= inspect_file(s, json, Some(&d));
            }
        } else {
            ok &= inspect_file(p, json, None);
        }
    }
    ok
}

fn write_out(
    mut scene: Scene,
    report: &ImportReport,
    dst: &Path,
    common: &Common,
    format: &str,
    src: &Path,
) -> Result<PathBuf, sago_datasets::Error> {
    if let Some(n) = &common.name {
        scene.name = n.clone();
    }
    if dst.extension().is_some_and(|e| e == "sago") {
        import::assign_classes_locally(&mut scene);
        sago_datasets::write_scene(dst, &scene)?;
        Ok(dst.to_path_buf())
    } else {
        let prov = serde_json::json!({
            "importer": format, "source": src, "scene": scene.name,
            "frames_listed": report.frames_listed, "frames_imported": report.frames_imported,
            "skipped_missing": report.skipped_missing, "max_size": common.max_size,
        });
        import::add_to_dataset(dst, common.split, &mut scene, prov)
    }
}

fn main() -> ExitCode {
    let cli = Cli::parse();
    let (format, src, dst, common) = match &cli.cmd {
        Cmd::Inspect {
            files,
            json,
            preview,
        } => {
            let mut ok = inspect(files, *json);
            if let Some(png) = preview {
                let r = SceneFile::open(&files[0])
                    .and_then(|f| sago_datasets::synth::write_preview(png, &f.to_scene(), 8));
                if let Err(e) = r {
                    eprintln!("error: {e}");
                    ok = false;
                }
            }
            return if ok {
                ExitCode::SUCCESS
            } else {
                ExitCode::FAILURE
            };
        }
        Cmd::Nerf { src, dst, common } => ("nerf", src, dst, common),
        Cmd::Colmap {
            src, dst, common, ..
        } => ("colmap", src, dst, common),
        Cmd::Kubric { src, dst, common } => ("kubric", src, dst, common),
        Cmd::Octscenes {
            src, dst, common, ..
        } => ("octscenes", src, dst, common),
    };
    let opts = ImportOptions {
        max_size: common.max_size,
        skip_missing: common.skip_missing,
        threads: common.threads,
    };
    let spinner = indicatif::ProgressBar::new_spinner();
    spinner.set_message(format!("importing {} ({format})", src.display()));
    spinner.enable_steady_tick(Duration::from_millis(120));
    let result = match &cli.cmd {
        Cmd::Nerf { .. } => import::nerf::import(src, &opts),
        Cmd::Colmap { images, .. } => import::colmap::import(src, images.as_deref(), &opts),
        Cmd::Kubric { .. } => import::kubric::import(src, &opts),
        Cmd::Octscenes {
            scene,
            poses,
            segmentations,
            ..
        } => import::octscenes::import(src, scene, poses, segmentations.as_deref(), &opts),
        Cmd::Inspect { .. } => unreachable!("handled above"),
    }
    .and_then(|(scene, report)| {
        let views = scene.num_views();
        write_out(scene, &report, dst, common, format, src).map(|p| (p, report, views))
    });
    spinner.finish_and_clear();
    match result {
        Ok((path, report, views)) => {
            if !report.skipped_missing.is_empty() {
                eprintln!(
                    "warning: skipped {} of {} frames without an image file: {}",
                    report.skipped_missing.len(),
                    report.frames_listed,
                    report.skipped_missing.join(", ")
                );
            }
            println!(
                "imported {views} views ({}x{} → {}x{}) into {}",
                report.source_size.0,
                report.source_size.1,
                report.output_size.0,
                report.output_size.1,
                path.display()
            );
            ExitCode::SUCCESS
        }
        Err(e) => {
            eprintln!("error: {e}");
            ExitCode::FAILURE
        }
    }
}
