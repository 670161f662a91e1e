//! `sago-bench gemm`: the `nn_gemm` kernel (f32, f16 storage of both operands, f16 weights)
//! at the shapes GOLD runs (decoder MLP rows × 1024 × 1024, ViT projections 785 × 768 ×
//! 768, im2col convolutions 64 × 4096 × 1600, the slot decoder's one-row sums and
//! one-column products, which the vector variants run) and square ones, beside the device's FMA
//! ceiling (`fma_peak`), the host CPU's FMA peak on all cores, and a blocked single-thread
//! CPU GEMM on the same data, all measured in the same run. Every GPU result is checked
//! against the CPU product (sampled rows) before it is reported.

use std::time::Instant;

use rand::{Rng, SeedableRng};
use sago_engine::nn::{upload, DType, GemmKernel, GemmShape, Graph};
use sago_engine::Context;
use serde_json::json;

use crate::raster::{cpu_peak, device_fma};

type Res<T> = Result<T, Box<dyn std::error::Error>>;

/// Blocked i-k-j CPU GEMM C = A · Bᵀ (A [m][k], B [n][k] as a linear layer stores it).
fn cpu_gemm(a: &[f32], b: &[f32], m: usize, n: usize, k: usize) -> Vec<f32> {
    // Transpose B once so the inner loop runs along contiguous rows of both.
    let mut bt = vec![0.0f32; k * n];
    for j in 0..n {
        for kk in 0..k {
            bt[kk * n + j] = b[j * k + kk];
        }
    }
    let mut c = vec![0.0f32; m * n];
    const BK: usize = 64;
    for k0 in (0..k).step_by(BK) {
        for i in 0..m {
            let row = &mut c[i * n..(i + 1) * n];
            for kk in k0..(k0 + BK).min(k) {
                let av = a[i * k + kk];
                let brow = &bt[kk * n..(kk + 1) * n];
                for (cv, bv) in row.iter_mut().zip(brow) {
                    *cv += av * bv;
                }
            }
        }
    }
    c
}

pub fn run(reps: usize, as_json: bool, quick: bool, only: Option<&str>) -> Res<()> {
    let ctx = Context::new()?;
    let peak = device_fma(&ctx)?;
    let (cpu, how) = cpu_peak();
    // (label, m, n, k, B transposed: B [n][k] as a linear layer stores it, else [k][n]).
    let shapes: Vec<(&str, usize, usize, usize, bool)> = if quick {
        vec![("square 256", 256, 256, 256, true)]
    } else {
        vec![
            ("square 256", 256, 256, 256, true),
            ("square 1024", 1024, 1024, 1024, true),
            ("decoder mlp (1 slot)", 784, 1024, 1024, true),
            ("vit projection", 785, 768, 768, true),
            ("conv 5x5 64ch", 4096, 64, 1600, true),
            // GOLD's decoder: the pixel sum over 7 slots, a bias gradient (column sums),
            // the alpha logits (one column).
            ("slot sum (m = 1)", 1, 16384, 7, false),
            ("column sums (m = 1)", 1, 64, 1792, false),
            ("alpha logits (n = 1)", 1792, 1, 64, true),
            // GOLD's slot encoder MLP at the bundled configuration (256 cells, 384 wide):
            // forward (B a linear layer's weight), input gradient (B untransposed), weight
            // gradient (Aᵀ: the output gradient stored [cells][out]).
            ("encoder mlp", 256, 384, 384, true),
            ("encoder mlp dA", 256, 384, 384, false),
            ("encoder mlp dB (Aᵀ)", 384, 384, 256, false),
        ]
    };
    let mut rows = vec![];
    if !as_json {
        println!(
            "device {}: FMA ceiling {peak:.1} GFLOP/s; host CPU peak {cpu:.1} GFLOP/s ({how})",
            ctx.info().name
        );
        println!(
            "{:<22} {:>16} {:>11} {:>10} {:>8} {:>12}",
            "shape", "m x n x k", "storage", "GFLOP/s", "% peak", "CPU GFLOP/s"
        );
    }
    let mut rng = rand_pcg::Pcg64::seed_from_u64(5);
    let shapes = shapes
        .into_iter()
        .filter(|s| only.is_none_or(|o| s.0.contains(o)));
    for (label, m, n, k, trans_b) in shapes {
        let a: Vec<f32> = (0..m * k).map(|_| rng.gen_range(-1.0..1.0)).collect();
        // A stored transposed ([k][m]) for the shapes labelled Aᵀ.
        let trans_a = label.contains("Aᵀ");
        let a_stored: Vec<f32> = match trans_a {
            false => a.clone(),
            true => (0..k * m).map(|i| a[(i % m) * k + i / m]).collect(),
        };
        let b: Vec<f32> = (0..n * k).map(|_| rng.gen_range(-1.0..1.0)).collect();
        // The stored B: b itself ([n][k]), or its transpose.
        let b_stored: Vec<f32> = match trans_b {
            true => b.clone(),
            false => (0..k * n).map(|i| b[(i % n) * k + i / n]).collect(),
        };
        let t = Instant::now();
        let want = cpu_gemm(&a, &b, m, n, k);
        let cpu_secs = t.elapsed().as_secs_f64();
        let flops = 2.0 * (m * n * k) as f64;
        for (storage, da, db, kernel) in [
            ("f32", DType::F32, DType::F32, None),
            // The baselines of the texel-buffer kernels (storage buffers, two floats per
            // load) and of the 64-bit-load `direct_p2` ones, where they apply.
            (
                "f32 buffers",
                DType::F32,
                DType::F32,
                Some(GemmKernel::DirectBuffers),
            ),
            (
                "f32 1/load",
                DType::F32,
                DType::F32,
                Some(GemmKernel::DirectScalar),
            ),
            ("f16", DType::F16, DType::F16, None),
            ("f32/f16w", DType::F32, DType::F16, None),
        ] {
            let mut g = Graph::new(&ctx)?;
            if let Some(kernel) = kernel {
                if !ctx.info().is_cpu() {
                    continue;
                }
                g.set_gemm_kernel(kernel);
            }
            let ta = upload(&ctx, "bench.a", &[m, k], &a_stored, da)?;
            let tb = upload(&ctx, "bench.b", &[n * k], &b_stored, db)?;
            let tc = g.tensor("bench.c", &[m, n])?;
            g.gemm(
                &GemmShape::dense(m, n, k, trans_a, trans_b),
                &ta,
                &tb,
                None,
                &tc,
                label,
            )?;
            let prog = ctx.build(&g.rec)?;
            ctx.run(&prog)?;
            let mut times = vec![];
            for _ in 0..reps {
                ctx.run(&prog)?;
                times.push(prog.last_gpu_ns() * 1e-9);
            }
            times.sort_by(|x, y| x.total_cmp(y));
            let secs = times[times.len() / 2];
            let got = tc.download(&ctx)?;
            // f16 storage rounds inputs to 11 bits: ~√k · 2^-11 relative.
            let tol = if da == DType::F32 && db == DType::F32 {
                1e-3
            } else {
                0.05 * (k as f32).sqrt() / 32.0 + 0.02
            };
            let scale = (k as f32).sqrt();
            for i in (0..m).step_by((m / 17).max(1)) {
                for j in (0..n).step_by((n / 13).max(1)) {
                    let (x, y) = (got[i * n + j], want[i * n + j]);
                    if (x - y).abs() > tol * scale {
                        return Err(
                            format!("gemm {label} {storage}: C[{i}][{j}] = {x}, CPU {y}").into(),
                        );
                    }
                }
            }
            let gf = flops / secs / 1e9;
            if !as_json {
                println!(
                    "{label:<22} {:>16} {storage:>11} {gf:>10.2} {:>7.1}% {:>12.2}",
                    format!("{m}x{n}x{k}"),
                    100.0 * gf / peak,
                    flops / cpu_secs / 1e9
                );
            }
            rows.push(json!({
                "shape": label, "m": m, "n": n, "k": k, "storage": storage,
                "gpu_ms": secs * 1e3, "gflops": gf, "fraction_of_device_peak": gf / peak,
                "cpu_single_thread_gflops": flops / cpu_secs / 1e9,
            }));
            drop((prog, g, ta, tb, tc));
        }
    }
    if as_json {
        println!(
            "{}",
            serde_json::to_string_pretty(&json!({
                "device": ctx.info().name,
                "device_fma_peak_gflops": peak,
                "cpu_peak_gflops": cpu,
                "cpu_peak_method": how,
                "gemm": rows,
            }))?
        );
    }
    ctx.close()?;
    Ok(())
}
