//! `sago-eval`: metrics of label images and of finished runs (SPEC §7).
//!
//! - `labels`: ARI-A, FG-ARI, AMI-A, FG-AMI, mIoU of one ground-truth / predicted label pair.
//! - `run`: per-scene table and dataset aggregate (mean ± std) of a run directory, written as
//!   `metrics.md`, `metrics.csv`, `metrics.json`; with label pairs and instance classes also
//!   the cross-scene identity confusion (`identity.md`, `identity.csv`,
//!   `identity_heatmap.png`) and `identity_figure.png`.
//! - `bench`: time of the label metrics of one image pair.
//!
//! The run directory layout is documented in `sago_engine::metrics::run`. FPS: an `fps`
//! recorded in `run.json` is reported as is; `run --measure-fps` measures it on the device
//! for every scene that has `point_cloud.ply` and cameras ([`scene_fps`]).

use std::collections::BTreeMap;
use std::fmt::Write as _;
use std::path::{Path, PathBuf};
use std::process::ExitCode;
use std::time::Instant;

use clap::{Parser, Subcommand};
use sago_datasets::image_io::{read_image, read_label_png, write_png};
use sago_engine::metrics::run::{
    GT_SUFFIX, IMAGES_DIR, LABELS_DIR, PRED_SUFFIX, RENDER_SUFFIX, RUN_FILE,
};
use sago_engine::metrics::{
    label_metrics, mean_std, psnr, ssim, AverageMethod, IdentificationTally, IdentityConfusion,
    LabelMetrics, LabelOptions, MeanStd, SceneRecord,
};
use serde_json::{json, Value};

/// Evaluate label images and finished runs: object-centric metrics (ARI, AMI, mIoU),
/// reconstruction metrics (PSNR, SSIM), cross-scene identity.
///
/// AMI uses scikit-learn's arithmetic averaging of the entropies unless --average says
/// otherwise; undefined scores (FG scores without foreground, mIoU without objects) are
/// reported as n/a (null in JSON), never as 0.
///
/// Examples:
///   sago-eval labels --gt view0.gt.png --pred view0.pred.png --json
///   sago-eval run runs/synth-gold
///   sago-eval bench --size 128 --reps 1000
#[derive(Parser, Debug)]
#[command(version, verbatim_doc_comment)]
struct Args {
    #[command(subcommand)]
    cmd: Cmd,
}

#[derive(Subcommand, Debug)]
enum Cmd {
    /// Metrics of one label image pair (8- or 16-bit grey PNGs of the same size).
    ///
    /// In GT, 0 is the background and every other value one object; in PRED every distinct
    /// value, 0 included, is one predicted segment.
    ///
    /// Example:
    ///   sago-eval labels --gt gt.png --pred pred.png --json
    #[command(verbatim_doc_comment)]
    Labels {
        #[arg(long)]
        gt: PathBuf,
        #[arg(long)]
        pred: PathBuf,
        /// AMI normalisation: arithmetic (default), max, min or geometric.
        #[arg(long, default_value = "arithmetic")]
        average: AverageMethod,
        /// Print {"ari_a", "fg_ari", "ami_a", "fg_ami", "miou"} as JSON.
        #[arg(long)]
        json: bool,
    },
    /// Per-scene table and dataset aggregate of a run directory; writes metrics.md,
    /// metrics.csv, metrics.json into it (and identity.md, identity.csv, identity_heatmap.png,
    /// identity_figure.png when scenes have label pairs and instance classes).
    ///
    /// Layout (full description: sago_engine::metrics::run):
    ///   RUN_DIR/SCENE/run.json                 scene record (scores, instance_classes, ...)
    ///   RUN_DIR/SCENE/labels/VIEW.gt.png       GT instances, 0 = background (optional)
    ///   RUN_DIR/SCENE/labels/VIEW.pred.png     predicted IDs, 0 = background, code + 1
    ///   RUN_DIR/SCENE/images/VIEW.gt.png       GT view (optional)
    ///   RUN_DIR/SCENE/images/VIEW.render.png   render of that view
    /// A `sago-fit --batch` run keeps its scenes in RUN_DIR/scenes/SCENE/; the shards of a
    /// sharded batch share one RUN_DIR, or several RUN_DIRs are merged into one table.
    ///
    /// Examples:
    ///   sago-eval run runs/synth-gold --figure-scenes 6
    ///   sago-eval run runs/shard0 runs/shard1 --out runs/merged
    #[command(verbatim_doc_comment)]
    Run {
        /// Batch directories (one sub-directory per scene, or a `scenes/` folder of them) or
        /// single scene directories; several are merged (a scene may appear only once).
        #[arg(required = true)]
        run_dirs: Vec<PathBuf>,
        /// Where the tables go (default: the first RUN_DIR).
        #[arg(long)]
        out: Option<PathBuf>,
        /// AMI normalisation: arithmetic (default), max, min or geometric.
        #[arg(long, default_value = "arithmetic")]
        average: AverageMethod,
        /// Scenes shown side by side in identity_figure.png.
        #[arg(long, default_value_t = 4)]
        figure_scenes: usize,
        /// Measure FPS on the device: RGB + features + IDs of every view of each scene, from
        /// SCENE/point_cloud.ply, SCENE/codebook.npy (optional) and the cameras of the
        /// container named by run.json's `scene_file` (relative to SCENE) or of
        /// SCENE/transforms.json.
        #[arg(long)]
        measure_fps: bool,
        /// Print the results as JSON (the content of metrics.json) instead of tables.
        #[arg(long)]
        json: bool,
    },
    /// Time the label metrics (ARI-A, FG-ARI, AMI-A, FG-AMI, mIoU) of one synthetic image
    /// pair, and PSNR + SSIM of an RGB pair of the same size.
    ///
    /// Example:
    ///   sago-eval bench --size 128 --reps 1000
    #[command(verbatim_doc_comment)]
    Bench {
        /// Image side in pixels.
        #[arg(long, default_value_t = 128)]
        size: usize,
        /// Timed repetitions (after a warm-up of reps / 10).
        #[arg(long, default_value_t = 1000)]
        reps: usize,
        /// Objects in the synthetic ground truth.
        #[arg(long, default_value_t = 7)]
        objects: u32,
        #[arg(long)]
        json: bool,
    },
}

fn main() -> ExitCode {
    let args = Args::parse();
    let result = match args.cmd {
        Cmd::Labels {
            gt,
            pred,
            average,
            json,
        } => cmd_labels(&gt, &pred, average, json),
        Cmd::Run {
            run_dirs,
            out,
            average,
            figure_scenes,
            measure_fps: fps,
            json,
        } => {
            let out = out.unwrap_or_else(|| run_dirs[0].clone());
            cmd_run(&run_dirs, &out, average, figure_scenes, fps, json)
        }
        Cmd::Bench {
            size,
            reps,
            objects,
            json,
        } => cmd_bench(size, reps, objects, json),
    };
    match result {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("error: {e}");
            ExitCode::FAILURE
        }
    }
}

/// FPS of rendering RGB + features + IDs for every view of the fitted scene in `dir`, timed
/// on the device with timestamp queries.
fn scene_fps(ctx: &sago_engine::Context, dir: &Path) -> Result<f64, String> {
    let ply = dir.join("point_cloud.ply");
    if !ply.is_file() {
        return Err(format!("{}: no point_cloud.ply to render", dir.display()));
    }
    let run_json: serde_json::Value = std::fs::read(dir.join(RUN_FILE))
        .ok()
        .and_then(|b| serde_json::from_slice(&b).ok())
        .unwrap_or(Value::Null);
    let cams_path = match run_json.get("scene_file").and_then(Value::as_str) {
        Some(f) => dir.join(f),
        None => dir.join("transforms.json"),
    };
    if !cams_path.exists() {
        return Err(format!(
            "{}: no cameras (run.json has no `scene_file` and there is no transforms.json)",
            dir.display()
        ));
    }
    let g = sago_tools::ply::read_ply(&ply).map_err(|e| e.to_string())?;
    let cams = sago_tools::cameras::load_cameras(&cams_path)?;
    let cb_path = dir.join("codebook.npy");
    let codebook = if cb_path.is_file() {
        let (shape, v) = sago_tools::npy::read_f32(&cb_path)?;
        if shape.len() != 2 || shape[1] != g.channels {
            return Err(format!(
                "{}: codebook must have shape [C, {}], got {shape:?}",
                cb_path.display(),
                g.channels
            ));
        }
        Some((shape[0] as u32, v))
    } else {
        None
    };
    let (fps, _) =
        sago_tools::fps::measure_fps(ctx, &g, &cams, codebook.as_ref().map(|(c, v)| (*c, &v[..])))?;
    Ok(fps)
}

/// A label image: width, height, values.
struct LabelImage {
    width: u32,
    height: u32,
    values: Vec<u16>,
}

fn read_labels(path: &Path) -> Result<LabelImage, String> {
    let (width, height, values) = read_label_png(path).map_err(|e| e.to_string())?;
    Ok(LabelImage {
        width,
        height,
        values,
    })
}

fn pair_metrics(
    gt_path: &Path,
    pred_path: &Path,
    average: AverageMethod,
) -> Result<(LabelImage, LabelImage, LabelMetrics), String> {
    let gt = read_labels(gt_path)?;
    let pred = read_labels(pred_path)?;
    if (gt.width, gt.height) != (pred.width, pred.height) {
        return Err(format!(
            "{}: size {}x{} differs from the ground truth {} ({}x{}); expected the same size",
            pred_path.display(),
            pred.width,
            pred.height,
            gt_path.display(),
            gt.width,
            gt.height
        ));
    }
    let opts = LabelOptions {
        background: 0,
        average,
    };
    let m = label_metrics(&gt.values, &pred.values, &opts)
        .map_err(|e| format!("{}: {e}", gt_path.display()))?;
    Ok((gt, pred, m))
}

fn fmt_opt(v: Option<f64>, digits: usize) -> String {
    match v {
        Some(x) if x.is_finite() => format!("{x:.digits$}"),
        Some(x) if x.is_infinite() => "inf".into(),
        _ => "n/a".into(),
    }
}

fn cmd_labels(gt: &Path, pred: &Path, average: AverageMethod, as_json: bool) -> Result<(), String> {
    let (_, _, m) = pair_metrics(gt, pred, average)?;
    if as_json {
        println!(
            "{}",
            json!({"ari_a": m.ari_a, "fg_ari": m.fg_ari, "ami_a": m.ami_a,
                   "fg_ami": m.fg_ami, "miou": m.miou})
        );
    } else {
        println!("FG-ARI {}", fmt_opt(m.fg_ari, 4));
        println!("ARI-A  {}", fmt_opt(Some(m.ari_a), 4));
        println!("FG-AMI {}  ({})", fmt_opt(m.fg_ami, 4), average.name());
        println!("AMI-A  {}  ({})", fmt_opt(Some(m.ami_a), 4), average.name());
        println!("mIoU   {}", fmt_opt(m.miou, 4));
    }
    Ok(())
}

/// The columns of the run table, in the order of the paper's Table 1.
const COLUMNS: [(&str, &str, usize); 8] = [
    ("fg_ari", "FG-ARI", 4),
    ("ari_a", "ARI-A", 4),
    ("fg_ami", "FG-AMI", 4),
    ("ami_a", "AMI-A", 4),
    ("miou", "mIoU", 4),
    ("psnr", "PSNR", 2),
    ("ssim", "SSIM", 4),
    ("fps", "FPS", 1),
];

/// One scene of a run with its scores.
struct SceneResult {
    dir: PathBuf,
    record: SceneRecord,
    /// Where the scores come from: "labels" (object-centric scores recomputed from label
    /// pairs), "images" (PSNR and SSIM recomputed from renders), "run.json" (the rest),
    /// joined by "+".
    source: String,
    views: usize,
    /// Render / ground-truth view pairs used for PSNR and SSIM.
    image_views: usize,
    scores: BTreeMap<&'static str, Option<f64>>,
    /// (view name, GT path, prediction path) of the label pairs.
    pairs: Vec<(String, PathBuf, PathBuf)>,
}

fn scene_dirs(run_dir: &Path) -> Result<Vec<PathBuf>, String> {
    if run_dir.join(RUN_FILE).is_file() {
        return Ok(vec![run_dir.to_path_buf()]);
    }
    let batch = run_dir.join(sago_tools::batch::SCENES_DIR);
    if batch.is_dir() {
        return scene_dirs(&batch);
    }
    let entries = std::fs::read_dir(run_dir)
        .map_err(|e| format!("{}: read run directory: {e}", run_dir.display()))?;
    let mut dirs: Vec<PathBuf> = entries
        .filter_map(|e| e.ok().map(|e| e.path()))
        .filter(|p| p.join(RUN_FILE).is_file())
        .collect();
    dirs.sort();
    if dirs.is_empty() {
        return Err(format!(
            "{}: no scene found: expected {RUN_FILE} in it or in its sub-directories \
             (RUN_DIR/SCENE/{RUN_FILE})",
            run_dir.display()
        ));
    }
    Ok(dirs)
}

/// The (view, ground truth, other) file pairs of `scene_dir/sub`: every `VIEW{gt_suffix}`
/// must have its `VIEW{other_suffix}`.
fn view_pairs(
    scene_dir: &Path,
    sub: &str,
    gt_suffix: &str,
    other_suffix: &str,
    what: &str,
) -> Result<Vec<(String, PathBuf, PathBuf)>, String> {
    let dir = scene_dir.join(sub);
    if !dir.is_dir() {
        return Ok(Vec::new());
    }
    let entries =
        std::fs::read_dir(&dir).map_err(|e| format!("{}: read directory: {e}", dir.display()))?;
    let mut pairs = Vec::new();
    for path in entries.filter_map(|e| e.ok().map(|e| e.path())) {
        let Some(name) = path.file_name().and_then(|n| n.to_str()) else {
            continue;
        };
        if let Some(view) = name.strip_suffix(gt_suffix) {
            let other = dir.join(format!("{view}{other_suffix}"));
            if !other.is_file() {
                return Err(format!(
                    "{}: no {what} for this view: expected {}",
                    path.display(),
                    other.display()
                ));
            }
            pairs.push((view.to_string(), path.clone(), other));
        }
    }
    pairs.sort();
    Ok(pairs)
}

/// PSNR and SSIM of a render against its ground-truth view (RGB; alpha is dropped).
fn image_pair_scores(gt_path: &Path, render_path: &Path) -> Result<(f64, f64), String> {
    let gt = read_image(gt_path).map_err(|e| e.to_string())?;
    let render = read_image(render_path).map_err(|e| e.to_string())?;
    if (gt.width, gt.height) != (render.width, render.height) {
        return Err(format!(
            "{}: size {}x{} differs from the ground truth {} ({}x{}); expected the same size",
            render_path.display(),
            render.width,
            render.height,
            gt_path.display(),
            gt.width,
            gt.height
        ));
    }
    let (a, b) = (gt.to_rgb(), render.to_rgb());
    let e = |e: sago_engine::metrics::MetricsError| format!("{}: {e}", gt_path.display());
    let p = psnr(&a, &b).map_err(e)?;
    let s = ssim(&a, &b, gt.width as usize, gt.height as usize, 3).map_err(e)?;
    Ok((p, s))
}

fn load_scene(dir: &Path, average: AverageMethod) -> Result<SceneResult, String> {
    let path = dir.join(RUN_FILE);
    let text = std::fs::read_to_string(&path).map_err(|e| format!("{}: {e}", path.display()))?;
    let record: SceneRecord = serde_json::from_str(&text)
        .map_err(|e| format!("{}: not a scene record: {e}", path.display()))?;
    let pairs = view_pairs(dir, LABELS_DIR, GT_SUFFIX, PRED_SUFFIX, "predicted ID map")?;
    let images = view_pairs(dir, IMAGES_DIR, GT_SUFFIX, RENDER_SUFFIX, "render")?;
    let mut scores: BTreeMap<&'static str, Option<f64>> = BTreeMap::new();
    let mut source = Vec::new();
    if pairs.is_empty() {
        scores.insert("fg_ari", record.fg_ari);
        scores.insert("ari_a", record.ari_a);
        scores.insert("fg_ami", record.fg_ami);
        scores.insert("ami_a", record.ami_a);
        scores.insert("miou", record.miou);
    } else {
        source.push("labels");
        let mut per_view: Vec<LabelMetrics> = Vec::new();
        for (_, gt, pred) in &pairs {
            per_view.push(pair_metrics(gt, pred, average)?.2);
        }
        let mean = |f: &dyn Fn(&LabelMetrics) -> Option<f64>| {
            mean_std(per_view.iter().map(f)).map(|s| s.mean)
        };
        scores.insert("fg_ari", mean(&|m| m.fg_ari));
        scores.insert("ari_a", mean(&|m| Some(m.ari_a)));
        scores.insert("fg_ami", mean(&|m| m.fg_ami));
        scores.insert("ami_a", mean(&|m| Some(m.ami_a)));
        scores.insert("miou", mean(&|m| m.miou));
    }
    if images.is_empty() {
        scores.insert("psnr", record.psnr);
        scores.insert("ssim", record.ssim);
    } else {
        source.push("images");
        let mut per_view = Vec::new();
        for (_, gt, render) in &images {
            per_view.push(image_pair_scores(gt, render)?);
        }
        // Mean of the per-view PSNRs (as 3DGS reports it); identical views give +inf.
        scores.insert(
            "psnr",
            mean_std(per_view.iter().map(|v| Some(v.0))).map(|m| m.mean),
        );
        scores.insert(
            "ssim",
            mean_std(per_view.iter().map(|v| Some(v.1))).map(|m| m.mean),
        );
    }
    if source.len() < 2 {
        source.push("run.json");
    }
    scores.insert("fps", record.fps);
    Ok(SceneResult {
        dir: dir.to_path_buf(),
        views: pairs.len(),
        image_views: images.len(),
        record,
        source: source.join("+"),
        scores,
        pairs,
    })
}

/// Cross-scene identity over every scene with label pairs and instance classes.
struct Identity {
    confusion: IdentityConfusion,
    /// GOLD's object-level identification accuracy (SPEC §5), each distinct value of the
    /// predicted ID map taken as a slot: objects matched to segments by IoU, then classes to
    /// codes.
    objects: IdentificationTally,
    scenes: usize,
}

fn identity(scenes: &[SceneResult]) -> Result<Option<Identity>, String> {
    let mut confusion = IdentityConfusion::new();
    let mut objects = IdentificationTally::new();
    let mut used = 0;
    for s in scenes {
        if s.pairs.is_empty() || s.record.instance_classes.is_none() {
            continue;
        }
        used += 1;
        for (_, gt, pred) in &s.pairs {
            let g = read_labels(gt)?;
            let p = read_labels(pred)?;
            sago_tools::report::count_identity_view(
                &mut confusion,
                &mut objects,
                &s.record,
                &g.values,
                &p.values,
            )
            .map_err(|e| format!("{}: {e}", gt.display()))?;
        }
    }
    Ok((used > 0).then_some(Identity {
        confusion,
        objects,
        scenes: used,
    }))
}

/// Column name of a predicted ID-map value: 0 is the background, v the code v - 1.
fn code_name(v: u32) -> String {
    if v == 0 {
        "bg".into()
    } else {
        format!("c{}", v - 1)
    }
}

fn cmd_run(
    run_dirs: &[PathBuf],
    run_dir: &Path,
    average: AverageMethod,
    figure_scenes: usize,
    measure_fps: bool,
    as_json: bool,
) -> Result<(), String> {
    let mut dirs = vec![];
    for r in run_dirs {
        dirs.extend(scene_dirs(r)?);
    }
    if run_dirs.len() > 1 {
        std::fs::create_dir_all(run_dir).map_err(|e| format!("{}: {e}", run_dir.display()))?;
    }
    let bar = if as_json || dirs.len() < 20 {
        indicatif::ProgressBar::hidden()
    } else {
        indicatif::ProgressBar::new(dirs.len() as u64)
    };
    let mut scenes = Vec::with_capacity(dirs.len());
    for d in &dirs {
        scenes.push(load_scene(d, average)?);
        bar.inc(1);
    }
    bar.finish_and_clear();
    let mut seen: BTreeMap<&str, &Path> = BTreeMap::new();
    for s in &scenes {
        if let Some(first) = seen.insert(&s.record.scene, &s.dir) {
            return Err(format!(
                "scene `{}` appears twice: in {} and in {}; merge runs of disjoint scenes",
                s.record.scene,
                first.display(),
                s.dir.display()
            ));
        }
    }
    let mut fps_device = None;
    if measure_fps {
        let ctx = sago_engine::Context::new().map_err(|e| format!("--measure-fps: {e}"))?;
        for (s, d) in scenes.iter_mut().zip(&dirs) {
            let fps = scene_fps(&ctx, d).map_err(|e| format!("--measure-fps: {e}"))?;
            s.record.fps = Some(fps);
            s.scores.insert("fps", Some(fps));
        }
        fps_device = Some(ctx.info().name.clone());
        ctx.close().map_err(|e| e.to_string())?;
    }

    let aggregate: BTreeMap<&str, Option<MeanStd>> = COLUMNS
        .iter()
        .map(|(k, _, _)| (*k, mean_std(scenes.iter().map(|s| s.scores[k]))))
        .collect();
    let ident = identity(&scenes)?;

    // metrics.md
    let mut md = String::new();
    let _ = writeln!(
        md,
        "# Metrics of {}\n\n{} scene(s). AMI: scikit-learn's adjusted_mutual_info_score, average \
         method `{}`. Aggregate: mean ± population std (ddof = 0) over the scenes where a score \
         is defined (n/a: undefined). FPS: {}.\n",
        run_dir.display(),
        scenes.len(),
        average.name(),
        match (&fps_device, scenes.iter().any(|s| s.record.fps.is_some())) {
            (Some(d), _) => format!("measured on {d} (RGB + features + IDs, timestamp queries)"),
            (None, true) => "as recorded in run.json".to_string(),
            (None, false) => "not measured (use --measure-fps)".to_string(),
        }
    );
    let header: Vec<&str> = COLUMNS.iter().map(|c| c.1).collect();
    let _ = writeln!(md, "| scene | views | source | {} |", header.join(" | "));
    let _ = writeln!(md, "|---|---:|---|{}", "---:|".repeat(COLUMNS.len()));
    for s in &scenes {
        let cells: Vec<String> = COLUMNS
            .iter()
            .map(|(k, _, d)| fmt_opt(s.scores[k], *d))
            .collect();
        let _ = writeln!(
            md,
            "| {} | {} | {} | {} |",
            s.record.scene,
            s.views,
            s.source,
            cells.join(" | ")
        );
    }
    let agg_cells: Vec<String> = COLUMNS
        .iter()
        .map(|(k, _, d)| match aggregate[k] {
            Some(m) => format!("{:.d$} ± {:.d$}", m.mean, m.std, d = *d),
            None => "n/a".into(),
        })
        .collect();
    let _ = writeln!(md, "| **mean ± std** | | | {} |", agg_cells.join(" | "));

    // metrics.csv
    let mut csv = String::new();
    let keys: Vec<&str> = COLUMNS.iter().map(|c| c.0).collect();
    let _ = writeln!(csv, "scene,views,source,{}", keys.join(","));
    let csv_num = |v: Option<f64>| match v {
        Some(x) if x.is_finite() => format!("{x}"),
        Some(x) if x.is_infinite() => "inf".into(),
        _ => String::new(),
    };
    for s in &scenes {
        let cells: Vec<String> = keys.iter().map(|k| csv_num(s.scores[k])).collect();
        let _ = writeln!(
            csv,
            "{},{},{},{}",
            s.record.scene,
            s.views,
            s.source,
            cells.join(",")
        );
    }
    for (name, f) in [
        ("mean", (|m: MeanStd| m.mean) as fn(MeanStd) -> f64),
        ("std", |m: MeanStd| m.std),
    ] {
        let cells: Vec<String> = keys.iter().map(|k| csv_num(aggregate[k].map(f))).collect();
        let _ = writeln!(csv, "{name},,,{}", cells.join(","));
    }

    // metrics.json
    let scene_json: Vec<Value> = scenes
        .iter()
        .map(|s| {
            let mut v = json!({
                "scene": s.record.scene,
                "dir": s.dir.file_name().map(|n| n.to_string_lossy().into_owned()),
                "source": s.source,
                "views": s.views,
                "image_views": s.image_views,
                "supervision": s.record.supervision,
                "iterations": s.record.iterations,
                "num_gaussians": s.record.num_gaussians,
                "seconds": s.record.seconds,
            });
            for k in &keys {
                v[*k] = json_num(s.scores[k]);
            }
            v
        })
        .collect();
    let agg_json: serde_json::Map<String, Value> = aggregate
        .iter()
        .map(|(k, m)| {
            (
                k.to_string(),
                m.map_or(
                    Value::Null,
                    |m| json!({"mean": m.mean, "std": m.std, "count": m.count}),
                ),
            )
        })
        .collect();
    let mut out = json!({
        "run_dir": run_dir.display().to_string(),
        "run_dirs": run_dirs.iter().map(|d| d.display().to_string()).collect::<Vec<_>>(),
        "average_method": average.name(),
        "std": "population (ddof = 0)",
        "columns": keys,
        "scenes": scene_json,
        "aggregate": agg_json,
        "fps_measured_on": fps_device,
        "identity": Value::Null,
    });

    if let Some(id) = &ident {
        out["identity"] = write_identity(run_dir, id, &scenes, figure_scenes)?;
        if let Some(s) = id.confusion.scores() {
            let _ = writeln!(
                md,
                "\nCross-scene identity over {} scene(s), {} object pixels: purity {:.4}, \
                 inverse purity {:.4}, NMI {:.4}, matched accuracy {:.4}; identification \
                 accuracy {} over {} objects (see identity.md).",
                id.scenes,
                s.pixels,
                s.purity,
                s.inverse_purity,
                s.nmi,
                s.matched_accuracy,
                fmt_opt(id.objects.accuracy(), 4),
                id.objects.objects()
            );
        }
    }

    write_text(&run_dir.join("metrics.md"), &md)?;
    write_text(&run_dir.join("metrics.csv"), &csv)?;
    let pretty = serde_json::to_string_pretty(&out).map_err(|e| e.to_string())?;
    write_text(&run_dir.join("metrics.json"), &(pretty.clone() + "\n"))?;
    if as_json {
        println!("{pretty}");
    } else {
        print!("{md}");
    }
    Ok(())
}

fn json_num(v: Option<f64>) -> Value {
    match v {
        Some(x) if x.is_finite() => json!(x),
        Some(x) if x.is_infinite() => json!("inf"),
        _ => Value::Null,
    }
}

fn write_text(path: &Path, text: &str) -> Result<(), String> {
    std::fs::write(path, text).map_err(|e| format!("{}: write: {e}", path.display()))
}

/// Writes identity.md, identity.csv, identity_heatmap.png and identity_figure.png; returns
/// the JSON summary.
fn write_identity(
    run_dir: &Path,
    id: &Identity,
    scenes: &[SceneResult],
    figure_scenes: usize,
) -> Result<Value, String> {
    let (classes, codes, m) = id.confusion.matrix();
    let nc = codes.len();
    let scores = id.confusion.scores();
    let matching = id.confusion.class_to_code();

    let mut md = String::new();
    let _ = writeln!(
        md,
        "# Cross-scene identity\n\nPixels of ground-truth object class (rows) × predicted code \
         (columns; `bg`: predicted background) over {} scene(s) and all their labelled views.\n",
        id.scenes
    );
    if let Some(s) = &scores {
        let _ = writeln!(
            md,
            "- pixels: {}\n- purity (per code, majority class): {:.4}\n- inverse purity (per \
             class, majority code): {:.4}\n- NMI (arithmetic): {:.4}\n- matched accuracy \
             (Hungarian class ↔ code): {:.4}\n",
            s.pixels, s.purity, s.inverse_purity, s.nmi, s.matched_accuracy
        );
    }
    let _ = writeln!(
        md,
        "Identification accuracy (SPEC §5; objects matched to predicted segments by IoU, then \
         classes to codes): {} over {} objects.\n",
        fmt_opt(id.objects.accuracy(), 4),
        id.objects.objects()
    );
    let names: Vec<String> = codes.iter().map(|&c| code_name(c)).collect();
    let _ = writeln!(md, "| class | matched | {} |", names.join(" | "));
    let _ = writeln!(md, "|---|---|{}", "---:|".repeat(nc));
    let mut csv = format!("class,{}\n", names.join(","));
    for (i, &cl) in classes.iter().enumerate() {
        let row = &m[i * nc..(i + 1) * nc];
        let cells: Vec<String> = row.iter().map(|c| c.to_string()).collect();
        let matched = matching.get(&cl).map_or("-".to_string(), |&c| code_name(c));
        let _ = writeln!(md, "| {cl} | {matched} | {} |", cells.join(" | "));
        let _ = writeln!(csv, "{cl},{}", cells.join(","));
    }
    write_text(&run_dir.join("identity.md"), &md)?;
    write_text(&run_dir.join("identity.csv"), &csv)?;
    write_heatmap(
        &run_dir.join("identity_heatmap.png"),
        &classes,
        &codes,
        &m,
        &matching,
    )?;
    let figure = write_figure(
        &run_dir.join("identity_figure.png"),
        scenes,
        &matching,
        figure_scenes,
    )?;

    Ok(json!({
        "scenes": id.scenes,
        "classes": classes,
        "codes": names,
        "counts": m.chunks(nc.max(1)).map(|r| r.to_vec()).collect::<Vec<_>>(),
        "class_to_code": matching.iter().map(|(k, v)| (k.to_string(), json!(code_name(*v))))
            .collect::<serde_json::Map<_, _>>(),
        "scores": scores,
        "identification_accuracy": id.objects.accuracy(),
        "objects": id.objects.objects(),
        "heatmap": "identity_heatmap.png",
        "figure": figure.then_some("identity_figure.png"),
    }))
}

/// Colour of a predicted ID-map value in the fixed identity palette of `sago_tools::palette`
/// (keyed by code, so a code has the same colour in every scene and tool); 0, the
/// background, is black.
fn code_colour(v: u32) -> [u8; 3] {
    match v {
        0 => [0, 0, 0],
        v => sago_tools::palette(v - 1),
    }
}

/// Heat map of the row-normalised confusion: one CELL×CELL square per (class, code), white
/// (0) to dark blue (1), with the code's palette colour above each column and each class's
/// matched code colour left of each row (grey when unmatched). Numbers are in identity.md.
fn write_heatmap(
    path: &Path,
    classes: &[u32],
    codes: &[u32],
    m: &[u64],
    matching: &BTreeMap<u32, u32>,
) -> Result<(), String> {
    const CELL: usize = 16;
    const STRIP: usize = 6;
    let (nr, nc) = (classes.len(), codes.len());
    let w = STRIP + 1 + nc * CELL;
    let h = STRIP + 1 + nr * CELL;
    let mut img = vec![255u8; w * h * 3];
    let mut put = |x: usize, y: usize, c: [u8; 3]| {
        img[(y * w + x) * 3..(y * w + x) * 3 + 3].copy_from_slice(&c);
    };
    for (j, &code) in codes.iter().enumerate() {
        let c = code_colour(code);
        for y in 0..STRIP {
            for x in 0..CELL - 1 {
                put(STRIP + 1 + j * CELL + x, y, c);
            }
        }
    }
    for (i, &class) in classes.iter().enumerate() {
        let c = matching
            .get(&class)
            .map_or([128, 128, 128], |&v| code_colour(v));
        let row = &m[i * nc..(i + 1) * nc];
        let total: u64 = row.iter().sum();
        for y in 0..CELL - 1 {
            for x in 0..STRIP {
                put(x, STRIP + 1 + i * CELL + y, c);
            }
        }
        for (j, &n) in row.iter().enumerate() {
            let f = if total > 0 {
                n as f64 / total as f64
            } else {
                0.0
            };
            let lerp = |a: f64, b: f64| (a + (b - a) * f).round() as u8;
            let c = [lerp(255.0, 8.0), lerp(255.0, 48.0), lerp(255.0, 107.0)];
            for y in 0..CELL - 1 {
                for x in 0..CELL - 1 {
                    put(STRIP + 1 + j * CELL + x, STRIP + 1 + i * CELL + y, c);
                }
            }
        }
    }
    write_png(path, w as u32, h as u32, 3, &img).map_err(|e| e.to_string())
}

/// Side-by-side figure: for up to `max_scenes` scenes (first labelled view each), the GT mask
/// on top, coloured by the code matched to each object's class, and the predicted ID map
/// below in the shared code palette; objects whose class has no matched code are grey.
/// Returns false when no scene has a label pair.
fn write_figure(
    path: &Path,
    scenes: &[SceneResult],
    matching: &BTreeMap<u32, u32>,
    max_scenes: usize,
) -> Result<bool, String> {
    const GAP: usize = 4;
    let mut panels = Vec::new();
    for s in scenes
        .iter()
        .filter(|s| s.record.instance_classes.is_some())
    {
        if panels.len() >= max_scenes {
            break;
        }
        if let Some((_, gt, pred)) = s.pairs.first() {
            let g = read_labels(gt)?;
            let p = read_labels(pred)?;
            let gt_rgb: Vec<[u8; 3]> = g
                .values
                .iter()
                .map(|&v| {
                    if v == 0 {
                        [0, 0, 0]
                    } else {
                        s.record
                            .class_of(v as u32)
                            .and_then(|c| matching.get(&c))
                            .map_or([128, 128, 128], |&code| code_colour(code))
                    }
                })
                .collect();
            let pred_rgb: Vec<[u8; 3]> = p.values.iter().map(|&v| code_colour(v as u32)).collect();
            panels.push((g.width as usize, g.height as usize, gt_rgb, pred_rgb));
        }
    }
    if panels.is_empty() {
        return Ok(false);
    }
    // Small views are enlarged by an integer factor to at least 128 px high.
    let max_h = panels.iter().map(|p| p.1).max().unwrap_or(1);
    let scale = (128 / max_h.max(1)).max(1);
    let w = panels.iter().map(|p| p.0 * scale).sum::<usize>() + GAP * (panels.len() + 1);
    let h = 2 * max_h * scale + 3 * GAP;
    let mut img = vec![255u8; w * h * 3];
    let mut x0 = GAP;
    for (pw, ph, top, bottom) in &panels {
        for (row, data) in [(0usize, top), (1, bottom)] {
            let y0 = GAP + row * (max_h * scale + GAP);
            for y in 0..ph * scale {
                for x in 0..pw * scale {
                    let c = data[(y / scale) * pw + x / scale];
                    let o = ((y0 + y) * w + x0 + x) * 3;
                    img[o..o + 3].copy_from_slice(&c);
                }
            }
        }
        x0 += pw * scale + GAP;
    }
    write_png(path, w as u32, h as u32, 3, &img).map_err(|e| e.to_string())?;
    Ok(true)
}

/// SplitMix64, for the benchmark's synthetic images.
struct Rng(u64);

impl Rng {
    fn next(&mut self) -> u64 {
        self.0 = self.0.wrapping_add(0x9E37_79B9_7F4A_7C15);
        let mut z = self.0;
        z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
        z ^ (z >> 31)
    }
}

fn machine() -> String {
    let cpu = std::fs::read_to_string("/proc/cpuinfo")
        .ok()
        .and_then(|s| {
            s.lines()
                .find(|l| l.starts_with("model name"))
                .and_then(|l| l.split(':').nth(1))
                .map(|m| m.trim().to_string())
        })
        .unwrap_or_else(|| std::env::consts::ARCH.to_string());
    let threads = std::thread::available_parallelism().map_or(0, |n| n.get());
    format!("{cpu}, {threads} hardware threads")
}

fn cmd_bench(size: usize, reps: usize, objects: u32, as_json: bool) -> Result<(), String> {
    if size == 0 || reps == 0 {
        return Err("--size and --reps must be at least 1".into());
    }
    // Ground truth: `objects` rectangles over background; prediction: the same objects
    // shifted by a few pixels, with 2 % of pixels relabelled and the background split in two.
    let mut g = Rng(2026);
    let n = size * size;
    let mut gt = vec![0u16; n];
    let mut rects = Vec::new();
    for o in 1..=objects {
        let (x0, y0) = (g.next() as usize % size, g.next() as usize % size);
        let (rw, rh) = (
            1 + g.next() as usize % (size / 3).max(1),
            1 + g.next() as usize % (size / 3).max(1),
        );
        rects.push((x0, y0, rw, rh, o));
        for y in y0..(y0 + rh).min(size) {
            for x in x0..(x0 + rw).min(size) {
                gt[y * size + x] = o as u16;
            }
        }
    }
    let mut pred = vec![0u16; n];
    for (i, p) in pred.iter_mut().enumerate() {
        *p = if (i % size) < size / 2 { 0 } else { 1 };
    }
    for &(x0, y0, rw, rh, o) in &rects {
        let (dx, dy) = (g.next() as usize % 4, g.next() as usize % 4);
        for y in (y0 + dy)..(y0 + dy + rh).min(size) {
            for x in (x0 + dx)..(x0 + dx + rw).min(size) {
                pred[y * size + x] = (o + 1) as u16;
            }
        }
    }
    for p in pred.iter_mut() {
        if g.next() % 50 < 1 {
            *p = (g.next() % (objects as u64 + 2)) as u16;
        }
    }
    let opts = LabelOptions::default();
    let time = |f: &mut dyn FnMut()| {
        for _ in 0..(reps / 10).max(1) {
            f();
        }
        let mut samples = Vec::with_capacity(reps);
        for _ in 0..reps {
            let t = Instant::now();
            f();
            samples.push(t.elapsed().as_secs_f64());
        }
        samples.sort_by(f64::total_cmp);
        let mean = samples.iter().sum::<f64>() / reps as f64;
        (mean, samples[reps / 2])
    };
    let mut sink = 0.0;
    let (label_mean, label_median) = time(&mut || {
        let m = label_metrics(&gt, &pred, &opts).expect("same-size images");
        sink += m.ami_a;
    });
    let rgb_a: Vec<u8> = (0..n * 3).map(|_| g.next() as u8).collect();
    let rgb_b: Vec<u8> = rgb_a
        .iter()
        .map(|&v| v.saturating_add((g.next() % 8) as u8))
        .collect();
    let (image_mean, image_median) = time(&mut || {
        sink += psnr(&rgb_a, &rgb_b).unwrap_or(0.0);
        sink += ssim(&rgb_a, &rgb_b, size, size, 3).unwrap_or(0.0);
    });
    let m = label_metrics(&gt, &pred, &opts).map_err(|e| e.to_string())?;
    let profile = if cfg!(debug_assertions) {
        "debug"
    } else {
        "release"
    };
    let machine = machine();
    if as_json {
        println!(
            "{}",
            json!({
                "size": size, "reps": reps, "objects": objects, "profile": profile,
                "machine": machine,
                "label_metrics_us": {"mean": label_mean * 1e6, "median": label_median * 1e6},
                "psnr_ssim_rgb_us": {"mean": image_mean * 1e6, "median": image_median * 1e6},
                "scores": m, "checksum": sink,
            })
        );
    } else {
        println!("machine: {machine} ({profile} build)");
        println!(
            "label metrics (ARI-A, FG-ARI, AMI-A, FG-AMI, mIoU), {size}x{size}, {objects} objects: \
             mean {:.1} us, median {:.1} us per pair ({reps} reps)",
            label_mean * 1e6,
            label_median * 1e6
        );
        println!(
            "PSNR + SSIM, {size}x{size} RGB: mean {:.1} us, median {:.1} us per pair",
            image_mean * 1e6,
            image_median * 1e6
        );
        println!(
            "scores of the pair: FG-ARI {} ARI-A {:.4} FG-AMI {} AMI-A {:.4} mIoU {}",
            fmt_opt(m.fg_ari, 4),
            m.ari_a,
            fmt_opt(m.fg_ami, 4),
            m.ami_a,
            fmt_opt(m.miou, 4)
        );
    }
    Ok(())
}
