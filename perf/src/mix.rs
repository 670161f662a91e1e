//! `sago-bench mix`: the `nn_mix` kernel (GOLD's decoder mixture y = Σ_k w_k x_k over the
//! slots, and its slot and weight gradients) at the shapes GOLD runs (7 object slots × 256
//! cells of the 64-wide hidden state; the 384-wide rows 385 apart of the unfactorised
//! output) and a larger grid, beside its CPU twin (`reference::nn_bwd::mix`, one thread)
//! on the same data, measured in the same run. Every device result is checked against the
//! twin before it is reported. The kernel moves far more bytes than it computes, so it is
//! read in GB/s.

use std::time::Instant;

use rand::{Rng, SeedableRng};
use sago_engine::nn::backward::{MixMode, MixShape};
use sago_engine::nn::{upload, DType, Graph};
use sago_engine::reference::nn_bwd;
use sago_engine::Context;
use serde_json::json;

type Res<T> = Result<T, Box<dyn std::error::Error>>;

/// Largest |device − twin| accepted, relative to the largest |twin| value: the kernel sums
/// in the twin's order, so only fused-multiply-add rounding differs (the kernel test,
/// tests/nn_bwd.rs, measures 2.3e-7 against MIX_TOL 1e-6 at the GOLD shape).
const CHECK_TOL: f32 = 1e-5;

/// Bytes one run reads and writes (f32).
fn bytes(mode: MixMode, s: &MixShape) -> f64 {
    let (k, n, f) = (s.slots as f64, s.n as f64, s.f as f64);
    let slot_rows = k * n * f;
    4.0 * match mode {
        MixMode::Mix => slot_rows + k * n + n * f,
        MixMode::SlotGrad => k * n + n * f + slot_rows,
        MixMode::WeightGrad => slot_rows + n * f + k * n,
    }
}

pub fn run(reps: usize, as_json: bool) -> Res<()> {
    let ctx = Context::new()?;
    let shapes: [(&str, usize, usize, usize, usize); 3] = [
        ("decoder hidden (GOLD)", 7, 256, 64, 64),
        ("384 wide, rows 385 apart", 7, 256, 384, 385),
        ("64x64 grid", 7, 4096, 64, 64),
    ];
    let modes = [
        ("mix", MixMode::Mix),
        ("slot grad", MixMode::SlotGrad),
        ("weight grad", MixMode::WeightGrad),
    ];
    if !as_json {
        println!("device {}", ctx.info().name);
        println!(
            "{:<26} {:>16} {:>12} {:>10} {:>8} {:>12}",
            "shape", "K x N x F (ldx)", "mode", "GPU us", "GB/s", "CPU GB/s"
        );
    }
    let mut rng = rand_pcg::Pcg64::seed_from_u64(9);
    let mut rows = vec![];
    for (label, slots, n, f, ldx) in shapes {
        let s = MixShape {
            slots,
            n,
            f,
            ldx,
            off_w: 0,
        };
        let mut rand =
            |len: usize| -> Vec<f32> { (0..len).map(|_| rng.gen_range(-1.0..1.0)).collect() };
        let (w0, x0, y0) = (rand(slots * n), rand(slots * n * ldx), rand(n * f));
        for (mode_name, mode) in modes {
            // The twin on the host, timed.
            let (mut w, mut x, mut y) = (w0.clone(), x0.clone(), y0.clone());
            let t = Instant::now();
            nn_bwd::mix(mode, &s, &mut w, &mut x, &mut y, false);
            let cpu_secs = t.elapsed().as_secs_f64();
            let want = match mode {
                MixMode::Mix => y,
                MixMode::SlotGrad => x,
                MixMode::WeightGrad => w,
            };
            let mut g = Graph::new(&ctx)?;
            let tw = upload(&ctx, "bench.w", &[slots * n], &w0, DType::F32)?;
            let tx = upload(&ctx, "bench.x", &[slots * n * ldx], &x0, DType::F32)?;
            let ty = upload(&ctx, "bench.y", &[n * f], &y0, DType::F32)?;
            g.mix(label, mode, &s, &tw, &tx, &ty, false)?;
            let prog = ctx.build(&g.rec)?;
            ctx.run(&prog)?;
            let got = match mode {
                MixMode::Mix => ty.download(&ctx)?,
                MixMode::SlotGrad => tx.download(&ctx)?,
                MixMode::WeightGrad => tw.download(&ctx)?,
            };
            let scale = want.iter().fold(0f32, |a, v| a.max(v.abs())).max(1e-6);
            for (i, (a, b)) in got.iter().zip(&want).enumerate() {
                if (a - b).abs() > CHECK_TOL * scale {
                    return Err(format!(
                        "mix {label} {mode_name}: element {i} = {a}, CPU twin {b}"
                    )
                    .into());
                }
            }
            let mut times = vec![];
            for _ in 0..reps {
                ctx.run(&prog)?;
                times.push(prog.last_gpu_ns() * 1e-9);
            }
            times.sort_by(|a, b| a.total_cmp(b));
            let secs = times[times.len() / 2];
            let b = bytes(mode, &s);
            if !as_json {
                println!(
                    "{label:<26} {:>16} {mode_name:>12} {:>10.1} {:>8.2} {:>12.2}",
                    format!("{slots}x{n}x{f} ({ldx})"),
                    secs * 1e6,
                    b / secs / 1e9,
                    b / cpu_secs / 1e9
                );
            }
            rows.push(json!({
                "shape": label, "slots": slots, "n": n, "f": f, "ldx": ldx, "mode": mode_name,
                "gpu_us": secs * 1e6, "gb_per_s": b / secs / 1e9,
                "cpu_twin_gb_per_s": b / cpu_secs / 1e9,
            }));
            drop((prog, g, tw, tx, ty));
        }
    }
    if as_json {
        println!(
            "{}",
            serde_json::to_string_pretty(&json!({"device": ctx.info().name, "mix": rows}))?
        );
    }
    ctx.close()?;
    Ok(())
}
