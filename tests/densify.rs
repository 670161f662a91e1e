//! Densification on the device against the CPU reference: statistics, decisions, the
//! compaction of every kind of group (parameters, moments, log-scales, sampled means, the
//! f16 copy), and the opacity reset, at awkward sizes.

use rand::Rng;
use sago_engine::densify::{
    record_opacity_reset, Densifier, DensifyParams, DensifyStats, GroupKind, KEEP_A, KEEP_B,
    KIND_CLONE, KIND_MASK, KIND_SPLIT,
};
use sago_engine::reference::densify as refd;
use sago_engine::{Buffer, Context, MemoryLocation, Recording};
use sago_tests::{context, finish, rng};

/// Split children's means: the kernel's f32 exp / cos / log against f64, on offsets of order
/// the scale (means up to 2, so one ulp is 2.4e-7); measured worst 9.5e-7 at n = 30 011.
const MEANS_ATOL: f32 = 5e-6;
/// The NDC gradient norm, f32 against f64 accumulation over a handful of views.
const GRAD_RTOL: f32 = 1e-6;

fn run(ctx: &Context, rec: &Recording) {
    ctx.run(&ctx.build(rec).unwrap()).unwrap();
}

fn upload<T: bytemuck::Pod>(ctx: &Context, name: &str, v: &[T]) -> Buffer {
    if v.is_empty() {
        ctx.buffer(name, 4, MemoryLocation::Device).unwrap()
    } else {
        ctx.buffer_from(name, v).unwrap()
    }
}

#[test]
fn stats_match_reference() {
    let ctx = context();
    let mut r = rng(71);
    for n in [0usize, 1, 255, 256, 257, 40_000] {
        let stats = DensifyStats::new(&ctx, n as u32).unwrap();
        let (mut gs, mut seen, mut mr) = (vec![0f32; n], vec![0u32; n], vec![0u32; n]);
        for _view in 0..3 {
            let radius: Vec<u32> = (0..n)
                .map(|_| {
                    if r.gen_bool(0.3) {
                        0
                    } else {
                        r.gen_range(1..40)
                    }
                })
                .collect();
            let gxy: Vec<f32> = (0..2 * n).map(|_| r.gen_range(-1e-5..1e-5)).collect();
            let (rb, gb) = (
                upload(&ctx, "t.radius", &radius),
                upload(&ctx, "t.gxy", &gxy),
            );
            let mut rec = Recording::new();
            stats.record_update(&mut rec, &rb, &gb, 97, 61).unwrap();
            run(&ctx, &rec);
            refd::stats_update(&mut gs, &mut seen, &mut mr, &radius, &gxy, 97, 61);
        }
        if n == 0 {
            continue;
        }
        let dgs: Vec<f32> = ctx.download_vec(&stats.grad_sum, n).unwrap();
        let dseen: Vec<u32> = ctx.download_vec(&stats.seen, n).unwrap();
        let dmr: Vec<u32> = ctx.download_vec(&stats.max_radius, n).unwrap();
        assert_eq!(dseen, seen, "n = {n}: views seen");
        assert_eq!(dmr, mr, "n = {n}: max radius");
        for i in 0..n {
            assert!(
                (dgs[i] - gs[i]).abs() <= GRAD_RTOL * gs[i].abs() + 1e-12,
                "n = {n}, Gaussian {i}: gradient sum {} against {}",
                dgs[i],
                gs[i]
            );
        }
    }
    finish(ctx);
}

/// Values kept clear of every threshold, so f32 and f64 comparisons agree.
struct Case {
    grad_sum: Vec<f32>,
    seen: Vec<u32>,
    max_radius: Vec<u32>,
    log_scales: Vec<f32>,
    opacity: Vec<f32>,
    quats: Vec<f32>,
    params: DensifyParams,
}

fn case(n: usize, r: &mut impl Rng, size_tests: bool, grow: bool) -> Case {
    let params = DensifyParams {
        grad_threshold: 2e-4,
        clone_scale: 0.05,
        min_opacity: 0.005,
        size_tests: size_tests.then_some((20, 0.5)),
        grow,
        seed: 12345,
    };
    let away = |r: &mut dyn rand::RngCore, t: f32| -> f32 {
        // log-uniform within a factor 4 of t, at least 2% from it
        let f: f32 = r.gen_range(1.02f32..4.0);
        if r.gen_bool(0.5) {
            t * f
        } else {
            t / f
        }
    };
    let seen: Vec<u32> = (0..n).map(|_| r.gen_range(0..4)).collect();
    let grad_sum = seen.iter().map(|&s| away(r, 2e-4) * s as f32).collect();
    let log_scales = (0..n)
        .flat_map(|_| {
            let t = [0.05, 0.5, 0.5 * 1.6][r.gen_range(0..3)];
            [away(r, t).ln(), away(r, t).ln(), away(r, t).ln()]
        })
        .collect();
    let opacity = (0..n)
        .map(|_| {
            let p = away(r, 0.005).min(0.9);
            (p / (1.0 - p)).ln()
        })
        .collect();
    let max_radius = (0..n)
        .map(|_| {
            if r.gen_bool(0.5) {
                r.gen_range(0..20)
            } else {
                r.gen_range(21..60)
            }
        })
        .collect();
    let quats = (0..4 * n).map(|_| r.gen_range(-1.0..1.0)).collect();
    Case {
        grad_sum,
        seen,
        max_radius,
        log_scales,
        opacity,
        quats,
        params,
    }
}

#[test]
fn decisions_and_compaction_match_reference() {
    let ctx = context();
    let mut r = rng(72);
    let mut kinds_seen = [0usize; 3];
    for (n, size_tests, grow) in [
        (0usize, true, true),
        (1, false, true),
        (255, true, true),
        (256, false, false),
        (257, true, true),
        (30_011, true, true),
    ] {
        let c = case(n, &mut r, size_tests, grow);
        let stats = DensifyStats::new(&ctx, n as u32).unwrap();
        if n > 0 {
            ctx.upload(&stats.grad_sum, 0, bytemuck::cast_slice(&c.grad_sum))
                .unwrap();
            ctx.upload(&stats.seen, 0, bytemuck::cast_slice(&c.seen))
                .unwrap();
            ctx.upload(&stats.max_radius, 0, bytemuck::cast_slice(&c.max_radius))
                .unwrap();
        }
        let ls = upload(&ctx, "t.log_scales", &c.log_scales);
        let op = upload(&ctx, "t.opacity", &c.opacity);
        let qb = upload(&ctx, "t.quats", &c.quats);
        let den = Densifier::new(&ctx, n as u32).unwrap();
        let mut rec = Recording::new();
        den.record_mark(&mut rec, &stats, &ls, &op, &c.params)
            .unwrap();
        run(&ctx, &rec);
        let want = refd::mark(
            &c.grad_sum,
            &c.seen,
            &c.max_radius,
            &c.log_scales,
            &c.opacity,
            &c.params,
        );
        let total: u32 = ctx.download_vec::<u32>(&den.total, 1).unwrap()[0];
        assert_eq!(
            total,
            want.iter().map(|&d| refd::slots(d)).sum::<u32>(),
            "n = {n}: new count"
        );
        if n == 0 {
            continue;
        }
        let got: Vec<u32> = ctx.download_vec(&den.decision, n).unwrap();
        assert_eq!(got, want, "n = {n}: decisions");
        for &d in &want {
            match d & KIND_MASK {
                KIND_CLONE => kinds_seen[1] += 1,
                KIND_SPLIT => kinds_seen[2] += 1,
                _ => kinds_seen[0] += (d & (KEEP_A | KEEP_B) != 0) as usize,
            }
        }
        if !grow {
            assert!(want.iter().all(|&d| d & KIND_MASK == 0), "prune-only grew");
        }

        // Compaction of each kind of group.
        let m = total as usize;
        let sh: Vec<f32> = (0..n * 12).map(|_| r.gen_range(-1.0..1.0)).collect();
        let means: Vec<f32> = (0..n * 3).map(|_| r.gen_range(-2.0..2.0)).collect();
        let (shb, mb) = (upload(&ctx, "t.sh", &sh), upload(&ctx, "t.means", &means));
        let out = |name: &str, k: usize, bytes: usize| {
            ctx.buffer(name, (m * k * bytes).max(4) as u64, MemoryLocation::Device)
                .unwrap()
        };
        let (o_sh, o_mom, o_ls, o_means, o_f16) = (
            out("t.o_sh", 12, 4),
            out("t.o_mom", 12, 4),
            out("t.o_ls", 3, 4),
            out("t.o_means", 3, 4),
            out("t.o_f16", 12, 2),
        );
        let seed = c.params.seed;
        let mut rec = Recording::new();
        den.record_apply(
            &mut rec,
            &shb,
            &o_sh,
            12,
            GroupKind::Param,
            false,
            seed,
            "sh",
        )
        .unwrap();
        den.record_apply(
            &mut rec,
            &shb,
            &o_mom,
            12,
            GroupKind::Moment,
            false,
            seed,
            "m",
        )
        .unwrap();
        den.record_apply(
            &mut rec,
            &ls,
            &o_ls,
            3,
            GroupKind::LogScale,
            false,
            seed,
            "ls",
        )
        .unwrap();
        den.record_apply(
            &mut rec,
            &mb,
            &o_means,
            3,
            GroupKind::Means {
                log_scales: &ls,
                quats: &qb,
            },
            false,
            seed,
            "means",
        )
        .unwrap();
        den.record_apply(
            &mut rec,
            &shb,
            &o_f16,
            12,
            GroupKind::Param,
            true,
            seed,
            "f16",
        )
        .unwrap();
        run(&ctx, &rec);
        let dl = |b: &Buffer, k: usize| -> Vec<f32> { ctx.download_vec(b, m * k).unwrap() };
        assert_eq!(
            dl(&o_sh, 12),
            refd::apply(&sh, 12, &want, &refd::Kind::Param, seed)
        );
        assert_eq!(
            dl(&o_mom, 12),
            refd::apply(&sh, 12, &want, &refd::Kind::Moment, seed)
        );
        let want_ls = refd::apply(&c.log_scales, 3, &want, &refd::Kind::LogScale, seed);
        for (a, b) in dl(&o_ls, 3).iter().zip(&want_ls) {
            assert!((a - b).abs() <= 1e-6, "log-scale {a} against {b}");
        }
        let kind = refd::Kind::Means {
            log_scales: &c.log_scales,
            quats: &c.quats,
        };
        let want_means = refd::apply(&means, 3, &want, &kind, seed);
        let got_means = dl(&o_means, 3);
        let worst = got_means
            .iter()
            .zip(&want_means)
            .map(|(a, b)| (a - b).abs())
            .fold(0f32, f32::max);
        assert!(
            worst <= MEANS_ATOL,
            "n = {n}: split means differ by {worst}"
        );
        let f16: Vec<half::f16> = ctx.download_vec(&o_f16, m * 12).unwrap();
        let want_f16: Vec<half::f16> = refd::apply(&sh, 12, &want, &refd::Kind::Param, seed)
            .iter()
            .map(|&x| half::f16::from_f32(x))
            .collect();
        assert_eq!(f16, want_f16, "n = {n}: f16 copy");
    }
    assert!(
        kinds_seen.iter().all(|&k| k > 100),
        "the cases should exercise keep, clone and split: {kinds_seen:?}"
    );
    finish(ctx);
}

#[test]
fn split_children_spread_like_the_parent() {
    // Statistical check of the sampler: offsets / scale over many splits are ~ N(0, 1).
    let ctx = context();
    let n = 20_000usize;
    let den = Densifier::new(&ctx, n as u32).unwrap();
    let decision = vec![KIND_SPLIT | KEEP_A | KEEP_B; n];
    ctx.upload(&den.decision, 0, bytemuck::cast_slice(&decision))
        .unwrap();
    let offsets: Vec<u32> = (0..n as u32).map(|i| 2 * i).collect();
    ctx.upload(&den.offsets, 0, bytemuck::cast_slice(&offsets))
        .unwrap();
    let scales = [0.5f32, 2.0, 0.1];
    let ls: Vec<f32> = (0..n).flat_map(|_| scales.map(f32::ln)).collect();
    let q: Vec<f32> = (0..n).flat_map(|_| [1.0f32, 0.0, 0.0, 0.0]).collect();
    let means = vec![0f32; 3 * n];
    let (lsb, qb, mb) = (
        upload(&ctx, "t.ls", &ls),
        upload(&ctx, "t.q", &q),
        upload(&ctx, "t.m", &means),
    );
    let out = ctx
        .buffer("t.out", (2 * n * 12) as u64, MemoryLocation::Device)
        .unwrap();
    let mut rec = Recording::new();
    den.record_apply(
        &mut rec,
        &mb,
        &out,
        3,
        GroupKind::Means {
            log_scales: &lsb,
            quats: &qb,
        },
        false,
        7,
        "means",
    )
    .unwrap();
    run(&ctx, &rec);
    let got: Vec<f32> = ctx.download_vec(&out, 2 * n * 3).unwrap();
    for (k, s) in scales.iter().enumerate() {
        let z: Vec<f64> = got.chunks_exact(3).map(|c| (c[k] / s) as f64).collect();
        let mean = z.iter().sum::<f64>() / z.len() as f64;
        let var = z.iter().map(|x| (x - mean).powi(2)).sum::<f64>() / z.len() as f64;
        // 40 000 samples: standard error of the mean 0.005, of the variance 0.007.
        assert!(
            mean.abs() < 0.03 && (var - 1.0).abs() < 0.04,
            "axis {k}: mean {mean}, variance {var}"
        );
    }
    drop((rec, lsb, qb, mb, out, den));
    finish(ctx);
}

#[test]
fn opacity_reset_clamps_and_zeroes_moments() {
    let ctx = context();
    let mut r = rng(73);
    for n in [1usize, 255, 257, 10_000] {
        let o: Vec<f32> = (0..n).map(|_| r.gen_range(-8.0..8.0)).collect();
        let ob = upload(&ctx, "t.o", &o);
        let m = upload(&ctx, "t.m", &vec![1f32; n]);
        let v = upload(&ctx, "t.v", &vec![2f32; n]);
        let mut rec = Recording::new();
        record_opacity_reset(&mut rec, &ob, &m, &v, n as u32, 0.01).unwrap();
        run(&ctx, &rec);
        let got: Vec<f32> = ctx.download_vec(&ob, n).unwrap();
        let cap = (0.01f64 / 0.99).ln() as f32;
        for i in 0..n {
            assert!((got[i] - o[i].min(cap)).abs() <= 1e-6, "opacity {i}");
        }
        assert!(ctx
            .download_vec::<f32>(&m, n)
            .unwrap()
            .iter()
            .all(|&x| x == 0.0));
        assert!(ctx
            .download_vec::<f32>(&v, n)
            .unwrap()
            .iter()
            .all(|&x| x == 0.0));
    }
    finish(ctx);
}
