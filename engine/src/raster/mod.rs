//! The Gaussian rasterizer, forward pass: `project` → scan of tile counts → `bin` → radix
//! sort of (tile | depth) keys → `tile_ranges` → `raster_fwd`, all on the device. Counts
//! produced on the device stay there (indirect dispatch); the host reads back only the
//! overflow flag and the intersection total, to grow the buffers and redo a frame.

use crate::error::{Error, Result};
use crate::kernels::{
    BIN, DISPATCH_ARGS, PROJECT, PROJECT_BWD, RASTER_BWD, RASTER_BWD_CAS, RASTER_BWD_CAS_F16,
    RASTER_BWD_CAS_F16_PAIRS, RASTER_BWD_CAS_PAIRS, RASTER_BWD_F16, RASTER_BWD_F16_PAIRS,
    RASTER_BWD_PAIRS, RASTER_FWD, RASTER_FWD_F16, RENDER_IDS, RENDER_IDS_F16, TILE_RANGES,
};
use crate::ops::scan::{ArgsEntry, DispatchArgsPush, NO_OUTPUT};
use crate::ops::sort::{RadixSort, SortBuffers};
use crate::ops::{Count, Scan};
use crate::recording::{grid, Dispatch, ReadBack, Recording};
use crate::vk::{Buffer, Context, MemoryLocation};

/// Tile edge in pixels (`TILE` in kernels/shared/gaussian.glsl).
pub const TILE: u32 = 16;
/// Most identity channels per Gaussian.
pub const MAX_CHANNELS: usize = 128;
/// Most SH degree.
pub const MAX_SH_DEGREE: u32 = 3;

crate::push_constants! {
    /// Mirror of `Push` in kernels/project.comp.
    pub struct ProjectPush {
        pub view0: [f32; 4],
        pub view1: [f32; 4],
        pub view2: [f32; 4],
        pub intrinsics: [f32; 4],
        pub width: u32,
        pub height: u32,
        pub num_gaussians: u32,
        pub sh_degree: u32,
        pub sh_coeffs: u32,
        pub tiles_x: u32,
        pub tiles_y: u32,
        pub near_plane: f32,
    }
}

crate::push_constants! {
    /// Mirror of `Push` in kernels/bin.comp.
    pub struct BinPush {
        pub num_gaussians: u32,
        pub tiles_x: u32,
        pub capacity: u32,
        pub overflow_index: u32,
    }
}

crate::push_constants! {
    /// Mirror of `Push` in kernels/tile_ranges.comp.
    pub struct TileRangesPush {
        pub capacity: u32,
        pub count_index: u32,
    }
}

crate::push_constants! {
    /// Mirror of `Push` in kernels/raster_fwd.comp.
    pub struct RasterPush {
        pub background: [f32; 4],
        pub width: u32,
        pub height: u32,
        pub tiles_x: u32,
        pub channels: u32,
    }
}

/// A pinhole camera: world-to-camera `viewmat` (row-major, OpenCV axes), intrinsics in
/// pixels with pixel centres at (j + 0.5, i + 0.5).
#[derive(Clone, Debug, PartialEq)]
pub struct Camera {
    pub width: u32,
    pub height: u32,
    pub fx: f32,
    pub fy: f32,
    pub cx: f32,
    pub cy: f32,
    pub viewmat: [[f32; 4]; 4],
    pub near: f32,
}

impl Camera {
    pub fn tiles_x(&self) -> u32 {
        self.width.div_ceil(TILE)
    }
    pub fn tiles_y(&self) -> u32 {
        self.height.div_ceil(TILE)
    }
    pub fn num_tiles(&self) -> u32 {
        self.tiles_x() * self.tiles_y()
    }

    pub fn validate(&self) -> Result<()> {
        let bad = |m: String| Err(Error::Invalid(format!("camera: {m}")));
        if self.width == 0 || self.height == 0 || self.width > 16384 || self.height > 16384 {
            return bad(format!(
                "width and height must be in 1..=16384, got {}x{}",
                self.width, self.height
            ));
        }
        for (name, v) in [("fx", self.fx), ("fy", self.fy)] {
            if !(v.is_finite() && v > 0.0) {
                return bad(format!("{name} must be finite and positive, got {v}"));
            }
        }
        for (name, v) in [("cx", self.cx), ("cy", self.cy), ("near", self.near)] {
            if !v.is_finite() {
                return bad(format!("{name} must be finite, got {v}"));
            }
        }
        if self.viewmat.iter().flatten().any(|v| !v.is_finite()) {
            return bad("viewmat has non-finite entries".into());
        }
        Ok(())
    }
}

/// `raster_bwd` caches a pixel's ∂L/∂F (on CPU devices) only above this many channels.
pub const DF_CACHE_MIN_CHANNELS: u32 = 16;

/// The rasterizer's tuning variables, read when a [`Rasterizer`] is made; `None`: unset,
/// the device's default.
#[derive(Clone, Debug, Default, PartialEq, Eq)]
pub struct RasterTuning {
    /// `SAGO_RASTER_BROADCAST=0|1`: the broadcast walk off or on (on only where
    /// [`broadcast_possible`]).
    pub broadcast: Option<bool>,
    /// `SAGO_RASTER_PIXELS`: pixels per invocation of the broadcast walk, one of
    /// [`PIXEL_RUNS`].
    pub pixels: Option<u32>,
    /// `SAGO_FEATURE_CHUNK`: identity channels per walk of `raster_fwd`, 1 to
    /// [`MAX_CHANNELS`].
    pub feature_chunk: Option<u32>,
}

impl RasterTuning {
    /// From the process environment.
    pub fn from_env() -> Result<Self> {
        Self::from_vars(&crate::process_env)
    }

    /// From any variable lookup (the tests give their own).
    pub fn from_vars(var: crate::VarLookup) -> Result<Self> {
        let int_in = |v: &str, ok: &dyn Fn(u32) -> bool| v.parse::<u32>().ok().filter(|&x| ok(x));
        Ok(RasterTuning {
            broadcast: crate::tuning_var(
                var,
                "SAGO_RASTER_BROADCAST",
                "0 or 1",
                &crate::flag_value,
            )?,
            pixels: crate::tuning_var(var, "SAGO_RASTER_PIXELS", "one of 1, 2, 4, 8, 16", &|v| {
                int_in(v, &|p| PIXEL_RUNS.contains(&p))
            })?,
            feature_chunk: crate::tuning_var(
                var,
                "SAGO_FEATURE_CHUNK",
                "an integer from 1 to 128",
                &|v| int_in(v, &|c| (1..=MAX_CHANNELS as u32).contains(&c)),
            )?,
        })
    }
}

/// Identity channels `raster_fwd` accumulates per walk of a tile's list by default. CPU
/// devices keep all channels of a pixel at once (one walk; registers are stack there);
/// GPUs walk in chunks of 16 so that the accumulators stay in registers.
/// `SAGO_FEATURE_CHUNK` overrides ([`Rasterizer::chunk`]).
pub fn feature_chunk(ctx: &Context, channels: u32) -> u32 {
    if ctx.info().is_cpu() {
        channels.clamp(1, MAX_CHANNELS as u32)
    } else {
        16
    }
}

/// Whether the device can take the raster kernels' broadcast walk, which hands Gaussians
/// and sums between exactly 8 lanes (the sums by subgroup shuffles).
pub fn broadcast_possible(ctx: &Context) -> bool {
    let i = ctx.info();
    i.subgroup_size == 8
        && i.min_subgroup_size == 8
        && i.max_subgroup_size == 8
        && i.subgroup_shuffle
}

/// Whether `raster_fwd` and `raster_bwd` hand each batch's Gaussians to the pixels through
/// subgroup broadcasts, 8 at a time, by default: on CPU devices with subgroups of exactly 8
/// lanes (llvmpipe on AVX2), where a read from shared memory at a loop-dependent index, and
/// every atomic, is a loop over the lanes; GPUs read shared memory at one address per
/// subgroup at full speed. `SAGO_RASTER_BROADCAST=0|1` overrides (1 only where possible).
pub fn sub_broadcast(ctx: &Context) -> bool {
    broadcast_possible(ctx) && ctx.info().is_cpu()
}

/// Pixels per invocation the broadcast walk can take: runs of a tile column, so divisors
/// of the tile height.
pub const PIXEL_RUNS: [u32; 5] = [1, 2, 4, 8, 16];

/// Floats per pixel of the ∂L/∂F image the backward reads: D rounded up to even, so that
/// channel pairs lie on 8-byte boundaries (the backward loads them as one 64-bit word on
/// CPU devices). The padding channel is never read as a gradient.
pub fn feature_grad_stride(channels: u32) -> u32 {
    channels + (channels & 1)
}

/// Pixels each invocation of the broadcast walk blends by default (a vertical run of its
/// tile column): every shared-memory read loop, broadcast, vote and subgroup sum then serves
/// that many pixels. On llvmpipe (128², 20 000 Gaussians, D = 0, 16 and 122) a sweep over
/// 1-16 put the forward's best at 16 and the backward's at 8. `SAGO_RASTER_PIXELS` sets
/// both (one of [`PIXEL_RUNS`]).
pub fn pixels_per_invocation(backward: bool) -> u32 {
    if backward {
        8
    } else {
        16
    }
}

/// Gaussians on the host, structure of arrays.
#[derive(Clone, Debug, Default)]
pub struct GaussiansHost {
    pub means: Vec<[f32; 3]>,
    pub log_scales: Vec<[f32; 3]>,
    /// (w, x, y, z); need not be normalised.
    pub quats: Vec<[f32; 4]>,
    pub opacity_logits: Vec<f32>,
    pub sh_degree: u32,
    /// [N][(degree + 1)²][3]
    pub sh: Vec<f32>,
    pub channels: usize,
    /// [N][channels]
    pub features: Vec<f32>,
}

impl GaussiansHost {
    pub fn len(&self) -> usize {
        self.means.len()
    }
    pub fn is_empty(&self) -> bool {
        self.means.is_empty()
    }
    pub fn sh_coeffs(&self) -> usize {
        ((self.sh_degree + 1) * (self.sh_degree + 1)) as usize
    }

    /// Checks that every array has the shape the count implies.
    pub fn validate(&self) -> Result<()> {
        let n = self.len();
        let check = |name: &str, got: usize, want: usize, shape: &str| {
            if got == want {
                Ok(())
            } else {
                Err(Error::Invalid(format!(
                    "gaussians: {name} must have shape {shape} = {want} values, got {got}"
                )))
            }
        };
        check(
            "log_scales",
            self.log_scales.len(),
            n,
            &format!("[{n}, 3] ([N, 3])"),
        )?;
        check("quats", self.quats.len(), n, &format!("[{n}, 4]"))?;
        check(
            "opacity_logits",
            self.opacity_logits.len(),
            n,
            &format!("[{n}]"),
        )?;
        if self.sh_degree > MAX_SH_DEGREE {
            return Err(Error::Invalid(format!(
                "gaussians: sh_degree must be ≤ {MAX_SH_DEGREE}, got {}",
                self.sh_degree
            )));
        }
        let k = self.sh_coeffs();
        check("sh", self.sh.len(), n * k * 3, &format!("[{n}, {k}, 3]"))?;
        if self.channels > MAX_CHANNELS {
            return Err(Error::Invalid(format!(
                "gaussians: at most {MAX_CHANNELS} feature channels, got {}",
                self.channels
            )));
        }
        check(
            "features",
            self.features.len(),
            n * self.channels,
            &format!("[{n}, {}]", self.channels),
        )?;
        if n > u32::MAX as usize / 64 {
            return Err(Error::Invalid(format!("gaussians: {n} is too many")));
        }
        Ok(())
    }
}

/// Storage and accumulation type of identity features on the device.
#[derive(Clone, Copy, Debug, PartialEq, Eq, serde::Serialize)]
pub enum Precision {
    F16,
    F32,
}

impl Precision {
    /// f16 where the device has shaderFloat16 and 16-bit storage, f32 otherwise.
    pub fn for_device(ctx: &Context) -> Self {
        let i = ctx.info();
        if i.shader_float16 && i.storage_16bit {
            Precision::F16
        } else {
            Precision::F32
        }
    }

    pub fn bytes(self) -> u64 {
        match self {
            Precision::F16 => 2,
            Precision::F32 => 4,
        }
    }

    fn check(self, ctx: &Context) -> Result<()> {
        if self == Precision::F16 && Precision::for_device(ctx) != Precision::F16 {
            return Err(Error::Invalid(format!(
                "device {} lacks shaderFloat16 or 16-bit storage; use f32 features",
                ctx.info().name
            )));
        }
        Ok(())
    }
}

/// Gaussians on the device, structure of arrays (f32; features f16 or f32).
pub struct GaussianBuffers {
    pub len: u32,
    pub sh_degree: u32,
    pub channels: u32,
    pub precision: Precision,
    pub means: Buffer,
    pub log_scales: Buffer,
    pub quats: Buffer,
    pub opacity_logits: Buffer,
    pub sh: Buffer,
    pub features: Buffer,
}

impl GaussianBuffers {
    /// The same Gaussians (shared buffers) seen without identity channels: a frame
    /// recorded with them renders and differentiates colour only, the features untouched.
    pub fn without_features(&self) -> GaussianBuffers {
        GaussianBuffers {
            channels: 0,
            means: self.means.clone(),
            log_scales: self.log_scales.clone(),
            quats: self.quats.clone(),
            opacity_logits: self.opacity_logits.clone(),
            sh: self.sh.clone(),
            features: self.features.clone(),
            ..*self
        }
    }
}

fn upload_or_word(ctx: &Context, name: &str, data: &[f32]) -> Result<Buffer> {
    if data.is_empty() {
        ctx.buffer(name, 4, MemoryLocation::Device)
    } else {
        ctx.buffer_from(name, data)
    }
}

impl GaussianBuffers {
    /// Uploads with the device's feature precision ([`Precision::for_device`]).
    pub fn upload(ctx: &Context, g: &GaussiansHost) -> Result<Self> {
        Self::upload_with(ctx, g, Precision::for_device(ctx))
    }

    pub fn upload_with(ctx: &Context, g: &GaussiansHost, precision: Precision) -> Result<Self> {
        g.validate()?;
        precision.check(ctx)?;
        let flat3 = |v: &[[f32; 3]]| v.iter().flatten().copied().collect::<Vec<f32>>();
        let quats: Vec<f32> = g.quats.iter().flatten().copied().collect();
        Ok(GaussianBuffers {
            len: g.len() as u32,
            sh_degree: g.sh_degree,
            channels: g.channels as u32,
            precision,
            means: upload_or_word(ctx, "gaussians.means", &flat3(&g.means))?,
            log_scales: upload_or_word(ctx, "gaussians.log_scales", &flat3(&g.log_scales))?,
            quats: upload_or_word(ctx, "gaussians.quats", &quats)?,
            opacity_logits: upload_or_word(ctx, "gaussians.opacity_logits", &g.opacity_logits)?,
            sh: upload_or_word(ctx, "gaussians.sh", &g.sh)?,
            features: match precision {
                Precision::F32 => upload_or_word(ctx, "gaussians.features", &g.features)?,
                Precision::F16 => {
                    let h: Vec<half::f16> =
                        g.features.iter().map(|&x| half::f16::from_f32(x)).collect();
                    if h.is_empty() {
                        ctx.buffer("gaussians.features", 4, MemoryLocation::Device)?
                    } else {
                        ctx.buffer_from("gaussians.features", &h)?
                    }
                }
            },
        })
    }
}

/// A rendered frame, downloaded.
#[derive(Clone, Debug)]
pub struct Frame {
    pub width: u32,
    pub height: u32,
    pub channels: usize,
    /// [H][W][3]
    pub rgb: Vec<f32>,
    /// [H][W]
    pub t: Vec<f32>,
    /// [H][W] one past the last contributing intersection
    pub last: Vec<u32>,
    /// [H][W][D]
    pub features: Vec<f32>,
    /// [tiles] (first, one past last) intersection of each tile
    pub ranges: Vec<[u32; 2]>,
    /// Tile intersections of the frame.
    pub intersections: u32,
}

/// Per-Gaussian projection outputs and the intersection lists, sized by capacities.
pub struct Rasterizer {
    ctx: Context,
    gaussian_capacity: u32,
    isect_capacity: u32,
    xy: Buffer,
    conic: Buffer,
    rgb: Buffer,
    opacity: Buffer,
    depth: Buffer,
    radius: Buffer,
    tile_rect: Buffer,
    tile_count: Buffer,
    offsets: Buffer,
    /// [0] intersection total, [1] overflow flag
    totals: Buffer,
    keys_lo: Buffer,
    keys_hi: Buffer,
    values: Buffer,
    args_entries: Buffer,
    args: Buffer,
    scan: Scan,
    sort: RadixSort,
    feature_chunk: Option<u32>,
    broadcast: Option<bool>,
    pixels: Option<u32>,
    tuning: RasterTuning,
}

fn dev(ctx: &Context, name: &str, bytes: u64) -> Result<Buffer> {
    ctx.buffer(name, bytes.max(4), MemoryLocation::Device)
}

impl Rasterizer {
    /// Reads the rasterizer's tuning variables ([`RasterTuning`]) and refuses bad values.
    pub fn new(ctx: &Context, gaussian_capacity: u32, isect_capacity: u32) -> Result<Self> {
        let tuning = RasterTuning::from_env()?;
        let n = gaussian_capacity as u64;
        let m = isect_capacity.max(1) as u64;
        Ok(Rasterizer {
            ctx: ctx.clone(),
            gaussian_capacity,
            isect_capacity: m as u32,
            xy: dev(ctx, "raster.xy", n * 8)?,
            conic: dev(ctx, "raster.conic", n * 12)?,
            rgb: dev(ctx, "raster.rgb", n * 12)?,
            opacity: dev(ctx, "raster.opacity", n * 4)?,
            depth: dev(ctx, "raster.depth", n * 4)?,
            radius: dev(ctx, "raster.radius", n * 4)?,
            tile_rect: dev(ctx, "raster.tile_rect", n * 16)?,
            tile_count: dev(ctx, "raster.tile_count", n * 4)?,
            offsets: dev(ctx, "raster.offsets", n * 4)?,
            totals: dev(ctx, "raster.totals", 8)?,
            keys_lo: dev(ctx, "raster.keys_lo", m * 4)?,
            keys_hi: dev(ctx, "raster.keys_hi", m * 4)?,
            values: dev(ctx, "raster.values", m * 4)?,
            args_entries: dev(ctx, "raster.args_entries", 32)?,
            args: dev(ctx, "raster.args", 12)?,
            scan: Scan::new(ctx, gaussian_capacity)?,
            sort: RadixSort::new(ctx, m as u32, true)?,
            feature_chunk: None,
            broadcast: None,
            pixels: None,
            tuning,
        })
    }

    pub fn gaussian_capacity(&self) -> u32 {
        self.gaussian_capacity
    }

    pub fn isect_capacity(&self) -> u32 {
        self.isect_capacity
    }

    /// Forces the identity channels per walk of `raster_fwd` (default [`feature_chunk`]);
    /// `raster_bwd` caches a pixel's ∂L/∂F when the chunk holds all channels and there are
    /// more than [`DF_CACHE_MIN_CHANNELS`].
    pub fn set_feature_chunk(&mut self, chunk: Option<u32>) {
        self.feature_chunk = chunk.map(|c| c.clamp(1, MAX_CHANNELS as u32));
    }

    /// Forces the broadcast walk of `raster_fwd` and `raster_bwd` on or off (default
    /// [`sub_broadcast`]); on needs [`broadcast_possible`] and is refused otherwise.
    pub fn set_broadcast(&mut self, on: Option<bool>) -> Result<()> {
        if on == Some(true) && !broadcast_possible(&self.ctx) {
            return Err(Error::Invalid(format!(
                "raster broadcast walk needs subgroups of exactly 8 lanes with shuffles; {} has {}..{} lanes, shuffles {}",
                self.ctx.info().name,
                self.ctx.info().min_subgroup_size,
                self.ctx.info().max_subgroup_size,
                self.ctx.info().subgroup_shuffle
            )));
        }
        self.broadcast = on;
        Ok(())
    }

    /// Whether the broadcast walk is in effect: forced, else the variable (where
    /// possible), else the device's default.
    pub fn broadcast(&self) -> bool {
        self.broadcast
            .unwrap_or_else(|| match self.tuning.broadcast {
                Some(on) => on && broadcast_possible(&self.ctx),
                None => sub_broadcast(&self.ctx),
            })
    }

    /// Forces the pixels per invocation of the broadcast walk in both kernels (default
    /// [`pixels_per_invocation`]): one of [`PIXEL_RUNS`]; the shared-memory walk always
    /// takes 1.
    pub fn set_pixels_per_invocation(&mut self, pixels: Option<u32>) -> Result<()> {
        if let Some(p) = pixels {
            if !PIXEL_RUNS.contains(&p) {
                return Err(Error::Invalid(format!(
                    "raster pixels per invocation must be one of {PIXEL_RUNS:?}, got {p}"
                )));
            }
        }
        self.pixels = pixels;
        Ok(())
    }

    /// Pixels per invocation in effect: 1 on the shared-memory walk.
    fn pixels(&self, backward: bool) -> u32 {
        if self.broadcast() {
            self.pixels
                .or(self.tuning.pixels)
                .unwrap_or_else(|| pixels_per_invocation(backward))
        } else {
            1
        }
    }

    /// The identity channels per walk in effect: the forced chunk, else the variable's,
    /// else the device's.
    pub fn chunk(&self, channels: u32) -> u32 {
        self.feature_chunk
            .or(self.tuning.feature_chunk)
            .unwrap_or_else(|| feature_chunk(&self.ctx, channels))
    }

    /// Per-Gaussian screen radius of the last projection (0: culled), [N] u32.
    pub fn radius(&self) -> &Buffer {
        &self.radius
    }

    /// [0] the last frame's intersection total, [1] its overflow flag (u32 each).
    pub fn totals(&self) -> &Buffer {
        &self.totals
    }

    /// Records the forward pass into `rec`, writing the frame into `out`.
    pub fn record_forward(
        &self,
        rec: &mut Recording,
        g: &GaussianBuffers,
        cam: &Camera,
        sh_degree: u32,
        background: [f32; 3],
        out: &FrameBuffers,
    ) -> Result<()> {
        cam.validate()?;
        if g.len > self.gaussian_capacity {
            return Err(Error::Invalid(format!(
                "{} Gaussians exceed the rasterizer's capacity of {}",
                g.len, self.gaussian_capacity
            )));
        }
        if out.width != cam.width
            || out.height != cam.height
            || out.channels != g.channels
            || out.precision != g.precision
        {
            return Err(Error::Invalid(format!(
                "frame buffers are {}x{} with {} {:?} channels; the camera and Gaussians need {}x{} with {} {:?}",
                out.width, out.height, out.channels, out.precision, cam.width, cam.height, g.channels, g.precision
            )));
        }
        let push = self.project_push(g, cam, sh_degree);
        let groups = grid(g.len.div_ceil(64));
        rec.dispatch(
            Dispatch::new(&PROJECT)
                .groups(groups)
                .bind("means", &g.means)
                .bind("log_scales", &g.log_scales)
                .bind("quats", &g.quats)
                .bind("opacity_logits", &g.opacity_logits)
                .bind("sh", &g.sh)
                .bind("xy", &self.xy)
                .bind("conic", &self.conic)
                .bind("rgb", &self.rgb)
                .bind("opacity", &self.opacity)
                .bind("depth", &self.depth)
                .bind("radius", &self.radius)
                .bind("tile_rect", &self.tile_rect)
                .bind("tile_count", &self.tile_count)
                .push(&push)
                .items(g.len as u64),
        );
        rec.fill(&self.totals, 0);
        self.scan.record(
            rec,
            &self.tile_count.all(),
            &self.offsets.all(),
            &Count::Host(g.len),
            Some((&self.totals, 0)),
        )?;
        rec.dispatch(
            Dispatch::new(&BIN)
                .groups(groups)
                .bind("tile_rect", &self.tile_rect)
                .bind("tile_count", &self.tile_count)
                .bind("offsets", &self.offsets)
                .bind("depth", &self.depth)
                .bind("keys_lo", &self.keys_lo)
                .bind("keys_hi", &self.keys_hi)
                .bind("values", &self.values)
                .bind("flags", &self.totals)
                .push(&BinPush {
                    num_gaussians: g.len,
                    tiles_x: cam.tiles_x(),
                    capacity: self.isect_capacity,
                    overflow_index: 1,
                })
                .items(g.len as u64),
        );
        let tile_bits = 32 - (cam.num_tiles().max(1) - 1).leading_zeros();
        let count = Count::Device {
            buffer: self.totals.clone(),
            index: 0,
        };
        self.sort.record(
            rec,
            &SortBuffers {
                keys: &self.keys_lo,
                keys_hi: Some(&self.keys_hi),
                values: &self.values,
            },
            &count,
            32 + tile_bits,
        )?;
        let entry = ArgsEntry {
            count_index: 0,
            capacity: self.isect_capacity,
            divisor: TILE_RANGES.local_size[0],
            repeats: 1,
            base: 0,
            max_groups: u32::MAX,
            out_index: NO_OUTPUT,
            mul: 0,
        };
        rec.write(&self.args_entries, 0, bytemuck::bytes_of(&entry));
        rec.dispatch(
            Dispatch::new(&DISPATCH_ARGS)
                .groups([1, 1, 1])
                .bind("count_buf", &self.totals)
                .bind("entries", &self.args_entries)
                .bind("args", &self.args)
                .bind("counts_out", &self.args_entries)
                .push(&DispatchArgsPush { num_entries: 1 })
                .label("raster_dispatch_args"),
        );
        rec.fill(&out.ranges, 0);
        rec.dispatch(
            Dispatch::new(&TILE_RANGES)
                .indirect(self.args.all())
                .bind("count_buf", &self.totals)
                .bind("keys_hi", &self.keys_hi)
                .bind("ranges", &out.ranges)
                .push(&TileRangesPush {
                    capacity: self.isect_capacity,
                    count_index: 0,
                }),
        );
        rec.dispatch(
            Dispatch::new(match g.precision {
                Precision::F32 => &RASTER_FWD,
                Precision::F16 => &RASTER_FWD_F16,
            })
            .spec("FEAT_CHUNK", self.chunk(g.channels))
            .spec("SUB_BCAST", self.broadcast() as u32)
            .spec("PIX", self.pixels(false))
            .spec("local_size_y", TILE / self.pixels(false))
            .groups([cam.tiles_x(), cam.tiles_y(), 1])
            .bind("ranges", &out.ranges)
            .bind("values", &self.values)
            .bind("xy", &self.xy)
            .bind("conic", &self.conic)
            .bind("opacity", &self.opacity)
            .bind("rgb", &self.rgb)
            .bind("features", &g.features)
            .bind("out_rgb", &out.rgb)
            .bind("out_t", &out.t)
            .bind("out_last", &out.last)
            .bind("out_features", &out.features)
            .push(&RasterPush {
                background: [background[0], background[1], background[2], 0.0],
                width: cam.width,
                height: cam.height,
                tiles_x: cam.tiles_x(),
                channels: g.channels,
            })
            .items(cam.width as u64 * cam.height as u64),
        );
        Ok(())
    }

    /// Renders one frame into `out` and returns its intersection count. When the
    /// intersections overflow the capacity, the lists grow to fit and the frame is rendered
    /// again, so `out` always holds a complete frame.
    pub fn render_into(
        &mut self,
        g: &GaussianBuffers,
        cam: &Camera,
        sh_degree: u32,
        background: [f32; 3],
        out: &FrameBuffers,
    ) -> Result<u32> {
        loop {
            let mut rec = Recording::new();
            self.record_forward(&mut rec, g, cam, sh_degree, background, out)?;
            let totals: ReadBack = rec.read_back(&self.totals.all());
            let prog = self.ctx.build(&rec)?;
            self.ctx.run(&prog)?;
            let t: Vec<u32> = prog.read_vec(totals)?;
            if t[1] == 0 {
                return Ok(t[0]);
            }
            let want = (t[0] as u64 * 5 / 4).max(1024);
            let max = (self.ctx.info().max_storage_buffer_range / 4).min(u32::MAX as u64);
            if t[0] as u64 > max {
                return Err(Error::Invalid(format!(
                    "{} tile intersections exceed the {max} one binding can hold",
                    t[0]
                )));
            }
            drop((prog, rec));
            let (ctx, chunk) = (self.ctx.clone(), self.feature_chunk);
            *self = Rasterizer::new(&ctx, self.gaussian_capacity, want.min(max) as u32)?;
            self.feature_chunk = chunk;
        }
    }

    /// [`Rasterizer::render_into`] fresh frame buffers, downloaded.
    pub fn render(
        &mut self,
        g: &GaussianBuffers,
        cam: &Camera,
        sh_degree: u32,
        background: [f32; 3],
    ) -> Result<Frame> {
        let out = FrameBuffers::new(&self.ctx, cam.width, cam.height, g.channels, g.precision)?;
        let n = self.render_into(g, cam, sh_degree, background, &out)?;
        out.download(&self.ctx, n)
    }
}

/// Gradients of the projected (2D) Gaussians and of their features, on the device.
pub struct GradBuffers {
    pub len: u32,
    pub channels: u32,
    /// [N][2]
    pub xy: Buffer,
    /// [N][3]
    pub conic: Buffer,
    /// [N] with respect to σ(opacity logit)
    pub opacity: Buffer,
    /// [N][3]
    pub rgb: Buffer,
    /// [N][2] Σ over pixels of |∂L/∂mean2D|
    pub xy_abs: Buffer,
    /// [N][D]
    pub features: Buffer,
}

/// Downloaded [`GradBuffers`].
#[derive(Clone, Debug)]
pub struct Grads2d {
    pub xy: Vec<f32>,
    pub conic: Vec<f32>,
    pub opacity: Vec<f32>,
    pub rgb: Vec<f32>,
    pub xy_abs: Vec<f32>,
    pub features: Vec<f32>,
}

impl GradBuffers {
    pub fn new(ctx: &Context, len: u32, channels: u32) -> Result<Self> {
        let n = len as u64;
        Ok(GradBuffers {
            len,
            channels,
            xy: dev(ctx, "grad.xy", n * 8)?,
            conic: dev(ctx, "grad.conic", n * 12)?,
            opacity: dev(ctx, "grad.opacity", n * 4)?,
            rgb: dev(ctx, "grad.rgb", n * 12)?,
            xy_abs: dev(ctx, "grad.xy_abs", n * 8)?,
            features: dev(ctx, "grad.features", n * 4 * channels as u64)?,
        })
    }

    /// The same buffers seen without identity channels (see
    /// [`GaussianBuffers::without_features`]); their feature gradients are left as they are.
    pub fn without_features(&self) -> GradBuffers {
        GradBuffers {
            len: self.len,
            channels: 0,
            xy: self.xy.clone(),
            conic: self.conic.clone(),
            opacity: self.opacity.clone(),
            rgb: self.rgb.clone(),
            xy_abs: self.xy_abs.clone(),
            features: self.features.clone(),
        }
    }

    pub fn record_zero(&self, rec: &mut Recording) {
        for b in [
            &self.xy,
            &self.conic,
            &self.opacity,
            &self.rgb,
            &self.xy_abs,
            &self.features,
        ] {
            rec.fill(b, 0);
        }
    }

    pub fn download(&self, ctx: &Context) -> Result<Grads2d> {
        let n = self.len as usize;
        Ok(Grads2d {
            xy: ctx.download_vec(&self.xy, n * 2)?,
            conic: ctx.download_vec(&self.conic, n * 3)?,
            opacity: ctx.download_vec(&self.opacity, n)?,
            rgb: ctx.download_vec(&self.rgb, n * 3)?,
            xy_abs: ctx.download_vec(&self.xy_abs, n * 2)?,
            features: ctx.download_vec(&self.features, n * self.channels as usize)?,
        })
    }
}

impl Rasterizer {
    /// Records the backward pass of the frame last recorded by [`Rasterizer::record_forward`]
    /// into `out`: `d_rgb` ([H][W][3]) and `d_features` ([H][W][DS], DS =
    /// [`feature_grad_stride`]`(D)`, the padding unread) are ∂L/∂ of the rendered
    /// maps; gradients are added to `grads` (zero them first). `cas` forces the
    /// compare-and-swap path even where f32 atomic add exists.
    #[allow(clippy::too_many_arguments)]
    pub fn record_backward(
        &self,
        rec: &mut Recording,
        g: &GaussianBuffers,
        cam: &Camera,
        background: [f32; 3],
        out: &FrameBuffers,
        d_rgb: &Buffer,
        d_features: &Buffer,
        grads: &GradBuffers,
        cas: bool,
    ) -> Result<()> {
        if grads.len < g.len || grads.channels != g.channels {
            return Err(Error::Invalid(format!(
                "gradient buffers hold {} Gaussians with {} channels; need {} with {}",
                grads.len, grads.channels, g.len, g.channels
            )));
        }
        let pixels = cam.width as u64 * cam.height as u64;
        let need = pixels * feature_grad_stride(g.channels) as u64 * 4;
        if g.channels > 0 && d_features.size() < need {
            return Err(Error::Invalid(format!(
                "raster backward: `{}` holds {} bytes; {}x{} pixels of {} feature gradients (rows padded to {}) need {need}",
                d_features.name(),
                d_features.size(),
                cam.width,
                cam.height,
                g.channels,
                feature_grad_stride(g.channels)
            )));
        }
        let cas = cas || !self.ctx.info().buffer_float32_atomic_add;
        // ∂L/∂F read as channel pairs in one 64-bit load: the broadcast walk (CPU devices)
        // reads it twice per channel, pixel and group of 8 Gaussians, and llvmpipe loops over
        // the lanes once per load of either width.
        let pairs = self.broadcast() && self.ctx.info().shader_int64;
        let kernel = match (cas, g.precision, pairs) {
            (false, Precision::F32, false) => &RASTER_BWD,
            (true, Precision::F32, false) => &RASTER_BWD_CAS,
            (false, Precision::F16, false) => &RASTER_BWD_F16,
            (true, Precision::F16, false) => &RASTER_BWD_CAS_F16,
            (false, Precision::F32, true) => &RASTER_BWD_PAIRS,
            (true, Precision::F32, true) => &RASTER_BWD_CAS_PAIRS,
            (false, Precision::F16, true) => &RASTER_BWD_F16_PAIRS,
            (true, Precision::F16, true) => &RASTER_BWD_CAS_F16_PAIRS,
        };
        // Where the forward keeps all of a pixel's channels at once (CPU devices), the
        // backward caches the pixel's ∂L/∂F the same way, above 16 channels: on llvmpipe
        // the cache halved the backward at D = 122 (128², 20 000 Gaussians) but made it
        // about 12% slower at D = 11 (64², 30 000 Gaussians).
        let df_cache = if self.chunk(g.channels) >= g.channels && g.channels > DF_CACHE_MIN_CHANNELS
        {
            g.channels
        } else {
            1
        };
        rec.dispatch(
            Dispatch::new(kernel)
                .spec("DF_CACHE", df_cache)
                .spec("SUB_BCAST", self.broadcast() as u32)
                .spec("PIX", self.pixels(true))
                .spec("local_size_y", TILE / self.pixels(true))
                .groups([cam.tiles_x(), cam.tiles_y(), 1])
                .bind("ranges", &out.ranges)
                .bind("values", &self.values)
                .bind("xy", &self.xy)
                .bind("conic", &self.conic)
                .bind("opacity", &self.opacity)
                .bind("rgb", &self.rgb)
                .bind("features", &g.features)
                .bind("out_t", &out.t)
                .bind("out_last", &out.last)
                .bind("d_rgb", d_rgb)
                .bind("d_features", d_features)
                .bind("g_xy", &grads.xy)
                .bind("g_conic", &grads.conic)
                .bind("g_opacity", &grads.opacity)
                .bind("g_rgb", &grads.rgb)
                .bind("g_xy_abs", &grads.xy_abs)
                .bind("g_features", &grads.features)
                .push(&RasterPush {
                    background: [background[0], background[1], background[2], 0.0],
                    width: cam.width,
                    height: cam.height,
                    tiles_x: cam.tiles_x(),
                    channels: g.channels,
                })
                .label(kernel.name)
                .items(cam.width as u64 * cam.height as u64),
        );
        Ok(())
    }
}

/// Gradients of the 3D Gaussian parameters of one frame, on the device.
pub struct ParamGrads {
    pub len: u32,
    pub sh_coeffs: u32,
    /// [N][3]
    pub means: Buffer,
    /// [N][3]
    pub log_scales: Buffer,
    /// [N][4]
    pub quats: Buffer,
    /// [N]
    pub opacity_logits: Buffer,
    /// [N][K][3]
    pub sh: Buffer,
}

/// Downloaded [`ParamGrads`].
#[derive(Clone, Debug)]
pub struct ParamGradsHost {
    pub means: Vec<f32>,
    pub log_scales: Vec<f32>,
    pub quats: Vec<f32>,
    pub opacity_logits: Vec<f32>,
    pub sh: Vec<f32>,
}

impl ParamGrads {
    pub fn new(ctx: &Context, len: u32, sh_degree: u32) -> Result<Self> {
        let n = len as u64;
        let k = (sh_degree + 1) * (sh_degree + 1);
        Ok(ParamGrads {
            len,
            sh_coeffs: k,
            means: dev(ctx, "grad.means", n * 12)?,
            log_scales: dev(ctx, "grad.log_scales", n * 12)?,
            quats: dev(ctx, "grad.quats", n * 16)?,
            opacity_logits: dev(ctx, "grad.opacity_logits", n * 4)?,
            sh: dev(ctx, "grad.sh", n * 12 * k as u64)?,
        })
    }

    pub fn download(&self, ctx: &Context) -> Result<ParamGradsHost> {
        let n = self.len as usize;
        Ok(ParamGradsHost {
            means: ctx.download_vec(&self.means, n * 3)?,
            log_scales: ctx.download_vec(&self.log_scales, n * 3)?,
            quats: ctx.download_vec(&self.quats, n * 4)?,
            opacity_logits: ctx.download_vec(&self.opacity_logits, n)?,
            sh: ctx.download_vec(&self.sh, n * 3 * self.sh_coeffs as usize)?,
        })
    }
}

impl Rasterizer {
    /// Records the projection backward: 2D gradients `grads` (from
    /// [`Rasterizer::record_backward`]) to the 3D parameters in `out` (overwritten).
    pub fn record_project_backward(
        &self,
        rec: &mut Recording,
        g: &GaussianBuffers,
        cam: &Camera,
        sh_degree: u32,
        grads: &GradBuffers,
        out: &ParamGrads,
    ) -> Result<()> {
        if out.len < g.len || out.sh_coeffs != (g.sh_degree + 1) * (g.sh_degree + 1) {
            return Err(Error::Invalid(format!(
                "parameter gradient buffers hold {} Gaussians with {} SH coefficients; need {} with {}",
                out.len,
                out.sh_coeffs,
                g.len,
                (g.sh_degree + 1) * (g.sh_degree + 1)
            )));
        }
        rec.dispatch(
            Dispatch::new(&PROJECT_BWD)
                .groups(grid(g.len.div_ceil(64)))
                .bind("means", &g.means)
                .bind("log_scales", &g.log_scales)
                .bind("quats", &g.quats)
                .bind("opacity_logits", &g.opacity_logits)
                .bind("sh", &g.sh)
                .bind("radius", &self.radius)
                .bind("g_xy", &grads.xy)
                .bind("g_conic", &grads.conic)
                .bind("g_opacity", &grads.opacity)
                .bind("g_rgb", &grads.rgb)
                .bind("g_means", &out.means)
                .bind("g_log_scales", &out.log_scales)
                .bind("g_quats", &out.quats)
                .bind("g_opacity_logits", &out.opacity_logits)
                .bind("g_sh", &out.sh)
                .push(&self.project_push(g, cam, sh_degree))
                .items(g.len as u64),
        );
        Ok(())
    }

    fn project_push(&self, g: &GaussianBuffers, cam: &Camera, sh_degree: u32) -> ProjectPush {
        let v = &cam.viewmat;
        ProjectPush {
            view0: v[0],
            view1: v[1],
            view2: v[2],
            intrinsics: [cam.fx, cam.fy, cam.cx, cam.cy],
            width: cam.width,
            height: cam.height,
            num_gaussians: g.len,
            sh_degree: sh_degree.min(g.sh_degree),
            sh_coeffs: (g.sh_degree + 1) * (g.sh_degree + 1),
            tiles_x: cam.tiles_x(),
            tiles_y: cam.tiles_y(),
            near_plane: cam.near,
        }
    }
}

crate::push_constants! {
    /// Mirror of `Push` in kernels/render_ids.comp.
    pub struct RenderIdsPush {
        pub num_pixels: u32,
        pub channels: u32,
        pub codes: u32,
    }
}

/// Id of background pixels in identity maps (`BACKGROUND` in kernels/render_ids.comp):
/// transparent ones, and those whose feature is nearest the zero feature.
pub const BACKGROUND_ID: u32 = u32::MAX;

/// Records the identity map of a rendered frame: per pixel the nearest row of `codebook`
/// ([C][D], f32) to its feature, or [`BACKGROUND_ID`] where 1 − T < 0.5 or where the zero
/// feature (the identity target of pixels no mask covers) is nearer than every row. `ids`
/// holds [H][W] u32.
pub fn record_render_ids(
    rec: &mut Recording,
    out: &FrameBuffers,
    codebook: &Buffer,
    codes: u32,
    ids: &Buffer,
) -> Result<()> {
    let px = out.width * out.height;
    if out.channels == 0 && codes > 0 {
        return Err(Error::Invalid("identity maps need feature channels".into()));
    }
    if codebook.size() < codes as u64 * out.channels as u64 * 4 || ids.size() < px as u64 * 4 {
        return Err(Error::Invalid(format!(
            "render_ids: codebook `{}` needs {codes}×{} f32 and ids `{}` {px} u32",
            codebook.name(),
            out.channels,
            ids.name()
        )));
    }
    rec.dispatch(
        Dispatch::new(match out.precision {
            Precision::F32 => &RENDER_IDS,
            Precision::F16 => &RENDER_IDS_F16,
        })
        .groups(grid(px.div_ceil(64)))
        .bind("features", &out.features)
        .bind("out_t", &out.t)
        .bind("codebook", codebook)
        .bind("ids", ids)
        .push(&RenderIdsPush {
            num_pixels: px,
            channels: out.channels,
            codes,
        })
        .items(px as u64),
    );
    Ok(())
}

/// The per-pixel outputs of a frame, on the device.
pub struct FrameBuffers {
    pub width: u32,
    pub height: u32,
    pub channels: u32,
    pub precision: Precision,
    pub ranges: Buffer,
    pub rgb: Buffer,
    pub t: Buffer,
    pub last: Buffer,
    pub features: Buffer,
}

impl FrameBuffers {
    /// The same frame seen without identity channels (see
    /// [`GaussianBuffers::without_features`]): its features keep the last frame's.
    pub fn without_features(&self) -> FrameBuffers {
        FrameBuffers {
            channels: 0,
            ranges: self.ranges.clone(),
            rgb: self.rgb.clone(),
            t: self.t.clone(),
            last: self.last.clone(),
            features: self.features.clone(),
            ..*self
        }
    }

    pub fn new(
        ctx: &Context,
        width: u32,
        height: u32,
        channels: u32,
        precision: Precision,
    ) -> Result<Self> {
        precision.check(ctx)?;
        let px = width as u64 * height as u64;
        let tiles = width.div_ceil(TILE) as u64 * height.div_ceil(TILE) as u64;
        Ok(FrameBuffers {
            width,
            height,
            channels,
            precision,
            ranges: dev(ctx, "frame.ranges", tiles * 8)?,
            rgb: dev(ctx, "frame.rgb", px * 12)?,
            t: dev(ctx, "frame.t", px * 4)?,
            last: dev(ctx, "frame.last", px * 4)?,
            features: dev(
                ctx,
                "frame.features",
                px * precision.bytes() * channels as u64,
            )?,
        })
    }

    pub fn download(&self, ctx: &Context, intersections: u32) -> Result<Frame> {
        let px = (self.width * self.height) as usize;
        Ok(Frame {
            width: self.width,
            height: self.height,
            channels: self.channels as usize,
            rgb: ctx.download_vec(&self.rgb, px * 3)?,
            t: ctx.download_vec(&self.t, px)?,
            last: ctx.download_vec(&self.last, px)?,
            features: match self.precision {
                Precision::F32 => ctx.download_vec(&self.features, px * self.channels as usize)?,
                Precision::F16 => ctx
                    .download_vec::<half::f16>(&self.features, px * self.channels as usize)?
                    .into_iter()
                    .map(f32::from)
                    .collect(),
            },
            ranges: ctx.download_vec(
                &self.ranges,
                (self.width.div_ceil(TILE) * self.height.div_ceil(TILE)) as usize,
            )?,
            intersections,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::RasterTuning;
    use crate::vk::tuning_tests::{refusals, with};

    #[test]
    fn raster_variables_are_refused_by_name() {
        let t = |name, v| with(&RasterTuning::from_vars, name, v).unwrap();
        assert_eq!(t("SAGO_RASTER_PIXELS", "4").pixels, Some(4));
        assert_eq!(t("SAGO_RASTER_BROADCAST", "0").broadcast, Some(false));
        assert_eq!(t("SAGO_FEATURE_CHUNK", "24").feature_chunk, Some(24));
        assert_eq!(t("SAGO_OTHER", "4"), RasterTuning::default());
        refusals(
            &RasterTuning::from_vars,
            &[
                ("SAGO_RASTER_PIXELS", "8", "3"),
                ("SAGO_RASTER_PIXELS", "16", "eight"),
                ("SAGO_RASTER_BROADCAST", "0", "yes"),
                ("SAGO_FEATURE_CHUNK", "128", "0"),
                ("SAGO_FEATURE_CHUNK", "1", "129"),
            ],
        );
    }
}
