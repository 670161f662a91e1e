//! `sago-bench reg3d`: the 3D identity regulariser kernel (`engine/src/reg3d.rs`, `Reg3d`:
//! loss and λ_3D ∂L_3D/∂f added to the feature gradients for m sampled Gaussians and k
//! neighbours each), with native f32 atomic adds (where the device has them) and the
//! compare-and-swap fallback, against the f64 CPU reference (`engine/src/reference/reg3d.rs`,
//! single thread) on the same random features, codebook and neighbour lists (set up as in
//! tests/reg3d.rs) in the same run. Before anything is reported, the device loss and every
//! feature gradient are checked against the reference: worst error relative to the largest
//! gradient under the tests' tolerance. Device time is the kernel's timestamp queries
//! (median of `--reps`, after the checked run; the host's neighbour search is not part of
//! either side).

use std::time::Instant;

use rand::{Rng, SeedableRng};
use sago_engine::reference::reg3d::loss_grad;
use sago_engine::reg3d::{Reg3d, MAX_CHANNELS, MAX_CODES, MAX_NEIGHBOURS};
use sago_engine::{Buffer, Context, Recording};
use serde_json::json;

use crate::{indent, median};

type Res<T = ()> = Result<T, Box<dyn std::error::Error>>;

/// Device f32 against the f64 reference, relative to the largest gradient (tests/reg3d.rs).
const REG3D_RTOL: f64 = 1e-4;
const LAMBDA: f32 = 2.0;

pub struct Args {
    pub samples: u32,
    pub k: u32,
    pub dims: Vec<u32>,
    pub codes: u32,
    pub gaussians: u32,
    pub reps: usize,
    pub json: bool,
}

/// `m` lists of a random sample and `k` random neighbours other than itself.
fn indices(r: &mut impl Rng, m: usize, k: usize, n: usize) -> Vec<u32> {
    let mut out = Vec::with_capacity(m * (k + 1));
    for _ in 0..m {
        let s = r.gen_range(0..n as u32);
        out.push(s);
        for _ in 0..k {
            // uniform over the other n - 1 Gaussians
            let j = r.gen_range(0..n as u32 - 1);
            out.push(if j >= s { j + 1 } else { j });
        }
    }
    out
}

struct Case<'a> {
    d: u32,
    features: &'a Buffer,
    codebook: &'a Buffer,
    grads: &'a Buffer,
    g0: &'a [f32],
    /// Reference loss and gradient (without `g0`).
    loss: f64,
    want: &'a [f64],
}

struct DeviceRun {
    gpu_s: f64,
    loss: f64,
    worst: f64,
    perf: sago_engine::PerfCounters,
}

fn device(ctx: &Context, a: &Args, reg: &Reg3d, c: &Case, cas: bool) -> Res<DeviceRun> {
    let what = format!(
        "reg3d m={} k={} D={} C={} ({})",
        a.samples,
        a.k,
        c.d,
        a.codes,
        if cas { "cas" } else { "native" }
    );
    ctx.upload(c.grads, 0, bytemuck::cast_slice(c.g0))?;
    let mut rec = Recording::new();
    reg.record(
        &mut rec, ctx, c.features, c.codebook, a.codes, c.d, c.grads, LAMBDA, cas,
    )?;
    let prog = ctx.build(&rec)?;
    ctx.run(&prog)?;
    let got: Vec<f32> = ctx.download_vec(c.grads, c.g0.len())?;
    let loss = reg.read(ctx)?;
    if (loss - c.loss).abs() > REG3D_RTOL * c.loss.abs() + 1e-9 {
        return Err(format!("{what}: device loss {loss}, reference {}", c.loss).into());
    }
    let gmax = c.want.iter().fold(0f64, |m, &g| m.max(g.abs())).max(1e-12);
    let mut worst = 0f64;
    for (i, (&g, &w)) in got.iter().zip(c.want).enumerate() {
        let err = (g as f64 - (c.g0[i] as f64 + w)).abs() / gmax;
        if err.is_nan() || err > REG3D_RTOL {
            return Err(format!(
                "{what}: gradient {i} is {g} against {} ({err:.2e} of the largest, tolerance {REG3D_RTOL:.0e})",
                c.g0[i] as f64 + w
            )
            .into());
        }
        worst = worst.max(err);
    }
    ctx.reset_perf();
    let mut gpu = vec![];
    for _ in 0..a.reps {
        ctx.run(&prog)?;
        gpu.push(prog.last_gpu_ns() * 1e-9);
    }
    Ok(DeviceRun {
        gpu_s: median(gpu),
        loss,
        worst,
        perf: ctx.perf(),
    })
}

pub fn run(a: &Args) -> Res {
    if a.samples == 0 || a.k == 0 || a.k > MAX_NEIGHBOURS {
        return Err(format!("reg3d: --m must be positive and --k in 1..={MAX_NEIGHBOURS}").into());
    }
    if a.codes == 0 || a.codes > MAX_CODES {
        return Err(format!("reg3d: --codes must be in 1..={MAX_CODES}").into());
    }
    if let Some(d) = a.dims.iter().find(|&&d| d == 0 || d > MAX_CHANNELS) {
        return Err(format!("reg3d: --d {d} is not in 1..={MAX_CHANNELS}").into());
    }
    if a.gaussians < 2 {
        return Err("reg3d: --gaussians must be at least 2".into());
    }
    let ctx = Context::new()?;
    let info = ctx.info().clone();
    let native = info.buffer_float32_atomic_add;
    let (m, k, n, codes) = (
        a.samples as usize,
        a.k as usize,
        a.gaussians as usize,
        a.codes as usize,
    );
    if !a.json {
        println!(
            "device: {} ({}); {m} samples × {k} neighbours among {n} Gaussians, {codes} codes; \
             native f32 atomic add {}; CPU reference (f64) on 1 thread",
            info.name,
            info.kind,
            if native { "yes" } else { "no (CAS only)" }
        );
    }
    let variants: &[bool] = if native { &[false, true] } else { &[true] };
    for &d in &a.dims {
        let du = d as usize;
        let mut r = rand_pcg::Pcg64::seed_from_u64(d as u64);
        let f: Vec<f32> = (0..n * du).map(|_| r.gen_range(-0.3..0.3)).collect();
        let cb: Vec<f32> = (0..codes * du).map(|_| r.gen_range(-1.0..1.0)).collect();
        let g0: Vec<f32> = (0..n * du).map(|_| r.gen_range(-1e-3..1e-3)).collect();
        let idx = indices(&mut r, m, k, n);

        let (loss, want) = loss_grad(&f, du, &cb, codes, &idx, k, LAMBDA as f64);
        let mut cpu = vec![];
        for _ in 0..a.reps {
            let t = Instant::now();
            std::hint::black_box(loss_grad(
                std::hint::black_box(&f),
                du,
                &cb,
                codes,
                &idx,
                k,
                LAMBDA as f64,
            ));
            cpu.push(t.elapsed().as_secs_f64());
        }
        let cpu_s = median(cpu);

        let features = ctx.buffer_from("bench.features", &f)?;
        let codebook = ctx.buffer_from("bench.codebook", &cb)?;
        let grads = ctx.buffer_from("bench.grads", &g0)?;
        let reg = Reg3d::new(&ctx, a.samples, a.k)?;
        reg.set_indices(&idx)?;
        let case = Case {
            d,
            features: &features,
            codebook: &codebook,
            grads: &grads,
            g0: &g0,
            loss,
            want: &want,
        };
        let rate = |s: f64| if s > 0.0 { m as f64 / s } else { f64::INFINITY };
        for &cas in variants {
            let dev = device(&ctx, a, &reg, &case, cas)?;
            let variant = if cas { "cas" } else { "native" };
            let line = json!({
                "bench": "reg3d",
                "m": m,
                "k": k,
                "d": d,
                "codes": codes,
                "gaussians": n,
                "variant": variant,
                "device": info.name,
                "device_kind": info.kind,
                "gpu_ms": dev.gpu_s * 1e3,
                "cpu_ms": cpu_s * 1e3,
                "gpu_per_s": rate(dev.gpu_s),
                "cpu_per_s": rate(cpu_s),
                "loss": dev.loss,
                "reference_loss": loss,
                "worst_rel_grad_err": dev.worst,
                "tolerance": REG3D_RTOL,
                "per_kernel": dev.perf.json()["kernels"],
            });
            if a.json {
                println!("{line}");
            } else {
                println!(
                    "reg3d D={d:>3} {variant:<6}: GPU {:>8.3} ms = {:>10.0} samples/s | CPU reference {:>8.3} ms = {:>10.0} samples/s | GPU/CPU {:.2}x",
                    dev.gpu_s * 1e3,
                    rate(dev.gpu_s),
                    cpu_s * 1e3,
                    rate(cpu_s),
                    cpu_s / dev.gpu_s
                );
                println!(
                    "    loss {:.6e} (reference {loss:.6e}); worst gradient error {:.2e} of the largest (tolerance {REG3D_RTOL:.0e})",
                    dev.loss, dev.worst
                );
                print!("{}", indent(&dev.perf.table()));
            }
        }
    }
    ctx.close()?;
    Ok(())
}
