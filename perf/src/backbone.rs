//! `sago-bench backbone`: frozen backbone views per second (`sago-gold features`' forward:
//! upload of the view, the backbone program, read-back of the features) with the device
//! time per kernel. It runs the fetched weights (fetched now when missing) or a given file,
//! on one generated 128×128 view, so the numbers are those of the real network.

use std::time::Instant;

use sago_engine::Context;
use sago_tools::backbone::features::{Extractor, FeatureSpec};
use serde_json::json;

type Res<T> = Result<T, Box<dyn std::error::Error>>;

#[allow(clippy::too_many_arguments)]
pub fn run(
    name: &str,
    layer: usize,
    image_size: usize,
    weights: Option<&std::path::Path>,
    views: u32,
    labels: bool,
    as_json: bool,
) -> Res<()> {
    let spec = FeatureSpec::new(name, layer, image_size, weights, &mut |l| eprintln!("{l}"))?;
    let s = 128u32;
    let scene = sago_datasets::synth::generate_scene(
        11,
        &sago_datasets::synth::SynthConfig {
            views: 1,
            width: s,
            height: s,
            supersample: 1,
            points: 100,
            ..Default::default()
        },
    );
    let ctx = Context::new()?;
    let device = ctx.info().name.clone();
    let t0 = Instant::now();
    let mut ex = Extractor::new(&ctx, &spec)?;
    let upload_s = t0.elapsed().as_secs_f64();
    // The first view records the program; it is timed apart from the others.
    let t1 = Instant::now();
    ex.view(&ctx, &scene.images, s, s)?;
    let first_s = t1.elapsed().as_secs_f64();
    let before = ctx.perf();
    let mut times = vec![];
    for _ in 0..views.max(1) {
        let t = Instant::now();
        ex.view(&ctx, &scene.images, s, s)?;
        times.push(t.elapsed().as_secs_f64());
    }
    let perf = ctx.perf().since(&before);
    let (grid, channels) = (ex.grid(), ex.channels());
    drop(ex);
    ctx.close()?;
    let n = times.len() as f64;
    let total: f64 = times.iter().sum();
    let vps = n / total.max(1e-9);
    let device_ms = perf
        .kernels
        .values()
        .map(|c| c.total_ns)
        .fold(0.0, |a, b| a + b)
        / 1e6
        / n;
    let grouped = perf.grouped(|l| l.split(' ').next().unwrap_or(l).to_string());
    if as_json {
        println!(
            "{}",
            json!({"backbone": spec.id, "device": device, "view": [s, s],
                "features": [grid, grid, channels], "views": times.len(),
                "seconds_per_view": times, "views_per_second": vps,
                "device_ms_per_view": device_ms, "upload_s": upload_s,
                "first_view_s": first_s, "kernels": grouped.json()})
        );
    } else {
        println!(
            "backbone `{}` ({s}×{s} views → {grid}×{grid}×{channels}) on {device}: {} view(s) in {total:.2} s = {vps:.3} views/s; device time {device_ms:.1} ms per view; upload {upload_s:.1} s, first view (recording) {first_s:.2} s",
            spec.id,
            times.len()
        );
        print!("{}", grouped.table());
        if labels {
            print!("{}", perf.table());
        }
    }
    Ok(())
}
