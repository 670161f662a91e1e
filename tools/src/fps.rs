//! Rendering speed of a fitted scene: RGB + identity features + identity maps for every
//! view, timed on the device with timestamp queries (the GPU time of every dispatch of a
//! frame, uploads excluded), as frames per second.

use sago_engine::raster::{
    record_render_ids, Camera, FrameBuffers, GaussianBuffers, GaussiansHost, Rasterizer,
};
use sago_engine::{Context, MemoryLocation, Recording};

/// Frames per second over all `cams` (each rendered once to size the lists and warm up,
/// then timed), with the total GPU seconds.
pub fn measure_fps(
    ctx: &Context,
    g: &GaussiansHost,
    cams: &[Camera],
    codebook: Option<(u32, &[f32])>,
) -> Result<(f64, f64), String> {
    let e = |e: sago_engine::Error| e.to_string();
    if cams.is_empty() {
        return Err("no cameras to time".into());
    }
    let buffers = GaussianBuffers::upload(ctx, g).map_err(e)?;
    let mut raster = Rasterizer::new(
        ctx,
        g.len() as u32,
        (g.len() as u32).saturating_mul(4).max(1 << 16),
    )
    .map_err(e)?;
    let cb = match codebook {
        Some((codes, v)) if codes > 0 && g.channels > 0 => {
            Some((codes, ctx.buffer_from("fps.codebook", v).map_err(e)?))
        }
        _ => None,
    };
    let mut gpu_s = 0.0;
    for cam in cams {
        // Grows the intersection lists for this view if needed.
        raster
            .render(&buffers, cam, g.sh_degree, [0.0; 3])
            .map_err(e)?;
        let out = FrameBuffers::new(
            ctx,
            cam.width,
            cam.height,
            g.channels as u32,
            buffers.precision,
        )
        .map_err(e)?;
        let ids = ctx
            .buffer(
                "fps.ids",
                cam.width as u64 * cam.height as u64 * 4,
                MemoryLocation::Device,
            )
            .map_err(e)?;
        let mut rec = Recording::new();
        raster
            .record_forward(&mut rec, &buffers, cam, g.sh_degree, [0.0; 3], &out)
            .map_err(e)?;
        if let Some((codes, b)) = &cb {
            record_render_ids(&mut rec, &out, b, *codes, &ids).map_err(e)?;
        }
        let prog = ctx.build(&rec).map_err(e)?;
        ctx.run(&prog).map_err(e)?;
        if prog.last_timings().is_empty() && !ctx.info().timestamps {
            return Err(format!(
                "device {} has no timestamp queries",
                ctx.info().name
            ));
        }
        gpu_s += prog.last_gpu_ns() * 1e-9;
    }
    if gpu_s <= 0.0 {
        return Err("no GPU time was recorded".into());
    }
    Ok((cams.len() as f64 / gpu_s, gpu_s))
}
