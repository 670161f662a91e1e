//! Neural-network kernels on the device against their CPU twins (f64 accumulation) at
//! awkward sizes: 0 where meaningful, 1, the GEMM tile (64) ± 1, and a large size.

use rand::Rng;
use sago_engine::nn::{
    upload, upload_linear, Act, BiasAxis, Conv2d, DType, Depthwise, Gather, GemmKernel, GemmShape,
    Graph, Gru, Padding, ReduceOp, Scatter, SoftmaxMode, Tensor,
};
use sago_engine::reference::nn as r;
use sago_engine::Context;
use sago_tests::{context, finish, randv, rel_err, rng, run_graph};

/// f32 GEMM against f64: errors grow like √k · 2^-24 · Σ|a b|; compared relative to
/// max(1, max |C|). Worst measured on lavapipe 6.4e-7 (k = 257); ×3.
const GEMM_RTOL: f64 = 2e-6;
/// f16 operands are rounded to 11 bits before the product (the reference gets the same
/// rounded inputs), so only f32 accumulation remains: same bound as f32 (measured 4.5e-7).
const GEMM_F16_RTOL: f64 = 2e-6;
/// LayerNorm: two f32 sums over ≤ 768 values then one scale. Worst measured 1.9e-7; ×10.
const LAYERNORM_TOL: f64 = 2e-6;
/// Softmax: exp and one f32 sum per line. Worst measured 1.2e-7; ×8.
const SOFTMAX_TOL: f64 = 1e-6;
/// Gumbel-softmax: the noise −log(−log u) in f32 (inner log by a series near u = 1; the outer
/// log is accurate to 2^-21 absolute on [0.5, 2]), amplified by 1/τ = 2. Worst measured
/// 2.0e-6; ×5.
const GUMBEL_TOL: f64 = 1e-5;
/// Element-wise: one f32 multiply-add and the A&S erf (|error| ≤ 1.5e-7) for GELU.
const ELTWISE_TOL: f64 = 5e-7;
/// Convolution as im2col + GEMM against the direct f64 loop; k up to 1600. Worst measured
/// 1.3e-6 (64 channels, 5×5); ×4.
const CONV_TOL: f64 = 5e-6;
/// Depthwise convolution: at most 49 f32 products summed in order against the f64 loop, then
/// ReLU6. Worst measured on lavapipe 6.0e-7 (144 channels of 32×32, 5×5); ×3.
const DEPTHWISE_TOL: f64 = 2e-6;
/// GRU: two GEMMs (k = 122, pre-activations up to ~6) then σ/tanh in f32. Worst measured
/// 2.0e-6 (8×122); ×2.5.
const GRU_TOL: f64 = 5e-6;
/// Bilinear weights in f32: two lerps. Worst measured 1.2e-7; ×4.
const RESIZE_TOL: f64 = 5e-7;
/// Attention: two GEMMs and a softmax, T ≤ 130. Worst measured 1.2e-7; ×16.
const ATTENTION_TOL: f64 = 2e-6;

fn round_f16(v: &[f32]) -> Vec<f32> {
    v.iter().map(|&x| half::f16::from_f32(x).to_f32()).collect()
}

fn check_gemm(ctx: &Context, s: &GemmShape, dtype: (DType, DType), seed: u64) -> f64 {
    [
        GemmKernel::Tiled,
        GemmKernel::Direct,
        GemmKernel::DirectBuffers,
        GemmKernel::DirectScalar,
    ]
    .into_iter()
    .map(|k| check_gemm_with(ctx, s, dtype, seed, k))
    .fold(0.0, f64::max)
}

fn check_gemm_with(
    ctx: &Context,
    s: &GemmShape,
    dtype: (DType, DType),
    seed: u64,
    kernel: GemmKernel,
) -> f64 {
    check_gemm_variant(ctx, s, dtype, seed, kernel, None)
}

/// [`check_gemm_with`], also asserting which variant ran when `want` names one.
fn check_gemm_variant(
    ctx: &Context,
    s: &GemmShape,
    dtype: (DType, DType),
    seed: u64,
    kernel: GemmKernel,
    want: Option<&str>,
) -> f64 {
    check_gemm_in(ctx, s, dtype, seed, kernel, want, 1)
}

/// [`check_gemm_variant`] with A and B in buffers of a multiple of `quantum` floats (a
/// tensor's buffer is rarely exactly as long as a product reads).
fn check_gemm_in(
    ctx: &Context,
    s: &GemmShape,
    dtype: (DType, DType),
    seed: u64,
    kernel: GemmKernel,
    want: Option<&str>,
    quantum: usize,
) -> f64 {
    let mut rr = rng(seed);
    let (ea, eb, ec) = s.extents();
    let mut a = randv(&mut rr, ea.max(1).next_multiple_of(quantum));
    let mut b = randv(&mut rr, eb.max(1).next_multiple_of(quantum));
    // Exactly as long as the product reads: the texel variants' views end at a buffer's
    // last whole texel, so a bias's tail must be within their reach.
    let bias_len = s.off_bias
        + match s.bias {
            Some(BiasAxis::Cols) => s.n,
            Some(BiasAxis::Rows) => s.m,
            None => 0,
        };
    let bias = randv(&mut rr, bias_len.max(1));
    let c0 = randv(&mut rr, ec.max(1));
    if dtype.0 == DType::F16 {
        a = round_f16(&a);
    }
    if dtype.1 == DType::F16 {
        b = round_f16(&b);
    }
    let mut g = Graph::new(ctx).unwrap();
    g.set_gemm_kernel(kernel);
    let ta = upload(ctx, "test.a", &[a.len()], &a, dtype.0).unwrap();
    let tb = upload(ctx, "test.b", &[b.len()], &b, dtype.1).unwrap();
    let tbias = g.input("test.bias", &[bias.len()], &bias).unwrap();
    let tc = g.input("test.c", &[c0.len()], &c0).unwrap();
    let bias_t = s.bias.map(|_| &tbias);
    if let Some(want) = want {
        let got = g.gemm_kernel(s, &ta, &tb, bias_t, &tc).unwrap();
        assert_eq!(got, want, "{s:?}");
    }
    g.gemm(s, &ta, &tb, bias_t, &tc, "test").unwrap();
    run_graph(ctx, g);
    let got = tc.download(ctx).unwrap();
    let mut want = c0.clone();
    r::gemm(s, &a, &b, s.bias.map(|_| bias.as_slice()), &mut want);
    rel_err(&got, &want)
}

/// A product three ways: plain; a column bias, accumulation and ReLU; a row bias and
/// GELU; each scaled by 0.75.
fn epilogues(s: GemmShape) -> impl Iterator<Item = GemmShape> {
    [
        (None, false, Act::None),
        (Some(BiasAxis::Cols), true, Act::Relu),
        (Some(BiasAxis::Rows), false, Act::Gelu),
    ]
    .into_iter()
    .map(move |(bias, accumulate, act)| GemmShape {
        bias,
        accumulate,
        act,
        alpha: 0.75,
        ..s
    })
}

#[test]
fn gemm_matches_reference() {
    let ctx = context();
    let mut worst = 0.0f64;
    let mut case = 0u64;
    for (m, n, k) in [
        (0, 5, 3),
        (4, 0, 3),
        (3, 4, 0),
        (1, 1, 1),
        // ±1 around the direct kernel's 16 × 32 tile and the tiled kernel's 64 × 64.
        (15, 33, 9),
        (17, 31, 5),
        (63, 65, 64),
        (64, 64, 65),
        (65, 63, 17),
        (130, 200, 257),
        // Even shapes, which `direct` reads two floats per load (`direct_p2*`), ±1 pair
        // around its tiles (16 × 32 with two rows per lane, 32 × 32 with four above
        // m = 16).
        (2, 2, 2),
        (14, 34, 10),
        (18, 30, 4),
        (34, 30, 8),
        (130, 196, 256),
    ] {
        for (ta, tb) in [(false, false), (true, false), (false, true), (true, true)] {
            if m % 2 == 0 && n % 2 == 0 && k % 2 == 0 && k > 0 {
                assert!(GemmShape::dense(m, n, k, ta, tb).pairs(), "{m}x{n}x{k}");
            }
            for s in epilogues(GemmShape::dense(m, n, k, ta, tb)) {
                case += 1;
                let e = check_gemm(&ctx, &s, (DType::F32, DType::F32), case);
                assert!(
                    e <= GEMM_RTOL,
                    "{m}x{n}x{k} ta={ta} tb={tb} {:?}: {e:.2e}",
                    s.bias
                );
                worst = worst.max(e);
            }
        }
    }
    eprintln!("gemm f32 worst {worst:.2e}");
    finish(ctx);
}

/// Whether the texel GEMM is this device's default; says so when a test skips.
fn texels_default(ctx: &Context) -> bool {
    let on = Graph::new(ctx).unwrap().gemm_texels();
    if !on {
        eprintln!(
            "skipped: the texel GEMM is not this device's default ({}, {})",
            ctx.info().name,
            ctx.info().driver
        );
    }
    on
}

/// The texel-buffer variants (`direct_texels*`, CPU devices): 4-aligned shapes ±1 around
/// their tiles (8, 16 or 32 rows by 32 or 64 columns), every transpose pair, bias axis,
/// accumulation, batches with strides and offsets, and C or the bias off the 4-float grid
/// (the variant reading texels but storing floats).
#[test]
fn gemm_texels_match_reference() {
    let ctx = context();
    if !texels_default(&ctx) {
        return finish(ctx);
    }
    let mut worst = 0.0f64;
    let mut case = 5000u64;
    for (m, n, k) in [
        (4, 4, 4),
        (8, 32, 4),
        (12, 28, 8),
        (16, 36, 12),
        (20, 64, 4),
        (32, 60, 16),
        (36, 68, 8),
        (64, 128, 132),
        // m off the grid (untransposed A only): a row bias in the tail of its buffer.
        (5, 64, 400),
        (9, 8, 4),
        (33, 36, 12),
    ] {
        for (ta, tb) in [(false, false), (true, false), (false, true), (true, true)] {
            if ta && m % 4 != 0 {
                continue;
            }
            for mut s in epilogues(GemmShape::dense(m, n, k, ta, tb)) {
                let bias = s.bias;
                assert!(s.texels() && s.texels_c(), "{s:?}");
                case += 1;
                let dt = (DType::F32, DType::F32);
                // A row bias of m % 4 floats ends in a partial texel: float stores.
                let want = Some(if bias == Some(BiasAxis::Rows) && m % 4 != 0 {
                    "nn_gemm_direct_texels"
                } else {
                    "nn_gemm_direct_texels_c4"
                });
                let e = check_gemm_variant(&ctx, &s, dt, case, GemmKernel::Direct, want);
                assert!(
                    e <= GEMM_RTOL,
                    "{m}x{n}x{k} ta={ta} tb={tb} {bias:?}: {e:.2e}"
                );
                worst = worst.max(e);
                // C one float off the texel grid: texel reads, float stores.
                s.off_c = 1;
                let want = Some("nn_gemm_direct_texels");
                let e = check_gemm_variant(&ctx, &s, dt, case + 100, GemmKernel::Direct, want);
                assert!(
                    e <= GEMM_RTOL,
                    "{m}x{n}x{k} ta={ta} tb={tb} off_c 1: {e:.2e}"
                );
                worst = worst.max(e);
            }
        }
    }
    // Batched, strided and offset operands on the texel grid, then a column bias off it.
    let mut s = GemmShape::dense(33, 40, 8, false, true);
    s.batch = 3;
    s.lda = 3 * 8;
    s.ldb = 3 * 8;
    s.stride_a = 8;
    s.stride_b = 8;
    s.off_a = 4;
    s.off_b = 8;
    s.ldc = 44;
    s.stride_c = 33 * 44;
    s.off_c = 12;
    s.bias = Some(BiasAxis::Cols);
    s.off_bias = 4;
    let dt = (DType::F32, DType::F32);
    let e = check_gemm_variant(
        &ctx,
        &s,
        dt,
        7001,
        GemmKernel::Direct,
        Some("nn_gemm_direct_texels_c4"),
    );
    assert!(e <= GEMM_RTOL, "batched texels: {e:.2e}");
    s.off_bias = 3;
    let e = check_gemm_variant(
        &ctx,
        &s,
        dt,
        7002,
        GemmKernel::Direct,
        Some("nn_gemm_direct_texels"),
    );
    assert!(e <= GEMM_RTOL, "batched texels, bias off the grid: {e:.2e}");
    // One-row and one-column products read along their contiguous run
    // (`GemmShape::contiguous`): the vector variants, or the tile one for a transposed A
    // of one column.
    for (m, n, ta, tb, want) in [
        (1, 64, true, false, "nn_gemm_gemv_texels"),
        (1, 64, false, false, "nn_gemm_gemv_texels"),
        (64, 1, false, false, "nn_gemm_rowdot_texels"),
        (64, 1, true, true, "nn_gemm_direct_texels"),
    ] {
        for s in epilogues(GemmShape::dense(m, n, 1792, ta, tb)) {
            let e = check_gemm_variant(&ctx, &s, dt, 7010, GemmKernel::Direct, Some(want));
            assert!(e <= GEMM_RTOL, "{m}x{n}x1792 ta={ta} tb={tb}: {e:.2e}");
        }
    }
    // Outer products (k = 1, lda = ldb = 1 where dense): one column of A times one row of B.
    for (ta, tb) in [(false, false), (false, true), (true, true)] {
        for s in epilogues(GemmShape::dense(256, 384, 1, ta, tb)) {
            let want = "nn_gemm_direct_texels_c4";
            let e = check_gemm_variant(&ctx, &s, dt, 7020, GemmKernel::Direct, Some(want));
            assert!(e <= GEMM_RTOL, "outer product ta={ta} tb={tb}: {e:.2e}");
        }
    }
    // Off the grid in A (k = 6 along an untransposed A): the two-floats-per-load variant.
    let s = GemmShape::dense(32, 64, 6, false, true);
    assert!(!s.texels() && s.pairs());
    let e = check_gemm_variant(
        &ctx,
        &s,
        dt,
        7003,
        GemmKernel::Direct,
        Some("nn_gemm_direct_p2_tb_r4"),
    );
    assert!(e <= GEMM_RTOL, "k = 6: {e:.2e}");
    // The texel variants off: storage-buffer reads at a texel-aligned shape.
    let s = GemmShape::dense(32, 64, 8, false, true);
    let e = check_gemm_variant(
        &ctx,
        &s,
        dt,
        7004,
        GemmKernel::DirectBuffers,
        Some("nn_gemm_direct_p2_tb_r4"),
    );
    assert!(e <= GEMM_RTOL, "buffers: {e:.2e}");
    eprintln!("gemm texels worst {worst:.2e}");
    finish(ctx);
}

/// The vector variants (CPU devices): one output row (`gemv_texels`) and one output
/// column (`rowdot_texels`), at sizes ±1 around their lanes and workgroups (4 and 256
/// columns, 8 and 64 rows), every transpose they take, each epilogue, batches with
/// strides, and operands off the texel grid where the variant allows it (A of
/// `gemv_texels`, B of `rowdot_texels`, C of both).
#[test]
fn gemm_vector_texels_match_reference() {
    let ctx = context();
    if !texels_default(&ctx) {
        return finish(ctx);
    }
    let dt = (DType::F32, DType::F32);
    let mut worst = 0.0f64;
    let mut case = 8000u64;
    let mut check = |s: &GemmShape, want: &str| {
        case += 1;
        let e = check_gemm_in(&ctx, s, dt, case, GemmKernel::Direct, Some(want), 4);
        // GEMM_RTOL's √k growth from its k = 257 (one sum per lane, k up to 2 049).
        let tol = GEMM_RTOL * (s.k as f64 / 257.0).sqrt().max(1.0);
        assert!(e <= tol, "{s:?}: {e:.2e}");
        worst = worst.max(e);
    };
    // m = 1, from GEMV_TEXELS_WORK = 8 192 multiply-adds on.
    for (n, k) in [
        (4, 2049),
        (28, 293),
        (32, 257),
        (36, 1793),
        (252, 33),
        (260, 35),
        (16384, 7),
    ] {
        for ta in [false, true] {
            for mut s in epilogues(GemmShape::dense(1, n, k, ta, false)) {
                check(&s, "nn_gemm_gemv_texels");
                // A and C off the grid; two batches of B 4-aligned apart.
                (s.off_a, s.off_c, s.off_b) = (3, 1, 4);
                s.batch = 2;
                (s.stride_a, s.stride_b, s.stride_c) = (k + 1, n * k + 4, n + 3);
                check(&s, "nn_gemm_gemv_texels");
            }
        }
    }
    // n = 1 (m = 1 too: a dot product).
    for (m, k) in [(1, 1792), (7, 4), (9, 64), (63, 8), (65, 4), (1793, 8)] {
        for tb in [false, true] {
            for mut s in epilogues(GemmShape::dense(m, 1, k, false, tb)) {
                check(&s, "nn_gemm_rowdot_texels");
                // B and C off the grid; two batches of A 4-aligned apart.
                (s.off_b, s.off_c, s.off_a) = (1, 3, 8);
                s.batch = 2;
                (s.stride_a, s.stride_b, s.stride_c) = (m * k + 4, k * s.ldb + 1, m * s.ldc + 1);
                check(&s, "nn_gemm_rowdot_texels");
            }
        }
    }
    // One row with a transposed B (its columns are rows apart), or short: not the vector
    // variant.
    check(&GemmShape::dense(1, 64, 64, false, true), "nn_gemm_gemv");
    check(&GemmShape::dense(1, 256, 7, false, false), "nn_gemm_gemv");
    check(
        &GemmShape::dense(1, 64, 1792, false, true),
        "nn_gemm_direct_texels_c4",
    );
    eprintln!("gemm vector texels worst {worst:.2e}");
    finish(ctx);
}

/// A long-k weight-gradient product (Aᵀ, operands above 2 MiB) runs as consecutive
/// products over parts of k, each added into C: the same result as one product, the
/// bias added once, and a fused activation (which cannot be split) or a short k whole.
#[test]
fn gemm_split_k_matches_reference() {
    let ctx = context();
    if !texels_default(&ctx) {
        return finish(ctx);
    }
    let dt = (DType::F32, DType::F32);
    let mut case = 9000u64;
    // (264 + 260) · 1 030 floats = 2.16 MB: parts of 500 values of k (1 MiB of operands
    // each), the last one 30.
    let (m, n) = (264, 260);
    for (k, parts) in [(1030, 3), (1024, 3), (511, 1)] {
        let epilogues = [
            (None, false, Act::None),
            (Some(BiasAxis::Cols), true, Act::None),
            (Some(BiasAxis::Rows), false, Act::None),
            (Some(BiasAxis::Cols), false, Act::Relu),
        ];
        for (bias, accumulate, act) in epilogues {
            let s = GemmShape {
                bias,
                accumulate,
                act,
                alpha: 0.75,
                ..GemmShape::dense(m, n, k, true, false)
            };
            case += 1;
            ctx.reset_perf();
            let e = check_gemm_in(&ctx, &s, dt, case, GemmKernel::Direct, None, 4);
            // GEMM_RTOL's √k growth, as in the vector test; the parts add in another order.
            let tol = GEMM_RTOL * (k as f64 / 257.0).sqrt();
            assert!(e <= tol, "{s:?}: {e:.2e}");
            let calls = ctx.perf().kernels.get("nn_gemm test").map(|c| c.calls);
            let want = if s.act == Act::None { parts } else { 1 };
            assert_eq!(calls, Some(want), "{s:?}: dispatches");
        }
    }
    finish(ctx);
}

#[test]
fn gemm_batched_strided_and_f16() {
    let ctx = context();
    // Three heads of a [T][3·dh] matrix: column blocks, like the ViT attention scores.
    let (t, dh, heads) = (33, 8, 3);
    let mut s = GemmShape::dense(t, t, dh, false, true);
    s.batch = heads;
    s.lda = heads * dh;
    s.ldb = heads * dh;
    s.stride_a = dh;
    s.stride_b = dh;
    s.off_a = 5;
    s.off_c = 7;
    let e = check_gemm(&ctx, &s, (DType::F32, DType::F32), 900);
    assert!(e <= GEMM_RTOL, "strided batch: {e:.2e}");
    // The same with even offsets: the two-floats-per-load `direct` variant.
    s.off_a = 4;
    assert!(s.pairs());
    let e = check_gemm(&ctx, &s, (DType::F32, DType::F32), 901);
    assert!(e <= GEMM_RTOL, "strided batch, even offsets: {e:.2e}");
    let mut worst = 0.0f64;
    for (m, n, k) in [(1, 1, 1), (65, 63, 64), (100, 130, 129)] {
        for (ta, tb) in [(false, false), (true, true), (false, true)] {
            let mut s = GemmShape::dense(m, n, k, ta, tb);
            s.bias = Some(BiasAxis::Cols);
            for dt in [(DType::F16, DType::F16), (DType::F32, DType::F16)] {
                let e = check_gemm(&ctx, &s, dt, (m * n + k) as u64);
                assert!(e <= GEMM_F16_RTOL, "{m}x{n}x{k} {dt:?}: {e:.2e}");
                worst = worst.max(e);
            }
        }
    }
    eprintln!("gemm f16 storage worst {worst:.2e}");
    finish(ctx);
}

#[test]
fn linear_split_into_row_blocks() {
    let ctx = context();
    let mut rr = rng(3);
    let (m, inp, out) = (7, 37, 101);
    let x = randv(&mut rr, m * inp);
    let w = randv(&mut rr, out * inp);
    let b = randv(&mut rr, out);
    // 16 rows per binding: 7 blocks, the last one short.
    let l = upload_linear(
        &ctx,
        "test.lin",
        &w,
        Some(&b),
        out,
        inp,
        DType::F32,
        16 * inp as u64 * 4,
    )
    .unwrap();
    assert_eq!(l.chunks.len(), 7);
    let mut g = Graph::new(&ctx).unwrap();
    let tx = g.input("test.x", &[m, inp], &x).unwrap();
    let y = g.linear("test.y", &tx, &l, Act::Relu).unwrap();
    run_graph(&ctx, g);
    let got = y.download(&ctx).unwrap();
    let want = r::linear(&x, &w, Some(&b), out, Act::Relu);
    let e = rel_err(&got, &want);
    assert!(e <= GEMM_RTOL, "split linear: {e:.2e}");
    drop((l, tx, y));
    finish(ctx);
}

#[test]
fn layer_norm_matches_reference() {
    let ctx = context();
    let mut rr = rng(5);
    for (rows, n) in [(0, 8), (1, 1), (3, 63), (5, 64), (2, 65), (100, 768)] {
        let x: Vec<f32> = (0..rows * n).map(|_| rr.gen_range(-3.0f32..5.0)).collect();
        let gm = randv(&mut rr, n);
        let bt = randv(&mut rr, n);
        let mut g = Graph::new(&ctx).unwrap();
        let tx = g.input("test.x", &[rows, n], &x).unwrap();
        let ln = sago_engine::nn::LayerNorm {
            name: "test.ln".into(),
            weight: g.input("test.ln.weight", &[n], &gm).unwrap(),
            bias: g.input("test.ln.bias", &[n], &bt).unwrap(),
            eps: 1e-5,
        };
        let out = g.layer_norm("test.y", &tx, Some(&ln), 0.0).unwrap();
        let plain = g.layer_norm("test.plain", &tx, None, 1e-12).unwrap();
        run_graph(&ctx, g);
        let (want, stats) = r::layer_norm(&x, n, Some((&gm, &bt)), 1e-5);
        let e = rel_err(&out.y.download(&ctx).unwrap(), &want);
        let es = rel_err(&out.stats.download(&ctx).unwrap(), &stats);
        let (want_plain, _) = r::layer_norm(&x, n, None, 1e-12);
        let ep = if n == 1 {
            0.0 // a single value normalises to 0 with any eps; 1e-12 makes 1/σ overflow-prone
        } else {
            rel_err(&plain.y.download(&ctx).unwrap(), &want_plain)
        };
        eprintln!("layernorm {rows}x{n}: {e:.2e} stats {es:.2e} plain {ep:.2e}");
        assert!(
            e <= LAYERNORM_TOL && es <= LAYERNORM_TOL && ep <= LAYERNORM_TOL,
            "{rows}x{n}"
        );
    }
    finish(ctx);
}

#[test]
fn softmax_over_slots_and_tokens() {
    let ctx = context();
    let mut rr = rng(7);
    // [tokens][slots] over slots (axis 1), over tokens (axis 0), a middle axis, and sizes
    // around the workgroup of 64 lines.
    let cases: Vec<(Vec<usize>, usize)> = vec![
        (vec![0, 8], 1),
        (vec![1, 1], 1),
        (vec![784, 8], 1),
        (vec![784, 8], 0),
        (vec![3, 65, 5], 1),
        (vec![63, 64], 1),
        (vec![2, 785, 785], 2),
    ];
    for (shape, axis) in cases {
        let n: usize = shape.iter().product();
        let x: Vec<f32> = (0..n).map(|_| rr.gen_range(-4.0f32..4.0)).collect();
        let outer: usize = shape[..axis].iter().product();
        let inner: usize = shape[axis + 1..].iter().product();
        let modes = [
            SoftmaxMode::Softmax {
                tau: 1.0,
                gumbel: None,
            },
            SoftmaxMode::Softmax {
                tau: 0.1,
                gumbel: None,
            },
            SoftmaxMode::Softmax {
                tau: 0.5,
                gumbel: Some(1234),
            },
            SoftmaxMode::Normalize { eps: 1e-8 },
        ];
        let xp: Vec<f32> = x.iter().map(|v| v.abs()).collect();
        for mode in modes {
            let src = if matches!(mode, SoftmaxMode::Normalize { .. }) {
                &xp
            } else {
                &x
            };
            let mut g = Graph::new(&ctx).unwrap();
            let tx = g.input("test.x", &shape, src).unwrap();
            let y = g.softmax("test.y", &tx, axis, mode).unwrap();
            run_graph(&ctx, g);
            let want = r::softmax(src, outer, shape[axis], inner, mode);
            let e = rel_err(&y.download(&ctx).unwrap(), &want);
            let tol = match mode {
                SoftmaxMode::Softmax {
                    gumbel: Some(_), ..
                } => GUMBEL_TOL,
                _ => SOFTMAX_TOL,
            };
            assert!(e <= tol, "{shape:?} axis {axis} {mode:?}: {e:.2e}");
        }
    }
    finish(ctx);
}

#[test]
fn gumbel_noise_is_standard_gumbel() {
    // Mean of the standard Gumbel is the Euler–Mascheroni constant, variance π²/6.
    let n = 200_000;
    let s: Vec<f64> = (0..n).map(|i| r::gumbel(99, i)).collect();
    let mean = s.iter().sum::<f64>() / n as f64;
    let var = s.iter().map(|v| (v - mean).powi(2)).sum::<f64>() / n as f64;
    assert!((mean - 0.5772).abs() < 0.01, "mean {mean}");
    assert!(
        (var - std::f64::consts::PI.powi(2) / 6.0).abs() < 0.03,
        "variance {var}"
    );
}

#[test]
fn eltwise_gathers() {
    let ctx = context();
    let mut rr = rng(11);
    let (rows, cols) = (37, 65);
    let a = randv(&mut rr, rows * cols);
    let b = randv(&mut rr, cols);
    let mut g = Graph::new(&ctx).unwrap();
    let ta = g.input("test.a", &[rows, cols], &a).unwrap();
    let tb = g.input("test.b", &[cols], &b).unwrap();
    let tt = g.transpose("test.t", &ta).unwrap();
    let y = g.tensor("test.y", &[rows, cols]).unwrap();
    g.eltwise(
        "bias-gelu",
        rows * cols,
        (&ta, Gather::identity(), 2.0),
        Some((&tb, Gather::periodic(cols), -1.0)),
        Act::Gelu,
        &y,
        0,
    )
    .unwrap();
    // Columns 3..8 of `a` written into columns 2..7 of a [rows][9] matrix.
    let cols5 = g.columns("test.c5", &ta, 3, 5).unwrap();
    let wide = g
        .input("test.wide", &[rows, 9], &vec![7.0; rows * 9])
        .unwrap();
    g.eltwise_to(
        "scatter",
        rows * 5,
        (&cols5, Gather::identity(), 1.0),
        None,
        Act::None,
        &wide,
        Scatter::columns(5, 9, 2),
    )
    .unwrap();
    run_graph(&ctx, g);
    let got_wide = wide.download(&ctx).unwrap();
    for i in 0..rows {
        for j in 0..9 {
            let want = if (2..7).contains(&j) {
                a[i * cols + j + 1]
            } else {
                7.0
            };
            assert_eq!(got_wide[i * 9 + j], want, "scatter [{i}][{j}]");
        }
    }
    let mut want_t = vec![0.0; rows * cols];
    for i in 0..rows {
        for j in 0..cols {
            want_t[j * rows + i] = a[i * cols + j];
        }
    }
    assert_eq!(tt.shape, vec![cols, rows]);
    assert_eq!(tt.download(&ctx).unwrap(), want_t);
    let mut want = vec![0.0; rows * cols];
    r::eltwise(
        rows * cols,
        (&a, Gather::identity(), 2.0),
        Some((&b, Gather::periodic(cols), -1.0)),
        Act::Gelu,
        &mut want,
        0,
    );
    let e = rel_err(&y.download(&ctx).unwrap(), &want);
    assert!(e <= ELTWISE_TOL, "bias + gelu: {e:.2e}");
    // The erf behind GELU: A&S on the device vs the f64 series/continued fraction.
    assert!((r::erf(0.5) - 0.520_499_877_813_046_5).abs() < 1e-13);
    assert!((r::erf(3.5) - 0.999_999_256_901_627_7).abs() < 1e-13);
    drop((ta, tb, tt, y, cols5, wide));
    finish(ctx);
}

fn conv_case(
    ctx: &Context,
    (b, cin, h, w): (usize, usize, usize, usize),
    cout: usize,
    k: usize,
    stride: usize,
    pad: usize,
    seed: u64,
) -> f64 {
    let mut rr = rng(seed);
    let x = randv(&mut rr, b * cin * h * w);
    let wt = randv(&mut rr, cout * cin * k * k);
    let bias = randv(&mut rr, cout);
    let mut g = Graph::new(ctx).unwrap();
    let conv = Conv2d {
        name: "test.conv".into(),
        in_channels: cin,
        out_channels: cout,
        kernel: k,
        stride,
        pad,
        weight: g
            .input("test.conv.weight", &[cout, cin * k * k], &wt)
            .unwrap(),
        bias: Some(g.input("test.conv.bias", &[cout], &bias).unwrap()),
    };
    let tx = g.input("test.x", &[b, cin, h, w], &x).unwrap();
    let (_cols, y) = g.conv2d("test.y", &tx, &conv, Act::Relu).unwrap();
    run_graph(ctx, g);
    let (want, oh, ow) = r::conv2d(
        &x,
        (b, cin, h, w),
        &wt,
        Some(&bias),
        cout,
        k,
        stride,
        pad,
        Act::Relu,
    );
    assert_eq!(y.shape, vec![b, cout, oh, ow]);
    rel_err(&y.download(ctx).unwrap(), &want)
}

#[test]
fn conv2d_matches_direct_convolution() {
    let ctx = context();
    // GOLD's CNN (5×5, strides 2 and 1, pad 2 and the last unpadded), the ViT patch
    // embedding (8×8 stride 8), edge sizes and 1×1 kernels.
    for (i, (dims, cout, k, s, p)) in [
        ((1, 1, 5, 5), 1, 5, 1, 0),
        ((1, 3, 33, 31), 8, 5, 2, 2),
        ((2, 8, 17, 17), 65, 5, 1, 2),
        ((1, 16, 12, 12), 5, 5, 1, 0),
        ((1, 3, 32, 24), 12, 8, 8, 0),
        ((1, 64, 20, 20), 64, 5, 1, 2),
        // im2col runs one invocation per (b, row, oy) segment: 257 and 255 of them about
        // the 256-wide workgroup.
        ((1, 1, 257, 3), 2, 1, 1, 0),
        ((1, 15, 17, 4), 3, 1, 1, 0),
    ]
    .into_iter()
    .enumerate()
    {
        let e = conv_case(&ctx, dims, cout, k, s, p, i as u64);
        eprintln!("conv {dims:?} → {cout}, k{k} s{s} p{p}: {e:.2e}");
        assert!(e <= CONV_TOL, "conv {dims:?}: {e:.2e}");
    }
    finish(ctx);
}

fn depthwise_case(
    ctx: &Context,
    (b, c, h, w): (usize, usize, usize, usize),
    k: usize,
    stride: usize,
    pad: Padding,
    seed: u64,
) -> f64 {
    let mut rr = rng(seed);
    // Scaled so that ReLU6 clips some outputs at each end.
    let x: Vec<f32> = randv(&mut rr, (b * c * h * w).max(1))
        .iter()
        .map(|v| 4.0 * v)
        .collect();
    let wt = randv(&mut rr, (c * k * k).max(1));
    let bias = randv(&mut rr, c.max(1));
    let mut g = Graph::new(ctx).unwrap();
    let dw = Depthwise {
        name: "test.dw".into(),
        channels: c,
        kernel: k,
        stride,
        pad,
        weight: g.input("test.dw.weight", &[wt.len()], &wt).unwrap(),
        bias: Some(g.input("test.dw.bias", &[bias.len()], &bias).unwrap()),
    };
    // Shaped by hand: a 0-channel input still has a (1-element) buffer.
    let mut tx = g.input("test.x", &[x.len()], &x).unwrap();
    tx.shape = vec![b, c, h, w];
    let y = g.depthwise("test.y", &tx, &dw, Act::Relu6).unwrap();
    run_graph(ctx, g);
    let n = b * c * h * w;
    let (want, oh, ow) = r::depthwise(
        &x[..n],
        (b, c, h, w),
        &wt,
        Some(&bias),
        (k, stride),
        pad,
        Act::Relu6,
    );
    assert_eq!(y.shape, vec![b, c, oh, ow]);
    if want.is_empty() {
        return 0.0;
    }
    let got = y.download(ctx).unwrap();
    assert!(got.contains(&6.0) || want.len() < 50, "no output reached 6");
    rel_err(&got, &want)
}

#[test]
fn depthwise_matches_direct_convolution() {
    let ctx = context();
    // EfficientNet's 3×3 and 5×5 at strides 1 and 2 with "same" padding (even and odd sizes:
    // at stride 2 an even side pads one more after than before), symmetric padding, 0 and
    // 1 channel, a 1×1 image, a kernel larger than the image, row segments (planes · Ho)
    // about the 256-wide workgroup, and a large map.
    let same = Padding::Same;
    for (i, (dims, k, s, p)) in [
        ((1, 0, 5, 5), 3, 1, same),
        ((1, 1, 1, 1), 3, 1, same),
        ((1, 1, 1, 1), 5, 2, same),
        ((1, 1, 7, 9), 3, 2, same),
        ((1, 3, 8, 8), 3, 2, same),
        ((1, 3, 8, 8), 5, 2, same),
        ((1, 3, 9, 11), 5, 2, same),
        ((2, 5, 6, 7), 5, 1, same),
        ((1, 4, 3, 3), 7, 1, same),
        ((1, 2, 10, 10), 3, 1, Padding::Symmetric(0)),
        ((1, 2, 10, 10), 5, 2, Padding::Symmetric(2)),
        ((1, 257, 1, 4), 3, 1, same),
        ((1, 255, 1, 4), 5, 1, same),
        ((1, 1, 257, 3), 3, 1, same),
        ((1, 96, 64, 64), 3, 2, same),
        ((1, 144, 32, 32), 5, 1, same),
    ]
    .into_iter()
    .enumerate()
    {
        let e = depthwise_case(&ctx, dims, k, s, p, 100 + i as u64);
        eprintln!("depthwise {dims:?} k{k} s{s} {p:?}: {e:.2e}");
        assert!(e <= DEPTHWISE_TOL, "depthwise {dims:?} k{k} s{s}: {e:.2e}");
    }
    // Refusals name the op and what was expected.
    let mut g = Graph::new(&ctx).unwrap();
    let x = g.input("test.x", &[1, 2, 4, 4], &[0.0; 32]).unwrap();
    let mk = |k: usize, c: usize, g: &Graph| Depthwise {
        name: "test.dw".into(),
        channels: c,
        kernel: k,
        stride: 1,
        pad: Padding::Symmetric(0),
        weight: g
            .input("test.dw.w", &[k * k * c], &vec![0.0; k * k * c])
            .unwrap(),
        bias: None,
    };
    let e = g
        .depthwise("test.y", &x, &mk(8, 2, &g), Act::None)
        .unwrap_err();
    assert!(e.to_string().contains("kernel 8"), "{e}");
    let e = g
        .depthwise("test.y", &x, &mk(3, 3, &g), Act::None)
        .unwrap_err();
    assert!(e.to_string().contains("[B, 3, H, W]"), "{e}");
    let e = g
        .depthwise("test.y", &x, &mk(5, 2, &g), Act::None)
        .unwrap_err();
    assert!(e.to_string().contains("smaller than the 5x5 kernel"), "{e}");
    drop((g, x));
    finish(ctx);
}

#[test]
fn gru_matches_reference() {
    let ctx = context();
    let mut rr = rng(13);
    for (rows, inp, hid) in [(1, 1, 1), (8, 122, 122), (8, 6, 6), (65, 33, 64)] {
        let x = randv(&mut rr, rows * inp);
        let h = randv(&mut rr, rows * hid);
        let wih = randv(&mut rr, 3 * hid * inp);
        let whh = randv(&mut rr, 3 * hid * hid);
        let bih = randv(&mut rr, 3 * hid);
        let bhh = randv(&mut rr, 3 * hid);
        let cell = Gru {
            name: "test.gru".into(),
            ih: upload_linear(
                &ctx,
                "test.gru.ih",
                &wih,
                Some(&bih),
                3 * hid,
                inp,
                DType::F32,
                u64::MAX,
            )
            .unwrap(),
            hh: upload_linear(
                &ctx,
                "test.gru.hh",
                &whh,
                Some(&bhh),
                3 * hid,
                hid,
                DType::F32,
                u64::MAX,
            )
            .unwrap(),
            hidden: hid,
        };
        let mut g = Graph::new(&ctx).unwrap();
        let tx = g.input("test.x", &[rows, inp], &x).unwrap();
        let th = g.input("test.h", &[rows, hid], &h).unwrap();
        let out = g.gru("test.out", &tx, &th, &cell).unwrap();
        run_graph(&ctx, g);
        let want = r::gru(&x, &h, &wih, &whh, &bih, &bhh, hid);
        let e = rel_err(&out.h.download(&ctx).unwrap(), &want);
        eprintln!("gru {rows}x{inp}→{hid}: {e:.2e}");
        assert!(e <= GRU_TOL, "gru {rows}x{inp}→{hid}: {e:.2e}");
    }
    finish(ctx);
}

#[test]
fn reductions_match_reference() {
    let ctx = context();
    let mut rr = rng(17);
    for (shape, axis) in [
        (vec![4, 0, 3], 2),
        (vec![1, 1], 0),
        (vec![7, 65, 3], 1),
        (vec![784, 10], 1),
        (vec![3000, 2], 0),
    ] {
        let n: usize = shape.iter().product();
        let x = randv(&mut rr, n);
        let outer: usize = shape[..axis].iter().product();
        let inner: usize = shape[axis + 1..].iter().product();
        for op in [
            ReduceOp::Sum,
            ReduceOp::Mean,
            ReduceOp::Max,
            ReduceOp::Argmax,
        ] {
            let mut g = Graph::new(&ctx).unwrap();
            let tx = g.input("test.x", &shape, &x).unwrap();
            let res = g.reduce("test.y", &tx, axis, op);
            if shape[axis] == 0 && matches!(op, ReduceOp::Max | ReduceOp::Argmax) {
                assert!(res.is_err());
                continue;
            }
            let y = res.unwrap();
            run_graph(&ctx, g);
            let want = r::reduce(&x, outer, shape[axis], inner, op);
            // Sums of ≤ 3000 values in [-1, 1] in f32: ≤ 3000 · 2^-24 · 1 ≈ 2e-4 absolute.
            let e = rel_err(&y.download(&ctx).unwrap(), &want);
            assert!(e <= 2e-4, "{shape:?} axis {axis} {op:?}: {e:.2e}");
            if op == ReduceOp::Argmax {
                assert_eq!(y.download(&ctx).unwrap(), want);
            }
        }
    }
    finish(ctx);
}

#[test]
fn bilinear_resize_matches_reference() {
    let ctx = context();
    let mut rr = rng(19);
    for (planes, h, w, oh, ow) in [
        (1, 1, 1, 5, 3),
        (8, 28, 28, 128, 128),
        (3, 128, 128, 112, 112),
        (2, 28, 28, 1, 1),
        (1, 7, 9, 65, 63),
        (0, 4, 4, 8, 8),
    ] {
        let x = randv(&mut rr, planes * h * w);
        let mut g = Graph::new(&ctx).unwrap();
        let tx = g.input("test.x", &[planes, h, w], &x).unwrap();
        let y = g.resize("test.y", &tx, oh, ow).unwrap();
        run_graph(&ctx, g);
        let want = r::resize(&x, planes, h, w, oh, ow);
        let e = rel_err(&y.download(&ctx).unwrap(), &want);
        assert!(e <= RESIZE_TOL, "{planes}x{h}x{w} → {oh}x{ow}: {e:.2e}");
    }
    finish(ctx);
}

#[test]
fn attention_matches_reference() {
    let ctx = context();
    let mut rr = rng(23);
    for (t, heads, dh) in [(1, 1, 1), (17, 2, 8), (65, 3, 16), (130, 4, 16)] {
        let w = heads * dh;
        let q = randv(&mut rr, t * w);
        let k = randv(&mut rr, t * w);
        let v = randv(&mut rr, t * w);
        let mut g = Graph::new(&ctx).unwrap();
        let tq = g.input("test.q", &[t, w], &q).unwrap();
        let tk = g.input("test.k", &[t, w], &k).unwrap();
        let tv = g.input("test.v", &[t, w], &v).unwrap();
        let out = g.attention("test.attn", &tq, &tk, &tv, heads).unwrap();
        run_graph(&ctx, g);
        let want = r::attention(&q, &k, &v, t, heads);
        let e = rel_err(&out.context.download(&ctx).unwrap(), &want);
        eprintln!("attention T={t} heads={heads} dh={dh}: {e:.2e}");
        assert!(e <= ATTENTION_TOL, "attention T={t}: {e:.2e}");
    }
    finish(ctx);
}

#[test]
fn bad_shapes_are_errors() {
    let ctx = context();
    let mut g = Graph::new(&ctx).unwrap();
    let x: Tensor = g.input("test.x", &[3, 4], &[0.0; 12]).unwrap();
    let l = upload_linear(
        &ctx,
        "test.lin",
        &[0.0; 10],
        None,
        2,
        5,
        DType::F32,
        u64::MAX,
    )
    .unwrap();
    let e = g
        .linear("test.y", &x, &l, Act::None)
        .unwrap_err()
        .to_string();
    assert!(e.contains("test.lin") && e.contains("5"), "{e}");
    let e = g
        .softmax("test.s", &x, 2, SoftmaxMode::Normalize { eps: 0.0 })
        .unwrap_err()
        .to_string();
    assert!(e.contains("axis 2"), "{e}");
    let s = GemmShape::dense(4, 4, 4, false, false);
    let e = g
        .gemm(&s, &x, &x, None, &x, "small")
        .unwrap_err()
        .to_string();
    assert!(e.contains("test.x") && e.contains("16"), "{e}");
    drop((g, x, l));
    finish(ctx);
}

/// Stacked tensors (`Graph::stack_begin`): image i's k-th tensor of a name is part i of one
/// buffer, a view that kernels bind at its own offset, and consecutive parts read as one
/// tensor (`Graph::stacked`), parts too short for the binding alignment with zero rows
/// between them. GEMMs on the parts and on the whole against f64.
#[test]
fn stacked_parts_are_views_bound_at_their_offsets() {
    use sago_engine::MemoryLocation;
    let ctx = context();
    // A view of a host buffer reads and writes its own range, and stays inside it.
    let host = ctx.buffer("host", 64, MemoryLocation::Upload).unwrap();
    let v = host.view(16, 16).unwrap();
    v.write_mapped(0, bytemuck::cast_slice(&[1.0f32, 2.0, 3.0, 4.0]))
        .unwrap();
    let back: Vec<f32> = bytemuck::pod_collect_to_vec(&host.read_mapped(16, 16).unwrap());
    assert_eq!(back, [1.0, 2.0, 3.0, 4.0]);
    assert_eq!((v.size(), v.offset(), v.all().offset), (16, 16, 16));
    assert!(v.write_mapped(4, &[0; 16]).is_err());
    assert!(host.view(60, 8).is_err());
    assert_ne!(v.key(), host.key());

    let mut r = rng(77);
    let (b, m, k, n) = (3, 5, 8, 4);
    let w = randv(&mut r, k * n);
    let mut g = Graph::new(&ctx).unwrap();
    let wt = g.input("w", &[k, n], &w).unwrap();
    let s = GemmShape::dense(m, n, k, false, false);
    g.stack_begin(b).unwrap();
    let (mut xs, mut ys, mut odd, mut z0) = (vec![], vec![], vec![], None);
    for i in 0..b {
        g.stack_image(i).unwrap();
        let x = g.tensor("x", &[m, k]).unwrap();
        let data = randv(&mut r, m * k);
        ctx.upload(&x.buf, 0, bytemuck::cast_slice(&data)).unwrap();
        let y = g.tensor("y", &[m, n]).unwrap();
        g.gemm(&s, &x, &wt, None, &y, "y").unwrap();
        // A second tensor of a name in one image is part of another buffer.
        let again = g.tensor("y", &[m, n]).unwrap();
        assert_ne!(again.buf.key().0, y.buf.key().0);
        // A shape that differs from image 0's gets a buffer of its own.
        let z = g.tensor("z", &[i + 1, 4]).unwrap();
        match z0 {
            None => z0 = Some(z.buf.key().0),
            Some(root) => assert!(z.buf.key().0 != root && z.buf.offset() == 0),
        }
        let o = g.tensor("odd", &[1, 3]).unwrap();
        let vals = [i as f32 + 1.0; 3];
        ctx.upload(&o.buf, 0, bytemuck::cast_slice(&vals)).unwrap();
        odd.push(o);
        xs.push((x, data));
        ys.push(y);
    }
    g.stack_end();
    // A part of r rows is followed by zero rows up to a multiple of the alignment in rows
    // (one row of aligned width is not padded).
    let align = g.part_alignment();
    let rows_of = |r: usize, cols: usize| match r.is_multiple_of(align)
        || (r == 1 && cols.is_multiple_of(align))
    {
        true => r,
        false => r.div_ceil(align) * align,
    };
    let xr: Vec<&Tensor> = xs.iter().map(|(x, _)| x).collect();
    let all = g.stacked(&xr, k).expect("the parts of x read as rows");
    let per = rows_of(m, k);
    assert_eq!(all.shape, [per * (b - 1) + m, k]);
    assert!(g.stacked(&[xr[1], xr[0]], k).is_none(), "out of order");
    assert!(
        g.stacked(&xr, 3).is_none(),
        "rows of 3 do not divide a part"
    );
    // Rows of 3 floats: zero rows between the parts.
    let or: Vec<&Tensor> = odd.iter().collect();
    let padded = g.stacked(&or, 3).expect("padded parts read as rows");
    let rows_per = rows_of(1, 3);
    assert_eq!(padded.shape, [rows_per * (b - 1) + 1, 3]);
    let want_padded: Vec<f32> = (0..padded.numel())
        .map(|e| match e % (3 * rows_per) < 3 {
            true => (e / (3 * rows_per)) as f32 + 1.0,
            false => 0.0,
        })
        .collect();
    assert_eq!(padded.download(&ctx).unwrap(), want_padded);
    // One GEMM over the stacked rows: each image's rows, and zeros from the padding.
    let whole = g.tensor("whole", &[all.rows(), n]).unwrap();
    let sw = GemmShape::dense(all.rows(), n, k, false, false);
    g.gemm(&sw, &all, &wt, None, &whole, "whole").unwrap();
    run_graph(&ctx, g);
    let mut want_all = vec![0.0; all.rows() * n];
    for (i, ((_, x), y)) in xs.iter().zip(&ys).enumerate() {
        let mut want = vec![0.0; m * n];
        r::gemm(&s, x, &w, None, &mut want);
        assert!(rel_err(&y.download(&ctx).unwrap(), &want) <= GEMM_RTOL);
        want_all[i * per * n..][..m * n].copy_from_slice(&want);
    }
    assert!(rel_err(&whole.download(&ctx).unwrap(), &want_all) <= GEMM_RTOL);
    drop((xs, ys, odd, padded, all, whole, wt, v, host));
    finish(ctx);
}
