//! Backward ops of the nn layers: (1) every CPU backward twin against central finite
//! differences of the CPU forward twin; (2) every device backward op against its CPU twin
//! at awkward sizes (1, the GEMM tile ± 1, batches with a shared operand, offsets,
//! accumulation into existing gradients).

use rand::Rng;
use sago_engine::nn::{
    upload_linear, Act, BiasAxis, Conv2d, DType, GemmShape, Graph, Gru, ImageWords, LayerNorm,
    SoftmaxMode, Tensor,
};
use sago_engine::reference::nn as r;
use sago_engine::reference::nn_bwd as rb;
use sago_tests::{context, finish, randv, rel_err, rel_err_floor, rng, run_graph};

/// Finite differences of the f32-output references, step 1e-2 (truncation ~1e-5) against
/// output rounding of about √N · 2^-24 / 2e-2; errors relative to max(1e-3, max |grad|).
/// Worst measured 4.1e-5 (softmax); ×5.
const FD_TOL: f64 = 2e-4;
/// Device GEMM gradients (k up to 257) against f64: the forward GEMM's bound
/// (tests/nn.rs: 2e-6), relative to max(1, max |grad|). Worst measured 4.8e-7; ×4.
const GEMM_BWD_TOL: f64 = 2e-6;
/// The GEMV path (m = 1): one sequential f32 dot product per output (the tiled GEMM's
/// order too), k up to 5000, against f64: error grows like √k · 2^-24 · Σ|a b|. Worst
/// measured 3.6e-6 (k = 5000); ×2.8.
const GEMV_TOL: f64 = 1e-5;
/// Activation backward: one multiply and the A&S erf for GELU'. Worst measured 1.3e-7; ×4.
const ACT_BWD_TOL: f64 = 5e-7;
/// LayerNorm backward: two f32 row sums (n ≤ 200) and the saved f32 stats. Worst measured
/// 8.0e-7; ×5.
const LAYERNORM_BWD_TOL: f64 = 4e-6;
/// Softmax backward from the f32 forward output (the Gumbel mode inherits the forward's
/// noise error). Worst measured 1.5e-7; ×7.
const SOFTMAX_BWD_TOL: f64 = 1e-6;
/// GRU backward: gates from f32 GEMMs, then three gradient GEMMs (k ≤ 3H). Worst measured
/// 1.4e-6; ×3.5.
const GRU_BWD_TOL: f64 = 5e-6;
/// Reparameterised samples: the f32 Box–Muller (log by a series near 1, cos) and one exp.
/// Worst measured 3.2e-7; ×6.
const REPARAM_TOL: f64 = 2e-6;
/// The slot mixture and its gradients (kernels/nn_mix.comp) against the f32 twin with the
/// same order of fused multiply-adds: sums of up to 384 products, so what differs is
/// whether each step is fused, about √F · 2^-24 relative to max(1, max |value|).
/// Worst measured 2.3e-7; ×4.3.
const MIX_TOL: f64 = 1e-6;
/// Convolution backward: GEMMs with k up to Cout·Ho·Wo, then col2im sums of ≤ 25 terms.
/// Worst measured 1.6e-7; ×6.
const CONV_BWD_TOL: f64 = 1e-6;

fn dot(r: &[f32], y: &[f32]) -> f64 {
    r.iter().zip(y).map(|(&a, &b)| a as f64 * b as f64).sum()
}

/// Worst relative error of `analytic` against finite differences of `f` over every
/// coordinate of `x`.
fn fd_check(x: &mut [f32], analytic: &[f32], mut f: impl FnMut(&[f32]) -> f64) -> f64 {
    let fd: Vec<f32> = (0..x.len())
        .map(|i| rb::finite_difference(x, i, 1e-2, &mut f) as f32)
        .collect();
    rel_err_floor(&fd, analytic, 1e-3)
}

// ---------------------------------------------------------------------------------------
// CPU backward twins against finite differences.

#[test]
fn gemm_reference_matches_finite_differences() {
    let mut rr = rng(1);
    let mut worst = 0.0f64;
    for (ta, tb) in [(false, false), (true, false), (false, true), (true, true)] {
        for bias in [None, Some(BiasAxis::Cols), Some(BiasAxis::Rows)] {
            let mut s = GemmShape::dense(3, 4, 5, ta, tb);
            s.batch = 2;
            s.stride_a = if bias == Some(BiasAxis::Rows) {
                0
            } else {
                s.stride_a
            };
            s.off_b = 2;
            s.off_c = 1;
            s.alpha = 0.7;
            s.bias = bias;
            s.off_bias = 1;
            let (ea, eb, ec) = s.extents();
            let mut a = randv(&mut rr, ea);
            let mut b = randv(&mut rr, eb);
            let mut bv = randv(&mut rr, 6);
            let w = randv(&mut rr, ec);
            let fwd = |a: &[f32], b: &[f32], bv: &[f32]| {
                let mut c = vec![0.0; ec];
                r::gemm(&s, a, b, bias.map(|_| bv), &mut c);
                dot(&w, &c)
            };
            let (mut da, mut db, mut dbias) = (vec![0.0; ea], vec![0.0; eb], vec![0.0; 6]);
            rb::gemm_backward(
                &s,
                &a,
                &b,
                &w,
                Some(&mut da),
                Some(&mut db),
                Some(&mut dbias),
            );
            let (a0, b0, bv0) = (a.clone(), b.clone(), bv.clone());
            worst = worst.max(fd_check(&mut a, &da, |x| fwd(x, &b0, &bv0)));
            worst = worst.max(fd_check(&mut b, &db, |x| fwd(&a0, x, &bv0)));
            if bias.is_some() {
                worst = worst.max(fd_check(&mut bv, &dbias, |x| fwd(&a0, &b0, x)));
            }
        }
    }
    eprintln!("gemm backward reference vs finite differences: worst {worst:.2e}");
    assert!(worst <= FD_TOL, "{worst:.2e}");
}

#[test]
fn pointwise_references_match_finite_differences() {
    let mut rr = rng(2);
    let mut worst = 0.0f64;
    // Activations, away from the kinks (ReLU6's at 0 and 6: x up to ±8.2, 0.2 from 6).
    for act in [Act::None, Act::Relu, Act::Gelu, Act::Relu6] {
        let scale = if act == Act::Relu6 { 4.0 } else { 1.0 };
        let mut x: Vec<f32> = (0..40)
            .map(|i| scale * (0.05 + 2.0 * (i as f32 / 40.0)) * if i % 2 == 0 { 1.0 } else { -1.0 })
            .collect();
        let w = randv(&mut rr, x.len());
        let g = rb::act_backward(&x, act, &w);
        let e = fd_check(&mut x, &g, |x| {
            dot(
                &w,
                &x.iter()
                    .map(|&v| r::act(v as f64, act) as f32)
                    .collect::<Vec<_>>(),
            )
        });
        worst = worst.max(e);
    }
    // LayerNorm with and without affine.
    for affine in [false, true] {
        let (rows, n) = (3, 7);
        let mut x = randv(&mut rr, rows * n);
        let mut gm = randv(&mut rr, n);
        let mut bt = randv(&mut rr, n);
        let w = randv(&mut rr, rows * n);
        let fwd = |x: &[f32], g: &[f32], b: &[f32]| {
            let aff = if affine { Some((g, b)) } else { None };
            dot(&w, &r::layer_norm(x, n, aff, 1e-5).0)
        };
        let (dx, dg, db) =
            rb::layer_norm_backward(&x, n, if affine { Some(&gm) } else { None }, 1e-5, &w);
        let (x0, g0, b0) = (x.clone(), gm.clone(), bt.clone());
        worst = worst.max(fd_check(&mut x, &dx, |x| fwd(x, &g0, &b0)));
        if affine {
            worst = worst.max(fd_check(&mut gm, &dg, |g| fwd(&x0, g, &b0)));
            worst = worst.max(fd_check(&mut bt, &db, |b| fwd(&x0, &g0, b)));
        }
    }
    // Softmax along each axis, deterministic, sampled (same seed both ways) and the
    // eps-normalisation.
    for mode in [
        SoftmaxMode::Softmax {
            tau: 0.5,
            gumbel: None,
        },
        SoftmaxMode::Softmax {
            tau: 0.7,
            gumbel: Some(11),
        },
        SoftmaxMode::Normalize { eps: 1e-8 },
    ] {
        for (o, a, i) in [(3, 5, 1), (2, 4, 3), (1, 6, 2)] {
            let mut x = randv(&mut rr, o * a * i);
            if matches!(mode, SoftmaxMode::Normalize { .. }) {
                x.iter_mut().for_each(|v| *v = v.abs() + 0.1);
            }
            let w = randv(&mut rr, x.len());
            let g = rb::softmax_backward(&x, o, a, i, mode, &w);
            let e = fd_check(&mut x, &g, |x| dot(&w, &r::softmax(x, o, a, i, mode)));
            worst = worst.max(e);
        }
    }
    // Reductions (sum and mean) broadcast back.
    let (o, a, i) = (2, 3, 4);
    let mut x = randv(&mut rr, o * a * i);
    let w = randv(&mut rr, o * i);
    for (op, scale) in [
        (sago_engine::nn::ReduceOp::Sum, 1.0),
        (sago_engine::nn::ReduceOp::Mean, 1.0 / a as f32),
    ] {
        let g = rb::reduce_backward(&w, o, a, i, scale);
        worst = worst.max(fd_check(&mut x, &g, |x| {
            dot(&w, &r::reduce(x, o, a, i, op))
        }));
    }
    eprintln!("pointwise backward references vs finite differences: worst {worst:.2e}");
    assert!(worst <= FD_TOL, "{worst:.2e}");
}

/// The mixture's two gradient modes against finite differences of L = ⟨r, Mix(w, x)⟩: the
/// slot gradient is ∂L/∂x (columns past F untouched, so 0), the weight gradient ∂L/∂w.
#[test]
fn mix_reference_gradients_match_finite_differences() {
    use sago_engine::nn::backward::{MixMode, MixShape};
    let mut rr = rng(33);
    let s = MixShape {
        slots: 3,
        n: 4,
        f: 5,
        ldx: 7,
        off_w: 2,
    };
    let mut w = randv(&mut rr, s.off_w + s.slots * s.n);
    let mut x = randv(&mut rr, s.slots * s.n * s.ldx);
    let r = randv(&mut rr, s.n * s.f);
    let loss = |w: &[f32], x: &[f32]| -> f64 {
        let (mut w, mut x, mut y) = (w.to_vec(), x.to_vec(), vec![0.0; s.n * s.f]);
        rb::mix(MixMode::Mix, &s, &mut w, &mut x, &mut y, false);
        dot(&r, &y)
    };
    // ∂L/∂x: the slot gradient of ∂y = r, into zeros (the skipped columns stay 0).
    let (mut w1, mut dx, mut dy) = (w.clone(), vec![0.0; x.len()], r.clone());
    rb::mix(MixMode::SlotGrad, &s, &mut w1, &mut dx, &mut dy, false);
    let wc = w.clone();
    let ex = fd_check(&mut x, &dx, |xv| loss(&wc, xv));
    // ∂L/∂w: the weight gradient, into zeros (the rows before off_w stay 0).
    let (mut dw, mut x1, mut dy) = (vec![0.0; w.len()], x.clone(), r.clone());
    rb::mix(MixMode::WeightGrad, &s, &mut dw, &mut x1, &mut dy, false);
    let xc = x.clone();
    let ew = fd_check(&mut w, &dw, |wv| loss(wv, &xc));
    eprintln!("mix reference vs finite differences: ∂x {ex:.2e}, ∂w {ew:.2e}");
    assert!(ex <= FD_TOL && ew <= FD_TOL, "∂x {ex:.2e}, ∂w {ew:.2e}");
}

#[test]
fn gru_and_conv_references_match_finite_differences() {
    let mut rr = rng(3);
    let mut worst = 0.0f64;
    let (rows, inp, hid) = (2, 4, 3);
    let mut x = randv(&mut rr, rows * inp);
    let mut h = randv(&mut rr, rows * hid);
    let mut wih = randv(&mut rr, 3 * hid * inp);
    let mut whh = randv(&mut rr, 3 * hid * hid);
    let mut bih = randv(&mut rr, 3 * hid);
    let mut bhh = randv(&mut rr, 3 * hid);
    let w = randv(&mut rr, rows * hid);
    let g = rb::gru_backward(&x, &h, &wih, &whh, &bih, &bhh, hid, &w);
    let p = [
        x.clone(),
        h.clone(),
        wih.clone(),
        whh.clone(),
        bih.clone(),
        bhh.clone(),
    ];
    let f = |which: usize, v: &[f32]| {
        let mut q = p.clone();
        q[which] = v.to_vec();
        dot(&w, &r::gru(&q[0], &q[1], &q[2], &q[3], &q[4], &q[5], hid))
    };
    worst = worst.max(fd_check(&mut x, &g.dx, |v| f(0, v)));
    worst = worst.max(fd_check(&mut h, &g.dh, |v| f(1, v)));
    worst = worst.max(fd_check(&mut wih, &g.dw_ih, |v| f(2, v)));
    worst = worst.max(fd_check(&mut whh, &g.dw_hh, |v| f(3, v)));
    worst = worst.max(fd_check(&mut bih, &g.db_ih, |v| f(4, v)));
    worst = worst.max(fd_check(&mut bhh, &g.db_hh, |v| f(5, v)));
    // Convolution (stride 2 with padding, stride 1 without).
    for (k, stride, pad) in [(3, 2, 1), (2, 1, 0)] {
        let dims = (2, 2, 5, 4);
        let cout = 3;
        let mut x = randv(&mut rr, 2 * 2 * 5 * 4);
        let mut wt = randv(&mut rr, cout * 2 * k * k);
        let mut bias = randv(&mut rr, cout);
        let (y, _, _) = r::conv2d(&x, dims, &wt, Some(&bias), cout, k, stride, pad, Act::None);
        let w = randv(&mut rr, y.len());
        let (dx, dw, db) = rb::conv2d_backward(&x, dims, &wt, cout, k, stride, pad, &w);
        let fwd = |x: &[f32], wt: &[f32], b: &[f32]| {
            dot(
                &w,
                &r::conv2d(x, dims, wt, Some(b), cout, k, stride, pad, Act::None).0,
            )
        };
        let (x0, w0, b0) = (x.clone(), wt.clone(), bias.clone());
        worst = worst.max(fd_check(&mut x, &dx, |v| fwd(v, &w0, &b0)));
        worst = worst.max(fd_check(&mut wt, &dw, |v| fwd(&x0, v, &b0)));
        worst = worst.max(fd_check(&mut bias, &db, |v| fwd(&x0, &w0, v)));
    }
    eprintln!("GRU / conv backward references vs finite differences: worst {worst:.2e}");
    assert!(worst <= FD_TOL, "{worst:.2e}");
}

// ---------------------------------------------------------------------------------------
// Device backward ops against the CPU twins.

#[test]
fn gemm_backward_matches_reference() {
    let ctx = context();
    let mut rr = rng(10);
    let mut worst = 0.0f64;
    for (m, n, k, batch, shared_a) in [
        (1, 1, 1, 1, false),
        (63, 65, 64, 1, false),
        (65, 63, 17, 2, false),
        (5, 130, 70, 3, true),
    ] {
        for (ta, tb) in [(false, false), (true, false), (false, true), (true, true)] {
            for (bias, acc) in [
                (None, false),
                (Some(BiasAxis::Cols), true),
                (Some(BiasAxis::Rows), false),
            ] {
                let mut s = GemmShape::dense(m, n, k, ta, tb);
                s.batch = batch;
                if shared_a {
                    s.stride_a = 0;
                }
                s.off_a = 3;
                s.off_c = 2;
                s.alpha = 0.75;
                s.bias = bias;
                s.off_bias = 1;
                let (ea, eb, ec) = s.extents();
                let nb = m.max(n) + 1;
                let a = randv(&mut rr, ea);
                let b = randv(&mut rr, eb);
                let dc = randv(&mut rr, ec);
                let (da0, db0, dbias0) = if acc {
                    (randv(&mut rr, ea), randv(&mut rr, eb), randv(&mut rr, nb))
                } else {
                    (vec![0.0; ea], vec![0.0; eb], vec![0.0; nb])
                };
                let mut g = Graph::new(&ctx).unwrap();
                let t = |name: &str, v: &[f32]| g.input(name, &[v.len()], v).unwrap();
                let (ta_, tb_, tdc) = (t("a", &a), t("b", &b), t("dc", &dc));
                let (tda, tdb, tdbias) = (t("da", &da0), t("db", &db0), t("dbias", &dbias0));
                g.gemm_backward(
                    &s,
                    &ta_,
                    &tb_,
                    &tdc,
                    Some((&tda, acc)),
                    Some((&tdb, acc)),
                    bias.map(|_| (&tdbias, acc)),
                    "test",
                )
                .unwrap();
                run_graph(&ctx, g);
                let (mut da, mut db, mut dbias) = (da0.clone(), db0.clone(), dbias0.clone());
                rb::gemm_backward(
                    &s,
                    &a,
                    &b,
                    &dc,
                    Some(&mut da),
                    Some(&mut db),
                    Some(&mut dbias),
                );
                let e = rel_err(&tda.download(&ctx).unwrap(), &da)
                    .max(rel_err(&tdb.download(&ctx).unwrap(), &db))
                    .max(if bias.is_some() {
                        rel_err(&tdbias.download(&ctx).unwrap(), &dbias)
                    } else {
                        0.0
                    });
                assert!(
                    e <= GEMM_BWD_TOL,
                    "{m}x{n}x{k} batch {batch} ta={ta} tb={tb} {bias:?}: {e:.2e}"
                );
                worst = worst.max(e);
            }
        }
    }
    eprintln!("gemm backward: worst {worst:.2e}");
    finish(ctx);
}

#[test]
fn linear_backward_splits_row_blocks() {
    let ctx = context();
    let mut rr = rng(11);
    let (m, inp, out) = (9, 33, 70);
    let x = randv(&mut rr, m * inp);
    let w = randv(&mut rr, out * inp);
    let bias = randv(&mut rr, out);
    let dy = randv(&mut rr, m * out);
    // Blocks of 16 rows: 5 GEMMs per gradient.
    let l = upload_linear(
        &ctx,
        "test.lin",
        &w,
        Some(&bias),
        out,
        inp,
        DType::F32,
        16 * inp as u64 * 4,
    )
    .unwrap();
    assert_eq!(l.chunks.len(), 5);
    let mut g = Graph::new(&ctx).unwrap();
    let tx = g.input("x", &[m, inp], &x).unwrap();
    let y = g.linear("y", &tx, &l, Act::Relu).unwrap();
    let tdy = g.input("dy", &[m, out], &dy).unwrap();
    let dx = g.tensor("dx", &[m, inp]).unwrap();
    let grads = g.linear_grads(&l).unwrap();
    g.linear_backward(
        &tx,
        &l,
        Act::Relu,
        Some(&y),
        &tdy,
        Some((&dx, false)),
        &grads,
        false,
    )
    .unwrap();
    run_graph(&ctx, g);
    let yref = r::linear(&x, &w, Some(&bias), out, Act::None);
    let dpre: Vec<f32> = yref
        .iter()
        .zip(&dy)
        .map(|(&p, &d)| if p > 0.0 { d } else { 0.0 })
        .collect();
    let s = {
        let mut s = GemmShape::dense(m, out, inp, false, true);
        s.bias = Some(BiasAxis::Cols);
        s
    };
    let (mut rdx, mut rdw, mut rdb) = (vec![0.0; m * inp], vec![0.0; out * inp], vec![0.0; out]);
    rb::gemm_backward(
        &s,
        &x,
        &w,
        &dpre,
        Some(&mut rdx),
        Some(&mut rdw),
        Some(&mut rdb),
    );
    let mut gw = vec![];
    for t in &grads.weight {
        gw.extend(t.download(&ctx).unwrap());
    }
    let e = rel_err(&dx.download(&ctx).unwrap(), &rdx)
        .max(rel_err(&gw, &rdw))
        .max(rel_err(
            &grads.bias.as_ref().unwrap().download(&ctx).unwrap(),
            &rdb,
        ));
    eprintln!("linear backward (5 row blocks, ReLU): {e:.2e}");
    assert!(e <= GEMM_BWD_TOL, "{e:.2e}");
    drop((tx, y, tdy, dx, grads, l));
    finish(ctx);
}

#[test]
fn mix_and_its_gradients_match_reference() {
    use sago_engine::nn::backward::{MixMode, MixShape};
    let ctx = context();
    let mut rr = rng(31);
    let mut worst = 0.0f64;
    // (slots, n, f, ldx, off_w): one of everything, the GOLD decoder's (7 object slots of
    // 256 patches, 384 features of rows of 385, masks from row 1), a workgroup ± 1, a
    // hidden-state mixture (ldx = f), and a zero-width one that dispatches nothing.
    for (slots, n, f, ldx, off_w) in [
        (1usize, 1usize, 1usize, 1usize, 0usize),
        (7, 256, 384, 385, 256),
        (3, 255, 5, 8, 3),
        (2, 257, 64, 64, 0),
        (4, 9, 0, 2, 1),
    ] {
        let s = MixShape {
            slots,
            n,
            f,
            ldx,
            off_w,
        };
        for mode in [MixMode::Mix, MixMode::SlotGrad, MixMode::WeightGrad] {
            for acc in [false, true] {
                let mut w = randv(&mut rr, off_w + slots * n);
                let mut x = randv(&mut rr, slots * n * ldx);
                let mut y = randv(&mut rr, (n * f).max(1));
                let mut g = Graph::new(&ctx).unwrap();
                let tw = g.input("w", &[w.len()], &w).unwrap();
                let tx = g.input("x", &[x.len()], &x).unwrap();
                let ty = g.input("y", &[y.len()], &y).unwrap();
                g.mix("test", mode, &s, &tw, &tx, &ty, acc).unwrap();
                run_graph(&ctx, g);
                let (got_w, got_x, got_y) = (
                    tw.download(&ctx).unwrap(),
                    tx.download(&ctx).unwrap(),
                    ty.download(&ctx).unwrap(),
                );
                rb::mix(mode, &s, &mut w, &mut x, &mut y, acc);
                // Every buffer is compared: what a mode must not write stays as it was.
                let e = rel_err(&got_w, &w)
                    .max(rel_err(&got_x, &x))
                    .max(rel_err(&got_y, &y));
                assert!(e <= MIX_TOL, "{s:?} {mode:?} accumulate {acc}: {e:.2e}");
                worst = worst.max(e);
            }
        }
    }
    // A shape its rows cannot hold is refused.
    let mut g = Graph::new(&ctx).unwrap();
    let t = g.input("t", &[8], &[0.0; 8]).unwrap();
    let bad = MixShape {
        slots: 1,
        n: 2,
        f: 3,
        ldx: 2,
        off_w: 0,
    };
    let err = g
        .mix("bad", MixMode::Mix, &bad, &t, &t, &t, false)
        .unwrap_err();
    assert!(err.to_string().contains("cannot hold"), "{err}");
    drop((g, t));
    eprintln!("mix: worst {worst:.2e}");
    finish(ctx);
}

#[test]
fn act_backward_matches_reference() {
    let ctx = context();
    let mut rr = rng(12);
    let mut worst = 0.0f64;
    for n in [1usize, 255, 257, 100_003] {
        for (act, acc) in [
            (Act::Relu, false),
            (Act::Gelu, true),
            (Act::None, true),
            (Act::Relu6, false),
        ] {
            // Past ReLU6's upper kink too.
            let span = if act == Act::Relu6 { 8.0f32 } else { 4.0 };
            let x: Vec<f32> = (0..n).map(|_| rr.gen_range(-span..span)).collect();
            let dy = randv(&mut rr, n);
            let d0 = randv(&mut rr, n);
            let mut g = Graph::new(&ctx).unwrap();
            let tx = g.input("x", &[n], &x).unwrap();
            let tdy = g.input("dy", &[n], &dy).unwrap();
            let tdx = g.input("dx", &[n], &d0).unwrap();
            g.act_backward("test", &tx, act, &tdy, (&tdx, acc)).unwrap();
            run_graph(&ctx, g);
            let mut want = rb::act_backward(&x, act, &dy);
            if acc {
                want.iter_mut().zip(&d0).for_each(|(w, d)| *w += d);
            }
            let e = rel_err(&tdx.download(&ctx).unwrap(), &want);
            assert!(e <= ACT_BWD_TOL, "n {n} {act:?}: {e:.2e}");
            worst = worst.max(e);
        }
    }
    eprintln!("act backward: worst {worst:.2e}");
    finish(ctx);
}

#[test]
fn layer_norm_backward_matches_reference() {
    let ctx = context();
    let mut rr = rng(13);
    let mut worst = 0.0f64;
    for (rows, n) in [
        (1usize, 1usize),
        (3, 7),
        (65, 63),
        (2, 65),
        (784, 48),
        (9, 200),
    ] {
        for (affine, acc) in [(false, false), (true, true)] {
            let x: Vec<f32> = (0..rows * n).map(|_| rr.gen_range(-2.0f32..3.0)).collect();
            let gm = randv(&mut rr, n);
            let bt = randv(&mut rr, n);
            let dy = randv(&mut rr, rows * n);
            let d0 = randv(&mut rr, rows * n);
            let p0 = randv(&mut rr, n);
            let mut g = Graph::new(&ctx).unwrap();
            let ln = LayerNorm {
                name: "test.ln".into(),
                weight: g.input("test.ln.weight", &[n], &gm).unwrap(),
                bias: g.input("test.ln.bias", &[n], &bt).unwrap(),
                eps: 1e-5,
            };
            let tx = g.input("x", &[rows, n], &x).unwrap();
            let out = g
                .layer_norm("y", &tx, if affine { Some(&ln) } else { None }, 1e-5)
                .unwrap();
            let tdy = g.input("dy", &[rows, n], &dy).unwrap();
            let tdx = g.input("dx", &[rows, n], &d0).unwrap();
            let pg = sago_engine::nn::backward::LayerNormGrads {
                weight: g.input("dg", &[n], &p0).unwrap(),
                bias: g.input("db", &[n], &p0).unwrap(),
            };
            g.layer_norm_backward(
                "test",
                &tx,
                &out.stats,
                if affine { Some(&ln) } else { None },
                &tdy,
                Some((&tdx, acc)),
                Some((&pg, acc)),
            )
            .unwrap();
            run_graph(&ctx, g);
            let (mut dx, mut dg, mut db) =
                rb::layer_norm_backward(&x, n, if affine { Some(&gm) } else { None }, 1e-5, &dy);
            if acc {
                dx.iter_mut().zip(&d0).for_each(|(w, d)| *w += d);
                dg.iter_mut().zip(&p0).for_each(|(w, d)| *w += d);
                db.iter_mut().zip(&p0).for_each(|(w, d)| *w += d);
            }
            let e = rel_err(&tdx.download(&ctx).unwrap(), &dx)
                .max(rel_err(&pg.weight.download(&ctx).unwrap(), &dg))
                .max(rel_err(&pg.bias.download(&ctx).unwrap(), &db));
            assert!(
                e <= LAYERNORM_BWD_TOL,
                "{rows}x{n} affine {affine}: {e:.2e}"
            );
            worst = worst.max(e);
        }
    }
    eprintln!("layer norm backward: worst {worst:.2e}");
    finish(ctx);
}

#[test]
fn softmax_backward_matches_reference() {
    let ctx = context();
    let mut rr = rng(14);
    let mut worst = 0.0f64;
    let shapes: [&[usize]; 4] = [&[1], &[3, 5, 4], &[784, 8], &[7, 11]];
    for shape in shapes {
        for axis in 0..shape.len() {
            for mode in [
                SoftmaxMode::Softmax {
                    tau: 0.5,
                    gumbel: None,
                },
                SoftmaxMode::Softmax {
                    tau: 1.0,
                    gumbel: Some(5),
                },
                SoftmaxMode::Normalize { eps: 1e-8 },
            ] {
                let numel: usize = shape.iter().product();
                let mut x = randv(&mut rr, numel);
                if matches!(mode, SoftmaxMode::Normalize { .. }) {
                    x.iter_mut().for_each(|v| *v = v.abs());
                }
                let dy = randv(&mut rr, numel);
                let mut g = Graph::new(&ctx).unwrap();
                let tx = g.input("x", shape, &x).unwrap();
                let y = g.softmax("y", &tx, axis, mode).unwrap();
                let tdy = g.input("dy", shape, &dy).unwrap();
                let tdx = g.tensor("dx", shape).unwrap();
                g.softmax_backward("test", &tx, &y, axis, mode, &tdy, (&tdx, false))
                    .unwrap();
                run_graph(&ctx, g);
                let outer: usize = shape[..axis].iter().product();
                let inner: usize = shape[axis + 1..].iter().product();
                let want = rb::softmax_backward(&x, outer, shape[axis], inner, mode, &dy);
                let e = rel_err(&tdx.download(&ctx).unwrap(), &want);
                assert!(
                    e <= SOFTMAX_BWD_TOL,
                    "{shape:?} axis {axis} {mode:?}: {e:.2e}"
                );
                worst = worst.max(e);
            }
        }
    }
    eprintln!("softmax backward: worst {worst:.2e}");
    finish(ctx);
}

#[test]
fn gru_backward_matches_reference() {
    let ctx = context();
    let mut rr = rng(15);
    let mut worst = 0.0f64;
    for (rows, inp, hid) in [
        (1usize, 1usize, 1usize),
        (7, 6, 6),
        (7, 122, 122),
        (3, 128, 65),
    ] {
        let x = randv(&mut rr, rows * inp);
        let h = randv(&mut rr, rows * hid);
        let wih = randv(&mut rr, 3 * hid * inp);
        let whh = randv(&mut rr, 3 * hid * hid);
        let bih = randv(&mut rr, 3 * hid);
        let bhh = randv(&mut rr, 3 * hid);
        let dout = randv(&mut rr, rows * hid);
        let lin = |name: &str, w: &[f32], b: &[f32], i: usize| {
            upload_linear(&ctx, name, w, Some(b), 3 * hid, i, DType::F32, u64::MAX).unwrap()
        };
        let cell = Gru {
            name: "test.gru".into(),
            ih: lin("test.gru.ih", &wih, &bih, inp),
            hh: lin("test.gru.hh", &whh, &bhh, hid),
            hidden: hid,
        };
        let mut g = Graph::new(&ctx).unwrap();
        let tx = g.input("x", &[rows, inp], &x).unwrap();
        let th = g.input("h", &[rows, hid], &h).unwrap();
        let out = g.gru("out", &tx, &th, &cell).unwrap();
        let tdo = g.input("dout", &[rows, hid], &dout).unwrap();
        let dx = g.tensor("dx", &[rows, inp]).unwrap();
        let dh = g.tensor("dh", &[rows, hid]).unwrap();
        let grads = g.gru_grads(&cell).unwrap();
        g.gru_backward(
            "test",
            &tx,
            &th,
            &cell,
            &out,
            &tdo,
            Some((&dx, false)),
            (&dh, false),
            &grads,
            Some(false),
        )
        .unwrap();
        run_graph(&ctx, g);
        let want = rb::gru_backward(&x, &h, &wih, &whh, &bih, &bhh, hid, &dout);
        let dl = |t: &Tensor| t.download(&ctx).unwrap();
        let e = rel_err(&dl(&dx), &want.dx)
            .max(rel_err(&dl(&dh), &want.dh))
            .max(rel_err(&dl(&grads.ih.weight[0]), &want.dw_ih))
            .max(rel_err(&dl(&grads.hh.weight[0]), &want.dw_hh))
            .max(rel_err(&dl(grads.ih.bias.as_ref().unwrap()), &want.db_ih))
            .max(rel_err(&dl(grads.hh.bias.as_ref().unwrap()), &want.db_hh));
        assert!(e <= GRU_BWD_TOL, "{rows}x{inp}→{hid}: {e:.2e}");
        worst = worst.max(e);
    }
    eprintln!("GRU backward: worst {worst:.2e}");
    finish(ctx);
}

#[test]
fn conv_backward_and_col2im_match_reference() {
    let ctx = context();
    let mut rr = rng(16);
    let mut worst = 0.0f64;
    // GOLD's 5×5 convolutions (stride 2 / 1, padding 2 / 0) at odd sizes, batch 2, and a
    // ReLU fused into the forward.
    for (b, cin, cout, h, w, k, stride, pad, act) in [
        (
            1usize,
            1usize,
            1usize,
            5usize,
            5usize,
            5usize,
            1usize,
            0usize,
            Act::None,
        ),
        (2, 3, 5, 13, 11, 5, 2, 2, Act::Relu),
        (1, 4, 6, 9, 9, 5, 1, 2, Act::Relu),
        (2, 2, 3, 8, 7, 3, 3, 1, Act::None),
        // col2im runs one invocation per image element: 257 and 255 of them.
        (1, 1, 2, 257, 1, 1, 1, 0, Act::None),
        (1, 3, 2, 5, 17, 3, 1, 1, Act::Relu),
    ] {
        let x = randv(&mut rr, b * cin * h * w);
        let wt = randv(&mut rr, cout * cin * k * k);
        let bias = randv(&mut rr, cout);
        let mut g = Graph::new(&ctx).unwrap();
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
        let tx = g.input("x", &[b, cin, h, w], &x).unwrap();
        let (cols, y) = g.conv2d("y", &tx, &conv, act).unwrap();
        let dy = randv(&mut rr, y.numel());
        let tdy = g.input("dy", &y.shape, &dy).unwrap();
        let dx = g.tensor("dx", &[b, cin, h, w]).unwrap();
        let grads = g.conv2d_grads(&conv).unwrap();
        g.conv2d_backward(
            &tx,
            &conv,
            act,
            &cols,
            &y,
            &tdy,
            Some((&dx, false)),
            &grads,
            false,
        )
        .unwrap();
        // col2im alone, accumulating into an existing gradient.
        let dcols = randv(&mut rr, cols.numel());
        let base = randv(&mut rr, b * cin * h * w);
        let tdc = g.input("dcols", &cols.shape, &dcols).unwrap();
        let dx2 = g.input("dx2", &[b, cin, h, w], &base).unwrap();
        let (oh, ow) = conv.out_size(h, w).unwrap();
        g.col2im("test", &tdc, k, stride, pad, (oh, ow), (&dx2, true))
            .unwrap();
        run_graph(&ctx, g);
        let (yr, _, _) = r::conv2d(
            &x,
            (b, cin, h, w),
            &wt,
            Some(&bias),
            cout,
            k,
            stride,
            pad,
            Act::None,
        );
        let dpre: Vec<f32> = yr
            .iter()
            .zip(&dy)
            .map(|(&p, &d)| if act == Act::Relu && p <= 0.0 { 0.0 } else { d })
            .collect();
        let (rdx, rdw, rdb) =
            rb::conv2d_backward(&x, (b, cin, h, w), &wt, cout, k, stride, pad, &dpre);
        let mut c2 = rb::col2im(&dcols, (b, cin, h, w), k, stride, pad, (oh, ow));
        c2.iter_mut().zip(&base).for_each(|(v, b)| *v += b);
        let dl = |t: &Tensor| t.download(&ctx).unwrap();
        let e = rel_err(&dl(&dx), &rdx)
            .max(rel_err(&dl(&grads.weight), &rdw))
            .max(rel_err(&dl(grads.bias.as_ref().unwrap()), &rdb))
            .max(rel_err(&dl(&dx2), &c2));
        assert!(
            e <= CONV_BWD_TOL,
            "{b}x{cin}x{h}x{w} k{k} s{stride}: {e:.2e}"
        );
        worst = worst.max(e);
    }
    eprintln!("conv backward / col2im: worst {worst:.2e}");
    finish(ctx);
}

#[test]
fn reduce_backward_broadcasts() {
    let ctx = context();
    let mut rr = rng(17);
    for (shape, axis) in [
        (vec![3usize, 5, 4], 1usize),
        (vec![7, 2], 0),
        (vec![2, 9], 1),
    ] {
        let outer: usize = shape[..axis].iter().product();
        let inner: usize = shape[axis + 1..].iter().product();
        let dy = randv(&mut rr, outer * inner);
        let mut g = Graph::new(&ctx).unwrap();
        let tdy = g.input("dy", &[outer * inner], &dy).unwrap();
        let scale = 1.0 / shape[axis] as f32;
        let dx = g.reduce_backward("dx", &tdy, &shape, axis, scale).unwrap();
        run_graph(&ctx, g);
        let want = rb::reduce_backward(&dy, outer, shape[axis], inner, scale);
        assert_eq!(dx.download(&ctx).unwrap(), want, "{shape:?} axis {axis}");
    }
    finish(ctx);
}

#[test]
fn reparam_matches_reference_and_finite_differences() {
    use sago_engine::nn::backward::Reparam;
    let ctx = context();
    let mut rr = rng(18);
    let mut worst = 0.0f64;
    let mut fd_worst = 0.0f64;
    for (rows, d, posterior) in [
        (1usize, 1usize, false),
        (8, 11, false),
        (7, 6, true),
        (300, 5, true),
    ] {
        let (p, mu_len, ls_len) = if posterior {
            (Reparam::posterior(rows, d, 9), rows * 2 * d, rows * 2 * d)
        } else {
            (Reparam::prior(rows, d, 9), d, d)
        };
        let post = randv(&mut rr, mu_len);
        let (mu, ls) = if posterior {
            (post.clone(), post.clone())
        } else {
            (randv(&mut rr, mu_len), randv(&mut rr, ls_len))
        };
        let dy = randv(&mut rr, rows * d);
        let base = randv(&mut rr, mu_len);
        let mut g = Graph::new(&ctx).unwrap();
        let tmu = g.input("mu", &[mu_len], &mu).unwrap();
        let tls = g.input("ls", &[ls_len], &ls).unwrap();
        let y = g.reparam("y", &tmu, &tls, p).unwrap();
        let tdy = g.input("dy", &[rows * d], &dy).unwrap();
        let dmu = g.input("dmu", &[mu_len], &base).unwrap();
        let dls = if posterior {
            dmu.clone()
        } else {
            g.input("dls", &[ls_len], &base).unwrap()
        };
        g.reparam_backward("test", &tls, p, &tdy, &dmu, &dls, true)
            .unwrap();
        run_graph(&ctx, g);
        let want_y = r::reparam(&mu, &ls, &p);
        let (mut wm, mut wl) = (vec![0.0; mu_len], vec![0.0; ls_len]);
        rb::reparam_backward(&ls, &p, &dy, &mut wm, &mut wl);
        let (gm, gl) = if posterior {
            let sum: Vec<f32> = (0..mu_len).map(|i| base[i] + wm[i] + wl[i]).collect();
            (sum.clone(), sum)
        } else {
            (
                wm.iter().zip(&base).map(|(a, b)| a + b).collect(),
                wl.iter()
                    .zip(&base)
                    .map(|(a, b)| a + b)
                    .collect::<Vec<f32>>(),
            )
        };
        let e = rel_err(&y.download(&ctx).unwrap(), &want_y)
            .max(rel_err(&dmu.download(&ctx).unwrap(), &gm))
            .max(rel_err(&dls.download(&ctx).unwrap(), &gl));
        assert!(
            e <= REPARAM_TOL,
            "{rows}x{d} posterior {posterior}: {e:.2e}"
        );
        worst = worst.max(e);
        // The reference backward against finite differences of the reference forward.
        if rows * d <= 80 {
            let mut m2 = mu.clone();
            let l2 = ls.clone();
            if posterior {
                let g2: Vec<f32> = wm.iter().zip(&wl).map(|(a, b)| a + b).collect();
                fd_worst =
                    fd_worst.max(fd_check(&mut m2, &g2, |x| dot(&dy, &r::reparam(x, x, &p))));
            } else {
                fd_worst = fd_worst.max(fd_check(&mut m2, &wm, |x| {
                    dot(&dy, &r::reparam(x, &l2, &p))
                }));
                let mut l3 = ls.clone();
                fd_worst = fd_worst.max(fd_check(&mut l3, &wl, |x| {
                    dot(&dy, &r::reparam(&mu, x, &p))
                }));
            }
        }
    }
    eprintln!("reparam: device worst {worst:.2e}, reference vs finite differences {fd_worst:.2e}");
    assert!(fd_worst <= FD_TOL, "{fd_worst:.2e}");
    finish(ctx);
}

#[test]
fn gemv_rows_match_reference() {
    // m = 1 GEMMs take the one-invocation-per-column variant (every flag of the tiled one)
    // or, for even shapes with n·k ≥ 2^16 on `direct` devices, `direct_p2`.
    let ctx = context();
    let mut rr = rng(19);
    let mut worst = 0.0f64;
    for (n, k, batch) in [
        (1usize, 1usize, 1usize),
        (63, 17, 3),
        (65, 5000, 1),
        (64, 1024, 2),
        (300, 64, 2),
    ] {
        for (ta, tb) in [(false, false), (true, false), (false, true), (true, true)] {
            for (bias, acc, act) in [
                (None, false, Act::None),
                (Some(BiasAxis::Cols), true, Act::Relu),
                (Some(BiasAxis::Rows), false, Act::Gelu),
            ] {
                let mut s = GemmShape::dense(1, n, k, ta, tb);
                s.batch = batch;
                s.off_b = 2;
                s.off_c = 1;
                s.bias = bias;
                s.accumulate = acc;
                s.act = act;
                s.alpha = 0.75;
                let (ea, eb, ec) = s.extents();
                let a = randv(&mut rr, ea);
                let b = randv(&mut rr, eb);
                let bv = randv(&mut rr, n + 1);
                let c0 = randv(&mut rr, ec);
                let mut g = Graph::new(&ctx).unwrap();
                let t = |name: &str, v: &[f32]| g.input(name, &[v.len()], v).unwrap();
                let (tav, tbv, tbias, tc) = (t("a", &a), t("b", &b), t("bias", &bv), t("c", &c0));
                g.gemm(&s, &tav, &tbv, bias.map(|_| &tbias), &tc, "test")
                    .unwrap();
                run_graph(&ctx, g);
                let mut want = c0.clone();
                r::gemm(&s, &a, &b, bias.map(|_| bv.as_slice()), &mut want);
                let e = rel_err(&tc.download(&ctx).unwrap(), &want);
                assert!(
                    e <= GEMV_TOL,
                    "1x{n}x{k} batch {batch} ta={ta} tb={tb} {bias:?}: {e:.2e}"
                );
                worst = worst.max(e);
            }
        }
    }
    eprintln!("gemv: worst {worst:.2e}");
    finish(ctx);
}

/// Run-time words (`SoftmaxMode::SoftmaxAt`, `Reparam::at`): the Gumbel softmax, its
/// backward, the reparameterised sample and its backward read τ and the seeds from the
/// graph's word table when the program runs, and give exactly (bit for bit) what the same
/// values fixed in the recording give; rewriting the table and re-running the program
/// gives another draw's results without recording again. An op reading words beyond the
/// table, or without one, is refused.
#[test]
fn run_time_words_give_what_fixed_values_give() {
    use sago_engine::nn::backward::Reparam;
    use sago_engine::MemoryLocation;
    let ctx = context();
    let mut rr = rng(19);
    let (rows, cols) = (5usize, 7usize);
    let x = randv(&mut rr, rows * cols);
    let dy = randv(&mut rr, rows * cols);
    let post = randv(&mut rr, 4 * 2 * 3);
    let dpost = randv(&mut rr, 4 * 3);
    let words = Tensor {
        name: "words".into(),
        buf: ctx.buffer("words", 12, MemoryLocation::Upload).unwrap(),
        shape: vec![3],
        dtype: DType::F32,
    };
    // The softmax, its backward, the posterior sample and its backward.
    let record = |g: &mut Graph, mode: SoftmaxMode, p: Reparam| {
        let tx = g.input("x", &[rows, cols], &x).unwrap();
        let y = g.softmax("y", &tx, 1, mode).unwrap();
        let tdy = g.input("dy", &[rows, cols], &dy).unwrap();
        let dx = g.tensor("dx", &[rows, cols]).unwrap();
        g.softmax_backward("t", &tx, &y, 1, mode, &tdy, (&dx, false))
            .unwrap();
        let tp = g.input("post", &[post.len()], &post).unwrap();
        let s = g.reparam("s", &tp, &tp, p).unwrap();
        let td = g.input("ds", &[dpost.len()], &dpost).unwrap();
        let dp = g.tensor("dp", &[post.len()]).unwrap();
        g.reparam_backward("t", &tp, p, &td, &dp, &dp, false)
            .unwrap();
        (tx, [y, dx, s, dp])
    };
    // Fixed: τ, Gumbel seed, posterior seed.
    let fixed = |tau: f32, gumbel: u32, seed: u32| {
        let mut g = Graph::new(&ctx).unwrap();
        let mode = SoftmaxMode::Softmax {
            tau,
            gumbel: Some(gumbel),
        };
        let (_, outs) = record(&mut g, mode, Reparam::posterior(4, 3, seed));
        run_graph(&ctx, g);
        outs.map(|t| t.download(&ctx).unwrap())
    };
    // The same through words 0 (1/τ), 1 (Gumbel seed), 2 (posterior seed), recorded once.
    let mut g = Graph::new(&ctx).unwrap();
    g.use_words(&words);
    let mode = SoftmaxMode::SoftmaxAt {
        at: 0,
        gumbel: true,
        images: ImageWords::ONE,
    };
    let p = Reparam::posterior(4, 3, 0).at(2);
    let (tx, outs) = record(&mut g, mode, p);
    // Out of the table, and without one.
    let beyond = g.softmax(
        "z",
        &tx,
        1,
        SoftmaxMode::SoftmaxAt {
            at: 2,
            gumbel: true,
            images: ImageWords::ONE,
        },
    );
    assert!(beyond.unwrap_err().to_string().contains("beyond the table"));
    let mut bare = Graph::new(&ctx).unwrap();
    let bx = bare.input("x", &[2], &[0.0, 1.0]).unwrap();
    let none = bare.softmax("z", &bx, 0, mode);
    assert!(none.unwrap_err().to_string().contains("no word table"));
    drop((bare, bx));
    let prog = ctx.build(&g.rec).unwrap();
    for (tau, gumbel, seed) in [(0.5f32, 5u32, 9u32), (0.8, 17, 3)] {
        let w = [(1.0 / tau).to_bits(), gumbel, seed];
        words.buf.write_mapped(0, bytemuck::cast_slice(&w)).unwrap();
        ctx.run(&prog).unwrap();
        let got = outs.each_ref().map(|t| t.download(&ctx).unwrap());
        assert_eq!(
            got,
            fixed(tau, gumbel, seed),
            "τ {tau}, seeds {gumbel}, {seed}"
        );
        // The resolved modes are the fixed ones.
        assert_eq!(
            mode.resolved(&w),
            SoftmaxMode::Softmax {
                tau: 1.0 / (1.0 / tau),
                gumbel: Some(gumbel)
            }
        );
        assert_eq!(p.resolved(&w), Reparam::posterior(4, 3, seed));
    }
    drop((prog, g, tx, outs, words));
    finish(ctx);
}

/// Reordered f32 sums of a few hundred terms (a batch's reparameterisation gradient summed
/// image by image against in one loop): observed ≤ 2e-7 relative to the largest entry.
const BATCH_SUM_TOL: f64 = 1e-5;

/// A slot-major batch of images with their own run-time words (`ImageWords`): the Gumbel
/// softmax, its backward, the reparameterised prior sample and the posterior sample and
/// its backward give each image exactly (bit for bit) what that image's own op gives, at
/// sizes around the workgroups (64 lines, 256 samples); the prior's backward, which sums
/// over the batch's images, gives the sum of theirs. Rows that are not whole rows of every image, and a batch without words,
/// are refused.
#[test]
fn batched_run_time_words_give_each_image_its_own_draw() {
    use sago_engine::gold::train::Draws;
    use sago_engine::nn::backward::Reparam;
    use sago_engine::MemoryLocation;
    let ctx = context();
    let mut rr = rng(23);
    let (per, c) = (5usize, 5usize);
    for (images, k, learned) in [
        (1usize, 7usize, false),
        (3, 7, true),
        (65, 1, false),
        (2, 4, false),
    ] {
        let rows = k * images;
        let x = randv(&mut rr, rows * c);
        let dy = randv(&mut rr, rows * c);
        let mu = randv(&mut rr, k * c);
        let ls: Vec<f32> = randv(&mut rr, k * c).iter().map(|v| 0.3 * v).collect();
        let words: Vec<u32> = (0..images)
            .flat_map(|i| {
                let tau = 0.5 + 0.1 * i as f32;
                [
                    (1.0 / tau).to_bits(),
                    1000 + 7 * i as u32,
                    31 + 3 * i as u32,
                    0,
                    0,
                ]
            })
            .collect();
        let table = Tensor {
            name: "words".into(),
            buf: ctx
                .buffer("words", (words.len() * 4) as u64, MemoryLocation::Upload)
                .unwrap(),
            shape: vec![words.len()],
            dtype: DType::F32,
        };
        table
            .buf
            .write_mapped(0, bytemuck::cast_slice(&words))
            .unwrap();
        let iw = ImageWords {
            count: images as u32,
            stride: per as u32,
        };
        let mode = SoftmaxMode::SoftmaxAt {
            at: 0,
            gumbel: true,
            images: iw,
        };
        let mut prior = Reparam::prior(rows, c, 0).at(2).images(iw);
        if learned {
            prior.row_stride = c;
        }
        // The four ops over rows x [rows, c]: softmax, its backward, the sample, its backward.
        let record = |g: &mut Graph, x: &[f32], dy: &[f32], mode: SoftmaxMode, p: Reparam| {
            let r = x.len() / c;
            let tx = g.input("x", &[r, c], x).unwrap();
            let y = g.softmax("y", &tx, 1, mode).unwrap();
            let tdy = g.input("dy", &[r, c], dy).unwrap();
            let dx = g.tensor("dx", &[r, c]).unwrap();
            g.softmax_backward("t", &tx, &y, 1, mode, &tdy, (&dx, false))
                .unwrap();
            let tmu = g.input("mu", &[mu.len()], &mu).unwrap();
            let tls = g.input("ls", &[ls.len()], &ls).unwrap();
            let s = g.reparam("s", &tmu, &tls, p).unwrap();
            let dmu = g.tensor("dmu", &[mu.len()]).unwrap();
            let dls = g.tensor("dls", &[ls.len()]).unwrap();
            g.reparam_backward("t", &tls, p, &tdy, &dmu, &dls, false)
                .unwrap();
            [y, dx, s, dmu, dls]
        };
        let run = |x: &[f32], dy: &[f32], mode: SoftmaxMode, p: Reparam| {
            let mut g = Graph::new(&ctx).unwrap();
            g.use_words(&table);
            let outs = record(&mut g, x, dy, mode, p);
            run_graph(&ctx, g);
            outs.map(|t| t.download(&ctx).unwrap())
        };
        let batch = run(&x, &dy, mode, prior);
        // Image i's rows j · images + i of the batch.
        let rows_of = |v: &[f32], i: usize| -> Vec<f32> {
            (0..k)
                .flat_map(|j| v[(j * images + i) * c..][..c].to_vec())
                .collect()
        };
        let (mut dmu, mut dls) = (vec![0f64; k * c], vec![0f64; k * c]);
        for i in 0..images {
            let one = run(
                &rows_of(&x, i),
                &rows_of(&dy, i),
                mode.image(i as u32),
                prior.image(i as u32),
            );
            for o in 0..3 {
                assert_eq!(
                    rows_of(&batch[o], i),
                    one[o],
                    "{images} images of {k} rows: output {o} of image {i}"
                );
            }
            for (acc, got) in [(&mut dmu, &one[3]), (&mut dls, &one[4])] {
                let span = if learned { k * c } else { c };
                for (a, g) in acc.iter_mut().zip(&got[..span]) {
                    *a += *g as f64;
                }
            }
        }
        let span = if learned { k * c } else { c };
        for (want, got, what) in [(&dmu, &batch[3], "dμ"), (&dls, &batch[4], "d log σ")] {
            let big = want[..span].iter().fold(1e-12f64, |m, v| m.max(v.abs()));
            let worst = want[..span]
                .iter()
                .zip(got)
                .map(|(w, g)| (w - *g as f64).abs() / big)
                .fold(0.0, f64::max);
            assert!(
                worst <= BATCH_SUM_TOL,
                "{images} images of {k} rows: {what} off by {worst:.2e}"
            );
        }
        // Posterior rows, each its own (μ, log σ²): each image's rows of the sample and of
        // their gradient are its own op's, bit for bit.
        let post = randv(&mut rr, rows * 2 * c);
        let dys = randv(&mut rr, rows * c);
        let pb = Reparam::posterior(rows, c, 0).at(2).image_rows(iw);
        let run_post = |post: &[f32], dys: &[f32], p: Reparam| {
            let mut g = Graph::new(&ctx).unwrap();
            g.use_words(&table);
            let tp = g.input("post", &[post.len()], post).unwrap();
            let s = g.reparam("s", &tp, &tp, p).unwrap();
            let td = g.input("ds", &[dys.len()], dys).unwrap();
            let dp = g.tensor("dp", &[post.len()]).unwrap();
            g.reparam_backward("t", &tp, p, &td, &dp, &dp, false)
                .unwrap();
            run_graph(&ctx, g);
            [s.download(&ctx).unwrap(), dp.download(&ctx).unwrap()]
        };
        let [sb, dpb] = run_post(&post, &dys, pb);
        let rows_w = |v: &[f32], i: usize, w: usize| -> Vec<f32> {
            (0..k)
                .flat_map(|j| v[(j * images + i) * w..][..w].to_vec())
                .collect()
        };
        for i in 0..images {
            let [s1, dp1] = run_post(
                &rows_w(&post, i, 2 * c),
                &rows_w(&dys, i, c),
                pb.image(i as u32),
            );
            assert_eq!(
                rows_w(&sb, i, c),
                s1,
                "{images} images: posterior sample {i}"
            );
            assert_eq!(
                rows_w(&dpb, i, 2 * c),
                dp1,
                "{images} images: posterior gradient {i}"
            );
        }
        // One table per image layout: the words Draws reads for a batch's slot attention.
        let d = Draws::Table {
            base: 0,
            sampled: true,
            images: iw,
        };
        assert_eq!(
            d.pi(1),
            SoftmaxMode::SoftmaxAt {
                at: 2,
                gumbel: true,
                images: iw
            }
        );
        drop(table);
    }
    // Refusals: rows that do not split into the images, a batch without words.
    let mut g = Graph::new(&ctx).unwrap();
    let words = g.input("words", &[20], &[0.0; 20]).unwrap();
    g.use_words(&words);
    let x = g.input("x", &[5, 2], &[0.0; 10]).unwrap();
    let three = ImageWords {
        count: 3,
        stride: 4,
    };
    let mode = SoftmaxMode::SoftmaxAt {
        at: 0,
        gumbel: true,
        images: three,
    };
    let e = g.softmax("y", &x, 1, mode).unwrap_err().to_string();
    assert!(e.contains("5 rows are not whole rows of 3 images"), "{e}");
    let mu = g.input("mu", &[2], &[0.0; 2]).unwrap();
    let e = g
        .reparam("s", &mu, &mu, Reparam::prior(6, 2, 0).images(three))
        .unwrap_err()
        .to_string();
    assert!(e.contains("needs run-time words"), "{e}");
    let e = g
        .reparam("s", &mu, &mu, Reparam::prior(6, 2, 0).at(18).images(three))
        .unwrap_err()
        .to_string();
    assert!(e.contains("beyond the table"), "{e}");
    drop((g, words, x, mu));
    finish(ctx);
}
