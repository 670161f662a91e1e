//! Batch fitting (`sago-fit --batch SPLIT_DIR --out RUN`): every scene container of a split
//! directory fitted on one device context (pipelines are compiled once and cached by the
//! context), scenes opened, verified and converted one ahead on the scene stream's thread while
//! the current one fits, resumable and crash-safe, with a deterministic shard partition for
//! clusters (`--shard i/n`, `--emit-slurm`).
//!
//! # Run directory
//!
//! ```text
//! RUN/config.toml                   the fit configuration (a rerun must use the same one)
//! RUN/manifest[.shard-I-of-N].json  one entry per scene of the shard: done or failed (+ error)
//! RUN/scenes/SCENE/                 a finished scene: run.json, point_cloud.ply, codebook.npy,
//!                                   renders/, curve.csv, curves.png, perf.json, perf.md
//! RUN/scenes/.SCENE.tmp/            a scene being fitted (renamed to SCENE/ when complete)
//! RUN/report.{json,md}, RUN/perf.{json,md}, RUN/plots/*.png   reports over every finished scene
//! ```
//!
//! A scene counts as finished exactly when `RUN/scenes/SCENE/run.json` exists: its folder is
//! written under a temporary name and renamed in one step, then the manifest (rewritten
//! atomically) records it. A rerun skips finished scenes (adopting any that a crash left out of
//! the manifest), discards temporary folders and refits failed or unfinished scenes from the
//! start, so their results are those of an uninterrupted run with the same seed.

use std::collections::BTreeMap;
use std::io::Write as _;
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{mpsc, Mutex};
use std::time::Instant;

use serde::{Deserialize, Serialize};

use crate::fit::{fit_with_stats, FitConfig, FitScene, IterStats, CHECKPOINT_FILE};
use sago_engine::Context;

/// Sub-folder of a batch run with one folder per finished scene.
pub const SCENES_DIR: &str = "scenes";
/// Value of [`Manifest::format`].
pub const MANIFEST_FORMAT: &str = "sago-batch-manifest";
pub const MANIFEST_VERSION: u32 = 1;
/// The batch's fit configuration inside the run folder.
pub const CONFIG_FILE: &str = "config.toml";
/// Per-scene loss / PSNR samples (CSV: iteration, loss, psnr).
pub const CURVE_FILE: &str = "curve.csv";
/// Per-scene perf counters (see [`crate::report::counters_json`]).
pub const PERF_FILE: &str = "perf.json";

/// A deterministic part of a split: scene k (in file-name order) belongs to shard k mod n.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Shard {
    pub index: usize,
    pub count: usize,
}

impl Shard {
    /// The whole split.
    pub const ALL: Shard = Shard { index: 0, count: 1 };

    /// Whether scene `k` (position in the sorted split) belongs to this shard.
    pub fn contains(&self, k: usize) -> bool {
        k % self.count == self.index
    }

    /// `""` for the whole split, `.shard-I-of-N` otherwise (manifest file names).
    pub fn suffix(&self) -> String {
        if self.count == 1 {
            String::new()
        } else {
            format!(".shard-{}-of-{}", self.index, self.count)
        }
    }

    /// The manifest file of this shard in `run`.
    pub fn manifest_path(&self, run: &Path) -> PathBuf {
        run.join(format!("manifest{}.json", self.suffix()))
    }
}

impl std::fmt::Display for Shard {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "{}/{}", self.index, self.count)
    }
}

impl std::str::FromStr for Shard {
    type Err = String;
    fn from_str(s: &str) -> Result<Shard, String> {
        let bad = || format!("--shard must be I/N with 0 <= I < N (e.g. 0/4), got `{s}`");
        let (i, n) = s.split_once('/').ok_or_else(bad)?;
        let index: usize = i.trim().parse().map_err(|_| bad())?;
        let count: usize = n.trim().parse().map_err(|_| bad())?;
        if count == 0 || index >= count {
            return Err(bad());
        }
        Ok(Shard { index, count })
    }
}

/// The `.sago` files of a split directory, sorted by file name (hidden files skipped).
pub fn list_scenes(split_dir: &Path) -> Result<Vec<PathBuf>, String> {
    let entries = std::fs::read_dir(split_dir).map_err(|e| {
        format!(
            "{}: cannot list the split directory: {e}",
            split_dir.display()
        )
    })?;
    let mut out = vec![];
    for e in entries {
        let p = e
            .map_err(|e| format!("{}: cannot list: {e}", split_dir.display()))?
            .path();
        let hidden = p
            .file_name()
            .is_some_and(|n| n.to_string_lossy().starts_with('.'));
        if !hidden && p.extension().is_some_and(|x| x == "sago") {
            out.push(p);
        }
    }
    out.sort();
    if out.is_empty() {
        let hint = if split_dir.join("train").is_dir() {
            format!(
                " (it looks like a dataset root: give a split, e.g. {})",
                split_dir.join("train").display()
            )
        } else {
            String::new()
        };
        return Err(format!(
            "{}: no scene containers (*.sago) in this directory{hint}",
            split_dir.display()
        ));
    }
    Ok(out)
}

/// The scenes of `shard`: (position in the split, path).
pub fn shard_scenes(paths: &[PathBuf], shard: Shard) -> Vec<(usize, PathBuf)> {
    paths
        .iter()
        .enumerate()
        .filter(|(k, _)| shard.contains(*k))
        .map(|(k, p)| (k, p.clone()))
        .collect()
}

/// A scene's name: its file name without `.sago`.
pub fn scene_name(path: &Path) -> String {
    path.file_stem()
        .map(|s| s.to_string_lossy().into_owned())
        .unwrap_or_default()
}

#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Status {
    Done,
    Failed,
}

/// One scene of a [`Manifest`].
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ManifestEntry {
    pub scene: String,
    /// The container, as given on the command line.
    pub file: String,
    pub status: Status,
    #[serde(default)]
    pub error: Option<String>,
    #[serde(default)]
    pub seconds: Option<f64>,
    #[serde(default)]
    pub psnr: Option<f64>,
    #[serde(default)]
    pub fg_ari: Option<f64>,
}

/// `RUN/manifest[.shard-I-of-N].json`: what this shard has finished or failed.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Manifest {
    pub format: String,
    pub version: u32,
    pub shard: String,
    pub split_dir: String,
    pub scenes: Vec<ManifestEntry>,
}

impl Manifest {
    /// Reads a manifest, checking its format, version and shard.
    pub fn read(path: &Path, shard: Shard) -> Result<Manifest, String> {
        let text = std::fs::read_to_string(path).map_err(|e| format!("{}: {e}", path.display()))?;
        let v: serde_json::Value = serde_json::from_str(&text)
            .map_err(|e| format!("{}: not JSON: {e}", path.display()))?;
        let bad = |field: &str, expected: String, found: &serde_json::Value| {
            Err(format!(
                "{}: field `{field}`: expected {expected}, found {found}",
                path.display()
            ))
        };
        if v["format"] != MANIFEST_FORMAT {
            return bad("format", format!("{MANIFEST_FORMAT:?}"), &v["format"]);
        }
        if v["version"] != MANIFEST_VERSION {
            return bad("version", MANIFEST_VERSION.to_string(), &v["version"]);
        }
        if v["shard"] != shard.to_string().as_str() {
            return bad("shard", format!("{:?}", shard.to_string()), &v["shard"]);
        }
        serde_json::from_value(v)
            .map_err(|e| format!("{}: not a batch manifest: {e}", path.display()))
    }

    fn write(&self, path: &Path) -> Result<(), String> {
        let text = serde_json::to_string_pretty(self).map_err(|e| e.to_string())? + "\n";
        crate::write_atomic(path, text.as_bytes()).map_err(|e| format!("{}: {e}", path.display()))
    }
}

/// How the batch reports progress.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Output {
    /// An overall bar and one bar per scene being fitted (on a terminal), a summary at the end.
    Bars,
    /// Only failures and the summary line.
    Quiet,
    /// JSON lines on stdout: `progress`, `scene` and `summary` events.
    Json,
}

/// Everything a batch needs.
#[derive(Clone, Debug)]
pub struct BatchOptions {
    pub split_dir: PathBuf,
    pub out: PathBuf,
    pub cfg: FitConfig,
    pub shard: Shard,
    /// Scenes fitted at the same time on the one device (threads sharing the context).
    pub concurrent: usize,
    pub output: Output,
    /// Keep each scene's `checkpoint.sagockpt` (parameters and Adam moments; large).
    pub keep_checkpoints: bool,
    /// Write the PNG plots.
    pub plots: bool,
}

/// What happened to one scene.
#[derive(Clone, Debug, Serialize)]
pub struct SceneOutcome {
    pub scene: String,
    pub file: String,
    /// `done`, `failed`, or `skipped` (finished by an earlier run).
    pub status: &'static str,
    pub error: Option<String>,
    pub seconds: Option<f64>,
    pub psnr: Option<f64>,
    pub fg_ari: Option<f64>,
    pub iterations: Option<u32>,
}

/// The result of [`run_batch`].
#[derive(Clone, Debug, Default, Serialize)]
pub struct BatchSummary {
    pub shard: String,
    /// Scenes of the shard.
    pub total: usize,
    /// Finished by earlier runs and skipped.
    pub skipped: usize,
    /// Fitted by this run.
    pub fitted: usize,
    /// (scene, error) of the scenes that failed in this run.
    pub failed: Vec<(String, String)>,
    /// Scenes not reached because the batch was interrupted.
    pub remaining: usize,
    pub interrupted: bool,
    pub seconds: f64,
    /// Scenes fitted per hour of this run's wall time.
    pub scenes_per_hour: f64,
    pub device: String,
}

enum Event {
    Started(usize, String),
    Progress(usize, String, IterStats),
    Finished(usize, Box<SceneOutcome>),
}

/// The run's fit configuration: written on the first run, and a rerun must match it.
fn check_config(out: &Path, cfg: &FitConfig) -> Result<(), String> {
    let path = out.join(CONFIG_FILE);
    let want = cfg.to_toml();
    match std::fs::read_to_string(&path) {
        Ok(have) if have == want => Ok(()),
        Ok(have) => {
            let diff = have
                .lines()
                .zip(want.lines())
                .find(|(a, b)| a != b)
                .map(|(a, b)| format!("`{a}` there, `{b}` now"))
                .unwrap_or_else(|| "a different number of settings".into());
            Err(format!(
                "{}: this run was started with another fit configuration ({diff}); rerun with \
                 the same options or choose another --out",
                path.display()
            ))
        }
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => {
            crate::write_atomic(&path, want.as_bytes())
                .map_err(|e| format!("{}: {e}", path.display()))
        }
        Err(e) => Err(format!("{}: {e}", path.display())),
    }
}

/// Reads the record a finished scene left (for adopting it into the manifest).
fn finished_entry(dir: &Path, name: &str, file: &str) -> Option<ManifestEntry> {
    let text = std::fs::read_to_string(dir.join("run.json")).ok()?;
    let v: serde_json::Value = serde_json::from_str(&text).ok()?;
    Some(ManifestEntry {
        scene: name.to_string(),
        file: file.to_string(),
        status: Status::Done,
        error: None,
        seconds: v["seconds"].as_f64(),
        psnr: v["psnr"].as_f64(),
        fg_ari: v["fg_ari"].as_f64(),
    })
}

fn sync_dir(dir: &Path) {
    if let Ok(f) = std::fs::File::open(dir) {
        let _ = f.sync_all();
    }
}

/// A one-line description of a panic payload.
fn panic_message(p: &(dyn std::any::Any + Send)) -> String {
    p.downcast_ref::<&str>()
        .map(|s| s.to_string())
        .or_else(|| p.downcast_ref::<String>().cloned())
        .unwrap_or_else(|| "unknown panic".into())
}

/// Fits every scene of `opts.shard` that is not finished yet. Fatal problems (the run folder
/// cannot be written, a mismatched configuration) are `Err`; a scene that cannot be read or
/// fitted is reported in [`BatchSummary::failed`] and the batch goes on. `on_scene` is called
/// on the calling thread after each scene.
pub fn run_batch(
    ctx: &Context,
    opts: &BatchOptions,
    stop: &AtomicBool,
    on_scene: &mut dyn FnMut(&SceneOutcome),
) -> Result<BatchSummary, String> {
    let t0 = Instant::now();
    let concurrent = opts.concurrent.max(1);
    let all = list_scenes(&opts.split_dir)?;
    let mine = shard_scenes(&all, opts.shard);
    let out = &opts.out;
    let scenes_dir = out.join(SCENES_DIR);
    std::fs::create_dir_all(&scenes_dir).map_err(|e| format!("{}: {e}", scenes_dir.display()))?;
    check_config(out, &opts.cfg)?;
    // The dataset's resolution and classes, when the split sits in a dataset folder.
    let dataset = opts
        .split_dir
        .parent()
        .filter(|p| p.join(sago_datasets::dataset::DATASET_JSON).is_file())
        .map(sago_datasets::Dataset::open)
        .transpose()
        .map_err(|e| e.to_string())?;

    let manifest_path = opts.shard.manifest_path(out);
    let mut manifest = if manifest_path.is_file() {
        Manifest::read(&manifest_path, opts.shard)?
    } else {
        Manifest {
            format: MANIFEST_FORMAT.into(),
            version: MANIFEST_VERSION,
            shard: opts.shard.to_string(),
            split_dir: opts.split_dir.display().to_string(),
            scenes: vec![],
        }
    };
    let mut entries: BTreeMap<String, ManifestEntry> = manifest
        .scenes
        .drain(..)
        .map(|e| (e.scene.clone(), e))
        .collect();
    // Finished scenes are those whose folder exists; the manifest follows the folders.
    let mut todo = vec![];
    let mut skipped = 0;
    for (_, path) in &mine {
        let name = scene_name(path);
        let file = path.display().to_string();
        let dir = scenes_dir.join(&name);
        if dir.join("run.json").is_file() {
            skipped += 1;
            let keep = entries.get(&name).is_some_and(|e| e.status == Status::Done);
            if !keep {
                let e = finished_entry(&dir, &name, &file).unwrap_or(ManifestEntry {
                    scene: name.clone(),
                    file,
                    status: Status::Done,
                    error: None,
                    seconds: None,
                    psnr: None,
                    fg_ari: None,
                });
                entries.insert(name.clone(), e);
            }
        } else {
            if entries.get(&name).is_some_and(|e| e.status == Status::Done) {
                entries.remove(&name);
            }
            todo.push(path.clone());
        }
    }
    let save_manifest = |entries: &BTreeMap<String, ManifestEntry>, m: &mut Manifest| {
        m.scenes = entries.values().cloned().collect();
        m.write(&manifest_path)
    };
    save_manifest(&entries, &mut manifest)?;

    let cfg = &opts.cfg;
    let device = ctx.info().name.clone();
    let mut summary = BatchSummary {
        shard: opts.shard.to_string(),
        total: mine.len(),
        skipped,
        device: device.clone(),
        ..Default::default()
    };

    // Progress display.
    let multi = indicatif::MultiProgress::new();
    if opts.output != Output::Bars {
        multi.set_draw_target(indicatif::ProgressDrawTarget::hidden());
    }
    let overall = multi.add(indicatif::ProgressBar::new(mine.len() as u64));
    overall.set_style(
        indicatif::ProgressStyle::with_template(
            "{prefix} [{bar:30}] {pos}/{len} scenes, {elapsed} elapsed, ETA {eta} {msg}",
        )
        .unwrap_or_else(|_| indicatif::ProgressStyle::default_bar())
        .progress_chars("=> "),
    );
    overall.set_prefix(format!("batch {}", opts.shard));
    overall.set_position(skipped as u64);
    overall.reset_eta();
    overall.set_message("0 failed");
    let scene_style =
        indicatif::ProgressStyle::with_template("  {prefix:<16} [{bar:20}] it {pos}/{len} {msg}")
            .unwrap_or_else(|_| indicatif::ProgressStyle::default_bar())
            .progress_chars("=> ");
    let slots: Vec<indicatif::ProgressBar> = (0..concurrent.min(todo.len().max(1)))
        .map(|_| {
            let b = multi.add(indicatif::ProgressBar::new(cfg.iterations as u64));
            b.set_style(scene_style.clone());
            b
        })
        .collect();
    let tty = std::io::IsTerminal::is_terminal(&std::io::stderr());
    let mut last_line = vec![std::time::Instant::now(); slots.len()];
    if opts.output == Output::Json {
        println!(
            "{}",
            serde_json::json!({"event": "start", "shard": opts.shard.to_string(),
                "scenes": mine.len(), "skipped": skipped, "to_fit": todo.len(),
                "device": device, "concurrent": concurrent})
        );
    }

    // One ahead on the stream's thread: open, verify, check against the dataset, convert.
    let stream = sago_datasets::stream::SceneStream::new(
        todo.clone(),
        Default::default(),
        move |f: &sago_datasets::SceneFile| -> Result<FitScene, String> {
            if let Some(d) = &dataset {
                d.check_scene(f).map_err(|e| e.to_string())?;
            }
            FitScene::from_file(f, &scene_name(f.path()))
        },
    );
    let queue = Mutex::new((stream, 0usize));
    let per_scene_perf = concurrent == 1;
    let (tx, rx) = mpsc::channel::<Event>();

    let result: Result<(), String> = std::thread::scope(|s| {
        for slot in 0..slots.len() {
            let tx = tx.clone();
            let queue = &queue;
            let todo = &todo;
            let scenes_dir = &scenes_dir;
            s.spawn(move || loop {
                if stop.load(Ordering::Relaxed) {
                    break;
                }
                let (k, item) = {
                    let Ok(mut q) = queue.lock() else { break };
                    let k = q.1;
                    let Some(item) = q.0.next() else { break };
                    q.1 += 1;
                    (k, item)
                };
                let path = &todo[k];
                let name = scene_name(path);
                let _ = tx.send(Event::Started(slot, name.clone()));
                let scene = match item {
                    Err(e) => Err(e.to_string()),
                    Ok(it) => it.staged,
                };
                let outcome = match scene {
                    Err(e) => failed(&name, path, e),
                    Ok(scene) => fit_one(
                        ctx,
                        cfg,
                        opts,
                        &scene,
                        path,
                        scenes_dir,
                        stop,
                        per_scene_perf,
                        &mut |st| {
                            let _ = tx.send(Event::Progress(slot, name.clone(), st));
                        },
                    ),
                };
                let interrupted = outcome.status == "interrupted";
                let _ = tx.send(Event::Finished(slot, Box::new(outcome)));
                if interrupted {
                    break;
                }
            });
        }
        drop(tx);
        let mut failures = 0usize;
        for ev in rx {
            match ev {
                Event::Started(slot, name) => {
                    slots[slot].reset();
                    slots[slot].set_prefix(name);
                    slots[slot].set_message("starting");
                }
                Event::Progress(slot, name, st) => {
                    slots[slot].set_position(st.iteration as u64);
                    if st.measured {
                        slots[slot]
                            .set_message(format!("loss {:.4}, PSNR {:.2} dB", st.loss, st.psnr));
                    }
                    if opts.output != Output::Json {
                        if let Some(note) = st.slow_note() {
                            multi.suspend(|| eprintln!("{name}: {note}"));
                        }
                    }
                    // Bars without a terminal draw nothing: a plain line per scene at most
                    // every MEASURE_EVERY_S instead (Slurm logs).
                    if opts.output == Output::Bars && !tty && st.measured {
                        let last = &mut last_line[slot];
                        if last.elapsed().as_secs_f64() >= crate::fit::MEASURE_EVERY_S
                            || st.iteration == cfg.iterations
                        {
                            *last = std::time::Instant::now();
                            eprintln!(
                                "{name}: iteration {}/{}: loss {:.4}, PSNR {:.2} dB, {} Gaussians, {} intersections, {:.2} s/iteration",
                                st.iteration, cfg.iterations, st.loss, st.psnr, st.gaussians, st.intersections, st.seconds
                            );
                        }
                    }
                    if opts.output == Output::Json && st.measured {
                        println!(
                            "{}",
                            serde_json::json!({"event": "progress", "scene": name,
                                "iteration": st.iteration, "loss": st.loss, "psnr": st.psnr})
                        );
                    }
                }
                Event::Finished(slot, o) => {
                    slots[slot].set_message("");
                    if o.status == "interrupted" {
                        summary.interrupted = true;
                        continue;
                    }
                    let entry = ManifestEntry {
                        scene: o.scene.clone(),
                        file: o.file.clone(),
                        status: if o.status == "done" {
                            Status::Done
                        } else {
                            Status::Failed
                        },
                        error: o.error.clone(),
                        seconds: o.seconds,
                        psnr: o.psnr,
                        fg_ari: o.fg_ari,
                    };
                    entries.insert(o.scene.clone(), entry);
                    save_manifest(&entries, &mut manifest)?;
                    if let Some(e) = &o.error {
                        failures += 1;
                        summary.failed.push((o.scene.clone(), e.clone()));
                        overall.set_message(format!("{failures} failed"));
                        if opts.output != Output::Json {
                            multi.suspend(|| eprintln!("sago-fit: scene {} failed: {e}", o.scene));
                        }
                    } else {
                        summary.fitted += 1;
                    }
                    overall.inc(1);
                    if opts.output == Output::Json {
                        let mut v = serde_json::to_value(&*o).unwrap_or_default();
                        v["event"] = "scene".into();
                        println!("{v}");
                    }
                    on_scene(&o);
                }
            }
        }
        Ok(())
    });
    result?;
    for b in &slots {
        b.finish_and_clear();
    }
    overall.finish_and_clear();
    if !per_scene_perf && summary.fitted > 0 {
        // Concurrent scenes share the device's counters: keep this run's total instead.
        let p = out.join(format!(
            "perf.concurrent{}.{}.json",
            opts.shard.suffix(),
            std::process::id()
        ));
        let v = crate::report::counters_json(&ctx.perf());
        crate::write_atomic(&p, v.to_string().as_bytes())
            .map_err(|e| format!("{}: {e}", p.display()))?;
    }
    summary.remaining = summary
        .total
        .saturating_sub(summary.skipped + summary.fitted + summary.failed.len());
    summary.interrupted |= summary.remaining > 0 && stop.load(Ordering::Relaxed);
    summary.seconds = t0.elapsed().as_secs_f64();
    summary.scenes_per_hour = summary.fitted as f64 / summary.seconds.max(1e-9) * 3600.0;
    crate::report::write_batch_reports(out, opts.plots)?;
    Ok(summary)
}

fn failed(name: &str, path: &Path, error: String) -> SceneOutcome {
    SceneOutcome {
        scene: name.to_string(),
        file: path.display().to_string(),
        status: "failed",
        error: Some(error),
        seconds: None,
        psnr: None,
        fg_ari: None,
        iterations: None,
    }
}

/// Fits one scene into `scenes/.NAME.tmp`, writes its records and renames the folder to
/// `scenes/NAME`.
#[allow(clippy::too_many_arguments)]
fn fit_one(
    ctx: &Context,
    cfg: &FitConfig,
    opts: &BatchOptions,
    scene: &FitScene,
    path: &Path,
    scenes_dir: &Path,
    stop: &AtomicBool,
    per_scene_perf: bool,
    progress: &mut dyn FnMut(IterStats),
) -> SceneOutcome {
    let name = scene.name.clone();
    let tmp = scenes_dir.join(format!(".{name}.tmp"));
    let dir = scenes_dir.join(&name);
    let io = |p: &Path, e: std::io::Error| format!("{}: {e}", p.display());
    let r = (|| -> Result<Option<crate::fit::FitSummary>, String> {
        if tmp.exists() {
            std::fs::remove_dir_all(&tmp).map_err(|e| io(&tmp, e))?;
        }
        std::fs::create_dir_all(&tmp).map_err(|e| io(&tmp, e))?;
        if per_scene_perf {
            ctx.reset_perf();
        }
        let mut curve: Vec<IterStats> = vec![];
        let fitted = std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| {
            fit_with_stats(ctx, scene, cfg, &tmp, None, stop, |s| {
                if s.on_curve {
                    curve.push(s);
                }
                progress(s);
            })
        }));
        let summary = match fitted {
            Err(p) => return Err(format!("the fit panicked: {}", panic_message(&*p))),
            Ok(Err(_)) if stop.load(Ordering::Relaxed) => return Ok(None),
            Ok(Err(e)) => return Err(e),
            Ok(Ok(s)) => s,
        };
        if !opts.keep_checkpoints {
            let _ = std::fs::remove_file(tmp.join(CHECKPOINT_FILE));
        }
        let mut record = summary.run_record(&name, path, cfg, scene, &ctx.info().name);
        record["seed"] = serde_json::json!(cfg.seed);
        let put = |file: &str, data: &[u8]| {
            let p = tmp.join(file);
            crate::write_atomic(&p, data).map_err(|e| io(&p, e))
        };
        let mut csv = String::from("iteration,loss,psnr\n");
        for s in &curve {
            csv += &format!("{},{},{}\n", s.iteration, s.loss, s.psnr);
        }
        put(CURVE_FILE, csv.as_bytes())?;
        if per_scene_perf {
            let perf = ctx.perf();
            put(
                PERF_FILE,
                (serde_json::to_string_pretty(&crate::report::counters_json(&perf))
                    .map_err(|e| e.to_string())?
                    + "\n")
                    .as_bytes(),
            )?;
            put(
                "perf.md",
                crate::report::perf_markdown(&format!("Perf counters of {name}"), &perf).as_bytes(),
            )?;
        }
        if opts.plots {
            crate::report::plot_curves(&tmp.join("curves.png"), &[(name.as_str(), &curve[..])])?;
        }
        // run.json last: its presence marks the folder complete.
        put(
            "run.json",
            (serde_json::to_string_pretty(&record).map_err(|e| e.to_string())? + "\n").as_bytes(),
        )?;
        sync_dir(&tmp);
        std::fs::rename(&tmp, &dir).map_err(|e| {
            format!(
                "{}: cannot rename the finished scene to {}: {e}",
                tmp.display(),
                dir.display()
            )
        })?;
        sync_dir(scenes_dir);
        Ok(Some(summary))
    })();
    match r {
        Ok(Some(s)) => SceneOutcome {
            scene: name,
            file: path.display().to_string(),
            status: "done",
            error: None,
            seconds: Some(s.seconds),
            psnr: Some(s.psnr),
            fg_ari: s.fg_ari,
            iterations: Some(s.iterations),
        },
        Ok(None) => SceneOutcome {
            status: "interrupted",
            ..failed(&name, path, String::new())
        },
        Err(e) => {
            let _ = std::fs::remove_dir_all(&tmp);
            failed(&name, path, e)
        }
    }
}

/// Quotes `s` for a POSIX shell.
pub fn shell_quote(s: &str) -> String {
    if !s.is_empty()
        && s.chars()
            .all(|c| c.is_ascii_alphanumeric() || "-_./=:,+@%".contains(c))
    {
        s.to_string()
    } else {
        format!("'{}'", s.replace('\'', r"'\''"))
    }
}

/// An sbatch job-array script: array task t runs `exe --batch SPLIT --out RUN --shard t/N
/// ARGS`, with `#SBATCH` lines for the array, the job name, the log files (in `RUN/slurm/`)
/// and `sbatch_options` (e.g. `--gres=gpu:1`, `--time=4:00:00`).
pub fn slurm_script(
    exe: &Path,
    split_dir: &Path,
    out: &Path,
    shards: usize,
    args: &[String],
    sbatch_options: &[String],
) -> String {
    let q = |p: &Path| shell_quote(&p.display().to_string());
    let mut s = String::from("#!/bin/bash\n");
    s += "# sago-fit batch as a Slurm job array: one array task per shard of the split.\n";
    s += "# Submit with `sbatch THIS_FILE`; rerunning (or requeueing) a task skips finished scenes.\n";
    s += "#SBATCH --job-name=sago-fit\n";
    s += &format!("#SBATCH --array=0-{}\n", shards.max(1) - 1);
    s += &format!(
        "#SBATCH --output={}\n",
        out.join("slurm").join("sago-fit_%A_%a.log").display()
    );
    for o in sbatch_options {
        s += &format!("#SBATCH {o}\n");
    }
    s += "set -euo pipefail\n";
    s += "SHARD=\"${SLURM_ARRAY_TASK_ID:?not inside a Slurm array task; submit this script with sbatch}\"\n";
    let extra: Vec<String> = args.iter().map(|a| shell_quote(a)).collect();
    s += &format!(
        "exec {} --batch {} --out {} --shard \"$SHARD/{}\"{}{}\n",
        q(exe),
        q(split_dir),
        q(out),
        shards.max(1),
        if extra.is_empty() { "" } else { " " },
        extra.join(" ")
    );
    s
}

/// Writes [`slurm_script`] to `path` (executable) and creates `RUN/slurm/` for the logs.
pub fn write_slurm_script(path: &Path, script: &str, out: &Path) -> Result<(), String> {
    let logs = out.join("slurm");
    std::fs::create_dir_all(&logs).map_err(|e| format!("{}: {e}", logs.display()))?;
    crate::write_atomic(path, script.as_bytes()).map_err(|e| format!("{}: {e}", path.display()))?;
    #[cfg(unix)]
    {
        use std::os::unix::fs::PermissionsExt;
        std::fs::set_permissions(path, std::fs::Permissions::from_mode(0o755))
            .map_err(|e| format!("{}: {e}", path.display()))?;
    }
    Ok(())
}

/// Peak and current resident set size of this process in KiB (`VmHWM`, `VmRSS` of
/// `/proc/self/status`), when the system reports them.
pub fn rss_kib() -> Option<(u64, u64)> {
    let s = std::fs::read_to_string("/proc/self/status").ok()?;
    let field = |k: &str| {
        s.lines()
            .find(|l| l.starts_with(k))?
            .split_whitespace()
            .nth(1)?
            .parse::<u64>()
            .ok()
    };
    Some((field("VmHWM:")?, field("VmRSS:")?))
}

/// Prints the summary of a batch: one JSON line, or a few text lines with the failures.
pub fn print_summary(s: &BatchSummary, out: &Path, output: Output) {
    if output == Output::Json {
        let mut v = serde_json::to_value(s).unwrap_or_default();
        v["event"] = "summary".into();
        v["out"] = out.display().to_string().into();
        println!("{v}");
        return;
    }
    let mut o = std::io::stdout().lock();
    let _ = writeln!(
        o,
        "batch {}: {} scenes, {} fitted ({:.1} scenes/hour), {} finished before, {} failed{} in {:.1} s on {}",
        s.shard,
        s.total,
        s.fitted,
        s.scenes_per_hour,
        s.skipped,
        s.failed.len(),
        if s.interrupted {
            format!(", {} not reached (interrupted; rerun to continue)", s.remaining)
        } else {
            String::new()
        },
        s.seconds,
        s.device
    );
    for (scene, e) in &s.failed {
        let _ = writeln!(o, "  failed: {scene}: {e}");
    }
    let _ = writeln!(o, "outputs and reports in {}", out.display());
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn shards_partition_the_scenes() {
        let paths: Vec<PathBuf> = (0..10)
            .map(|i| PathBuf::from(format!("s{i:02}.sago")))
            .collect();
        let mut seen = [0; 10];
        for i in 0..3 {
            let sh: Shard = format!("{i}/3").parse().unwrap();
            for (k, p) in shard_scenes(&paths, sh) {
                seen[k] += 1;
                assert_eq!(p, paths[k]);
                assert_eq!(k % 3, i);
            }
        }
        assert!(seen.iter().all(|&c| c == 1));
        for bad in ["3/3", "1", "a/2", "0/0", "-1/2"] {
            assert!(bad.parse::<Shard>().is_err(), "{bad}");
        }
        assert_eq!(Shard::ALL.suffix(), "");
        assert_eq!("2/5".parse::<Shard>().unwrap().suffix(), ".shard-2-of-5");
    }

    #[test]
    fn slurm_script_maps_array_tasks_to_shards() {
        let s = slurm_script(
            Path::new("/opt/sago/sago-fit"),
            Path::new("/data/my split"),
            Path::new("/runs/r"),
            4,
            &["--iterations".into(), "100".into()],
            &["--gres=gpu:1".into()],
        );
        assert!(s.starts_with("#!/bin/bash\n"));
        assert!(s.contains("#SBATCH --array=0-3\n"));
        assert!(s.contains("#SBATCH --gres=gpu:1\n"));
        assert!(s.contains("#SBATCH --output=/runs/r/slurm/sago-fit_%A_%a.log\n"));
        assert!(s.contains(
            "exec /opt/sago/sago-fit --batch '/data/my split' --out /runs/r --shard \"$SHARD/4\" --iterations 100\n"
        ));
        assert!(s.contains("SHARD=\"${SLURM_ARRAY_TASK_ID:?"));
    }

    #[test]
    fn quoting_survives_the_shell() {
        assert_eq!(shell_quote("abc/d.sago"), "abc/d.sago");
        assert_eq!(shell_quote("a b"), "'a b'");
        assert_eq!(shell_quote("it's"), r"'it'\''s'");
        assert_eq!(shell_quote(""), "''");
    }
}
