//! Helpers shared by the integration tests: every test opens its own context (with the
//! validation layer when SAGO_VALIDATE=1, as in CI) and ends with [`finish`], which fails
//! on leaked buffers and validation errors.

use rand::SeedableRng;
use sago_engine::raster::{Camera, GaussiansHost};
use sago_engine::Context;

pub fn context() -> Context {
    match Context::new() {
        Ok(c) => c,
        Err(e) => panic!("these tests need a Vulkan device (lavapipe is enough): {e}"),
    }
}

/// Closes the context: no buffer may outlive the test, no validation error may have occurred.
pub fn finish(ctx: Context) {
    if let Err(e) = ctx.close() {
        panic!("teardown: {e}");
    }
}

pub fn rng(seed: u64) -> rand_pcg::Pcg64 {
    rand_pcg::Pcg64::seed_from_u64(seed)
}

/// `n` values drawn from U(-1, 1).
pub fn randv(r: &mut impl rand::Rng, n: usize) -> Vec<f32> {
    (0..n).map(|_| r.gen_range(-1.0f32..1.0)).collect()
}

/// max |got − want| / max(floor, max |want|).
pub fn rel_err_floor(got: &[f32], want: &[f32], floor: f64) -> f64 {
    assert_eq!(got.len(), want.len(), "lengths differ");
    let scale = want.iter().fold(floor, |a, &b| a.max((b as f64).abs()));
    got.iter()
        .zip(want)
        .fold(0.0f64, |a, (&g, &w)| a.max((g as f64 - w as f64).abs()))
        / scale
}

/// max |got − want| / max(1, max |want|).
pub fn rel_err(got: &[f32], want: &[f32]) -> f64 {
    rel_err_floor(got, want, 1.0)
}

/// Builds and runs a graph's recording.
pub fn run_graph(ctx: &Context, g: sago_engine::nn::Graph) {
    let prog = ctx.build(&g.rec).unwrap();
    ctx.run(&prog).unwrap();
}

/// Where the gsplat garden scene is kept, beside the checkout.
pub fn garden_path() -> std::path::PathBuf {
    std::path::Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("../../shared/data/gsplat_test_garden/test_garden.npz")
}

/// The gsplat test scene (Mip-NeRF 360 "garden" crop) completed as gsplat's own tests do:
/// cropped to [-2, 2]³, log of scales drawn from U[1e-4, 0.02], random quaternions,
/// opacities from U[0.01, 0.99], colours as SH DC, three random identity channels (fixed
/// seed). Returns the Gaussians, camera 0, and the Gaussian count before cropping.
pub fn garden_scene(path: &std::path::Path) -> Result<(GaussiansHost, Camera, usize), String> {
    use rand::Rng;
    let arrays = sago_datasets::npz::read_npz(path)?;
    let get = |n: &str| {
        arrays
            .iter()
            .find(|a| a.0 == n)
            .ok_or_else(|| format!("{}: no array `{n}`", path.display()))
    };
    let f32s = |b: &[u8]| -> Vec<f32> {
        b.chunks_exact(4)
            .map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]]))
            .collect()
    };
    let i64_of = |b: &[u8]| -> Result<i64, String> {
        let head: [u8; 8] = b
            .get(..8)
            .and_then(|s| s.try_into().ok())
            .ok_or("short scalar")?;
        Ok(i64::from_le_bytes(head))
    };
    for (n, want) in [
        ("means3d", "<f4"),
        ("viewmats", "<f4"),
        ("Ks", "<f4"),
        ("colors", "|u1"),
    ] {
        let got = &get(n)?.1;
        if got != want {
            return Err(format!(
                "{}: `{n}` has dtype {got}, expected {want}",
                path.display()
            ));
        }
    }
    let means = f32s(&get("means3d")?.3);
    let colors = &get("colors")?.3;
    let viewmats = f32s(&get("viewmats")?.3);
    let ks = f32s(&get("Ks")?.3);
    let (h, w) = (
        i64_of(&get("height")?.3)? as u32,
        i64_of(&get("width")?.3)? as u32,
    );
    if colors.len() != means.len() || viewmats.len() < 16 || ks.len() < 9 {
        return Err(format!("{}: array sizes do not match", path.display()));
    }
    let mut r = rng(42);
    let mut g = GaussiansHost {
        sh_degree: 0,
        channels: 3,
        ..Default::default()
    };
    let c0 = 0.282_094_8f32;
    for (i, m) in means.chunks_exact(3).enumerate() {
        if m.iter().any(|v| v.abs() > 2.0) {
            continue;
        }
        g.means.push([m[0], m[1], m[2]]);
        g.log_scales
            .push(std::array::from_fn(|_| r.gen_range(1e-4f32..0.02).ln()));
        g.quats
            .push(std::array::from_fn(|_| r.gen_range(-1.0..1.0)));
        let o: f32 = r.gen_range(0.01..0.99);
        g.opacity_logits.push((o / (1.0 - o)).ln());
        for c in 0..3 {
            g.sh.push((colors[3 * i + c] as f32 / 255.0 - 0.5) / c0);
            g.features.push(r.gen_range(-1.0..1.0));
        }
    }
    let cam = Camera {
        width: w,
        height: h,
        fx: ks[0],
        fy: ks[4],
        cx: ks[2],
        cy: ks[5],
        viewmat: std::array::from_fn(|row| std::array::from_fn(|col| viewmats[row * 4 + col])),
        near: 0.01,
    };
    Ok((g, cam, means.len() / 3))
}

/// A pinhole camera at the origin looking down +z, focal length 0.9 × the longer side.
pub fn camera(w: u32, h: u32) -> Camera {
    Camera {
        width: w,
        height: h,
        fx: 0.9 * w.max(h) as f32,
        fy: 0.9 * w.max(h) as f32,
        cx: 0.5 * w as f32,
        cy: 0.5 * h as f32,
        viewmat: [
            [1.0, 0.0, 0.0, 0.0],
            [0.0, 1.0, 0.0, 0.0],
            [0.0, 0.0, 1.0, 0.0],
            [0.0, 0.0, 0.0, 1.0],
        ],
        near: 0.01,
    }
}

/// `n` random Gaussians in front of [`camera`] (depth 1.5..6, scales e^-4.5..e^-1.5, random
/// rotations, opacities, SH up to `sh_degree`, features in [-1, 1]), deterministic by seed.
pub fn scene(n: usize, channels: usize, sh_degree: u32, seed: u64) -> GaussiansHost {
    use rand::Rng;
    let mut r = rng(seed);
    let k = ((sh_degree + 1) * (sh_degree + 1)) as usize;
    let mut g = GaussiansHost {
        sh_degree,
        channels,
        ..Default::default()
    };
    for _ in 0..n {
        let z: f32 = r.gen_range(1.5..6.0);
        g.means
            .push([r.gen_range(-0.6..0.6) * z, r.gen_range(-0.6..0.6) * z, z]);
        let base: f32 = r.gen_range(-4.5..-1.5);
        g.log_scales.push([
            base + r.gen_range(-0.5..0.5),
            base + r.gen_range(-0.5..0.5),
            base + r.gen_range(-0.5..0.5),
        ]);
        g.quats.push([
            r.gen_range(-1.0..1.0),
            r.gen_range(-1.0..1.0),
            r.gen_range(-1.0..1.0),
            r.gen_range(-1.0..1.0),
        ]);
        g.opacity_logits.push(r.gen_range(-2.0..4.0));
        for j in 0..k * 3 {
            g.sh.push(if j < 3 {
                r.gen_range(-1.5..1.5)
            } else {
                r.gen_range(-0.3..0.3)
            });
        }
        for _ in 0..channels {
            g.features.push(r.gen_range(-1.0..1.0));
        }
    }
    g
}

/// Rows of `d` floats padded to the ∂L/∂F stride the raster backward reads
/// ([`sago_engine::raster::feature_grad_stride`]), the padding set to `pad` (never read).
pub fn pad_feature_rows(v: &[f32], d: usize, pad: f32) -> Vec<f32> {
    let ds = sago_engine::raster::feature_grad_stride(d as u32) as usize;
    if d == 0 {
        return vec![0.0];
    }
    v.chunks(d)
        .flat_map(|row| row.iter().copied().chain(std::iter::repeat_n(pad, ds - d)))
        .collect()
}

/// The GOLD gradient tests' base configuration: the tiny model with a 48-channel target,
/// two slot-attention iterations and τ = 0.5.
pub fn gold_train_config() -> sago_engine::gold::GoldConfig {
    sago_engine::gold::GoldConfig {
        feat: 48,
        num_iterations: 2,
        tau: 0.5,
        ..sago_engine::gold::GoldConfig::tiny()
    }
}

/// Random GOLD weights for the gradient tests: uniform within ±1.5/√fan (±0.5 for vectors),
/// around 1 for LayerNorm gains.
pub fn random_gold_weights(
    cfg: &sago_engine::gold::GoldConfig,
    seed: u64,
) -> sago_engine::gold::GoldWeights {
    use rand::Rng;
    let mut r = rng(seed);
    let mut out = std::collections::BTreeMap::new();
    for (name, shape) in cfg.expected_tensors().unwrap() {
        let n: usize = shape.iter().product();
        let fan: usize = shape[1..].iter().product::<usize>().max(1);
        let scale = match shape.len() >= 2 && shape[0] > 1 {
            true => 1.5 / (fan as f32).sqrt(),
            false => 0.5,
        };
        let ln_gain = name.contains("norm") && name.ends_with(".weight")
            || name.contains("layer_norm.weight");
        let base = if ln_gain { 1.0 } else { 0.0 };
        let data = (0..n)
            .map(|_| base + scale * r.gen_range(-1.0f32..1.0))
            .collect();
        out.insert(name, sago_engine::gold::HostTensor { shape, data });
    }
    sago_engine::gold::GoldWeights::new(cfg.clone(), out, "random").unwrap()
}
