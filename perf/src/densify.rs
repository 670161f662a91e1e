//! `sago-bench densify`: one device densification step as `sago-fit` runs it
//! (`engine/src/densify.rs`): `densify_mark` and the slot scan (`Densifier::record_mark`), the
//! 4-byte read-back of the new count, `densify_apply` of the six parameter groups (means,
//! log-scales, quaternions, opacity, SH, identity features; f16 features with an f32 master
//! copy where the device renders in f16) and both Adam moments of each, then
//! `opacity_reset` on the new opacities. Inputs are synthetic random Gaussians with random
//! accumulated statistics (a mid-training mix of keeps, clones, splits and prunes, see
//! [`synthetic`]), kept clear of every threshold as in tests/densify.rs so that the f32
//! kernels and the f64 reference take the same decisions. The CPU reference
//! (`engine/src/reference/densify.rs`: `mark`, the slot count, `apply` of every group and
//! moment, plus the reset as a plain loop; single thread) runs on the same data in the same
//! process; the device decisions, new count and every compacted array are checked against it
//! before anything is reported. Device time is the sum of the dispatches' timestamp queries
//! (median of `--reps`, after one checked run); the wall time adds submission and read-back.

use std::time::Instant;

use rand::{Rng, SeedableRng};
use sago_engine::densify::{
    record_opacity_reset, Densifier, DensifyParams, DensifyStats, GroupKind, KEEP_A, KEEP_B,
    KIND_CLONE, KIND_MASK, KIND_SPLIT,
};
use sago_engine::raster::Precision;
use sago_engine::reference::densify as refd;
use sago_engine::{Buffer, Context, MemoryLocation, Recording};
use serde_json::json;

use crate::{indent, median};

type Res<T = ()> = Result<T, Box<dyn std::error::Error>>;

/// Split children's means, kernel f32 against reference f64 (as in tests/densify.rs).
const MEANS_ATOL: f32 = 5e-6;
/// Split children's log-scales (as in tests/densify.rs).
const LOG_SCALE_ATOL: f32 = 1e-6;
/// The opacity cap of `sago-fit`'s opacity reset.
const RESET_OPACITY: f32 = 0.01;
const NAMES: [&str; 6] = sago_engine::densify::GROUP_NAMES;

pub struct Args {
    pub sizes: Vec<usize>,
    pub reps: usize,
    pub channels: usize,
    pub sh_degree: u32,
    pub json: bool,
}

/// The thresholds of tests/densify.rs (size tests on, growing).
fn params() -> DensifyParams {
    DensifyParams {
        grad_threshold: 2e-4,
        clone_scale: 0.05,
        min_opacity: 0.005,
        size_tests: Some((20, 0.5)),
        grow: true,
        seed: 12345,
    }
}

/// Host copy of the model before the step.
struct Host {
    grad_sum: Vec<f32>,
    seen: Vec<u32>,
    max_radius: Vec<u32>,
    /// The six parameter groups, in [`NAMES`] order.
    groups: Vec<Vec<f32>>,
    /// Adam (m, v) of each group.
    moments: Vec<[Vec<f32>; 2]>,
}

/// A mid-training mix, every value at least 2% from its threshold: ~10% of the Gaussians
/// unseen, ~10% of the others over the gradient threshold (about half small enough to clone),
/// 5% transparent, 5% too wide on screen, 10% too big in the world (half of them with
/// children still too big).
fn synthetic(n: usize, strides: &[usize; 6], p: &DensifyParams, seed: u64) -> Host {
    let mut r = rand_pcg::Pcg64::seed_from_u64(seed);
    let r = &mut r;
    let (max_r, big_s) = p.size_tests.unwrap_or((20, 0.5));
    let clone_s = p.clone_scale;
    let seen: Vec<u32> = (0..n)
        .map(|_| {
            if r.gen_bool(0.1) {
                0
            } else {
                r.gen_range(1..=4)
            }
        })
        .collect();
    let grad_sum = seen
        .iter()
        .map(|&s| {
            let f: f32 = r.gen_range(1.02..4.0);
            let g = if r.gen_bool(0.1) { f } else { 1.0 / f };
            p.grad_threshold * g * s as f32
        })
        .collect();
    let max_radius = (0..n)
        .map(|_| match r.gen_bool(0.05) {
            true => r.gen_range(max_r + 1..max_r.saturating_mul(3)),
            false => r.gen_range(0..=max_r),
        })
        .collect();
    let means = (0..3 * n).map(|_| r.gen_range(-2.0..2.0)).collect();
    // The largest scale picks the branch; the other two are smaller.
    let log_scales = (0..n)
        .flat_map(|_| {
            let u: f64 = r.gen();
            let s = if u < 0.45 {
                clone_s / r.gen_range(1.02..4.0)
            } else if u < 0.9 {
                (clone_s * 1.02) * ((big_s / 1.02) / (clone_s * 1.02)).powf(r.gen())
            } else if u < 0.95 {
                big_s * 1.02 * (1.6 / 1.04f32).powf(r.gen())
            } else {
                big_s * 1.6 * r.gen_range(1.02..4.0)
            };
            let mut v = [s, s * r.gen_range(0.2..1.0), s * r.gen_range(0.2..1.0)];
            v.swap(0, r.gen_range(0..3));
            v.map(f32::ln)
        })
        .collect();
    let quats = (0..4 * n).map(|_| r.gen_range(-1.0..1.0)).collect();
    let opacity = (0..n)
        .map(|_| {
            let o = match r.gen_bool(0.05) {
                true => p.min_opacity / r.gen_range(1.02..4.0),
                false => r.gen_range((p.min_opacity * 1.02).max(0.02)..0.99),
            };
            (o / (1.0 - o)).ln()
        })
        .collect();
    let sh = (0..strides[4] * n)
        .map(|_| r.gen_range(-1.0..1.0))
        .collect();
    let features = (0..strides[5] * n)
        .map(|_| r.gen_range(-0.3..0.3))
        .collect();
    let moments = strides
        .iter()
        .map(|&s| {
            [
                (0..s * n).map(|_| r.gen_range(-1e-3..1e-3)).collect(),
                (0..s * n).map(|_| r.gen_range(0.0..1e-6)).collect(),
            ]
        })
        .collect();
    Host {
        grad_sum,
        seen,
        max_radius,
        groups: vec![means, log_scales, quats, opacity, sh, features],
        moments,
    }
}

/// The model after the step.
struct Step {
    decision: Vec<u32>,
    total: u32,
    groups: Vec<Vec<f32>>,
    moments: Vec<[Vec<f32>; 2]>,
}

fn reset_cap() -> f32 {
    let p = RESET_OPACITY as f64;
    (p / (1.0 - p)).ln() as f32
}

/// The reference step: decisions, count, compaction of every group and moment, opacity reset.
fn cpu_step(h: &Host, strides: &[usize; 6], p: &DensifyParams) -> Step {
    let (ls, quats) = (&h.groups[1], &h.groups[2]);
    let decision = refd::mark(&h.grad_sum, &h.seen, &h.max_radius, ls, &h.groups[3], p);
    let total = decision.iter().map(|&d| refd::slots(d)).sum();
    let mut groups: Vec<Vec<f32>> = (0..6)
        .map(|i| {
            let kind = match i {
                0 => refd::Kind::Means {
                    log_scales: ls,
                    quats,
                },
                1 => refd::Kind::LogScale,
                _ => refd::Kind::Param,
            };
            refd::apply(&h.groups[i], strides[i], &decision, &kind, p.seed)
        })
        .collect();
    let mut moments: Vec<[Vec<f32>; 2]> = (0..6)
        .map(|i| {
            h.moments[i]
                .each_ref()
                .map(|m| refd::apply(m, strides[i], &decision, &refd::Kind::Moment, p.seed))
        })
        .collect();
    let cap = reset_cap();
    groups[3].iter_mut().for_each(|o| *o = o.min(cap));
    moments[3].iter_mut().for_each(|m| m.fill(0.0));
    Step {
        decision,
        total,
        groups,
        moments,
    }
}

/// Exact decode of an IEEE binary16.
fn f16_to_f32(h: u16) -> f32 {
    let sign = if h & 0x8000 != 0 { -1.0 } else { 1.0 };
    let (e, f) = ((h >> 10) & 0x1f, (h & 0x3ff) as f32);
    sign * match e {
        0 => f * (-24f32).exp2(),
        31 if f == 0.0 => f32::INFINITY,
        31 => f32::NAN,
        _ => (1.0 + f / 1024.0) * (e as f32 - 15.0).exp2(),
    }
}

/// Largest |got − want| (`Err` when the lengths differ).
fn worst(what: &str, got: &[f32], want: &[f32]) -> Result<f32, String> {
    if got.len() != want.len() {
        return Err(format!(
            "{what}: {} values against {}",
            got.len(),
            want.len()
        ));
    }
    Ok(got
        .iter()
        .zip(want)
        .map(|(a, b)| if a == b { 0.0 } else { (a - b).abs() })
        .fold(0f32, nan_max))
}

/// `max` that keeps a NaN (f32::max drops it).
fn nan_max(a: f32, b: f32) -> f32 {
    if a.is_nan() || b.is_nan() {
        f32::NAN
    } else {
        a.max(b)
    }
}

fn upload<T: bytemuck::Pod>(ctx: &Context, name: &str, v: &[T]) -> Res<Buffer> {
    Ok(ctx.buffer_from(name, v)?)
}

struct Timing {
    gpu_s: f64,
    wall_s: f64,
    cpu_s: f64,
    total: u32,
    counts: [usize; 4],
    perf: sago_engine::PerfCounters,
}

fn bench_size(
    ctx: &Context,
    n: usize,
    strides: &[usize; 6],
    f16: bool,
    reps: usize,
) -> Res<Timing> {
    let p = params();
    let h = synthetic(n, strides, &p, n as u64);
    let want = cpu_step(&h, strides, &p);

    // The device model before the step.
    let stats = DensifyStats::new(ctx, n as u32)?;
    ctx.upload(&stats.grad_sum, 0, bytemuck::cast_slice(&h.grad_sum))?;
    ctx.upload(&stats.seen, 0, bytemuck::cast_slice(&h.seen))?;
    ctx.upload(&stats.max_radius, 0, bytemuck::cast_slice(&h.max_radius))?;
    let src: Vec<Buffer> = (0..6)
        .map(|i| upload(ctx, &format!("bench.{}", NAMES[i]), &h.groups[i]))
        .collect::<Res<_>>()?;
    let src_m: Vec<[Buffer; 2]> = (0..6)
        .map(|i| -> Res<[Buffer; 2]> {
            Ok([
                upload(ctx, &format!("bench.{}.m", NAMES[i]), &h.moments[i][0])?,
                upload(ctx, &format!("bench.{}.v", NAMES[i]), &h.moments[i][1])?,
            ])
        })
        .collect::<Res<_>>()?;

    let den = Densifier::new(ctx, n as u32)?;
    let mut rec = Recording::new();
    den.record_mark(&mut rec, &stats, &src[1], &src[3], &p)?;
    let mark = ctx.build(&rec)?;
    ctx.run(&mark)?;
    let total = ctx.download_vec::<u32>(&den.total, 1)?[0];
    if total != want.total {
        return Err(format!(
            "densify n={n}: device new count {total}, reference {}",
            want.total
        )
        .into());
    }
    let m = total as usize;
    let alloc = |name: &str, scalars: usize, bytes: usize| {
        ctx.buffer(
            name,
            (scalars * bytes).max(4) as u64,
            MemoryLocation::Device,
        )
    };
    let dst: Vec<Buffer> = (0..6)
        .map(|i| {
            let bytes = if i == 5 && f16 { 2 } else { 4 };
            alloc(&format!("bench.new.{}", NAMES[i]), strides[i] * m, bytes)
        })
        .collect::<Result<_, _>>()?;
    let master = f16
        .then(|| alloc("bench.new.features_f32", strides[5] * m, 4))
        .transpose()?;
    let dst_m: Vec<[Buffer; 2]> = (0..6)
        .map(|i| -> Res<[Buffer; 2]> {
            Ok([
                alloc(&format!("bench.new.{}.m", NAMES[i]), strides[i] * m, 4)?,
                alloc(&format!("bench.new.{}.v", NAMES[i]), strides[i] * m, 4)?,
            ])
        })
        .collect::<Res<_>>()?;
    let mut rec = Recording::new();
    for i in 0..6 {
        let kind = match i {
            0 => GroupKind::Means {
                log_scales: &src[1],
                quats: &src[2],
            },
            1 => GroupKind::LogScale,
            _ => GroupKind::Param,
        };
        let st = strides[i] as u32;
        if let (5, Some(mb)) = (i, &master) {
            den.record_apply(
                &mut rec,
                &src[5],
                mb,
                st,
                kind,
                false,
                p.seed,
                "features_f32",
            )?;
        }
        den.record_apply(
            &mut rec,
            &src[i],
            &dst[i],
            st,
            kind,
            i == 5 && f16,
            p.seed,
            NAMES[i],
        )?;
        for (from, to) in src_m[i].iter().zip(&dst_m[i]) {
            den.record_apply(
                &mut rec,
                from,
                to,
                st,
                GroupKind::Moment,
                false,
                p.seed,
                "moments",
            )?;
        }
    }
    let [om, ov] = &dst_m[3];
    record_opacity_reset(&mut rec, &dst[3], om, ov, total, RESET_OPACITY)?;
    let apply = ctx.build(&rec)?;
    ctx.run(&apply)?;

    // Check everything against the reference before timing.
    let got: Vec<u32> = ctx.download_vec(&den.decision, n)?;
    if let Some(i) = (0..n).find(|&i| got[i] != want.decision[i]) {
        let bad = (0..n).filter(|&i| got[i] != want.decision[i]).count();
        return Err(format!(
            "densify n={n}: {bad} decisions differ, first Gaussian {i}: {:#x} against {:#x}",
            got[i], want.decision[i]
        )
        .into());
    }
    let dl = |b: &Buffer, k: usize| ctx.download_vec::<f32>(b, m * k);
    for i in 0..6 {
        let tol = match i {
            0 => MEANS_ATOL,
            1 => LOG_SCALE_ATOL,
            3 => 1e-6, // the reset's logit, f32 against f64
            _ => 0.0,
        };
        let mut checks = vec![];
        if i == 5 && f16 {
            let h16: Vec<u16> = ctx.download_vec(&dst[5], m * strides[5])?;
            let err = h16
                .iter()
                .zip(&want.groups[5])
                .map(|(&g, &w)| {
                    (f16_to_f32(g) - w).abs() / (w.abs() * (-11f32).exp2() + (-25f32).exp2())
                })
                .fold(0f32, nan_max);
            if err.is_nan() || err > 1.0 {
                return Err(format!("densify n={n}: f16 features off by {err} half-ulps").into());
            }
            let mb = master.as_ref().expect("allocated with f16");
            checks.push(("features_f32", dl(mb, strides[5])?, &want.groups[5], 0.0));
        } else {
            checks.push((NAMES[i], dl(&dst[i], strides[i])?, &want.groups[i], tol));
        }
        for (k, which) in ["m", "v"].iter().enumerate() {
            checks.push((
                *which,
                dl(&dst_m[i][k], strides[i])?,
                &want.moments[i][k],
                0.0,
            ));
        }
        for (what, g, w, tol) in checks {
            let e = worst(what, &g, w)?;
            if e.is_nan() || e > tol {
                return Err(format!(
                    "densify n={n}: `{what}` of `{}` differs from the reference by {e} (tolerance {tol})",
                    NAMES[i]
                )
                .into());
            }
        }
    }

    ctx.reset_perf();
    let (mut gpu, mut wall) = (vec![], vec![]);
    for _ in 0..reps {
        let t = Instant::now();
        ctx.run(&mark)?;
        let again = ctx.download_vec::<u32>(&den.total, 1)?[0];
        ctx.run(&apply)?;
        wall.push(t.elapsed().as_secs_f64());
        gpu.push((mark.last_gpu_ns() + apply.last_gpu_ns()) * 1e-9);
        if again != total {
            return Err(format!("densify n={n}: new count {again} on a rerun, was {total}").into());
        }
    }
    let perf = ctx.perf();
    drop((apply, mark, rec, dst, master, dst_m, den, src, src_m, stats));

    let mut cpu = vec![];
    for _ in 0..reps {
        let t = Instant::now();
        std::hint::black_box(cpu_step(std::hint::black_box(&h), strides, &p));
        cpu.push(t.elapsed().as_secs_f64());
    }
    let mut counts = [0usize; 4]; // kept, cloned, split, pruned
    for &d in &want.decision {
        match d & KIND_MASK {
            KIND_CLONE => counts[1] += 1,
            KIND_SPLIT => counts[2] += 1,
            _ if d & (KEEP_A | KEEP_B) != 0 => counts[0] += 1,
            _ => counts[3] += 1,
        }
    }
    Ok(Timing {
        gpu_s: median(gpu),
        wall_s: median(wall),
        cpu_s: median(cpu),
        total,
        counts,
        perf,
    })
}

pub fn run(a: &Args) -> Res {
    if a.sizes.contains(&0) {
        return Err("densify: --n sizes must be positive".into());
    }
    if a.channels == 0 || a.sh_degree > 3 {
        return Err("densify: --channels must be positive and --sh-degree at most 3".into());
    }
    let ctx = Context::new()?;
    let info = ctx.info().clone();
    let f16 = Precision::for_device(&ctx) == Precision::F16;
    let k = (a.sh_degree as usize + 1).pow(2);
    let strides = [3, 3, 4, 1, 3 * k, a.channels];
    let scalars: usize = strides.iter().sum();
    // Each group is bound whole; the widest must fit one storage-buffer binding.
    let widest = *strides.iter().max().expect("six groups") as u64 * 4;
    let range = info.max_storage_buffer_range;
    if let Some(&n) = a.sizes.iter().find(|&&n| n as u64 * widest > range) {
        return Err(format!(
            "densify: {n} Gaussians × {} f32 per Gaussian exceed the device's \
             maxStorageBufferRange of {range} bytes in one binding; at most {} Gaussians \
             with --channels {}",
            widest / 4,
            range / widest,
            a.channels
        )
        .into());
    }
    if !a.json {
        println!(
            "device: {} ({}); {} features ({} channels{}), SH degree {}: {scalars} scalars and \
             2 Adam moments per Gaussian; CPU reference on 1 thread",
            info.name,
            info.kind,
            if f16 { "f16" } else { "f32" },
            a.channels,
            if f16 { ", f32 master copy" } else { "" },
            a.sh_degree
        );
    }
    for &n in &a.sizes {
        let t = bench_size(&ctx, n, &strides, f16, a.reps)?;
        let rate = |s: f64| if s > 0.0 { n as f64 / s } else { f64::INFINITY };
        let [kept, cloned, split, pruned] = t.counts;
        let line = json!({
            "bench": "densify",
            "n": n,
            "device": info.name,
            "device_kind": info.kind,
            "features": if f16 { "f16" } else { "f32" },
            "channels": a.channels,
            "sh_degree": a.sh_degree,
            "new_count": t.total,
            "decisions": { "kept": kept, "cloned": cloned, "split": split, "pruned": pruned },
            "gpu_ms": t.gpu_s * 1e3,
            "wall_ms": t.wall_s * 1e3,
            "cpu_ms": t.cpu_s * 1e3,
            "gpu_per_s": rate(t.gpu_s),
            "cpu_per_s": rate(t.cpu_s),
            "per_kernel": t.perf.json()["kernels"],
        });
        if a.json {
            println!("{line}");
        } else {
            println!(
                "densify n={n:>9}: GPU {:>9.3} ms = {:>8.3} MGaussians/s (wall {:.3} ms) | CPU reference {:>9.3} ms = {:>8.3} MGaussians/s | GPU/CPU {:.2}x",
                t.gpu_s * 1e3,
                rate(t.gpu_s) / 1e6,
                t.wall_s * 1e3,
                t.cpu_s * 1e3,
                rate(t.cpu_s) / 1e6,
                t.cpu_s / t.gpu_s
            );
            println!(
                "    -> {} Gaussians: {kept} kept, {cloned} cloned, {split} split, {pruned} pruned; matches the reference",
                t.total
            );
            print!("{}", indent(&t.perf.table()));
        }
    }
    ctx.close()?;
    Ok(())
}
