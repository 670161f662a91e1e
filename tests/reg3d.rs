//! The 3D regulariser: the reference gradient against finite differences of the reference
//! loss, and the device loss and gradient against the reference at awkward sizes, with
//! native f32 atomics and the compare-and-swap fallback.

use rand::Rng;
use sago_engine::reference::reg3d::loss_grad;
use sago_engine::reg3d::Reg3d;
use sago_engine::Recording;
use sago_tests::{context, finish, rng};

/// Device f32 against the f64 reference: cosines and softmax of order-1 values, then sums
/// over ≤ 11 vectors × 128 codes; measured worst 7.7e-6 of the largest gradient over the
/// cases below.
const REG3D_RTOL: f64 = 1e-4;

fn indices(r: &mut impl Rng, m: usize, k: usize, n: usize) -> Vec<u32> {
    (0..m)
        .flat_map(|_| {
            let s = r.gen_range(0..n as u32);
            let mut v = vec![s];
            while v.len() < k + 1 {
                let j = r.gen_range(0..n as u32);
                if j != s {
                    v.push(j);
                }
            }
            v
        })
        .collect()
}

#[test]
fn reference_gradient_matches_finite_differences() {
    let mut r = rng(81);
    let (n, d, c, k, m) = (12usize, 7usize, 5usize, 3usize, 4usize);
    let f: Vec<f32> = (0..n * d).map(|_| r.gen_range(-1.0..1.0)).collect();
    let cb: Vec<f32> = (0..c * d).map(|_| r.gen_range(-1.0..1.0)).collect();
    let idx = indices(&mut r, m, k, n);
    let (_, g) = loss_grad(&f, d, &cb, c, &idx, k, 2.0);
    let h = 1e-3f32;
    let mut worst = 0f64;
    for i in 0..n * d {
        let (mut a, mut b) = (f.clone(), f.clone());
        a[i] += h;
        b[i] -= h;
        let la = loss_grad(&a, d, &cb, c, &idx, k, 2.0).0 * 2.0;
        let lb = loss_grad(&b, d, &cb, c, &idx, k, 2.0).0 * 2.0;
        let fd = (la - lb) / (2.0 * h as f64);
        worst = worst.max((fd - g[i]).abs() / (1e-3 + g[i].abs()));
    }
    // Central differences with h = 1e-3 on f32 inputs: error O(h²) ≈ 1e-6 relative.
    assert!(
        worst < 1e-3,
        "finite differences differ by {worst} (relative)"
    );
}

#[test]
fn device_matches_reference() {
    let ctx = context();
    let mut r = rng(82);
    let mut worst = 0f64;
    for (m, k, c, d, cas) in [
        (0usize, 5usize, 11usize, 122usize, false),
        (1, 1, 2, 2, false),
        (63, 5, 11, 122, false),
        (64, 10, 128, 128, true),
        (65, 5, 11, 122, true),
        (1000, 5, 11, 122, false),
        (1000, 5, 37, 11, true),
    ] {
        let n = 3000usize;
        let f: Vec<f32> = (0..n * d).map(|_| r.gen_range(-0.3..0.3)).collect();
        let cb: Vec<f32> = (0..c * d).map(|_| r.gen_range(-1.0..1.0)).collect();
        let g0: Vec<f32> = (0..n * d).map(|_| r.gen_range(-1e-3..1e-3)).collect();
        let idx = indices(&mut r, m, k, n);
        let fb = ctx.buffer_from("t.features", &f).unwrap();
        let cbb = ctx.buffer_from("t.codebook", &cb).unwrap();
        let gb = ctx.buffer_from("t.grads", &g0).unwrap();
        let reg = Reg3d::new(&ctx, m as u32, k as u32).unwrap();
        reg.set_indices(&idx).unwrap();
        let mut rec = Recording::new();
        reg.record(&mut rec, &ctx, &fb, &cbb, c as u32, d as u32, &gb, 2.0, cas)
            .unwrap();
        ctx.run(&ctx.build(&rec).unwrap()).unwrap();
        let got: Vec<f32> = ctx.download_vec(&gb, n * d).unwrap();
        if m == 0 {
            assert_eq!(got, g0, "no samples: gradients unchanged");
            continue;
        }
        let (loss, want) = loss_grad(&f, d, &cb, c, &idx, k, 2.0);
        let dl = reg.read(&ctx).unwrap();
        assert!(
            (dl - loss).abs() <= REG3D_RTOL * loss.abs() + 1e-9,
            "m {m} k {k} C {c} D {d}: loss {dl} against {loss}"
        );
        let gmax = want.iter().fold(0f64, |a, &b| a.max(b.abs()));
        for i in 0..n * d {
            let want_i = g0[i] as f64 + want[i];
            let err = (got[i] as f64 - want_i).abs() / gmax.max(1e-12);
            worst = worst.max(err);
            assert!(
                err <= REG3D_RTOL,
                "m {m} k {k} C {c} D {d} (cas {cas}): gradient {i} is {} against {want_i}",
                got[i]
            );
        }
        assert!(
            loss > 0.0 && gmax > 0.0,
            "the case should exercise the loss"
        );
    }
    eprintln!("reg3d: worst gradient error {worst:.2e} of the largest gradient");
    finish(ctx);
}
