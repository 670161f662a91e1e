//! Reports of a batch run: perf counters per kernel (calls, total ms, mean µs, share,
//! throughput) per scene and aggregated over the batch, as JSON and Markdown, and PNG plots
//! (per-kernel time bars, loss and PSNR curves, a histogram of per-scene fit times).
//!
//! Everything is rebuilt from the run folder (`RUN/scenes/*/{run.json,perf.json,curve.csv}`
//! and the manifests), so the reports of a resumed or sharded run cover every finished scene,
//! whichever process fitted it.
//!
//! Also the demo's cross-scene pieces: the identity of fitted scene folders
//! ([`cross_scene_identity`]) and the identity sheet ([`write_identity_sheet`]).

use std::collections::BTreeMap;
use std::fmt::Write as _;
use std::path::Path;

use plotters::prelude::*;
use sago_engine::metrics::{IdentificationTally, IdentityConfusion};
use sago_engine::PerfCounters;
use serde_json::{json, Value};

use crate::batch::{Manifest, Status, CURVE_FILE, PERF_FILE, SCENES_DIR};
use crate::fit::IterStats;

/// Perf counters as JSON: the table rows (`kernels`, largest total first), the total, and the
/// raw sums (`raw`: calls, total_ns, items per kernel) that [`counters_from_json`] reads back.
pub fn counters_json(p: &PerfCounters) -> Value {
    let raw: serde_json::Map<String, Value> = p
        .kernels
        .iter()
        .map(|(k, c)| {
            (
                k.clone(),
                json!({"calls": c.calls, "total_ns": c.total_ns, "items": c.items}),
            )
        })
        .collect();
    json!({
        "total_ms": p.total_ns() / 1e6,
        "kernels": p.rows(),
        "raw": raw,
    })
}

/// The counters of [`counters_json`]; `None` when `v` has no `raw` object.
pub fn counters_from_json(v: &Value) -> Option<PerfCounters> {
    let mut p = PerfCounters::default();
    for (k, c) in v.get("raw")?.as_object()? {
        let e = p.kernels.entry(k.clone()).or_default();
        e.calls = c["calls"].as_u64()?;
        e.total_ns = c["total_ns"].as_f64()?;
        e.items = c["items"].as_u64()?;
    }
    Some(p)
}

/// A Markdown table of perf counters under a `## title` heading.
pub fn perf_markdown(title: &str, p: &PerfCounters) -> String {
    let mut s = format!("## {title}\n\n");
    s += "| kernel | calls | total ms | mean µs | share | throughput (items/s) |\n";
    s += "|---|---:|---:|---:|---:|---:|\n";
    for r in p.rows() {
        let _ = writeln!(
            s,
            "| {} | {} | {:.3} | {:.2} | {:.1}% | {} |",
            r.kernel,
            r.calls,
            r.total_ms,
            r.mean_us,
            r.share * 100.0,
            r.items_per_s
                .map(|v| format!("{v:.3e}"))
                .unwrap_or_else(|| "-".into())
        );
    }
    let _ = writeln!(s, "| **total** | | {:.3} | | | |\n", p.total_ns() / 1e6);
    s
}

/// Reads `RUN/scenes/NAME/curve.csv`.
pub fn read_curve(path: &Path) -> Result<Vec<IterStats>, String> {
    let text = std::fs::read_to_string(path).map_err(|e| format!("{}: {e}", path.display()))?;
    let mut out = vec![];
    for (i, line) in text.lines().enumerate().skip(1) {
        let f: Vec<&str> = line.split(',').collect();
        let bad = || {
            format!(
                "{}: line {}: expected `iteration,loss,psnr`, got `{line}`",
                path.display(),
                i + 1
            )
        };
        if f.len() != 3 {
            return Err(bad());
        }
        out.push(IterStats::point(
            f[0].parse().map_err(|_| bad())?,
            f[1].parse().map_err(|_| bad())?,
            f[2].parse().map_err(|_| bad())?,
        ));
    }
    Ok(out)
}

struct SceneRow {
    name: String,
    record: Value,
    perf: Option<PerfCounters>,
    curve: Vec<IterStats>,
}

fn num(v: &Value, k: &str) -> Option<f64> {
    v.get(k).and_then(Value::as_f64)
}

fn fmt(v: Option<f64>, d: usize) -> String {
    v.map(|x| format!("{x:.d$}"))
        .unwrap_or_else(|| "n/a".into())
}

/// Writes `RUN/report.{json,md}`, `RUN/perf.{json,md}` and (with `plots`) `RUN/plots/`
/// (`kernel_time.png`, `curves.png`, `fit_time_hist.png`) from every finished scene of the
/// run and the failures its manifests record.
pub fn write_batch_reports(run: &Path, plots: bool) -> Result<(), String> {
    let scenes_dir = run.join(SCENES_DIR);
    let mut rows = vec![];
    let mut names: Vec<String> = std::fs::read_dir(&scenes_dir)
        .map_err(|e| format!("{}: {e}", scenes_dir.display()))?
        .filter_map(|e| e.ok())
        .map(|e| e.file_name().to_string_lossy().into_owned())
        .filter(|n| !n.starts_with('.') && scenes_dir.join(n).join("run.json").is_file())
        .collect();
    names.sort();
    for name in names {
        let dir = scenes_dir.join(&name);
        let read_json = |f: &str| -> Option<Value> {
            serde_json::from_str(&std::fs::read_to_string(dir.join(f)).ok()?).ok()
        };
        let record = read_json("run.json").unwrap_or(Value::Null);
        let perf = read_json(PERF_FILE).and_then(|v| counters_from_json(&v));
        let curve = read_curve(&dir.join(CURVE_FILE)).unwrap_or_default();
        rows.push(SceneRow {
            name,
            record,
            perf,
            curve,
        });
    }
    // Failures recorded by any shard's manifest (and not finished since).
    let mut failures: BTreeMap<String, String> = BTreeMap::new();
    for e in std::fs::read_dir(run)
        .map_err(|e| format!("{}: {e}", run.display()))?
        .filter_map(|e| e.ok())
    {
        let n = e.file_name().to_string_lossy().into_owned();
        if !(n.starts_with("manifest") && n.ends_with(".json")) {
            continue;
        }
        let Ok(text) = std::fs::read_to_string(e.path()) else {
            continue;
        };
        if let Ok(m) = serde_json::from_str::<Manifest>(&text) {
            for s in m.scenes {
                if s.status == Status::Failed && !rows.iter().any(|r| r.name == s.scene) {
                    failures.insert(s.scene, s.error.unwrap_or_default());
                }
            }
        }
    }
    let mut total = PerfCounters::default();
    for r in &rows {
        if let Some(p) = &r.perf {
            total.merge(p);
        }
    }
    let mut concurrent_files = 0;
    for e in std::fs::read_dir(run)
        .map_err(|e| format!("{}: {e}", run.display()))?
        .filter_map(|e| e.ok())
    {
        let n = e.file_name().to_string_lossy().into_owned();
        if n.starts_with("perf.concurrent") && n.ends_with(".json") {
            if let Some(p) = std::fs::read_to_string(e.path())
                .ok()
                .and_then(|t| serde_json::from_str::<Value>(&t).ok())
                .and_then(|v| counters_from_json(&v))
            {
                total.merge(&p);
                concurrent_files += 1;
            }
        }
    }

    // report.md / report.json
    let secs: Vec<f64> = rows
        .iter()
        .filter_map(|r| num(&r.record, "seconds"))
        .collect();
    let mean = |v: &[f64]| (!v.is_empty()).then(|| v.iter().sum::<f64>() / v.len() as f64);
    let psnrs: Vec<f64> = rows.iter().filter_map(|r| num(&r.record, "psnr")).collect();
    // The object-centric scores' means over the scenes that have them (SPEC §7).
    let score_means: Vec<(&str, &str, Option<f64>)> = [
        ("fg_ari", "FG-ARI"),
        ("ari_a", "ARI-A"),
        ("fg_ami", "FG-AMI"),
        ("ami_a", "AMI-A"),
        ("miou", "mIoU"),
    ]
    .into_iter()
    .map(|(key, name)| {
        let v: Vec<f64> = rows.iter().filter_map(|r| num(&r.record, key)).collect();
        (key, name, mean(&v))
    })
    .collect();
    let mut md = format!(
        "# Batch report\n\n{} finished scene(s), {} failed. Fit time per scene: mean {} s \
         (total {:.1} s, i.e. {} scenes/hour of fitting). Mean PSNR {} dB.\n\n",
        rows.len(),
        failures.len(),
        fmt(mean(&secs), 2),
        secs.iter().sum::<f64>(),
        fmt(mean(&secs).map(|m| 3600.0 / m.max(1e-9)), 1),
        fmt(mean(&psnrs), 2)
    );
    if score_means.iter().any(|m| m.2.is_some()) {
        let parts: Vec<String> = score_means
            .iter()
            .map(|(_, name, v)| format!("{name} {}", fmt(*v, 4)))
            .collect();
        let _ = writeln!(md, "Mean scores: {}.\n", parts.join(", "));
    }
    md += "| scene | iterations | Gaussians | seconds | it/s | final loss | PSNR | SSIM | FG-ARI | ARI-A | AMI-A | mIoU |\n";
    md += "|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|\n";
    for r in &rows {
        let v = &r.record;
        let _ = writeln!(
            md,
            "| {} | {} | {} | {} | {} | {} | {} | {} | {} | {} | {} | {} |",
            r.name,
            fmt(num(v, "iterations"), 0),
            fmt(num(v, "num_gaussians"), 0),
            fmt(num(v, "seconds"), 2),
            fmt(num(v, "iters_per_s"), 2),
            fmt(num(v, "final_loss"), 4),
            fmt(num(v, "psnr"), 2),
            fmt(num(v, "ssim"), 4),
            fmt(num(v, "fg_ari"), 4),
            fmt(num(v, "ari_a"), 4),
            fmt(num(v, "ami_a"), 4),
            fmt(num(v, "miou"), 4),
        );
    }
    if !failures.is_empty() {
        md += "\n## Failures\n\n";
        for (s, e) in &failures {
            let _ = writeln!(md, "- `{s}`: {e}");
        }
    }
    if plots {
        md += "\nPlots: `plots/kernel_time.png` (GPU time per kernel over the batch), \
               `plots/curves.png` (loss and training-view PSNR of every scene), \
               `plots/fit_time_hist.png` (per-scene fit time); `scenes/SCENE/curves.png` per scene.\n";
    }
    let report = json!({
        "scenes": rows.iter().map(|r| {
            let mut v = r.record.clone();
            if !v.is_object() { v = json!({"scene": r.name}); }
            v["dir"] = format!("{SCENES_DIR}/{}", r.name).into();
            v
        }).collect::<Vec<_>>(),
        "failures": failures.iter().map(|(s, e)| json!({"scene": s, "error": e})).collect::<Vec<_>>(),
        "finished": rows.len(),
        "failed": failures.len(),
        "fit_seconds": {"mean": mean(&secs), "total": secs.iter().sum::<f64>()},
        "psnr_mean": mean(&psnrs),
        "scores_mean": score_means.iter().map(|(k, _, v)| (k.to_string(), json!(v)))
            .collect::<serde_json::Map<_, _>>(),
    });
    let put = |name: &str, text: String| {
        let p = run.join(name);
        crate::write_atomic(&p, text.as_bytes()).map_err(|e| format!("{}: {e}", p.display()))
    };
    put("report.md", md)?;
    put(
        "report.json",
        serde_json::to_string_pretty(&report).map_err(|e| e.to_string())? + "\n",
    )?;

    // perf.md / perf.json
    let mut pm = String::from(
        "# Perf counters\n\nGPU time per kernel from timestamp queries around every dispatch.\n\n",
    );
    if concurrent_files > 0 {
        let _ = writeln!(
            pm,
            "Scenes fitted concurrently share the device's counters: {concurrent_files} such \
             run(s) contribute to the aggregate only, not to the per-scene tables.\n"
        );
    }
    pm += &perf_markdown("Batch aggregate", &total);
    let mut per_scene = serde_json::Map::new();
    for r in &rows {
        if let Some(p) = &r.perf {
            pm += &perf_markdown(&r.name, p);
            per_scene.insert(r.name.clone(), counters_json(p));
        }
    }
    put("perf.md", pm)?;
    put(
        "perf.json",
        serde_json::to_string_pretty(
            &json!({"aggregate": counters_json(&total), "scenes": per_scene}),
        )
        .map_err(|e| e.to_string())?
            + "\n",
    )?;

    if plots {
        let pd = run.join("plots");
        std::fs::create_dir_all(&pd).map_err(|e| format!("{}: {e}", pd.display()))?;
        plot_kernel_bars(&pd.join("kernel_time.png"), &total)?;
        let curves: Vec<(&str, &[IterStats])> = rows
            .iter()
            .map(|r| (r.name.as_str(), &r.curve[..]))
            .collect();
        plot_curves(&pd.join("curves.png"), &curves)?;
        plot_histogram(&pd.join("fit_time_hist.png"), &secs)?;
    }
    Ok(())
}

fn register_font() {
    static ONCE: std::sync::Once = std::sync::Once::new();
    ONCE.call_once(|| {
        let _ = plotters::style::register_font(
            "sans-serif",
            FontStyle::Normal,
            epaint_default_fonts::HACK_REGULAR,
        );
    });
}

/// Renders `draw` into a `w`×`h` RGB image and writes it as a PNG atomically.
fn png(
    path: &Path,
    w: u32,
    h: u32,
    draw: impl FnOnce(DrawingArea<BitMapBackend, plotters::coord::Shift>) -> Result<(), String>,
) -> Result<(), String> {
    register_font();
    let mut buf = vec![255u8; (w * h * 3) as usize];
    {
        let root = BitMapBackend::with_buffer(&mut buf, (w, h)).into_drawing_area();
        root.fill(&WHITE).map_err(|e| e.to_string())?;
        draw(root.clone())?;
        root.present().map_err(|e| e.to_string())?;
    }
    let mut bytes = vec![];
    sago_datasets::image_io::write_png_to(&mut bytes, path, w, h, 3, &buf)
        .map_err(|e| e.to_string())?;
    crate::write_atomic(path, &bytes).map_err(|e| format!("{}: {e}", path.display()))
}

fn plot_err<E: std::fmt::Display>(path: &Path) -> impl Fn(E) -> String + '_ {
    move |e| format!("{}: plot: {e}", path.display())
}

/// Horizontal bars: total GPU ms per kernel (the 24 largest).
pub fn plot_kernel_bars(path: &Path, p: &PerfCounters) -> Result<(), String> {
    let rows: Vec<_> = p.rows().into_iter().take(24).collect();
    let n = rows.len().max(1);
    let max = rows
        .iter()
        .map(|r| r.total_ms)
        .fold(0.0, f64::max)
        .max(1e-6);
    let pe = plot_err(path);
    png(path, 900, 120 + 26 * n as u32, |root| {
        let mut chart = ChartBuilder::on(&root)
            .caption("GPU time per kernel (ms, whole batch)", ("sans-serif", 18))
            .margin(10)
            .x_label_area_size(30)
            .y_label_area_size(190)
            .build_cartesian_2d(0.0..max * 1.1, (0..n).into_segmented())
            .map_err(&pe)?;
        let labels: Vec<String> = rows.iter().map(|r| r.kernel.clone()).collect();
        chart
            .configure_mesh()
            .disable_y_mesh()
            .y_labels(n)
            .y_label_formatter(&|v| match v {
                SegmentValue::CenterOf(i) => labels.get(*i).cloned().unwrap_or_default(),
                _ => String::new(),
            })
            .x_desc("total ms")
            .label_style(("sans-serif", 12))
            .draw()
            .map_err(&pe)?;
        chart
            .draw_series(rows.iter().enumerate().map(|(i, r)| {
                Rectangle::new(
                    [
                        (0.0, SegmentValue::Exact(i)),
                        (r.total_ms, SegmentValue::Exact(i + 1)),
                    ],
                    RGBColor(49, 104, 176).filled(),
                )
            }))
            .map_err(&pe)?;
        Ok(())
    })
}

/// Loss (top) and training-view PSNR (bottom) against the iteration, one line per scene.
pub fn plot_curves(path: &Path, scenes: &[(&str, &[IterStats])]) -> Result<(), String> {
    let pe = plot_err(path);
    let all = || scenes.iter().flat_map(|s| s.1.iter());
    let max_it = all().map(|s| s.iteration).max().unwrap_or(1).max(1) as f64;
    let finite = |v: f64| v.is_finite().then_some(v);
    let (lmin, lmax) = all()
        .filter_map(|s| finite(s.loss))
        .fold((f64::INFINITY, f64::NEG_INFINITY), |a, v| {
            (a.0.min(v), a.1.max(v))
        });
    let (pmin, pmax) = all()
        .filter_map(|s| finite(s.psnr))
        .fold((f64::INFINITY, f64::NEG_INFINITY), |a, v| {
            (a.0.min(v), a.1.max(v))
        });
    let range = |lo: f64, hi: f64| {
        if lo.is_finite() && hi.is_finite() {
            let pad = ((hi - lo) * 0.05).max(1e-3);
            (lo - pad)..(hi + pad)
        } else {
            0.0..1.0
        }
    };
    let title = if scenes.len() == 1 {
        scenes[0].0.to_string()
    } else {
        format!("{} scenes", scenes.len())
    };
    png(path, 800, 640, |root| {
        let panels = root.split_evenly((2, 1));
        for (k, area) in panels.iter().enumerate() {
            let (yr, what) = if k == 0 {
                (range(lmin, lmax), "loss")
            } else {
                (range(pmin, pmax), "PSNR (dB)")
            };
            let mut chart = ChartBuilder::on(area)
                .caption(format!("{title}: {what}"), ("sans-serif", 16))
                .margin(10)
                .x_label_area_size(30)
                .y_label_area_size(50)
                .build_cartesian_2d(0.0..max_it, yr)
                .map_err(&pe)?;
            chart
                .configure_mesh()
                .x_desc("iteration")
                .label_style(("sans-serif", 12))
                .draw()
                .map_err(&pe)?;
            for (i, (_, c)) in scenes.iter().enumerate() {
                let colour = Palette99::pick(i).mix(if scenes.len() > 8 { 0.5 } else { 1.0 });
                chart
                    .draw_series(LineSeries::new(
                        c.iter().filter_map(|s| {
                            let y = if k == 0 { s.loss } else { s.psnr };
                            y.is_finite().then_some((s.iteration as f64, y))
                        }),
                        colour.stroke_width(1),
                    ))
                    .map_err(&pe)?;
            }
        }
        Ok(())
    })
}

/// Iterations per second against pixels × Gaussians, log-log, one line per series
/// (`sago-bench fit --scaling`).
pub fn plot_scaling(path: &Path, series: &[(&str, &[(f64, f64)])]) -> Result<(), String> {
    let pe = plot_err(path);
    let pts = || {
        series
            .iter()
            .flat_map(|s| s.1.iter())
            .filter(|p| p.0 > 0.0 && p.1 > 0.0)
    };
    let fold = |f: fn(&(f64, f64)) -> f64| {
        pts()
            .map(f)
            .fold((f64::INFINITY, f64::NEG_INFINITY), |a, v| {
                (a.0.min(v), a.1.max(v))
            })
    };
    let widen = |(lo, hi): (f64, f64)| {
        if lo.is_finite() {
            (lo / 1.5, hi * 1.5)
        } else {
            (1.0, 10.0)
        }
    };
    let (x0, x1) = widen(fold(|p| p.0));
    let (y0, y1) = widen(fold(|p| p.1));
    png(path, 800, 560, |root| {
        let mut chart = ChartBuilder::on(&root)
            .caption("fit iterations per second", ("sans-serif", 18))
            .margin(12)
            .x_label_area_size(40)
            .y_label_area_size(60)
            .build_cartesian_2d((x0..x1).log_scale(), (y0..y1).log_scale())
            .map_err(&pe)?;
        chart
            .configure_mesh()
            .x_desc("pixels per view × Gaussians")
            .y_desc("iterations / s")
            .x_label_formatter(&|v| format!("{v:.0e}"))
            .label_style(("sans-serif", 12))
            .draw()
            .map_err(&pe)?;
        for (i, (name, pts)) in series.iter().enumerate() {
            let colour = Palette99::pick(i).to_rgba();
            let mut sorted: Vec<(f64, f64)> = pts
                .iter()
                .copied()
                .filter(|p| p.0 > 0.0 && p.1 > 0.0)
                .collect();
            sorted.sort_by(|a, b| a.0.total_cmp(&b.0));
            chart
                .draw_series(sorted.iter().map(|&p| Circle::new(p, 4, colour.filled())))
                .map_err(&pe)?
                .label(name.to_string())
                .legend(move |(x, y)| Circle::new((x, y), 4, colour.filled()));
            chart
                .draw_series(LineSeries::new(sorted, colour.stroke_width(1)))
                .map_err(&pe)?;
        }
        chart
            .configure_series_labels()
            .background_style(WHITE.mix(0.8))
            .border_style(BLACK)
            .draw()
            .map_err(&pe)?;
        Ok(())
    })
}

/// Histogram of per-scene fit times (seconds).
pub fn plot_histogram(path: &Path, secs: &[f64]) -> Result<(), String> {
    let pe = plot_err(path);
    let lo = secs.iter().copied().fold(f64::INFINITY, f64::min);
    let hi = secs.iter().copied().fold(f64::NEG_INFINITY, f64::max);
    let (lo, hi) = if lo.is_finite() {
        (lo, hi.max(lo + 1e-3))
    } else {
        (0.0, 1.0)
    };
    let bins = ((secs.len() as f64).sqrt().ceil() as usize).clamp(1, 40);
    let width = (hi - lo) / bins as f64;
    let mut counts = vec![0u32; bins];
    for &s in secs {
        let b = (((s - lo) / width) as usize).min(bins - 1);
        counts[b] += 1;
    }
    let top = counts.iter().copied().max().unwrap_or(1).max(1);
    png(path, 800, 480, |root| {
        let mut chart = ChartBuilder::on(&root)
            .caption(
                format!("Fit time per scene ({} scenes)", secs.len()),
                ("sans-serif", 16),
            )
            .margin(10)
            .x_label_area_size(35)
            .y_label_area_size(45)
            .build_cartesian_2d(lo..hi + width * 0.01, 0u32..top + 1)
            .map_err(&pe)?;
        chart
            .configure_mesh()
            .x_desc("seconds")
            .y_desc("scenes")
            .label_style(("sans-serif", 12))
            .draw()
            .map_err(&pe)?;
        chart
            .draw_series(counts.iter().enumerate().map(|(i, &c)| {
                let x0 = lo + i as f64 * width;
                Rectangle::new(
                    [(x0, 0), (x0 + width * 0.95, c)],
                    RGBColor(49, 104, 176).filled(),
                )
            }))
            .map_err(&pe)?;
        Ok(())
    })
}

/// Cross-scene identity of fitted scene folders, counted as `sago-eval run` counts it from the
/// same files: each folder's `run.json` (instance → class) and its label pairs
/// (`labels/VIEW.gt.png`, `labels/VIEW.pred.png`; predicted 0 = background, c + 1 = code c).
pub struct CrossIdentity {
    /// Object pixels of ground-truth class × predicted value, over every scene and view.
    pub confusion: IdentityConfusion,
    /// GOLD's identification accuracy, each predicted value taken as a slot.
    pub objects: IdentificationTally,
    /// Label pairs read.
    pub views: usize,
}

/// [`CrossIdentity`] of `scene_dirs`; every folder must map its instances to classes and hold
/// label pairs.
pub fn cross_scene_identity(scene_dirs: &[std::path::PathBuf]) -> Result<CrossIdentity, String> {
    use sago_engine::metrics::run::{SceneRecord, GT_SUFFIX, LABELS_DIR, PRED_SUFFIX, RUN_FILE};
    let mut confusion = IdentityConfusion::new();
    let mut objects = IdentificationTally::new();
    let mut views = 0;
    for dir in scene_dirs {
        let path = dir.join(RUN_FILE);
        let text =
            std::fs::read_to_string(&path).map_err(|e| format!("{}: {e}", path.display()))?;
        let record: SceneRecord = serde_json::from_str(&text)
            .map_err(|e| format!("{}: not a scene record: {e}", path.display()))?;
        if record
            .instance_classes
            .as_ref()
            .is_none_or(|m| m.is_empty())
        {
            return Err(format!(
                "{}: no instance_classes; cross-scene identity needs each instance's class",
                path.display()
            ));
        }
        let labels = dir.join(LABELS_DIR);
        let entries = std::fs::read_dir(&labels)
            .map_err(|e| format!("{}: read label folder: {e}", labels.display()))?;
        let mut gts: Vec<std::path::PathBuf> = entries
            .filter_map(|e| e.ok().map(|e| e.path()))
            .filter(|p| {
                p.file_name()
                    .and_then(|n| n.to_str())
                    .is_some_and(|n| n.ends_with(GT_SUFFIX))
            })
            .collect();
        gts.sort();
        if gts.is_empty() {
            return Err(format!(
                "{}: no label pairs (VIEW{GT_SUFFIX}, VIEW{PRED_SUFFIX})",
                labels.display()
            ));
        }
        for gt in gts {
            let name = gt.file_name().and_then(|n| n.to_str()).unwrap_or_default();
            let view = name.strip_suffix(GT_SUFFIX).unwrap_or(name);
            let pred = labels.join(format!("{view}{PRED_SUFFIX}"));
            let read =
                |p: &Path| sago_datasets::image_io::read_label_png(p).map_err(|e| e.to_string());
            let (gw, gh, g) = read(&gt)?;
            let (pw, ph, p) = read(&pred)?;
            if (gw, gh) != (pw, ph) {
                return Err(format!(
                    "{}: size {pw}x{ph} differs from the ground truth's {gw}x{gh}",
                    pred.display()
                ));
            }
            count_identity_view(&mut confusion, &mut objects, &record, &g, &p)
                .map_err(|e| format!("{}: {e}", gt.display()))?;
            views += 1;
        }
    }
    Ok(CrossIdentity {
        confusion,
        objects,
        views,
    })
}

/// Adds one view's label pair (ground-truth instances `g`, 0 = background; predicted values
/// `p`, 0 = background, c + 1 = code c) to the class × code confusion and the object-level
/// identification tally, instances mapped to classes by the scene's record: how `sago-eval
/// run` and the cross-scene demo count identity.
pub fn count_identity_view(
    confusion: &mut IdentityConfusion,
    objects: &mut IdentificationTally,
    record: &sago_engine::metrics::SceneRecord,
    g: &[u16],
    p: &[u16],
) -> Result<(), String> {
    let classes = g
        .iter()
        .map(|&v| (v != 0).then(|| record.class_of(v as u32)).flatten());
    confusion.add_view(classes, p);
    objects
        .add_view(g, p, 0, |v| record.class_of(v), |v| v.checked_sub(1))
        .map_err(|e| e.to_string())
}

/// An RGB8 image, [H][W][3].
pub struct SheetTile {
    pub width: u32,
    pub height: u32,
    pub rgb: Vec<u8>,
}

/// A piece of a sheet row's label: text, after a colour swatch when `swatch` is given.
pub struct LabelPart {
    pub text: String,
    pub swatch: Option<[u8; 3]>,
}

/// One row of an identity sheet: its label, then per view its tiles side by side (the
/// cross-scene sheet: the RGB render and the identity code map; a fit's overview: the
/// view, the render, the identity map and the ground truth).
pub struct SheetRow {
    pub label: Vec<LabelPart>,
    pub views: Vec<Vec<SheetTile>>,
}

/// Space between the tiles of a view.
pub const SHEET_PAIR_GAP: u32 = 2;
/// Margin around and between views and rows.
pub const SHEET_MARGIN: u32 = 8;
/// Height of each row's label band.
pub const SHEET_LABEL_H: u32 = 18;
const SHEET_BACKGROUND: [u8; 3] = [48, 48, 48];

/// The integer factor by which tiles `h` pixels high are drawn, to at least 128 px.
pub fn sheet_scale(h: u32) -> u32 {
    (128 / h.max(1)).max(1)
}

/// (width, height) of a sheet of `rows` rows of `views` views of two tiles each, the
/// tiles `tw`×`th` once scaled.
pub fn identity_sheet_size(rows: u32, views: u32, tw: u32, th: u32) -> (u32, u32) {
    sheet_size(rows, views, 2, tw, th)
}

/// (width, height) of a sheet of `rows` rows of `views` views of `tiles` tiles each, the
/// tiles `tw`×`th` once scaled.
pub fn sheet_size(rows: u32, views: u32, tiles: u32, tw: u32, th: u32) -> (u32, u32) {
    let view_w = tiles * tw + tiles.saturating_sub(1) * SHEET_PAIR_GAP;
    (
        views * view_w + (views + 1) * SHEET_MARGIN,
        rows * (SHEET_LABEL_H + th) + (rows + 1) * SHEET_MARGIN,
    )
}

/// Writes a sheet atomically: one row per scene (or view), its label above it, and per view
/// its tiles side by side, every tile enlarged by [`sheet_scale`]. Every tile must have one
/// size, every row as many views and every view as many tiles. Returns the sheet's
/// (width, height).
pub fn write_identity_sheet(path: &Path, rows: &[SheetRow]) -> Result<(u32, u32), String> {
    let first = rows.first().and_then(|r| r.views.first()).ok_or_else(|| {
        format!(
            "{}: an identity sheet needs a row with a view",
            path.display()
        )
    })?;
    let first = first
        .first()
        .ok_or_else(|| format!("{}: a sheet's views need at least one tile", path.display()))?;
    let (w0, h0) = (first.width, first.height);
    let nv = rows[0].views.len();
    let nt = rows[0].views[0].len();
    for (r, row) in rows.iter().enumerate() {
        if row.views.len() != nv {
            return Err(format!(
                "{}: row {r} has {} views, the first {nv}",
                path.display(),
                row.views.len()
            ));
        }
        if let Some(v) = row.views.iter().position(|v| v.len() != nt) {
            return Err(format!(
                "{}: row {r} view {v} has {} tiles, the first {nt}",
                path.display(),
                row.views[v].len()
            ));
        }
        for t in row.views.iter().flatten() {
            if (t.width, t.height) != (w0, h0) || t.rgb.len() != (w0 * h0 * 3) as usize {
                return Err(format!(
                    "{}: row {r} has a {}x{} tile of {} bytes; every tile must be {w0}x{h0} RGB",
                    path.display(),
                    t.width,
                    t.height,
                    t.rgb.len()
                ));
            }
        }
    }
    let s = sheet_scale(h0);
    let (tw, th) = (w0 * s, h0 * s);
    let (w, h) = sheet_size(rows.len() as u32, nv as u32, nt as u32, tw, th);
    let mut buf: Vec<u8> = SHEET_BACKGROUND
        .iter()
        .copied()
        .cycle()
        .take((w * h * 3) as usize)
        .collect();
    let row_y = |r: usize| SHEET_MARGIN + r as u32 * (SHEET_LABEL_H + th + SHEET_MARGIN);
    for (r, row) in rows.iter().enumerate() {
        let y0 = row_y(r) + SHEET_LABEL_H;
        let view_w = nt as u32 * (tw + SHEET_PAIR_GAP) - SHEET_PAIR_GAP;
        for (v, tiles) in row.views.iter().enumerate() {
            let x0 = SHEET_MARGIN + v as u32 * (view_w + SHEET_MARGIN);
            for (i, t) in tiles.iter().enumerate() {
                let x0 = x0 + i as u32 * (tw + SHEET_PAIR_GAP);
                for y in 0..th {
                    for x in 0..tw {
                        let src = (((y / s) * w0 + x / s) * 3) as usize;
                        let dst = (((y0 + y) * w + x0 + x) * 3) as usize;
                        buf[dst..dst + 3].copy_from_slice(&t.rgb[src..src + 3]);
                    }
                }
            }
        }
    }
    register_font();
    let pe = plot_err(path);
    {
        let root = BitMapBackend::with_buffer(&mut buf, (w, h)).into_drawing_area();
        let font = ("sans-serif", 13).into_font();
        for (r, row) in rows.iter().enumerate() {
            let y = row_y(r) as i32 + 2;
            let mut x = SHEET_MARGIN as i32;
            for part in &row.label {
                if let Some(c) = part.swatch {
                    root.draw(&Rectangle::new(
                        [(x, y + 1), (x + 11, y + 12)],
                        RGBColor(c[0], c[1], c[2]).filled(),
                    ))
                    .map_err(&pe)?;
                    x += 15;
                }
                let style = font.color(&RGBColor(230, 230, 230));
                root.draw(&Text::new(part.text.clone(), (x, y), style.clone()))
                    .map_err(&pe)?;
                x += root.estimate_text_size(&part.text, &style).map_err(&pe)?.0 as i32 + 4;
            }
        }
        root.present().map_err(&pe)?;
    }
    let mut bytes = vec![];
    sago_datasets::image_io::write_png_to(&mut bytes, path, w, h, 3, &buf)
        .map_err(|e| e.to_string())?;
    crate::write_atomic(path, &bytes).map_err(|e| format!("{}: {e}", path.display()))?;
    Ok((w, h))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn counters_round_trip_and_plots_render() {
        let mut p = PerfCounters::default();
        p.add("raster_fwd", 2.0e6, 1000);
        p.add("raster_fwd", 1.0e6, 1000);
        p.add("adam", 0.5e6, 0);
        let back = counters_from_json(&counters_json(&p)).unwrap();
        assert_eq!(back.kernels.len(), 2);
        assert_eq!(back.kernels["raster_fwd"].calls, 2);
        assert_eq!(back.kernels["raster_fwd"].items, 2000);
        let md = perf_markdown("t", &p);
        assert!(md.contains("| raster_fwd | 2 | 3.000 | 1500.00 |"), "{md}");
        let dir = std::env::temp_dir().join(format!("sago-report-test-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        plot_kernel_bars(&dir.join("k.png"), &p).unwrap();
        let c = [
            IterStats::point(50, 0.5, 15.0),
            IterStats::point(100, 0.3, 18.0),
        ];
        plot_curves(&dir.join("c.png"), &[("a", &c[..]), ("b", &c[..1])]).unwrap();
        plot_histogram(&dir.join("h.png"), &[1.0, 2.0, 2.5, 7.0]).unwrap();
        plot_histogram(&dir.join("h0.png"), &[]).unwrap();
        plot_curves(&dir.join("c0.png"), &[]).unwrap();
        plot_scaling(&dir.join("s.png"), &[("a", &[(1e6, 2.0), (4e6, 0.7)][..])]).unwrap();
        plot_scaling(&dir.join("s0.png"), &[]).unwrap();
        for f in ["k.png", "c.png", "h.png", "s.png"] {
            let img = sago_datasets::image_io::read_image(&dir.join(f)).unwrap();
            assert!(img.width > 100);
        }
        std::fs::remove_dir_all(&dir).ok();
    }
}
