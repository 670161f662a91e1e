//! Fused Adam on the device against the CPU reference: awkward sizes, several steps,
//! selective updates, the f16 copy, and NaN detection.

use rand::Rng;
use sago_engine::optim::{record_adam, AdamConfig, AdamHyper, AdamState, AdamStep};
use sago_engine::reference::adam::adam_step;
use sago_engine::{MemoryLocation, Recording};
use sago_tests::{context, finish, rng};

/// f32 device arithmetic against f64: a few ulp per step on values of order 1.
const ADAM_RTOL: f32 = 1e-5;

#[test]
fn matches_reference_over_steps() {
    let ctx = context();
    let cfg = AdamConfig::default();
    let mut r = rng(61);
    for n in [1usize, 255, 256, 257, 100_003] {
        let mut p: Vec<f32> = (0..n).map(|_| r.gen_range(-1.0..1.0)).collect();
        let (mut m, mut v) = (vec![0.0f32; n], vec![0.0f32; n]);
        let params = ctx.buffer_from("test.params", &p).unwrap();
        let grads = ctx
            .buffer("test.grads", n as u64 * 4, MemoryLocation::Device)
            .unwrap();
        let flags = ctx.buffer_from("test.flags", &[0u32; 2]).unwrap();
        let f16 = ctx
            .buffer("test.params_f16", n as u64 * 2, MemoryLocation::Device)
            .unwrap();
        let state = AdamState::new(&ctx, "test", n as u32).unwrap();
        let hyper = AdamHyper::new(&ctx, 1).unwrap();
        let mut rec = Recording::new();
        let step = AdamStep {
            params: &params,
            grads: &grads,
            state: &state,
            hyper: &hyper,
            group: 0,
            selective: None,
            flags: (&flags, 1),
            f16_copy: Some(&f16),
            split: None,
            clip: None,
            label: "test",
        };
        record_adam(&mut rec, &step, &cfg).unwrap();
        let prog = ctx.build(&rec).unwrap();
        for t in 1..=3u32 {
            let g: Vec<f32> = (0..n).map(|_| r.gen_range(-2.0..2.0)).collect();
            ctx.upload(&grads, 0, bytemuck::cast_slice(&g)).unwrap();
            let lr = 0.01 * t as f32;
            hyper.set(0, lr, t, &cfg).unwrap();
            ctx.run(&prog).unwrap();
            adam_step(
                &mut p,
                &g,
                &mut m,
                &mut v,
                lr as f64,
                t,
                (0.9, 0.999, 1e-15),
                None,
            );
        }
        let got: Vec<f32> = ctx.download_vec(&params, n).unwrap();
        for i in 0..n {
            assert!(
                (got[i] - p[i]).abs() <= ADAM_RTOL * p[i].abs().max(1.0),
                "n={n} [{i}]: {} vs {}",
                got[i],
                p[i]
            );
        }
        let h: Vec<half::f16> = ctx.download_vec(&f16, n).unwrap();
        assert!(
            h.iter()
                .zip(&got)
                .all(|(a, b)| *a == half::f16::from_f32(*b)),
            "f16 copy"
        );
        assert_eq!(ctx.download_vec::<u32>(&flags, 2).unwrap(), vec![0, 0]);
        drop((prog, rec, params, grads, flags, f16, state, hyper));
    }
    finish(ctx);
}

#[test]
fn selective_and_nan() {
    let ctx = context();
    let cfg = AdamConfig::default();
    let n = 1000usize;
    let stride = 4u32;
    let p0: Vec<f32> = (0..n).map(|i| i as f32 * 0.001).collect();
    let mut g: Vec<f32> = vec![0.5; n];
    g[17] = f32::NAN;
    let radius: Vec<u32> = (0..n / stride as usize)
        .map(|j| (j % 3 != 0) as u32)
        .collect();
    let params = ctx.buffer_from("test.params", &p0).unwrap();
    let grads = ctx.buffer_from("test.grads", &g).unwrap();
    let rad = ctx.buffer_from("test.radius", &radius).unwrap();
    let flags = ctx.buffer_from("test.flags", &[0u32; 3]).unwrap();
    let state = AdamState::new(&ctx, "test", n as u32).unwrap();
    let hyper = AdamHyper::new(&ctx, 2).unwrap();
    hyper.set(1, 0.1, 1, &cfg).unwrap();
    let mut rec = Recording::new();
    let step = AdamStep {
        params: &params,
        grads: &grads,
        state: &state,
        hyper: &hyper,
        group: 1,
        selective: Some((&rad, stride)),
        flags: (&flags, 2),
        f16_copy: None,
        split: None,
        clip: None,
        label: "test",
    };
    record_adam(&mut rec, &step, &cfg).unwrap();
    let prog = ctx.build(&rec).unwrap();
    ctx.run(&prog).unwrap();
    let got: Vec<f32> = ctx.download_vec(&params, n).unwrap();
    let mut want = p0.clone();
    let (mut m, mut v) = (vec![0.0; n], vec![0.0; n]);
    let vis = |i: usize| radius[i / stride as usize] != 0;
    let bad = adam_step(
        &mut want,
        &g,
        &mut m,
        &mut v,
        0.1,
        1,
        (0.9, 0.999, 1e-15),
        Some(&vis),
    );
    assert!(bad, "reference must see the NaN (index 17 is visible)");
    for i in 0..n {
        assert!(
            (got[i] - want[i]).abs() <= ADAM_RTOL * want[i].abs().max(1.0),
            "[{i}] {} vs {}",
            got[i],
            want[i]
        );
        if !vis(i) || i == 17 {
            assert_eq!(got[i], p0[i], "[{i}] must be untouched");
        }
    }
    assert_eq!(
        ctx.download_vec::<u32>(&flags, 3).unwrap(),
        vec![0, 0, 1],
        "NaN flag"
    );
    drop((prog, rec, params, grads, rad, flags, state, hyper));
    finish(ctx);
}

/// Two learning rates in one interleaved group (as SH DC and rest).
#[test]
fn split_learning_rates() {
    let ctx = context();
    let cfg = AdamConfig::default();
    let (n, stride, split) = (4800usize, 48u32, 3u32);
    let mut r = rng(63);
    let p0: Vec<f32> = (0..n).map(|_| r.gen_range(-1.0..1.0)).collect();
    let g: Vec<f32> = (0..n).map(|_| r.gen_range(-1.0..1.0)).collect();
    let params = ctx.buffer_from("test.params", &p0).unwrap();
    let grads = ctx.buffer_from("test.grads", &g).unwrap();
    let flags = ctx.buffer_from("test.flags", &[0u32]).unwrap();
    let state = AdamState::new(&ctx, "test", n as u32).unwrap();
    let hyper = AdamHyper::new(&ctx, 2).unwrap();
    hyper.set(0, 0.05, 1, &cfg).unwrap();
    hyper.set(1, 0.001, 1, &cfg).unwrap();
    let mut rec = Recording::new();
    let step = AdamStep {
        params: &params,
        grads: &grads,
        state: &state,
        hyper: &hyper,
        group: 0,
        selective: None,
        flags: (&flags, 0),
        f16_copy: None,
        split: Some((stride, split)),
        clip: None,
        label: "test",
    };
    record_adam(&mut rec, &step, &cfg).unwrap();
    let prog = ctx.build(&rec).unwrap();
    ctx.run(&prog).unwrap();
    let got: Vec<f32> = ctx.download_vec(&params, n).unwrap();
    for lr_first in [true, false] {
        let mut want = p0.clone();
        let (mut m, mut v) = (vec![0.0; n], vec![0.0; n]);
        let lr = if lr_first { 0.05 } else { 0.001 };
        let sel = |i: usize| ((i as u32 % stride) < split) == lr_first;
        adam_step(
            &mut want,
            &g,
            &mut m,
            &mut v,
            lr,
            1,
            (0.9, 0.999, 1e-15),
            Some(&sel),
        );
        for i in (0..n).filter(|&i| sel(i)) {
            assert!(
                (got[i] - want[i]).abs() <= ADAM_RTOL * want[i].abs().max(1.0),
                "[{i}] {} vs {}",
                got[i],
                want[i]
            );
        }
    }
    drop((prog, rec, params, grads, flags, state, hyper));
    finish(ctx);
}
