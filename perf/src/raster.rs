//! `sago-bench raster`: forward and backward rasterization at D = 0, 16, 122 identity
//! channels in f16 and f32, on the real garden scene (648×420) and synthetic scenes
//! (128×128, 256×256), beside two ceilings measured in the same run: the device's own FMA
//! rate (`fma_peak`) and the host CPU's native FMA peak on all cores.
//!
//! FLOP model (per Gaussian–pixel evaluation, i.e. per list entry a pixel walks before it
//! stops): forward 20 per walk of the list (geometry is recomputed on each of the
//! ceil(D / chunk) walks, `raster::feature_chunk`) + 2·D, backward 44 + 4·D. Evaluations are counted exactly from the frame:
//! Σ over pixels of (last contributor − tile start).

use std::time::Instant;

use rand::{Rng, SeedableRng};
use sago_engine::kernels::FMA_PEAK;
use sago_engine::raster::{
    feature_grad_stride, Camera, FrameBuffers, GaussianBuffers, GaussiansHost, GradBuffers,
    ParamGrads, Precision, Rasterizer, TILE,
};
use sago_engine::{Context, Dispatch, MemoryLocation, Recording};
use serde_json::json;

sago_engine::push_constants! {
    /// Mirror of `Push` in kernels/fma_peak.comp.
    pub struct FmaPush {
        pub iters: u32,
        pub seed: f32,
    }
}

type Res<T> = Result<T, Box<dyn std::error::Error>>;

/// Device FMA rate in GFLOP/s (median of 3 runs).
pub fn device_fma(ctx: &Context) -> Res<f64> {
    let groups = 512u32;
    let iters = 4096u32;
    let out = ctx.buffer("bench.fma", groups as u64 * 256 * 4, MemoryLocation::Device)?;
    let mut rec = Recording::new();
    rec.dispatch(
        Dispatch::new(&FMA_PEAK)
            .groups([groups, 1, 1])
            .bind("sums", &out)
            .push(&FmaPush { iters, seed: 0.5 }),
    );
    let prog = ctx.build(&rec)?;
    ctx.run(&prog)?;
    let mut t = vec![];
    for _ in 0..3 {
        ctx.run(&prog)?;
        t.push(prog.last_gpu_ns() * 1e-9);
    }
    t.sort_by(|a, b| a.total_cmp(b));
    let flops = groups as f64 * 256.0 * iters as f64 * 8.0 * 4.0 * 2.0;
    Ok(flops / t[1] / 1e9)
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
unsafe fn fma_loop_avx2(iters: usize, seed: f32) -> f32 {
    use std::arch::x86_64::*;
    let b = _mm256_set1_ps(0.9999);
    let c = _mm256_set1_ps(1e-4);
    let mut a = [_mm256_set1_ps(seed); 10];
    for (k, v) in a.iter_mut().enumerate() {
        *v = _mm256_add_ps(*v, _mm256_set1_ps(k as f32 * 0.01));
    }
    for _ in 0..iters {
        for v in a.iter_mut() {
            *v = _mm256_fmadd_ps(*v, b, c);
        }
    }
    let mut out = [0f32; 8];
    let mut s = _mm256_setzero_ps();
    for v in a {
        s = _mm256_add_ps(s, v);
    }
    _mm256_storeu_ps(out.as_mut_ptr(), s);
    out.iter().sum()
}

fn fma_loop_portable(iters: usize, seed: f32) -> f32 {
    let mut a = [[seed; 8]; 10];
    for _ in 0..iters {
        for v in a.iter_mut() {
            for x in v.iter_mut() {
                *x = *x * 0.9999 + 1e-4;
            }
        }
    }
    a.iter().flatten().sum()
}

/// Host CPU FMA peak on all cores in GFLOP/s, and how it was measured.
pub fn cpu_peak() -> (f64, &'static str) {
    let threads = std::thread::available_parallelism()
        .map(|n| n.get())
        .unwrap_or(1);
    #[cfg(target_arch = "x86_64")]
    let avx2 = is_x86_feature_detected!("avx2") && is_x86_feature_detected!("fma");
    #[cfg(not(target_arch = "x86_64"))]
    let avx2 = false;
    let iters = 20_000_000usize;
    let t = Instant::now();
    std::thread::scope(|s| {
        for i in 0..threads {
            s.spawn(move || {
                #[cfg(target_arch = "x86_64")]
                if avx2 {
                    // SAFETY: the features were detected at run time just above.
                    return std::hint::black_box(unsafe { fma_loop_avx2(iters, i as f32) });
                }
                std::hint::black_box(fma_loop_portable(iters / 8, i as f32))
            });
        }
    });
    let secs = t.elapsed().as_secs_f64();
    let per_thread = if avx2 {
        iters as f64 * 10.0 * 8.0 * 2.0
    } else {
        (iters / 8) as f64 * 80.0 * 2.0
    };
    (
        per_thread * threads as f64 / secs / 1e9,
        if avx2 {
            "avx2+fma, all cores"
        } else {
            "portable mul-add, all cores"
        },
    )
}

fn with_channels(g: &GaussiansHost, d: usize, seed: u64) -> GaussiansHost {
    let mut r = rand_pcg::Pcg64::seed_from_u64(seed);
    GaussiansHost {
        channels: d,
        features: (0..g.len() * d).map(|_| r.gen_range(-1.0..1.0)).collect(),
        ..g.clone()
    }
}

/// Runs every configuration; prints JSON lines or a table.
pub fn run(reps: usize, as_json: bool, quick: bool) -> Res<()> {
    let ctx = Context::new()?;
    let info = ctx.info().clone();
    let fma = device_fma(&ctx)?;
    let (peak, how) = cpu_peak();
    let fma_line = json!({"bench": "device_fma", "gflops": fma, "device": info.name});
    let peak_line = json!({"bench": "peak", "gflops": peak, "how": how, "threads": std::thread::available_parallelism().map(|n| n.get()).unwrap_or(1)});
    if as_json {
        println!("{fma_line}\n{peak_line}");
    } else {
        println!("device: {} ({}); device FMA ceiling {fma:.1} GFLOP/s; host CPU peak {peak:.1} GFLOP/s ({how})", info.name, info.kind);
    }
    let mut scenes: Vec<(String, GaussiansHost, Camera)> = vec![];
    let garden = sago_tests::garden_path();
    if garden.exists() {
        let (g, cam, _) = sago_tests::garden_scene(&garden)?;
        scenes.push(("garden".into(), g, cam));
    } else if !as_json {
        println!(
            "(garden scene absent at {}; synthetic scenes only)",
            garden.display()
        );
    }
    for (res, n) in [(128u32, 20_000usize), (256, 60_000)] {
        scenes.push((
            format!("synthetic{res}"),
            sago_tests::scene(n, 0, 1, res as u64),
            sago_tests::camera(res, res),
        ));
    }
    if quick {
        scenes.retain(|s| s.0 == "synthetic128");
    }
    let precisions: Vec<Precision> = if Precision::for_device(&ctx) == Precision::F16 {
        vec![Precision::F16, Precision::F32]
    } else {
        vec![Precision::F32]
    };
    for (name, base, cam) in &scenes {
        let mut d0_ms = None;
        for d in [0usize, 16, 122] {
            let g = with_channels(base, d, 7 + d as u64);
            for &precision in &precisions {
                let r = bench_one(&ctx, &g, cam, precision, reps)?;
                let chunk = sago_engine::raster::RasterTuning::from_env()?
                    .feature_chunk
                    .unwrap_or_else(|| sago_engine::raster::feature_chunk(&ctx, d as u32));
                let walks = (d as u32).div_ceil(chunk).max(1) as f64;
                let fwd_flops = r.evals * (20.0 * walks + 2.0 * d as f64);
                let bwd_flops = r.evals * (44.0 + 4.0 * d as f64);
                let raster_s = (r.raster_fwd_ms + r.raster_bwd_ms) * 1e-3;
                let gflops = (fwd_flops + bwd_flops) / raster_s / 1e9;
                let total_ms = r.raster_fwd_ms + r.raster_bwd_ms;
                if d == 0 && precision == Precision::F32 {
                    d0_ms = Some(total_ms);
                }
                let line = json!({
                    "bench": "raster",
                    "scene": name,
                    "width": cam.width,
                    "height": cam.height,
                    "gaussians": g.len(),
                    "channels": d,
                    "precision": match precision { Precision::F16 => "f16", Precision::F32 => "f32" },
                    "fwd_ms": r.fwd_ms,
                    "bwd_ms": r.bwd_ms,
                    "raster_fwd_ms": r.raster_fwd_ms,
                    "raster_bwd_ms": r.raster_bwd_ms,
                    "intersections": r.intersections,
                    "evaluations": r.evals,
                    "evals_per_s": r.evals / raster_s,
                    "gflops": gflops,
                    "share_of_device_fma": gflops / fma,
                    "time_ratio_vs_d0": d0_ms.map(|t0| total_ms / t0),
                    "flop_ratio_vs_d0": (20.0 * walks + 2.0 * d as f64 + 44.0 + 4.0 * d as f64) / 64.0,
                    "device": info.name,
                });
                if as_json {
                    println!("{line}");
                } else {
                    println!(
                        "{name:<12} {}x{} N={:>6} D={d:>3} {:<3}: fwd {:>8.2} ms (raster {:>8.2}) bwd {:>8.2} ms (raster {:>8.2}) | {:.3e} evals/s, {:.2} GFLOP/s = {:.0}% of device FMA",
                        cam.width,
                        cam.height,
                        g.len(),
                        line["precision"].as_str().unwrap_or(""),
                        r.fwd_ms,
                        r.raster_fwd_ms,
                        r.bwd_ms,
                        r.raster_bwd_ms,
                        r.evals / raster_s,
                        gflops,
                        100.0 * gflops / fma
                    );
                }
            }
        }
    }
    ctx.close()?;
    Ok(())
}

struct One {
    fwd_ms: f64,
    bwd_ms: f64,
    raster_fwd_ms: f64,
    raster_bwd_ms: f64,
    intersections: u32,
    evals: f64,
}

fn bench_one(
    ctx: &Context,
    g: &GaussiansHost,
    cam: &Camera,
    precision: Precision,
    reps: usize,
) -> Res<One> {
    let n = g.len() as u32;
    let d = g.channels as u32;
    let buffers = GaussianBuffers::upload_with(ctx, g, precision)?;
    // Size the intersection lists with one render (it grows them on overflow).
    let mut raster = Rasterizer::new(ctx, n, n.saturating_mul(4).max(1 << 16))?;
    let frame = raster.render(&buffers, cam, g.sh_degree, [0.0; 3])?;
    let evals: f64 = (0..(cam.width * cam.height) as usize)
        .map(|p| {
            let (x, y) = (p as u32 % cam.width, p as u32 / cam.width);
            let tile = ((y / TILE) * cam.tiles_x() + x / TILE) as usize;
            (frame.last[p] - frame.ranges[tile][0]) as f64
        })
        .sum();
    let out = FrameBuffers::new(ctx, cam.width, cam.height, d, precision)?;
    let g2 = GradBuffers::new(ctx, n, d)?;
    let g3 = ParamGrads::new(ctx, n, g.sh_degree)?;
    let px = (cam.width * cam.height) as u64;
    let d_rgb = ctx.buffer("bench.d_rgb", px * 12, MemoryLocation::Device)?;
    let d_feat = ctx.buffer(
        "bench.d_features",
        (px * 4 * feature_grad_stride(d) as u64).max(4),
        MemoryLocation::Device,
    )?;
    let mut rec = Recording::new();
    rec.fill(&d_rgb, 0x3c23d70a); // 0.01f32
    rec.fill(&d_feat, 0x3c23d70a);
    raster.record_forward(&mut rec, &buffers, cam, g.sh_degree, [0.0; 3], &out)?;
    g2.record_zero(&mut rec);
    raster.record_backward(
        &mut rec, &buffers, cam, [0.0; 3], &out, &d_rgb, &d_feat, &g2, false,
    )?;
    raster.record_project_backward(&mut rec, &buffers, cam, g.sh_degree, &g2, &g3)?;
    let prog = ctx.build(&rec)?;
    ctx.run(&prog)?;
    let mut samples = vec![];
    for _ in 0..reps.max(1) {
        ctx.run(&prog)?;
        let t = prog.last_timings();
        let sum = |f: &dyn Fn(&str) -> bool| {
            t.iter()
                .filter(|(l, _)| f(l))
                .map(|(_, ns)| ns)
                .sum::<f64>()
                / 1e6
        };
        let bwd = |l: &str| l.starts_with("raster_bwd") || l == "project_bwd";
        samples.push((
            sum(&|l| !bwd(l)),
            sum(&bwd),
            sum(&|l| l.starts_with("raster_fwd")),
            sum(&|l| l.starts_with("raster_bwd")),
        ));
    }
    samples.sort_by(|a, b| (a.0 + a.1).total_cmp(&(b.0 + b.1)));
    let m = samples[samples.len() / 2];
    drop((prog, rec, raster, out, g2, g3, buffers, d_rgb, d_feat));
    Ok(One {
        fwd_ms: m.0,
        bwd_ms: m.1,
        raster_fwd_ms: m.2,
        raster_bwd_ms: m.3,
        intersections: frame.intersections,
        evals,
    })
}
