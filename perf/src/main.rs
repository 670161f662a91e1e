//! sago-bench: device listing and kernel benchmarks. GPU times come from timestamp queries
//! around each dispatch (uploads excluded); CPU baselines run in the same process on the
//! same data. Every benchmark checks its GPU result before reporting it.

mod backbone;
mod bandwidth;
mod batch;
mod densify;
mod dispatch;
mod fit;
mod fox;
mod gemm;
mod gold_label;
mod gold_train;
mod mix;
mod raster;
mod reg3d;

use std::time::Instant;

use clap::{Parser, Subcommand};
use rand::{Rng, SeedableRng};
use rdst::{RadixKey, RadixSort as _};
use sago_engine::ops::scan::{Count, Scan};
use sago_engine::ops::sort::{passes, RadixSort, Ranking, SortBuffers, SortConfig};
use sago_engine::{Context, MemoryLocation, Recording};
use serde_json::json;

#[derive(Parser)]
#[command(name = "sago-bench", about = "sago kernel benchmarks", long_about = None)]
#[command(
    after_help = "Examples:\n  sago-bench devices\n  sago-bench sort --n 1M,4M,16M\n  \
                        sago-bench sort --n 4M --key-bits 45 --key64 --json\n  sago-bench scan --n 1M,16M,128M\n  sago-bench raster --json\n  sago-bench gemm\n  sago-bench gold-train --preset small\n  \
                        sago-bench backbone --backbone efficientnet-lite0 --layer 3 --image-size 128\n  \
                        sago-bench densify --n 30K,300K\n  sago-bench reg3d --m 1000 --k 5 --d 32,122 --json"
)]
struct Cli {
    #[command(subcommand)]
    cmd: Cmd,
}

#[derive(Subcommand)]
enum Cmd {
    /// List Vulkan devices with the limits that matter to sago.
    Devices {
        #[arg(long)]
        json: bool,
    },
    /// Radix sort of key-value pairs against std's sort_unstable and rdst (all cores), with the device's copy, gather and scatter bandwidth.
    Sort {
        /// Sizes, comma separated; K and M are binary (4M = 4194304).
        #[arg(long, default_value = "1M,4M,16M", value_parser = parse_sizes)]
        n: Sizes,
        /// Key bits to sort (≤ 32, or ≤ 64 with --key64).
        #[arg(long, default_value_t = 32)]
        key_bits: u32,
        /// 64-bit keys (low and high words).
        #[arg(long)]
        key64: bool,
        /// Timed repetitions (median reported), after one warm-up.
        #[arg(long, default_value_t = 5)]
        reps: usize,
        /// Keys per workgroup (default: the device's tuned value).
        #[arg(long)]
        block_keys: Option<u32>,
        /// Workgroup size in subgroups (default 1).
        #[arg(long)]
        subgroups_per_group: Option<u32>,
        /// Ranking: `ballot` or `lanes` (default: lanes on CPU devices, ballot on GPUs).
        #[arg(long)]
        ranking: Option<String>,
        #[arg(long)]
        json: bool,
    },
    /// Forward and backward rasterization at D = 0, 16, 122 (f16 and f32) with the device
    /// FMA ceiling and the host CPU peak measured in the same run.
    Raster {
        #[arg(long, default_value_t = 3)]
        reps: usize,
        /// Only the 128×128 synthetic scene.
        #[arg(long)]
        quick: bool,
        #[arg(long)]
        json: bool,
    },
    /// The nn GEMM (f32, f16 storage, f16 weights) at GOLD's shapes against the device FMA
    /// ceiling, the host CPU peak and a blocked CPU GEMM, measured in the same run.
    Gemm {
        #[arg(long, default_value_t = 3)]
        reps: usize,
        /// Only the 256³ product.
        #[arg(long)]
        quick: bool,
        /// Only the shapes whose label contains this text (e.g. `encoder`).
        #[arg(long)]
        shape: Option<String>,
        #[arg(long)]
        json: bool,
    },
    /// The fixed cost of one dispatch: a chain of tiny dispatches (a barrier between each
    /// two) and independent ones, wall-clock time against the time between timestamps.
    Dispatch {
        #[arg(long, default_value_t = 2000)]
        n: usize,
        /// Elements per dispatch (256: one workgroup).
        #[arg(long, default_value_t = 256)]
        elements: usize,
        #[arg(long, default_value_t = 5)]
        reps: usize,
        #[arg(long)]
        json: bool,
    },
    /// The nn_mix kernel (GOLD's decoder mixture and its two gradients) at GOLD's shapes,
    /// in GB/s, against its CPU twin on the same data.
    Mix {
        #[arg(long, default_value_t = 5)]
        reps: usize,
        #[arg(long)]
        json: bool,
    },
    /// GOLD labelling views per second (random weights in memory) with the device time per
    /// kernel in the ViT backbone and the GOLD model.
    GoldLabel {
        /// `patch` (official sizes), `dino` (ViT-B/8 at 224 + GOLD with 768 features) or
        /// `tiny-vit` (the test's tiny ViT).
        #[arg(long, default_value = "dino")]
        preset: String,
        /// A model configuration JSON (GoldConfig fields, as `sago-gold train --config`);
        /// replaces the preset. A model that reads cached features gets random ones.
        #[arg(long)]
        config: Option<std::path::PathBuf>,
        #[arg(long, default_value_t = 1)]
        views: u32,
        /// Also print the table per dispatch label (layer by layer).
        #[arg(long)]
        labels: bool,
        #[arg(long)]
        json: bool,
    },
    /// Frozen backbone views per second (`sago-gold features`' forward on a 128×128 view)
    /// with the device time per kernel; the fetched weights (fetched when missing) or a file.
    Backbone {
        /// `dinov2-vits14` or `efficientnet-lite0`.
        #[arg(long, default_value = "dinov2-vits14")]
        backbone: String,
        /// ViT block or EfficientNet stage (0: the last).
        #[arg(long, default_value_t = 5)]
        layer: usize,
        /// The backbone's input side (views are resized to it).
        #[arg(long, default_value_t = 224)]
        image_size: usize,
        /// Weights (safetensors) instead of the fetched file.
        #[arg(long)]
        weights: Option<std::path::PathBuf>,
        #[arg(long, default_value_t = 4)]
        views: u32,
        /// Also print the table per dispatch label (layer by layer).
        #[arg(long)]
        labels: bool,
        #[arg(long)]
        json: bool,
    },
    /// GOLD training images per second (forward, loss, backward, clipping and Adam) with
    /// the device time per kernel in forward / backward / optimiser.
    GoldTrain {
        /// `tiny` (CI model, 32×32), `small` (64×64, reduced widths) or `gso` (official).
        #[arg(long, default_value = "small")]
        preset: String,
        /// A model configuration JSON (GoldConfig fields, as `sago-gold train --config`);
        /// replaces the preset.
        #[arg(long)]
        config: Option<std::path::PathBuf>,
        /// Training options JSON (TrainOptions fields, as `sago-gold train --options`):
        /// whether the forward is sampled and the batch (τ and the seeds are run-time words:
        /// the step records once). Default: TrainOptions' defaults (sampled).
        #[arg(long)]
        options: Option<std::path::PathBuf>,
        #[arg(long, default_value_t = 4)]
        steps: u32,
        #[arg(long, default_value_t = 2)]
        batch: u32,
        /// Also print the table per dispatch label (layer by layer).
        #[arg(long)]
        labels: bool,
        #[arg(long)]
        json: bool,
    },
    /// Iterations per second of sago-fit on the standard scene (60 views of 128×128, ~30k
    /// Gaussians, D = 122), full and span identity, with the per-kernel breakdown.
    Fit {
        #[arg(long, default_value_t = 20)]
        iterations: u32,
        /// `full`, `span` or `both`.
        #[arg(long, default_value = "both")]
        identity: String,
        /// Views of the scene (default 60; 8 with --scaling).
        #[arg(long)]
        views: Option<u32>,
        #[arg(long, default_value_t = 128)]
        res: u32,
        /// Iterations per second over resolution × Gaussians × identity mode instead (a
        /// fixed count of random Gaussians per cell, no densification).
        #[arg(long)]
        scaling: bool,
        /// With --scaling: the resolutions (square, px).
        #[arg(long, default_value = "64,128,256,512", value_delimiter = ',')]
        scaling_res: Vec<u32>,
        /// With --scaling: the Gaussian counts.
        #[arg(long, default_value = "10000,30000,100000", value_delimiter = ',')]
        scaling_gaussians: Vec<usize>,
        /// With --scaling: `colour`, `span`, `full`, comma-separated.
        #[arg(long, default_value = "colour,span,full")]
        scaling_modes: String,
        /// With --scaling: iterations timed per cell (after views + 3 warm-up iterations).
        #[arg(long, default_value_t = 8)]
        scaling_iterations: u32,
        /// With --scaling: write the plot of it/s against pixels × Gaussians here (PNG).
        #[arg(long)]
        plot: Option<std::path::PathBuf>,
        /// Override one fit setting, KEY=VALUE in TOML (repeatable), as `sago-fit --set`,
        /// e.g. `--set span_lr_scale=1`.
        #[arg(long = "set", value_name = "KEY=VALUE")]
        set: Vec<String>,
        #[arg(long)]
        json: bool,
    },
    /// Colour-only fit of the real fox photos at ≤ MAX_SIZE px (PSNR target 22 dB after
    /// 3 000 iterations).
    FitFox {
        /// The fox capture (a folder with transforms.json).
        #[arg(long, default_value = "../shared/data/fox")]
        data: std::path::PathBuf,
        #[arg(long, default_value_t = 270)]
        max_size: u32,
        #[arg(long, default_value_t = 3000)]
        iterations: u32,
        /// Override one fit setting of the scaled schedule, KEY=VALUE in TOML (repeatable),
        /// e.g. `--set opacity_reset_interval=0`.
        #[arg(long = "set", value_name = "KEY=VALUE")]
        set: Vec<String>,
        #[arg(long)]
        json: bool,
    },
    /// Scenes per hour of `sago-fit --batch` and the peak RSS after every scene.
    Batch {
        /// Scenes in the batch (hard links to --distinct generated ones).
        #[arg(long, default_value_t = 200)]
        scenes: usize,
        #[arg(long, default_value_t = 8)]
        distinct: usize,
        #[arg(long, default_value_t = 100)]
        iterations: u32,
        #[arg(long, default_value_t = 60)]
        views: u32,
        #[arg(long, default_value_t = 128)]
        res: u32,
        /// Initial points per scene (= Gaussians; no densification yet).
        #[arg(long, default_value_t = 10_000)]
        points: u32,
        /// Scenes fitted at the same time.
        #[arg(long, default_value_t = 1)]
        concurrent: usize,
        /// `full` or `span`.
        #[arg(long, default_value = "full")]
        identity: String,
        /// Keep the run folder here (default: a temporary folder, removed).
        #[arg(long)]
        keep: Option<std::path::PathBuf>,
        #[arg(long)]
        json: bool,
    },
    /// One densification step (mark, scan, compaction of every group and Adam moment,
    /// opacity reset) on random Gaussians, against the CPU reference on the same data.
    Densify {
        /// Gaussian counts, comma separated; K and M are binary.
        #[arg(long, default_value = "30K,300K", value_parser = parse_sizes)]
        n: Sizes,
        #[arg(long, default_value_t = 5)]
        reps: usize,
        /// Identity feature channels (f16 with an f32 master copy where the device renders
        /// in f16, as in sago-fit). sago-fit's full identity has 122, which on lavapipe
        /// (128 MiB per binding) limits a step to about 275 000 Gaussians.
        #[arg(long, default_value_t = 32)]
        channels: usize,
        #[arg(long, default_value_t = 3)]
        sh_degree: u32,
        #[arg(long)]
        json: bool,
    },
    /// The 3D regulariser kernel (native f32 atomics and CAS) against the CPU reference.
    Reg3d {
        /// Sampled Gaussians.
        #[arg(long, default_value_t = 1000)]
        m: u32,
        /// Neighbours per sample.
        #[arg(long, default_value_t = 5)]
        k: u32,
        /// Feature widths D, comma separated.
        #[arg(long, value_delimiter = ',', default_value = "32,122")]
        d: Vec<u32>,
        /// Codebook entries.
        #[arg(long, default_value_t = 11)]
        codes: u32,
        /// Gaussians holding features (samples and neighbours are drawn among them).
        #[arg(long, default_value_t = 30_000)]
        gaussians: u32,
        #[arg(long, default_value_t = 5)]
        reps: usize,
        #[arg(long)]
        json: bool,
    },
    /// Exclusive scan of u32 against a serial CPU loop.
    Scan {
        #[arg(long, default_value = "1M,16M", value_parser = parse_sizes)]
        n: Sizes,
        #[arg(long, default_value_t = 5)]
        reps: usize,
        #[arg(long)]
        json: bool,
    },
}

#[derive(Clone, Debug)]
struct Sizes(Vec<usize>);

fn parse_sizes(s: &str) -> Result<Sizes, String> {
    let mut out = vec![];
    for part in s.split(',').map(str::trim).filter(|p| !p.is_empty()) {
        let (num, mul) = match part.chars().last() {
            Some('K' | 'k') => (&part[..part.len() - 1], 1usize << 10),
            Some('M' | 'm') => (&part[..part.len() - 1], 1 << 20),
            Some('G' | 'g') => (&part[..part.len() - 1], 1 << 30),
            _ => (part, 1),
        };
        let v: f64 = num
            .parse()
            .map_err(|_| format!("size `{part}` is not a number with an optional K/M/G suffix"))?;
        if v.is_nan() || v < 0.0 || v * mul as f64 > u32::MAX as f64 {
            return Err(format!("size `{part}` must be between 0 and 2^32 - 1"));
        }
        out.push((v * mul as f64) as usize);
    }
    if out.is_empty() {
        return Err("give at least one size".into());
    }
    Ok(Sizes(out))
}

/// The GOLD configuration a bench runs and its name in the report: the file's (checked)
/// when `config` is given, else the preset's.
fn gold_config(
    config: Option<&std::path::Path>,
    preset_name: &str,
    preset: fn(&str) -> Result<sago_engine::gold::GoldConfig, Box<dyn std::error::Error>>,
) -> Result<(sago_engine::gold::GoldConfig, String), Box<dyn std::error::Error>> {
    Ok(match config {
        Some(p) => {
            let c = sago_tools::gold::read_config(p)?;
            c.check().map_err(|e| format!("{}: {e}", p.display()))?;
            (c, p.display().to_string())
        }
        None => (preset(preset_name)?, preset_name.to_string()),
    })
}

fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(|a, b| a.total_cmp(b));
    v[v.len() / 2]
}

fn main() {
    let cli = Cli::parse();
    let result = match cli.cmd {
        Cmd::Devices { json } => devices(json),
        Cmd::Sort {
            n,
            key_bits,
            key64,
            reps,
            block_keys,
            subgroups_per_group,
            ranking,
            json,
        } => sort(
            &n.0,
            key_bits,
            key64,
            reps.max(1),
            Tuning {
                block_keys,
                subgroups_per_group,
                ranking,
            },
            json,
        ),
        Cmd::Scan { n, reps, json } => scan(&n.0, reps.max(1), json),
        Cmd::Densify {
            n,
            reps,
            channels,
            sh_degree,
            json,
        } => densify::run(&densify::Args {
            sizes: n.0,
            reps: reps.max(1),
            channels,
            sh_degree,
            json,
        }),
        Cmd::Reg3d {
            m,
            k,
            d,
            codes,
            gaussians,
            reps,
            json,
        } => reg3d::run(&reg3d::Args {
            samples: m,
            k,
            dims: d,
            codes,
            gaussians,
            reps: reps.max(1),
            json,
        }),
        Cmd::Raster { reps, quick, json } => raster::run(reps, json, quick),
        Cmd::Gemm {
            reps,
            quick,
            shape,
            json,
        } => gemm::run(reps.max(1), json, quick, shape.as_deref()),
        Cmd::Mix { reps, json } => mix::run(reps.max(1), json),
        Cmd::Dispatch {
            n,
            elements,
            reps,
            json,
        } => dispatch::run(n, elements.max(1), reps.max(1), json),
        Cmd::FitFox {
            data,
            max_size,
            iterations,
            set,
            json,
        } => fox::run(&data, max_size, iterations, &set, json),
        Cmd::GoldLabel {
            preset,
            config,
            views,
            labels,
            json,
        } => gold_label::run(&preset, config.as_deref(), views, labels, json),
        Cmd::Backbone {
            backbone,
            layer,
            image_size,
            weights,
            views,
            labels,
            json,
        } => backbone::run(
            &backbone,
            layer,
            image_size,
            weights.as_deref(),
            views,
            labels,
            json,
        ),
        Cmd::GoldTrain {
            preset,
            config,
            options,
            steps,
            batch,
            labels,
            json,
        } => gold_train::run(
            &preset,
            config.as_deref(),
            options.as_deref(),
            steps.max(1),
            batch.max(1),
            labels,
            json,
        ),
        Cmd::Batch {
            scenes,
            distinct,
            iterations,
            views,
            res,
            points,
            concurrent,
            identity,
            keep,
            json,
        } => {
            let identity = match identity.as_str() {
                "full" => sago_tools::fit::Identity::Full,
                "span" => sago_tools::fit::Identity::Span,
                o => {
                    eprintln!("sago-bench: --identity must be `full` or `span`, got `{o}`");
                    std::process::exit(1);
                }
            };
            batch::run(&batch::Args {
                scenes,
                distinct,
                iterations,
                views,
                res,
                points,
                concurrent,
                identity,
                keep,
                json,
            })
        }
        Cmd::Fit {
            scaling: true,
            views,
            scaling_res,
            scaling_gaussians,
            scaling_modes,
            scaling_iterations,
            plot,
            set,
            json,
            ..
        } => fit::Mode::parse(&scaling_modes)
            .map_err(Into::into)
            .and_then(|modes| {
                if scaling_res.contains(&0) || scaling_gaussians.contains(&0) {
                    return Err("--scaling-res and --scaling-gaussians must be positive".into());
                }
                fit::scaling(&fit::Scaling {
                    res: scaling_res,
                    gaussians: scaling_gaussians,
                    modes,
                    views: views.unwrap_or(8).max(1),
                    measure: scaling_iterations.max(1),
                    plot,
                    sets: set,
                    json,
                })
            }),
        Cmd::Fit {
            iterations,
            identity,
            views,
            res,
            set,
            json,
            ..
        } => {
            let views = views.unwrap_or(60);
            use sago_tools::fit::Identity;
            let ids: &[Identity] = match identity.as_str() {
                "full" => &[Identity::Full],
                "span" => &[Identity::Span],
                "both" => &[Identity::Full, Identity::Span],
                _ => &[],
            };
            if ids.is_empty() {
                Err(format!("--identity must be full, span or both, got `{identity}`").into())
            } else {
                fit::run(iterations, ids, views, res, &set, json)
            }
        }
    };
    if let Err(e) = result {
        eprintln!("sago-bench: {e}");
        std::process::exit(1);
    }
}

type Res = Result<(), Box<dyn std::error::Error>>;

fn devices(as_json: bool) -> Res {
    let list = sago_engine::list_devices()?;
    if list.is_empty() {
        return Err(Box::new(sago_engine::Error::NoDevice(String::new())));
    }
    if as_json {
        for (d, ok) in &list {
            let mut v = serde_json::to_value(d)?;
            v["usable"] = json!(ok.is_ok());
            if let Err(why) = ok {
                v["unusable_because"] = json!(why);
            }
            println!("{v}");
        }
        return Ok(());
    }
    for (d, ok) in &list {
        println!(
            "[{}] {} ({}, Vulkan {}, {})",
            d.index, d.name, d.kind, d.api_version, d.driver
        );
        if let Err(why) = ok {
            println!("    not usable: lacks {why}");
        }
        println!(
            "    subgroup {} (min {}, max {}, size control {}), shared memory {} KiB, {} invocations/group",
            d.subgroup_size,
            d.min_subgroup_size,
            d.max_subgroup_size,
            d.subgroup_size_control,
            d.max_shared_memory / 1024,
            d.max_workgroup_invocations
        );
        println!(
            "    max storage range {} MiB, max allocation {} MiB, push constants {} B, driver version {:#x}",
            d.max_storage_buffer_range >> 20,
            d.max_allocation_size >> 20,
            d.max_push_constants,
            d.driver_version
        );
        println!(
            "    fp16 arithmetic {}, 16-bit storage {}, int64 {}, f32 atomic add buffer/shared {}/{}, \
             buffer device address {}, timestamps {}",
            d.shader_float16,
            d.storage_16bit,
            d.shader_int64,
            d.buffer_float32_atomic_add,
            d.shared_float32_atomic_add,
            d.buffer_device_address,
            d.timestamps
        );
    }
    Ok(())
}

// The value rides along with the key, as in the GPU sort; only the key is read.
#[derive(Clone, Copy)]
#[allow(dead_code)]
struct Pair32<const L: usize> {
    key: u32,
    val: u32,
}
impl<const L: usize> RadixKey for Pair32<L> {
    const LEVELS: usize = L;
    #[inline]
    fn get_level(&self, level: usize) -> u8 {
        (self.key >> (level * 8)) as u8
    }
}

#[derive(Clone, Copy)]
#[allow(dead_code)]
struct Pair64<const L: usize> {
    key: u64,
    val: u32,
}
impl<const L: usize> RadixKey for Pair64<L> {
    const LEVELS: usize = L;
    #[inline]
    fn get_level(&self, level: usize) -> u8 {
        (self.key >> (level * 8)) as u8
    }
}

/// Median seconds of `reps` runs of `f` on fresh copies of `data` (copy not timed).
fn time_cpu<T: Clone>(data: &[T], reps: usize, f: impl Fn(&mut Vec<T>)) -> f64 {
    let mut times = vec![];
    for _ in 0..reps + 1 {
        let mut v = data.to_vec();
        let t = Instant::now();
        f(&mut v);
        times.push(t.elapsed().as_secs_f64());
        std::hint::black_box(&v);
    }
    times.remove(0);
    median(times)
}

/// rdst with the fewest byte levels covering `key_bits` (all cores through rayon).
fn rdst_seconds(keys: &[u64], key_bits: u32, key64: bool, reps: usize) -> f64 {
    macro_rules! run {
        ($ty:ident, $kt:ty, $($l:literal),*) => {
            match passes(key_bits) as usize {
                $($l => {
                    let v: Vec<$ty<$l>> = keys.iter().enumerate().map(|(i, &k)| $ty { key: k as $kt, val: i as u32 }).collect();
                    time_cpu(&v, reps, |v| v.radix_sort_unstable())
                })*
                _ => unreachable!("key bits validated"),
            }
        };
    }
    if key64 {
        run!(Pair64, u64, 1, 2, 3, 4, 5, 6, 7, 8)
    } else {
        run!(Pair32, u32, 1, 2, 3, 4)
    }
}

struct Tuning {
    block_keys: Option<u32>,
    subgroups_per_group: Option<u32>,
    ranking: Option<String>,
}

fn sort(
    sizes: &[usize],
    key_bits: u32,
    key64: bool,
    reps: usize,
    tuning: Tuning,
    as_json: bool,
) -> Res {
    let max_bits = if key64 { 64 } else { 32 };
    if key_bits == 0 || key_bits > max_bits {
        return Err(format!(
            "--key-bits must be in 1..={max_bits}{}",
            if key64 { "" } else { " (use --key64 for more)" }
        )
        .into());
    }
    let ctx = Context::new()?;
    let info = ctx.info().clone();
    let threads = std::thread::available_parallelism()
        .map(|n| n.get())
        .unwrap_or(1);
    let mask = if key_bits == 64 {
        u64::MAX
    } else {
        (1u64 << key_bits) - 1
    };
    let n_passes = passes(key_bits);
    let mut cfg = SortConfig::for_device(&ctx);
    if let Some(b) = tuning.block_keys {
        cfg.block_keys = b;
    }
    if let Some(s) = tuning.subgroups_per_group {
        cfg.subgroups_per_group = s;
    }
    match tuning.ranking.as_deref() {
        None => {}
        Some("ballot") => cfg.ranking = Ranking::Ballot,
        Some("lanes") => cfg.ranking = Ranking::LaneCounters,
        Some(other) => {
            return Err(format!("--ranking must be `ballot` or `lanes`, got `{other}`").into())
        }
    }
    // Bytes per pair per pass: histogram reads one key word; scatter reads and writes the
    // key word(s) and the value (lane counters read the digit's key word once more to
    // count). The scanned histogram adds a little on top (computed below).
    let words = if key64 { 2 } else { 1 };
    let lanes_extra = if cfg.ranking == Ranking::LaneCounters {
        4.0
    } else {
        0.0
    };
    let pass_bytes = 4.0 + lanes_extra + 2.0 * (4.0 * words as f64 + 4.0);
    if !as_json {
        println!(
            "device: {} ({}); CPU baselines on {threads} threads; {} key bits, {n_passes} passes",
            info.name, info.kind, key_bits
        );
    }
    for &n in sizes {
        let mut rng = rand_pcg::Pcg64::seed_from_u64(n as u64);
        let keys: Vec<u64> = (0..n).map(|_| rng.gen::<u64>() & mask).collect();
        let lo: Vec<u32> = keys.iter().map(|&k| k as u32).collect();
        let hi: Vec<u32> = keys.iter().map(|&k| (k >> 32) as u32).collect();
        let vals: Vec<u32> = (0..n as u32).collect();
        let pad = |v: &[u32]| if v.is_empty() { vec![0] } else { v.to_vec() };

        let sorter = RadixSort::with_config(&ctx, n as u32, key64, cfg)?;
        let orig_lo = ctx.buffer_from("bench.orig_keys", &pad(&lo))?;
        let orig_hi = ctx.buffer_from("bench.orig_keys_hi", &pad(&hi))?;
        let orig_vals = ctx.buffer_from("bench.orig_values", &pad(&vals))?;
        let bytes = (n.max(1) * 4) as u64;
        let k = ctx.buffer("bench.keys", bytes, MemoryLocation::Device)?;
        let kh = ctx.buffer("bench.keys_hi", bytes, MemoryLocation::Device)?;
        let v = ctx.buffer("bench.values", bytes, MemoryLocation::Device)?;
        let mut rec = Recording::new();
        rec.copy(&orig_lo, &k);
        rec.copy(&orig_vals, &v);
        if key64 {
            rec.copy(&orig_hi, &kh);
        }
        let sb = SortBuffers {
            keys: &k,
            keys_hi: key64.then_some(&kh),
            values: &v,
        };
        sorter.record(&mut rec, &sb, &Count::Host(n as u32), key_bits)?;
        let prog = ctx.build(&rec)?;
        ctx.run(&prog)?; // warm-up (pipeline creation, first touch)
                         // Check the result: keys ascending and values a permutation consistent with them.
        let got_v: Vec<u32> = ctx.download_vec(&v, n)?;
        let got_k: Vec<u32> = ctx.download_vec(&k, n)?;
        for i in 0..n {
            let src = got_v[i] as usize;
            if src >= n || got_k[i] != lo[src] || (i > 0 && keys[got_v[i - 1] as usize] > keys[src])
            {
                return Err(format!("GPU sort of {n} pairs is wrong at position {i}").into());
            }
        }
        ctx.reset_perf();
        let mut gpu = vec![];
        for _ in 0..reps {
            ctx.run(&prog)?;
            gpu.push(prog.last_gpu_ns() * 1e-9);
        }
        let gpu_s = median(gpu);
        let perf = ctx.perf();
        drop((prog, rec, sorter, orig_lo, orig_hi, orig_vals, k, kh, v));

        let std_s = if key64 {
            let v: Vec<(u64, u32)> = keys.iter().copied().zip(0..).collect();
            time_cpu(&v, reps, |v| v.sort_unstable_by_key(|p| p.0))
        } else {
            let v: Vec<(u32, u32)> = lo.iter().copied().zip(0..).collect();
            time_cpu(&v, reps, |v| v.sort_unstable_by_key(|p| p.0))
        };
        let rdst_s = rdst_seconds(&keys, key_bits, key64, reps);
        let rate = |s: f64| if s > 0.0 { n as f64 / s } else { f64::INFINITY };
        let best_cpu = rate(std_s).max(rate(rdst_s));
        let blocks = (n as u64).div_ceil(cfg.block_keys as u64);
        let hist_bytes = blocks as f64 * 256.0 * 4.0 * 4.0 / n.max(1) as f64;
        let moved = pass_bytes + hist_bytes;
        // The device's ceilings in the same run, and what this sort's traffic would take at
        // them: every byte at the best streaming rate of a kernel, or the histogram pass at
        // that rate and each key and value word the scatter places as one move of the
        // `scatter` pattern (a random permutation: the scatter's worst case).
        let bw = bandwidth::measure(&ctx, n, reps)?;
        let floor_streaming = n_passes as f64 * n as f64 * moved / bw.streaming() / 1e9;
        let hist_pass = 4.0 + lanes_extra + hist_bytes;
        let scattered_words = (words + 1) as f64;
        let floor_scatter = n_passes as f64
            * n as f64
            * (hist_pass / bw.streaming()
                + scattered_words * 12.0 / bw.of(sago_engine::ops::bandwidth::Pattern::Scatter))
            / 1e9;
        let line = json!({
            "bench": "sort",
            "n": n,
            "key_bits": key_bits,
            "key64": key64,
            "device": info.name,
            "device_kind": info.kind,
            "ranking": format!("{:?}", cfg.ranking),
            "block_keys": cfg.block_keys,
            "gpu_pairs_per_s": rate(gpu_s),
            "gpu_ms": gpu_s * 1e3,
            "cpu_threads": threads,
            "cpu_baselines": {
                "std_sort_unstable": rate(std_s),
                "rdst": rate(rdst_s),
            },
            "ratio_vs_best_cpu": rate(gpu_s) / best_cpu,
            "passes": n_passes,
            "bytes_per_pair_per_pass": moved,
            "lower_bound_bytes_per_pair_per_pass": if key64 { 32 } else { 20 },
            "effective_gb_per_s": moved * n_passes as f64 * n as f64 / gpu_s / 1e9,
            "device_bandwidth_gb_per_s": bw.json(),
            "floor_ms_at_streaming_rate": floor_streaming * 1e3,
            "ratio_vs_best_cpu_at_streaming_rate": rate(floor_streaming) / best_cpu,
            "floor_ms_at_scatter_rate": floor_scatter * 1e3,
            "per_kernel": perf.json()["kernels"],
        });
        if as_json {
            println!("{line}");
        } else {
            println!(
                "sort n={n:>10}: GPU {:>9.3} ms = {:>8.2} Mpairs/s | std sort_unstable {:>8.2} | rdst ({threads} threads) {:>8.2} Mpairs/s | GPU/best CPU {:.2}x",
                gpu_s * 1e3,
                rate(gpu_s) / 1e6,
                rate(std_s) / 1e6,
                rate(rdst_s) / 1e6,
                rate(gpu_s) / best_cpu
            );
            println!(
                "    {moved:.2} B/pair/pass moved (reduce-then-scan lower bound {} B), {:.2} GB/s effective",
                if key64 { 32 } else { 20 },
                moved * n_passes as f64 * n as f64 / gpu_s / 1e9
            );
            println!(
                "    device memory: {}; this sort's bytes at the best kernel streaming rate take {:.3} ms ({:.2} Mpairs/s, {:.2}x the best CPU), with scattered writes at the scatter rate {:.3} ms",
                bw.line(),
                floor_streaming * 1e3,
                rate(floor_streaming) / 1e6,
                rate(floor_streaming) / best_cpu,
                floor_scatter * 1e3
            );
            print!("{}", indent(&perf.table()));
        }
    }
    ctx.close()?;
    Ok(())
}

fn indent(s: &str) -> String {
    s.lines().map(|l| format!("    {l}\n")).collect()
}

fn scan(sizes: &[usize], reps: usize, as_json: bool) -> Res {
    let ctx = Context::new()?;
    let info = ctx.info().clone();
    if !as_json {
        println!("device: {} ({})", info.name, info.kind);
    }
    for &n in sizes {
        let mut rng = rand_pcg::Pcg64::seed_from_u64(n as u64);
        let data: Vec<u32> = (0..n).map(|_| rng.gen_range(0..16)).collect();
        let src = ctx.buffer_from("bench.src", if n == 0 { &[0u32][..] } else { &data })?;
        let dst = ctx.buffer("bench.dst", (n.max(1) * 4) as u64, MemoryLocation::Device)?;
        let scan = Scan::new(&ctx, n as u32)?;
        let mut rec = Recording::new();
        scan.record(
            &mut rec,
            &src.all(),
            &dst.all(),
            &Count::Host(n as u32),
            None,
        )?;
        let prog = ctx.build(&rec)?;
        ctx.run(&prog)?;
        let got: Vec<u32> = ctx.download_vec(&dst, n)?;
        let mut run = 0u32;
        for (i, &x) in data.iter().enumerate() {
            if got[i] != run {
                return Err(format!("GPU scan of {n} is wrong at {i}").into());
            }
            run = run.wrapping_add(x);
        }
        ctx.reset_perf();
        let mut gpu = vec![];
        for _ in 0..reps {
            ctx.run(&prog)?;
            gpu.push(prog.last_gpu_ns() * 1e-9);
        }
        let gpu_s = median(gpu);
        let perf = ctx.perf();
        drop((prog, rec, scan, src, dst));
        let cpu_s = time_cpu(&data, reps, |v| {
            let mut run = 0u32;
            for x in v.iter_mut() {
                let t = *x;
                *x = run;
                run = run.wrapping_add(t);
            }
        });
        let rate = |s: f64| if s > 0.0 { n as f64 / s } else { f64::INFINITY };
        let line = json!({
            "bench": "scan",
            "n": n,
            "device": info.name,
            "gpu_elems_per_s": rate(gpu_s),
            "gpu_ms": gpu_s * 1e3,
            "cpu_baselines": { "serial_loop": rate(cpu_s) },
            "per_kernel": perf.json()["kernels"],
        });
        if as_json {
            println!("{line}");
        } else {
            println!(
                "scan n={n:>10}: GPU {:>9.3} ms = {:>9.2} Melem/s | serial CPU loop {:>9.2} Melem/s",
                gpu_s * 1e3,
                rate(gpu_s) / 1e6,
                rate(cpu_s) / 1e6
            );
            print!("{}", indent(&perf.table()));
        }
    }
    ctx.close()?;
    Ok(())
}
