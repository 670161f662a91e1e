//! The photometric loss on the device against the f64 reference (value and gradient), at
//! awkward image sizes.

use rand::Rng;
use sago_engine::loss::{LossWeights, PhotometricLoss};
use sago_engine::reference::loss::photometric_loss;
use sago_engine::{MemoryLocation, Recording};
use sago_tests::{context, finish, rng};

/// f32 window sums against f64; gradient entries are ~1/M, so compare relative to the
/// largest. Worst measured on lavapipe 6.7e-7 (15×17); 5e-6 leaves a margin of about 7.
const LOSS_GRAD_RTOL: f64 = 5e-6;
/// Loss value from f32 per-workgroup sums, absolute.
const LOSS_ATOL: f64 = 1e-5;

#[test]
fn matches_reference() {
    let ctx = context();
    let mut r = rng(71);
    let w8 = LossWeights::default();
    for (w, h) in [(1u32, 1u32), (15, 17), (16, 16), (128, 96)] {
        let n = (w * h * 3) as usize;
        let x: Vec<f32> = (0..n).map(|_| r.gen_range(0.0..1.0)).collect();
        let y: Vec<f32> = (0..n).map(|_| r.gen_range(0.0..1.0)).collect();
        let loss = PhotometricLoss::new(&ctx, w, h).unwrap();
        let xb = ctx.buffer_from("test.render", &x).unwrap();
        let yb = ctx.buffer_from("test.target", &y).unwrap();
        let g = ctx
            .buffer("test.d_rgb", n as u64 * 4, MemoryLocation::Device)
            .unwrap();
        let mut rec = Recording::new();
        loss.record(&mut rec, &xb, &yb, &g, w8).unwrap();
        let prog = ctx.build(&rec).unwrap();
        ctx.run(&prog).unwrap();
        drop((prog, rec));
        let got: Vec<f32> = ctx.download_vec(&g, n).unwrap();
        let value = loss.read(&ctx, w8).unwrap();
        let xf: Vec<f64> = x.iter().map(|&v| v as f64).collect();
        let yf: Vec<f64> = y.iter().map(|&v| v as f64).collect();
        let (want_loss, want_l1, want_ssim, want) =
            photometric_loss(&xf, &yf, w as usize, h as usize, 0.8, 0.2);
        let scale = want.iter().fold(0.0f64, |a, b| a.max(b.abs()));
        let err = got
            .iter()
            .zip(&want)
            .fold(0.0f64, |a, (g, w)| a.max((*g as f64 - w).abs()));
        eprintln!(
            "{w}x{h}: loss {:.6} (ref {want_loss:.6}), gradient max |Δ| {err:.2e} of {scale:.2e}",
            value.loss
        );
        assert!(
            err <= LOSS_GRAD_RTOL * scale,
            "{w}x{h}: gradient error {err} of {scale}"
        );
        assert!(
            (value.loss - want_loss).abs() <= LOSS_ATOL,
            "{w}x{h}: loss {} vs {want_loss}",
            value.loss
        );
        assert!(
            (value.l1 - want_l1).abs() <= LOSS_ATOL && (value.ssim - want_ssim).abs() <= LOSS_ATOL
        );
        drop((loss, xb, yb, g));
    }
    finish(ctx);
}
