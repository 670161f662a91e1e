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
/// Feature loss against f64 with f32 features: one subtraction and a sum of ≤ 7 terms.
const FEATURE_LOSS_RTOL: f64 = 1e-5;
/// With f16 rendered features the inputs are rounded to 11 bits (2^-11 ≈ 4.9e-4 relative)
/// before the difference; the gradient is compared relative to its largest entry.
const FEATURE_LOSS_F16_RTOL: f64 = 2e-3;
/// Loss value from f32 per-workgroup sums, absolute.
const LOSS_ATOL: f64 = 1e-5;

#[test]
fn matches_reference() {
    let ctx = context();
    let mut r = rng(71);
    let w8 = LossWeights::default();
    // Odd widths take the scalar blur; even ones, on devices with shaderInt64, `pairs`.
    for (w, h) in [
        (1u32, 1u32),
        (2, 1),
        (9, 7),
        (10, 13),
        (15, 17),
        (16, 16),
        (7, 257),
        (34, 5),
        (128, 96),
    ] {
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

/// Identity feature loss with soft masks against the reference, f32 and f16 features.
#[test]
fn feature_loss_matches_reference() {
    use sago_engine::loss::FeatureLoss;
    use sago_engine::raster::feature_grad_stride;
    use sago_engine::reference::loss::feature_loss;
    let ctx = context();
    let mut r = rng(72);
    for (pixels, d, k, c) in [
        (1usize, 1usize, 1usize, 1usize),
        (257, 16, 3, 5),
        (255, 11, 2, 4),
        (4096, 122, 7, 11),
    ] {
        let rendered: Vec<f32> = (0..pixels * d).map(|_| r.gen_range(-1.0..1.0)).collect();
        let masks: Vec<f32> = (0..k * pixels)
            .map(|_| {
                if r.gen_bool(0.3) {
                    0.0
                } else {
                    r.gen_range(0.0..0.5)
                }
            })
            .collect();
        let codes: Vec<u32> = (0..k).map(|_| r.gen_range(0..c as u32)).collect();
        let codebook: Vec<f32> = (0..c * d).map(|_| r.gen_range(-1.0..1.0)).collect();
        let (want_loss, want) = feature_loss(&rendered, &masks, &codes, &codebook, pixels, d, 1.5);
        let scale = want.iter().fold(0.0f64, |a, b| a.max(b.abs()));
        for f16 in [false, true] {
            if f16
                && sago_engine::raster::Precision::for_device(&ctx)
                    != sago_engine::raster::Precision::F16
            {
                continue;
            }
            let rb = if f16 {
                let h: Vec<half::f16> = rendered.iter().map(|&x| half::f16::from_f32(x)).collect();
                ctx.buffer_from("test.rendered", &h).unwrap()
            } else {
                ctx.buffer_from("test.rendered", &rendered).unwrap()
            };
            let mb = ctx.buffer_from("test.masks", &masks).unwrap();
            let cb = ctx.buffer_from("test.codes", &codes).unwrap();
            let eb = ctx.buffer_from("test.codebook", &codebook).unwrap();
            // Rows padded to an even stride, pre-filled so the padding's zero is checked.
            let ds = feature_grad_stride(d as u32) as usize;
            let gb = ctx
                .buffer_from("test.d_features", &vec![7.0f32; pixels * ds])
                .unwrap();
            let fl = FeatureLoss::new(&ctx, pixels as u32, d as u32).unwrap();
            let mut rec = Recording::new();
            fl.record(&mut rec, &rb, f16, &mb, &cb, k as u32, &eb, &gb, 1.5)
                .unwrap();
            let prog = ctx.build(&rec).unwrap();
            ctx.run(&prog).unwrap();
            drop((prog, rec));
            let padded: Vec<f32> = ctx.download_vec(&gb, pixels * ds).unwrap();
            let got: Vec<f32> = padded
                .chunks(ds)
                .flat_map(|row| &row[..d])
                .copied()
                .collect();
            assert!(
                padded
                    .chunks(ds)
                    .all(|row| row[d..].iter().all(|&x| x == 0.0)),
                "P={pixels} D={d}: the padding channel must be written 0"
            );
            let value = fl.read(&ctx, 1.5).unwrap();
            let tol = if f16 {
                FEATURE_LOSS_F16_RTOL
            } else {
                FEATURE_LOSS_RTOL
            };
            let err = got
                .iter()
                .zip(&want)
                .fold(0.0f64, |a, (g, w)| a.max((*g as f64 - w).abs()));
            assert!(
                err <= tol * scale,
                "P={pixels} D={d} f16={f16}: gradient error {err} of {scale}"
            );
            assert!(
                (value - want_loss).abs() <= tol * want_loss.max(1e-6),
                "loss {value} vs {want_loss}"
            );
            drop((rb, mb, cb, eb, gb, fl));
        }
    }
    finish(ctx);
}
