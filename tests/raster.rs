//! GPU forward rasterizer against the f64 CPU reference on random scenes: projection,
//! binning, sorting, tile ranges and blending, with the boundary-band rule at the alpha
//! and transmittance thresholds; degenerate Gaussians give no NaN.

use rand::Rng;
use sago_engine::raster::{Camera, GaussianBuffers, GaussiansHost, Precision, Rasterizer};
use sago_engine::reference::project::project;
use sago_engine::reference::raster::{bin, raster_fwd, tile_ranges};
use sago_engine::Context;
use sago_tests::{context, finish, pad_feature_rows, rng};

/// Colour and feature tolerance outside the boundary band: f32 blending against f64. The
/// worst case measured on these scenes (lavapipe) was 4.5e-6 (features, N = 1000, D = 16);
/// 2e-5 leaves a margin of about 4.
const ATOL: f64 = 2e-5;
/// Transmittance tolerance outside the band: worst measured 8.8e-7, margin about 6.
const T_ATOL: f64 = 5e-6;
/// At most this share of pixels may fall in the boundary band, so that the comparison
/// stays meaningful.
const MAX_BAND_SHARE: f64 = 0.05;
/// Gradient tolerance, relative to the largest reference gradient of each group (f32 sums
/// in a nondeterministic atomic order against f64). Worst measured on lavapipe: 6.0e-6
/// (mean2D, both atomic paths); 5e-5 leaves a margin of about 8.
const GRAD_RTOL: f64 = 5e-5;
/// Colour / feature tolerance on the real garden scene, denser than the synthetic ones
/// (longer blends, so more f32 rounding): worst measured 5.2e-5 (features); margin ~4.
const GARDEN_ATOL: f64 = 2e-4;
/// Transmittance tolerance on the garden scene: worst measured 1.8e-5; margin ~5.
const GARDEN_T_ATOL: f64 = 1e-4;
/// f16 features against f32 (features in [-1, 1], |F| ≤ 1): f16 rounding of the inputs
/// (2^-11 relative) plus f16 accumulation over a pixel's blend. Worst measured on lavapipe
/// 2.85e-3 (D = 122, 1000 Gaussians, 128×128); 1e-2 leaves a margin of about 3.5.
const F16_FEATURE_ATOL: f32 = 1e-2;
/// Gradients (features, mean2D, conic, opacity) with f16 features, relative to the largest
/// gradient; the f16 values enter through ∂L/∂α, accumulated in f32. Worst measured 2.3e-7;
/// 2e-6 leaves a margin of about 9.
const F16_GRAD_RTOL: f32 = 2e-6;
/// Share of compared pixels whose last contributor (position in its tile's list) may
/// differ: an f32 alpha landing on the other side of 1/255 just outside the band. None seen
/// on these scenes; the allowance keeps the test from hinging on one pixel.
const MAX_LAST_MISMATCH_SHARE: f64 = 1e-3;

use sago_tests::{camera, scene};

struct Diff {
    max_rgb: f64,
    max_feat: f64,
    max_t: f64,
    band: usize,
    pixels: usize,
    /// Pixels outside the band whose last contributor differs.
    last_mismatch: usize,
}

fn compare(ctx: &Context, g: &GaussiansHost, cam: &Camera, sh_degree: u32) -> Diff {
    compare_chunked(ctx, g, cam, sh_degree, None, None, None)
}

/// `chunk`, `broadcast` and `pixels` (per invocation): None for the device's defaults.
fn compare_chunked(
    ctx: &Context,
    g: &GaussiansHost,
    cam: &Camera,
    sh_degree: u32,
    chunk: Option<u32>,
    broadcast: Option<bool>,
    pixels: Option<u32>,
) -> Diff {
    let bg = [0.1f32, 0.2, 0.3];
    let buffers = GaussianBuffers::upload_with(ctx, g, Precision::F32).unwrap();
    let mut raster = Rasterizer::new(ctx, g.len() as u32, 1024).unwrap();
    raster.set_feature_chunk(chunk);
    raster.set_broadcast(broadcast).unwrap();
    raster.set_pixels_per_invocation(pixels).unwrap();
    let frame = raster.render(&buffers, cam, sh_degree, bg).unwrap();
    drop((raster, buffers));
    let proj = project(g, cam, sh_degree);
    let want = raster_fwd(&proj, &g.features, g.channels, cam, bg.map(|x| x as f64));
    let want_ranges = tile_ranges(&bin(&proj, cam), cam.num_tiles() as usize);
    let d = g.channels;
    let mut out = Diff {
        max_rgb: 0.0,
        max_feat: 0.0,
        max_t: 0.0,
        band: 0,
        pixels: (cam.width * cam.height) as usize,
        last_mismatch: 0,
    };
    for p in 0..out.pixels {
        assert!(
            frame.rgb[3 * p..3 * p + 3].iter().all(|x| x.is_finite()),
            "pixel {p}: non-finite colour"
        );
        assert!(
            frame.features[d * p..d * (p + 1)]
                .iter()
                .all(|x| x.is_finite()),
            "pixel {p}: non-finite feature"
        );
        if want.band[p] {
            out.band += 1;
            continue;
        }
        for c in 0..3 {
            out.max_rgb = out
                .max_rgb
                .max((frame.rgb[3 * p + c] as f64 - want.rgb[3 * p + c]).abs());
        }
        for c in 0..d {
            out.max_feat = out
                .max_feat
                .max((frame.features[d * p + c] as f64 - want.features[d * p + c]).abs());
        }
        out.max_t = out.max_t.max((frame.t[p] as f64 - want.t[p]).abs());
        // Compare positions within the tile's list: one extra intersection in an earlier
        // tile would shift every later global index.
        let (px, py) = (p as u32 % cam.width, p as u32 / cam.width);
        let tile = ((py / 16) * cam.tiles_x() + px / 16) as usize;
        let got_rel = frame.last[p] - frame.ranges[tile][0];
        let want_rel = want.last[p] - want_ranges[tile][0];
        out.last_mismatch += (got_rel != want_rel) as usize;
    }
    out
}

/// Compares with the reference on the device's default path and, where the device has it,
/// on the other walk (subgroup broadcasts on CPU devices, shared-memory reads on GPUs) and
/// on the broadcast walk with 1 and 4 pixels per invocation (the defaults are 16 and 8).
fn check(ctx: &Context, n: usize, w: u32, h: u32, d: usize, sh_degree: u32, seed: u64) {
    let g = scene(n, d, 3, seed);
    let cam = camera(w, h);
    let default = sago_engine::raster::sub_broadcast(ctx);
    let mut walks = vec![(None, None)];
    if sago_engine::raster::broadcast_possible(ctx) {
        walks.push((Some(!default), None));
        walks.push((Some(true), Some(1)));
        walks.push((Some(true), Some(4)));
    }
    for (broadcast, pixels) in walks {
        check_walk(&g, &cam, ctx, sh_degree, broadcast, pixels);
    }
}

fn check_walk(
    g: &GaussiansHost,
    cam: &Camera,
    ctx: &Context,
    sh_degree: u32,
    broadcast: Option<bool>,
    pixels: Option<u32>,
) {
    let (n, w, h, d) = (g.len(), cam.width, cam.height, g.channels);
    let diff = compare_chunked(ctx, g, cam, sh_degree, None, broadcast, pixels);
    let what =
        format!("N={n} {w}x{h} D={d} sh={sh_degree} broadcast {broadcast:?} pixels {pixels:?}");
    eprintln!(
        "{what}: max |Δrgb| {:.2e}, |Δfeat| {:.2e}, |ΔT| {:.2e}, band {}/{}, last differs at {}",
        diff.max_rgb, diff.max_feat, diff.max_t, diff.band, diff.pixels, diff.last_mismatch
    );
    assert!(
        diff.last_mismatch as f64 <= MAX_LAST_MISMATCH_SHARE * (diff.pixels - diff.band) as f64,
        "{what}: last contributor differs at {} pixels",
        diff.last_mismatch
    );
    assert!(
        diff.max_rgb <= ATOL,
        "{what}: colour differs by {}",
        diff.max_rgb
    );
    assert!(
        diff.max_feat <= ATOL,
        "{what}: features differ by {}",
        diff.max_feat
    );
    assert!(
        diff.max_t <= T_ATOL,
        "{what}: transmittance differs by {}",
        diff.max_t
    );
    assert!(
        diff.band as f64 <= MAX_BAND_SHARE * diff.pixels as f64,
        "{what}: {} of {} pixels in the boundary band",
        diff.band,
        diff.pixels
    );
}

#[test]
fn small_scenes_match_reference() {
    let ctx = context();
    check(&ctx, 1, 1, 1, 0, 0, 1);
    check(&ctx, 1, 15, 17, 3, 3, 2);
    check(&ctx, 17, 15, 17, 3, 1, 3);
    check(&ctx, 1000, 128, 128, 16, 3, 4);
    check(&ctx, 1000, 128, 128, 0, 1, 9);
    finish(ctx);
}

#[test]
fn paper_channel_count_matches_reference() {
    let ctx = context();
    check(&ctx, 1000, 128, 128, 122, 2, 5);
    // Channel chunks per walk of the lists, as GPUs use them (16), and an odd one.
    for chunk in [16, 7] {
        let g = scene(300, 122, 1, 8);
        let diff = compare_chunked(&ctx, &g, &camera(48, 40), 1, Some(chunk), None, None);
        assert!(
            diff.max_feat <= ATOL && diff.max_rgb <= ATOL,
            "chunk {chunk}: {} / {}",
            diff.max_feat,
            diff.max_rgb
        );
    }
    finish(ctx);
}

#[test]
fn large_scene_matches_reference() {
    let ctx = context();
    check(&ctx, 50_000, 648, 420, 3, 3, 6);
    finish(ctx);
}

/// NaN, Inf, zero quaternions, zero and huge scales, Gaussians behind the camera and on
/// the near plane: no NaN anywhere, and the same picture as the reference.
type Corrupt = dyn Fn(&mut GaussiansHost, usize);

#[test]
fn degenerate_gaussians_are_harmless() {
    let ctx = context();
    let mut g = scene(200, 4, 1, 7);
    const NAN: f32 = f32::NAN;
    const INF: f32 = f32::INFINITY;
    let bad: [(usize, &Corrupt); 10] = [
        (0, &|g, i| g.means[i][0] = NAN),
        (1, &|g, i| g.means[i][2] = -2.0),
        (2, &|g, i| g.means[i][2] = 0.0),
        (3, &|g, i| g.quats[i] = [0.0; 4]),
        (4, &|g, i| g.log_scales[i] = [INF, 0.0, 0.0]),
        (5, &|g, i| g.log_scales[i] = [-INF; 3]),
        (6, &|g, i| g.log_scales[i] = [20.0; 3]),
        (7, &|g, i| g.opacity_logits[i] = NAN),
        (8, &|g, i| g.opacity_logits[i] = INF),
        (9, &|g, i| g.sh[i * 12] = NAN),
    ];
    for (k, f) in bad {
        for rep in 0..5 {
            f(&mut g, k * 5 + rep);
        }
    }
    let cam = camera(64, 48);
    let diff = compare(&ctx, &g, &cam, 1);
    assert!(
        diff.max_rgb <= ATOL && diff.max_feat <= ATOL,
        "max diff {} / {}",
        diff.max_rgb,
        diff.max_feat
    );
    finish(ctx);
}

#[test]
fn intersections_overflow_and_grow() {
    let ctx = context();
    let g = scene(3000, 0, 0, 8);
    let cam = camera(96, 96);
    let buffers = GaussianBuffers::upload_with(&ctx, &g, Precision::F32).unwrap();
    let mut raster = Rasterizer::new(&ctx, g.len() as u32, 16).unwrap();
    let frame = raster.render(&buffers, &cam, 0, [0.0; 3]).unwrap();
    assert!(
        raster.isect_capacity() >= frame.intersections,
        "capacity did not grow"
    );
    assert!(frame.intersections > 16);
    let proj = project(&g, &cam, 0);
    let want: u32 = proj
        .iter()
        .map(|p| if p.radius > 0 { p.tile_count() } else { 0 })
        .sum();
    assert_eq!(frame.intersections, want);
    drop((raster, buffers));
    finish(ctx);
}

/// Backward gradients against the f64 reference, for the f32-atomic and the
/// compare-and-swap paths. Each gradient group is compared relative to its largest value.
#[test]
fn backward_matches_reference() {
    let ctx = context();
    let hidden = check_backward(&ctx, scene(300, 5, 2, 21));
    eprintln!("sparse scene: {hidden} intersections behind every pixel's last contributor");
    // Dense and nearly opaque: most tiles saturate early, so the backward walk starts well
    // before the end of the tile's list and the skipped part must hold no contributor.
    // 20 channels: above DF_CACHE_MIN_CHANNELS, so CPU devices take the cached path.
    let mut g = scene(3000, 20, 2, 23);
    g.opacity_logits.iter_mut().for_each(|o| *o = 4.0);
    let hidden = check_backward(&ctx, g);
    eprintln!("dense scene: {hidden} intersections behind every pixel's last contributor");
    assert!(
        hidden > 1000,
        "the dense scene should hide many intersections: {hidden}"
    );
    finish(ctx);
}

/// Compares the backward pass of `g` (48×40 view) with the reference; returns how many tile
/// intersections lie behind the last contributor of every pixel of their tile.
fn check_backward(ctx: &Context, g: GaussiansHost) -> usize {
    use sago_engine::raster::{FrameBuffers, GradBuffers};
    use sago_engine::reference::raster_bwd::raster_bwd;
    use sago_engine::Recording;
    let (n, d) = (g.means.len(), g.channels);
    let cam = camera(48, 40);
    let bg = [0.3f32, 0.1, 0.2];
    let mut r = rng(22);
    let npix = (cam.width * cam.height) as usize;
    let d_rgb: Vec<f32> = (0..npix * 3).map(|_| r.gen_range(-1.0..1.0)).collect();
    let d_feat: Vec<f32> = (0..npix * d).map(|_| r.gen_range(-1.0..1.0)).collect();
    let proj = project(&g, &cam, 2);
    let (want, want_feat) = raster_bwd(
        &proj,
        &g.features,
        d,
        &cam,
        bg.map(|x| x as f64),
        &d_rgb.iter().map(|&x| x as f64).collect::<Vec<_>>(),
        &d_feat.iter().map(|&x| x as f64).collect::<Vec<_>>(),
    );
    let buffers = GaussianBuffers::upload_with(ctx, &g, Precision::F32).unwrap();
    let mut raster = Rasterizer::new(ctx, n as u32, 1 << 16).unwrap();
    let out = FrameBuffers::new(ctx, cam.width, cam.height, d as u32, Precision::F32).unwrap();
    let grads = GradBuffers::new(ctx, n as u32, d as u32).unwrap();
    let d_rgb_buf = ctx.buffer_from("test.d_rgb", &d_rgb).unwrap();
    // A padding of NaN: the backward must never read it.
    let d_feat_buf = ctx
        .buffer_from("test.d_features", &pad_feature_rows(&d_feat, d, f32::NAN))
        .unwrap();
    // chunk None: the device's default (on CPU devices above DF_CACHE_MIN_CHANNELS, as in
    // the dense scene's 20, ∂L/∂F cached per pixel); Some(1): read from global memory, the
    // GPU path.
    // broadcast None: the device's walk (subgroup broadcasts on 8-lane CPU devices); the
    // other walk too where the device has both.
    // pixels: per invocation of the broadcast walk (None: the defaults, 16 forward and 8
    // backward).
    let mut runs = vec![
        (false, None, None, None),
        (true, None, None, None),
        (false, Some(1), None, None),
        (true, Some(1), None, None),
    ];
    if sago_engine::raster::broadcast_possible(ctx) {
        let other = Some(!sago_engine::raster::sub_broadcast(ctx));
        runs.push((false, None, other, None));
        runs.push((true, Some(1), other, None));
        runs.push((false, None, Some(true), Some(1)));
        runs.push((false, Some(1), Some(true), Some(4)));
        runs.push((true, None, Some(true), Some(16)));
    }
    for (cas, chunk, broadcast, pixels) in runs {
        raster.set_feature_chunk(chunk);
        raster.set_broadcast(broadcast).unwrap();
        raster.set_pixels_per_invocation(pixels).unwrap();
        let mut rec = Recording::new();
        raster
            .record_forward(&mut rec, &buffers, &cam, 2, bg, &out)
            .unwrap();
        grads.record_zero(&mut rec);
        raster
            .record_backward(
                &mut rec,
                &buffers,
                &cam,
                bg,
                &out,
                &d_rgb_buf,
                &d_feat_buf,
                &grads,
                cas,
            )
            .unwrap();
        let prog = ctx.build(&rec).unwrap();
        ctx.run(&prog).unwrap();
        drop((prog, rec));
        let got = grads.download(ctx).unwrap();
        let groups: [(&str, &[f32], Vec<f64>); 6] = [
            ("xy", &got.xy, want.iter().flat_map(|w| w.xy).collect()),
            (
                "conic",
                &got.conic,
                want.iter().flat_map(|w| w.conic).collect(),
            ),
            (
                "opacity",
                &got.opacity,
                want.iter().map(|w| w.opacity).collect(),
            ),
            ("rgb", &got.rgb, want.iter().flat_map(|w| w.rgb).collect()),
            (
                "xy_abs",
                &got.xy_abs,
                want.iter().flat_map(|w| w.xy_abs).collect(),
            ),
            ("features", &got.features, want_feat.clone()),
        ];
        // Every group is reported before the first failure.
        let mut failed = Vec::new();
        for (name, got, want) in groups {
            let scale = want.iter().fold(0.0f64, |m, x| m.max(x.abs()));
            let err = got
                .iter()
                .zip(&want)
                .fold(0.0f64, |m, (a, b)| m.max((*a as f64 - b).abs()));
            eprintln!(
                "cas={cas} chunk={chunk:?} broadcast={broadcast:?} pixels={pixels:?} {name}: max |Δ| {err:.3e} of scale {scale:.3e}"
            );
            assert!(scale > 0.0, "{name}: reference gradient is all zero");
            if err > GRAD_RTOL * scale {
                failed.push(format!("{name}: max error {err} vs scale {scale}"));
            }
        }
        assert!(
            failed.is_empty(),
            "cas={cas} chunk={chunk:?} broadcast={broadcast:?} pixels={pixels:?}: {failed:?}"
        );
    }
    let frame = out.download(ctx, 0).unwrap();
    let tiles_x = cam.width.div_ceil(sago_engine::raster::TILE);
    let mut end = frame.ranges.iter().map(|r| r[0]).collect::<Vec<_>>();
    for y in 0..cam.height {
        for x in 0..cam.width {
            let t = ((y / sago_engine::raster::TILE) * tiles_x + x / sago_engine::raster::TILE)
                as usize;
            end[t] = end[t].max(frame.last[(y * cam.width + x) as usize]);
        }
    }
    drop((raster, out, grads, buffers, d_rgb_buf, d_feat_buf));
    frame
        .ranges
        .iter()
        .zip(&end)
        .map(|(r, &e)| (r[1] - e) as usize)
        .sum()
}

/// Finite-difference step for the end-to-end gradient check. The quotient divides by the
/// difference of the two f32 parameter values as actually stored, so f32 rounding of the
/// step costs nothing. Larger steps move pixels across the 1/255 alpha cutoff: h = 1e-3
/// already gave a 0.5% error on a mean, h = 1e-2 7%; h = 1e-4 converges.
const E2E_FD_STEP: f32 = 1e-4;
/// Tolerance relative to max(|analytic|, |fd|, 1% of the group's largest gradient): the
/// f32 device pipeline against f64 differences. Worst measured on lavapipe 4.3e-5
/// (quaternions); 2e-4 leaves a margin of about 5.
const E2E_FD_RTOL: f64 = 2e-4;

/// Every parameter group (means, log-scales, quaternions, opacity, every SH band up to 3,
/// identity features): device forward + raster_bwd + project_bwd against central
/// differences of the f64 reference forward.
#[test]
fn gradients_match_finite_differences() {
    use sago_engine::raster::{FrameBuffers, GradBuffers, ParamGrads};
    use sago_engine::Recording;
    let ctx = context();
    let (n, d, deg) = (5usize, 2usize, 3u32);
    let mut g = scene(n, d, deg, 31);
    // Larger, fairly opaque Gaussians well inside a small image.
    for i in 0..n {
        g.means[i] = [
            (i as f32 - 2.0) * 0.15,
            0.1 * (i as f32 % 3.0) - 0.1,
            2.0 + 0.3 * i as f32,
        ];
        g.log_scales[i] = [-1.6, -1.9, -1.7];
        g.opacity_logits[i] = 0.5;
    }
    let cam = camera(24, 20);
    let bg = [0.2f32, 0.3, 0.1];
    let mut r = rng(32);
    let npix = (cam.width * cam.height) as usize;
    let w_rgb: Vec<f32> = (0..npix * 3).map(|_| r.gen_range(-1.0..1.0)).collect();
    let w_feat: Vec<f32> = (0..npix * d).map(|_| r.gen_range(-1.0..1.0)).collect();
    let loss = |g: &GaussiansHost| -> f64 {
        let proj = project(g, &cam, deg);
        let img = raster_fwd(&proj, &g.features, d, &cam, bg.map(|x| x as f64));
        img.rgb
            .iter()
            .zip(&w_rgb)
            .map(|(a, b)| a * *b as f64)
            .sum::<f64>()
            + img
                .features
                .iter()
                .zip(&w_feat)
                .map(|(a, b)| a * *b as f64)
                .sum::<f64>()
    };

    let buffers = GaussianBuffers::upload_with(&ctx, &g, Precision::F32).unwrap();
    let raster = Rasterizer::new(&ctx, n as u32, 1 << 12).unwrap();
    let out = FrameBuffers::new(&ctx, cam.width, cam.height, d as u32, Precision::F32).unwrap();
    let g2 = GradBuffers::new(&ctx, n as u32, d as u32).unwrap();
    let g3 = ParamGrads::new(&ctx, n as u32, deg).unwrap();
    let d_rgb = ctx.buffer_from("test.d_rgb", &w_rgb).unwrap();
    let d_feat = ctx
        .buffer_from("test.d_features", &pad_feature_rows(&w_feat, d, 0.0))
        .unwrap();
    let mut rec = Recording::new();
    raster
        .record_forward(&mut rec, &buffers, &cam, deg, bg, &out)
        .unwrap();
    g2.record_zero(&mut rec);
    raster
        .record_backward(
            &mut rec, &buffers, &cam, bg, &out, &d_rgb, &d_feat, &g2, false,
        )
        .unwrap();
    raster
        .record_project_backward(&mut rec, &buffers, &cam, deg, &g2, &g3)
        .unwrap();
    let prog = ctx.build(&rec).unwrap();
    ctx.run(&prog).unwrap();
    drop((prog, rec));
    let got = g3.download(&ctx).unwrap();
    let got_feat = g2.download(&ctx).unwrap().features;

    type Field = fn(&mut GaussiansHost) -> &mut [f32];
    let groups: [(&str, Field, &[f32]); 6] = [
        ("means", |g| g.means.as_flattened_mut(), &got.means),
        (
            "log_scales",
            |g| g.log_scales.as_flattened_mut(),
            &got.log_scales,
        ),
        ("quats", |g| g.quats.as_flattened_mut(), &got.quats),
        (
            "opacity_logits",
            |g| &mut g.opacity_logits[..],
            &got.opacity_logits,
        ),
        ("sh", |g| &mut g.sh[..], &got.sh),
        ("features", |g| &mut g.features[..], &got_feat),
    ];
    for (name, field, analytic) in groups {
        let count = field(&mut g.clone()).len();
        let mut fds = vec![];
        for j in 0..count {
            let mut plus = g.clone();
            field(&mut plus)[j] += E2E_FD_STEP;
            let mut minus = g.clone();
            field(&mut minus)[j] -= E2E_FD_STEP;
            let h = (field(&mut plus)[j] as f64 - field(&mut minus)[j] as f64) / 2.0;
            fds.push((loss(&plus) - loss(&minus)) / (2.0 * h));
        }
        let scale = fds.iter().fold(0.0f64, |m, x| m.max(x.abs()));
        assert!(
            scale > 0.0,
            "{name}: the loss does not depend on this group"
        );
        let mut worst = 0.0f64;
        for j in 0..count {
            let (a, f) = (analytic[j] as f64, fds[j]);
            let rel = (a - f).abs() / a.abs().max(f.abs()).max(0.01 * scale);
            worst = worst.max(rel);
            assert!(
                rel <= E2E_FD_RTOL,
                "{name}[{j}]: analytic {a} vs finite difference {f}"
            );
        }
        eprintln!("{name}: {count} parameters, worst relative error {worst:.2e}");
    }
    drop((raster, out, g2, g3, buffers, d_rgb, d_feat));
    finish(ctx);
}

/// Identity maps against the reference, computed from the same rendered features.
#[test]
fn identity_maps_match_reference() {
    use sago_engine::raster::{record_render_ids, FrameBuffers, BACKGROUND_ID};
    use sago_engine::reference::render_ids::render_ids;
    use sago_engine::{MemoryLocation, Recording};
    let ctx = context();
    let (d, codes) = (8usize, 11usize);
    let mut r = rng(41);
    let g = scene(150, d, 0, 42);
    let codebook: Vec<f32> = (0..codes * d).map(|_| r.gen_range(-0.8..0.8)).collect();
    for (w, h) in [(1, 1), (15, 17), (96, 64)] {
        let cam = camera(w, h);
        let buffers = GaussianBuffers::upload_with(&ctx, &g, Precision::F32).unwrap();
        let raster = Rasterizer::new(&ctx, g.len() as u32, 1 << 16).unwrap();
        let out = FrameBuffers::new(&ctx, w, h, d as u32, Precision::F32).unwrap();
        let cb = ctx.buffer_from("test.codebook", &codebook).unwrap();
        let ids = ctx
            .buffer("test.ids", (w * h) as u64 * 4, MemoryLocation::Device)
            .unwrap();
        let mut rec = Recording::new();
        raster
            .record_forward(&mut rec, &buffers, &cam, 0, [0.0; 3], &out)
            .unwrap();
        record_render_ids(&mut rec, &out, &cb, codes as u32, &ids).unwrap();
        let prog = ctx.build(&rec).unwrap();
        ctx.run(&prog).unwrap();
        drop((prog, rec));
        let frame = out.download(&ctx, 0).unwrap();
        let got: Vec<u32> = ctx.download_vec(&ids, (w * h) as usize).unwrap();
        let want = render_ids(&frame.features, &frame.t, &codebook, d);
        let (mut fg, mut zero_bg) = (0, 0);
        for (p, (&gid, &(wid, best, second))) in got.iter().zip(&want).enumerate() {
            let near_tie = second - best <= 1e-5 * best.max(1e-6);
            assert!(
                gid == wid || near_tie,
                "{w}x{h} pixel {p}: id {gid}, reference {wid}"
            );
            fg += (wid != BACKGROUND_ID) as usize;
            // Opaque, yet nearer the zero feature than every code: the background code.
            zero_bg += (wid == BACKGROUND_ID && 1.0 - frame.t[p] >= 0.5) as usize;
        }
        if w * h > 1000 {
            assert!(
                fg > 0 && fg < got.len(),
                "{w}x{h}: want both background and objects, got {fg} foreground"
            );
            assert!(
                zero_bg > 0,
                "{w}x{h}: no opaque pixel took the zero (background) code"
            );
        }
        drop((raster, out, buffers, cb, ids));
    }
    finish(ctx);
}

/// f16 feature storage and accumulation against the f32 path on the same scene: forward
/// features and backward feature gradients. Skipped where the device lacks f16.
#[test]
fn f16_features_stay_close_to_f32() {
    use sago_engine::raster::{FrameBuffers, GradBuffers};
    use sago_engine::Recording;
    let ctx = context();
    if Precision::for_device(&ctx) != Precision::F16 {
        eprintln!("device has no shaderFloat16 / 16-bit storage; f16 path not exercised");
        return finish(ctx);
    }
    let cam = camera(128, 128);
    for d in [16usize, 122] {
        let g = scene(1000, d, 1, 50 + d as u64);
        let mut r = rng(51);
        let npix = (cam.width * cam.height) as usize;
        let d_feat: Vec<f32> = (0..npix * d).map(|_| r.gen_range(-1.0..1.0)).collect();
        let d_rgb = vec![0.0f32; npix * 3];
        let dr = ctx.buffer_from("test.d_rgb", &d_rgb).unwrap();
        let df = ctx
            .buffer_from("test.d_features", &pad_feature_rows(&d_feat, d, 0.0))
            .unwrap();
        let mut results = vec![];
        for precision in [Precision::F32, Precision::F16] {
            let buffers = GaussianBuffers::upload_with(&ctx, &g, precision).unwrap();
            let raster = Rasterizer::new(&ctx, g.len() as u32, 1 << 17).unwrap();
            let out = FrameBuffers::new(&ctx, cam.width, cam.height, d as u32, precision).unwrap();
            let grads = GradBuffers::new(&ctx, g.len() as u32, d as u32).unwrap();
            let mut rec = Recording::new();
            raster
                .record_forward(&mut rec, &buffers, &cam, 1, [0.0; 3], &out)
                .unwrap();
            grads.record_zero(&mut rec);
            raster
                .record_backward(
                    &mut rec, &buffers, &cam, [0.0; 3], &out, &dr, &df, &grads, false,
                )
                .unwrap();
            let prog = ctx.build(&rec).unwrap();
            ctx.run(&prog).unwrap();
            drop((prog, rec));
            results.push((
                out.download(&ctx, 0).unwrap().features,
                grads.download(&ctx).unwrap().features,
            ));
            drop((raster, out, grads, buffers));
        }
        let fwd = results[0]
            .0
            .iter()
            .zip(&results[1].0)
            .fold(0.0f32, |m, (a, b)| m.max((a - b).abs()));
        let scale = results[0].1.iter().fold(0.0f32, |m, x| m.max(x.abs()));
        let bwd = results[0]
            .1
            .iter()
            .zip(&results[1].1)
            .fold(0.0f32, |m, (a, b)| m.max((a - b).abs()));
        eprintln!(
            "D={d}: f16 forward max |Δ| {fwd:.3e}; backward max |Δ| {bwd:.3e} of scale {scale:.3e}"
        );
        assert!(
            fwd <= F16_FEATURE_ATOL,
            "D={d}: f16 features differ from f32 by {fwd}"
        );
        assert!(
            bwd <= F16_GRAD_RTOL * scale,
            "D={d}: f16 feature gradients differ by {bwd} of {scale}"
        );
        drop((dr, df));
    }
    finish(ctx);
}

/// The real gsplat test scene (a crop of Mip-NeRF 360 "garden", 648×420), completed as
/// gsplat's tests do (crop to [-2, 2]³, scales U[1e-4, 0.02], random unit quaternions,
/// random opacities, fixed seed): the device render equals the f64 reference.
#[test]
fn gsplat_garden_scene_matches_reference() {
    let path = sago_tests::garden_path();
    if !path.exists() {
        eprintln!("skipping: {} is absent", path.display());
        return;
    }
    let (g, cam, total) = sago_tests::garden_scene(&path).unwrap();
    eprintln!(
        "garden: {} of {total} Gaussians inside [-2, 2]^3, {}x{}",
        g.len(),
        cam.width,
        cam.height
    );
    let ctx = context();
    let diff = compare(&ctx, &g, &cam, 0);
    eprintln!(
        "garden: max |Δrgb| {:.2e}, |Δfeat| {:.2e}, |ΔT| {:.2e}, band {}/{}, last differs at {}",
        diff.max_rgb, diff.max_feat, diff.max_t, diff.band, diff.pixels, diff.last_mismatch
    );
    assert!(
        diff.max_rgb <= GARDEN_ATOL,
        "colour differs by {}",
        diff.max_rgb
    );
    assert!(
        diff.max_feat <= GARDEN_ATOL,
        "features differ by {}",
        diff.max_feat
    );
    assert!(
        diff.max_t <= GARDEN_T_ATOL,
        "transmittance differs by {}",
        diff.max_t
    );
    assert!(diff.band as f64 <= MAX_BAND_SHARE * diff.pixels as f64);
    assert!(
        diff.last_mismatch as f64 <= MAX_LAST_MISMATCH_SHARE * (diff.pixels - diff.band) as f64
    );
    finish(ctx);
}
