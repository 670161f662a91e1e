//! sago-render: renders a standard 3DGS `.ply` (any trainer's INRIA layout, plus optional
//! `f_id_*` identity features) from the cameras of a `transforms.json` or a `.sago` scene:
//! `rgb_NNNN.png` per camera in file order, and with features `feat_NNNN.png` (the first
//! three principal components of the Gaussians' features) and, given a codebook,
//! `id_NNNN.png` (nearest code per pixel, in the fixed identity palette).

use std::path::PathBuf;
use std::process::ExitCode;
use std::time::Instant;

use clap::Parser;
use sago_engine::raster::{
    record_render_ids, Camera, FrameBuffers, GaussianBuffers, GaussiansHost, Rasterizer,
    BACKGROUND_ID,
};
use sago_engine::{Context, MemoryLocation, Recording};

#[derive(Parser)]
#[command(name = "sago-render", about = "Render a 3DGS .ply from given cameras")]
#[command(
    after_help = "Examples:\n  sago-render --ply point_cloud.ply --cameras transforms.json --out renders\n  \
                        sago-render --ply run/point_cloud.ply --cameras scene.sago --out ids --codebook run/codebook.npy"
)]
struct Cli {
    /// The point cloud (INRIA 3DGS layout, optional f_id_* features).
    #[arg(long)]
    ply: PathBuf,
    /// transforms.json (NeRF / instant-ngp convention) or a .sago scene container.
    #[arg(long)]
    cameras: PathBuf,
    /// Output folder (created).
    #[arg(long)]
    out: PathBuf,
    /// Codebook [C, D] (float32 .npy) for identity maps.
    #[arg(long)]
    codebook: Option<PathBuf>,
    /// SH degree to evaluate (default: all the file has).
    #[arg(long)]
    sh_degree: Option<u32>,
    /// Downscale so the longer image side is at most this many pixels.
    #[arg(long)]
    max_size: Option<u32>,
    /// Background colour, r,g,b in [0, 1].
    #[arg(long, default_value = "0,0,0", value_parser = parse_rgb)]
    background: [f32; 3],
    /// Print a JSON summary instead of progress.
    #[arg(long)]
    json: bool,
}

fn parse_rgb(s: &str) -> Result<[f32; 3], String> {
    let v: Vec<f32> = s
        .split(',')
        .map(|x| {
            x.trim()
                .parse::<f32>()
                .map_err(|_| format!("`{x}` is not a number"))
        })
        .collect::<Result<_, _>>()?;
    match v.as_slice() {
        [r, g, b] if v.iter().all(|c| (0.0..=1.0).contains(c)) => Ok([*r, *g, *b]),
        _ => Err(format!("expected r,g,b with each in [0, 1], got `{s}`")),
    }
}

fn main() -> ExitCode {
    let cli = Cli::parse();
    match run(&cli) {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("sago-render: {e}");
            ExitCode::FAILURE
        }
    }
}

/// The first three principal directions of the Gaussians' features (power iteration with
/// deflation on the D×D covariance), with the range of the projections for colouring.
// Index loops over a D×D matrix and its columns read more clearly than iterator chains.
#[allow(clippy::needless_range_loop)]
fn feature_pca(g: &GaussiansHost) -> (Vec<[f64; 3]>, [f64; 3], [f64; 3], Vec<f64>) {
    let d = g.channels;
    let n = g.len().max(1);
    let mut mean = vec![0.0; d];
    for f in g.features.chunks_exact(d) {
        for (m, x) in mean.iter_mut().zip(f) {
            *m += *x as f64 / n as f64;
        }
    }
    let mut cov = vec![0.0; d * d];
    for f in g.features.chunks_exact(d) {
        for i in 0..d {
            for j in 0..d {
                cov[i * d + j] += (f[i] as f64 - mean[i]) * (f[j] as f64 - mean[j]) / n as f64;
            }
        }
    }
    let mut axes = vec![[0.0; 3]; d];
    for c in 0..3.min(d) {
        let mut v: Vec<f64> = (0..d).map(|i| 1.0 + (i * 7 + c * 3) as f64 % 5.0).collect();
        let mut lambda = 0.0;
        for _ in 0..200 {
            let mut w = vec![0.0; d];
            for i in 0..d {
                w[i] = (0..d).map(|j| cov[i * d + j] * v[j]).sum();
            }
            let norm = w.iter().map(|x| x * x).sum::<f64>().sqrt();
            if norm < 1e-30 {
                break;
            }
            lambda = norm;
            v = w.into_iter().map(|x| x / norm).collect();
        }
        for i in 0..d {
            axes[i][c] = v[i];
            for j in 0..d {
                cov[i * d + j] -= lambda * v[i] * v[j];
            }
        }
    }
    let (mut lo, mut hi) = ([f64::INFINITY; 3], [f64::NEG_INFINITY; 3]);
    for f in g.features.chunks_exact(d) {
        for c in 0..3 {
            let p: f64 = (0..d).map(|i| (f[i] as f64 - mean[i]) * axes[i][c]).sum();
            lo[c] = lo[c].min(p);
            hi[c] = hi[c].max(p);
        }
    }
    (axes, lo, hi, mean)
}

fn run(cli: &Cli) -> Result<(), String> {
    let t0 = Instant::now();
    let g = sago_tools::ply::read_ply(&cli.ply).map_err(|e| e.to_string())?;
    let cams: Vec<Camera> = sago_tools::cameras::load_cameras(&cli.cameras)?
        .into_iter()
        .map(|c| sago_tools::cameras::scaled(c, cli.max_size))
        .collect();
    let codebook = match &cli.codebook {
        None => None,
        Some(p) => {
            let (shape, v) = sago_tools::npy::read_f32(p)?;
            if shape.len() != 2 || shape[1] != g.channels || shape[0] == 0 {
                return Err(format!(
                    "{}: codebook must have shape [C, {}] (the PLY's f_id count), got {shape:?}",
                    p.display(),
                    g.channels
                ));
            }
            Some((shape[0] as u32, v))
        }
    };
    std::fs::create_dir_all(&cli.out).map_err(|e| format!("{}: {e}", cli.out.display()))?;
    let ctx = Context::new().map_err(|e| e.to_string())?;
    let sh_degree = cli.sh_degree.unwrap_or(g.sh_degree).min(g.sh_degree);
    let buffers =
        GaussianBuffers::upload(&ctx, &g).map_err(|e| format!("{}: {e}", cli.ply.display()))?;
    let mut raster = Rasterizer::new(
        &ctx,
        g.len() as u32,
        (g.len() as u32).saturating_mul(4).max(1 << 16),
    )
    .map_err(|e| e.to_string())?;
    let cb_buf = match &codebook {
        Some((_, v)) => Some(
            ctx.buffer_from("render.codebook", v)
                .map_err(|e| e.to_string())?,
        ),
        None => None,
    };
    let pca = (g.channels > 0).then(|| feature_pca(&g));
    let bar = if cli.json {
        indicatif::ProgressBar::hidden()
    } else {
        indicatif::ProgressBar::new(cams.len() as u64)
    };
    let mut outputs = vec![];
    for (i, cam) in cams.iter().enumerate() {
        bar.set_message(format!("camera {i}"));
        let out = FrameBuffers::new(
            &ctx,
            cam.width,
            cam.height,
            g.channels as u32,
            buffers.precision,
        )
        .map_err(|e| e.to_string())?;
        let n = raster
            .render_into(&buffers, cam, sh_degree, cli.background, &out)
            .map_err(|e| format!("camera {i}: {e}"))?;
        let frame = out.download(&ctx, n).map_err(|e| e.to_string())?;
        let px = (cam.width * cam.height) as usize;
        let rgb: Vec<u8> = frame
            .rgb
            .iter()
            .map(|v| (v.clamp(0.0, 1.0) * 255.0).round() as u8)
            .collect();
        let name = cli.out.join(format!("rgb_{i:04}.png"));
        sago_datasets::image_io::write_png(&name, cam.width, cam.height, 3, &rgb)
            .map_err(|e| e.to_string())?;
        outputs.push(name);
        if let Some((axes, lo, hi, mean)) = &pca {
            let d = g.channels;
            let mut img = vec![0u8; px * 3];
            for p in 0..px {
                let alpha = 1.0 - frame.t[p] as f64;
                let f = &frame.features[p * d..(p + 1) * d];
                for c in 0..3 {
                    // Rendered features are alpha-weighted sums: compare with alpha · mean.
                    let proj: f64 = (0..d)
                        .map(|k| (f[k] as f64 - alpha * mean[k]) * axes[k][c])
                        .sum();
                    let span = (hi[c] - lo[c]).max(1e-12);
                    img[3 * p + c] =
                        (((proj - alpha * lo[c]) / span).clamp(0.0, 1.0) * 255.0) as u8;
                }
            }
            let name = cli.out.join(format!("feat_{i:04}.png"));
            sago_datasets::image_io::write_png(&name, cam.width, cam.height, 3, &img)
                .map_err(|e| e.to_string())?;
            outputs.push(name);
        }
        if let (Some((codes, _)), Some(cb)) = (&codebook, &cb_buf) {
            let ids = ids_for(&ctx, &out, cb, *codes)?;
            let img: Vec<u8> = ids.iter().flat_map(|&id| sago_tools::palette(id)).collect();
            let name = cli.out.join(format!("id_{i:04}.png"));
            sago_datasets::image_io::write_png(&name, cam.width, cam.height, 3, &img)
                .map_err(|e| e.to_string())?;
            outputs.push(name);
        }
        bar.inc(1);
    }
    bar.finish_and_clear();
    drop((raster, buffers, cb_buf));
    ctx.close().map_err(|e| e.to_string())?;
    let summary = serde_json::json!({
        "ply": cli.ply.display().to_string(),
        "gaussians": g.len(),
        "channels": g.channels,
        "sh_degree": sh_degree,
        "cameras": cams.len(),
        "outputs": outputs.iter().map(|p| p.display().to_string()).collect::<Vec<_>>(),
        "seconds": t0.elapsed().as_secs_f64(),
    });
    if cli.json {
        println!("{summary}");
    } else {
        println!(
            "rendered {} camera(s) of {} Gaussians into {} ({} files, {:.1} s)",
            cams.len(),
            g.len(),
            cli.out.display(),
            outputs.len(),
            t0.elapsed().as_secs_f64()
        );
    }
    Ok(())
}

/// Identity map of the frame in `out`: nearest code per pixel, or BACKGROUND_ID.
fn ids_for(
    ctx: &Context,
    out: &FrameBuffers,
    codebook: &sago_engine::Buffer,
    codes: u32,
) -> Result<Vec<u32>, String> {
    let e = |e: sago_engine::Error| e.to_string();
    let px = (out.width * out.height) as usize;
    let ids = ctx
        .buffer("render.ids", px as u64 * 4, MemoryLocation::Device)
        .map_err(e)?;
    let mut rec = Recording::new();
    record_render_ids(&mut rec, out, codebook, codes, &ids).map_err(e)?;
    let prog = ctx.build(&rec).map_err(e)?;
    ctx.run(&prog).map_err(e)?;
    drop((prog, rec));
    let v: Vec<u32> = ctx.download_vec(&ids, px).map_err(e)?;
    debug_assert!(v.iter().all(|&x| x == BACKGROUND_ID || x < codes));
    Ok(v)
}
