//! The device side of a per-scene fit, as named phases the caller sequences: the view
//! program (forward, losses and backward of one view), the 3D regulariser, the optimiser
//! step (Adam per parameter group), densification (and the opacity reset), and evaluation
//! renders. Each phase records into programs that are built once and reused across
//! iterations; a phase that changes the Gaussians' count or the lists' capacity drops the
//! programs that depend on it. Schedules (learning rates, SH degree, view order), the
//! initial Gaussians, neighbour search, files and progress belong to the caller
//! (`sago-tools`' fit).

use crate::densify::{
    record_opacity_reset, Densifier, DensifyParams, DensifyStats, GroupKind, GROUP_NAMES,
};
use crate::error::{Error, Result};
use crate::loss::{FeatureLoss, LossWeights, PhotometricLoss};
use crate::optim::{record_adam, AdamConfig, AdamHyper, AdamState, AdamStep};
use crate::raster::{
    record_render_ids, Camera, FrameBuffers, GaussianBuffers, GaussiansHost, GradBuffers,
    ParamGrads, Precision, Rasterizer,
};
use crate::reg3d::Reg3d;
use crate::{Buffer, Context, MemoryLocation, Program, ReadBack, Recording};

/// The parameter groups, as named in checkpoints and NaN reports.
pub const GROUPS: [&str; 6] = ["means", "log_scales", "quats", "opacity", "sh", "features"];

/// One training view: its camera, RGB8 image [H][W][3], and its identity target: K masks
/// [K][H][W] and the code of each.
pub struct ViewInputs<'a> {
    pub camera: Camera,
    pub image: &'a [u8],
    pub masks: &'a [f32],
    pub codes: &'a [u32],
}

/// What the phases need beyond the Gaussians and the views.
#[derive(Clone, Debug)]
pub struct FitterSetup {
    pub width: u32,
    pub height: u32,
    /// The codebook the identity features are rendered against, [codes][channels].
    pub codebook: Vec<f32>,
    pub codes: usize,
    /// K, the masks of every view.
    pub masks_per_view: usize,
    pub loss: LossWeights,
    pub lambda_feature: f32,
    pub adam: AdamConfig,
    /// Skip the Adam update of Gaussians the view did not see.
    pub selective_adam: bool,
    /// λ_3D of the 3D regulariser.
    pub lambda_3d: f32,
    /// Neighbours per regulariser sample.
    pub reg3d_k: usize,
    /// Whether the view programs accumulate the densification statistics.
    pub densify: bool,
}

/// What one view step saw.
#[derive(Clone, Copy, Debug)]
pub struct ViewStep {
    /// Tile intersections of the view.
    pub intersections: u32,
}

/// The three losses of the last view step (and regulariser run).
#[derive(Clone, Copy, Debug)]
pub struct Losses {
    pub photometric: f64,
    pub feature: f64,
    /// λ_3D-weighted, of the regulariser's last run; 0 before it first runs.
    pub reg3d: f64,
}

/// The parameters, Adam moments and densification statistics on the device, for `n`
/// Gaussians; densification replaces them with compacted arrays.
struct Model {
    n: usize,
    buffers: GaussianBuffers,
    /// f32 master features when they are rendered from an f16 copy.
    master: Option<Buffer>,
    states: Vec<AdamState>,
    stats: DensifyStats,
}

impl Model {
    fn feat_params(&self) -> &Buffer {
        self.master.as_ref().unwrap_or(&self.buffers.features)
    }

    /// The six groups Adam updates, in the order of `GROUPS`.
    fn params(&self) -> [&Buffer; 6] {
        let b = &self.buffers;
        [
            &b.means,
            &b.log_scales,
            &b.quats,
            &b.opacity_logits,
            &b.sh,
            self.feat_params(),
        ]
    }
}

struct Device {
    raster: Rasterizer,
    out: FrameBuffers,
    g2: GradBuffers,
    g3: ParamGrads,
    photo: PhotometricLoss,
    feat: FeatureLoss,
    d_rgb: Buffer,
    d_feat: Buffer,
}

/// Gaussian capacity of the rasterizer's per-Gaussian arrays for `n` Gaussians, with
/// headroom so that densification does not reallocate them every time.
fn raster_capacity(n: usize) -> u32 {
    (n + n / 4).max(1) as u32
}

struct View {
    camera: Camera,
    target: Buffer,
    masks: Buffer,
    codes: Buffer,
}

/// A fit's device state and the programs of its phases.
pub struct Fitter<'c> {
    ctx: &'c Context,
    setup: FitterSetup,
    model: Model,
    dev: Device,
    views: Vec<View>,
    codebook: Buffer,
    channels: usize,
    sh_degree_max: u32,
    sh: u32,
    stride: [usize; 6],
    hyper: AdamHyper,
    flags: Buffer,
    /// Per view, the program with identity (index 2v + 1) and the colour-only one (2v).
    programs: Vec<Option<(Program, ReadBack)>>,
    adam: Option<Program>,
    /// The Adam step of every group but the features ([`Self::colour_optimiser_step`]).
    adam_colour: Option<Program>,
    reg: Option<(Reg3d, Program)>,
    reg_ran: bool,
}

impl<'c> Fitter<'c> {
    /// Uploads `g` (its SH degree is the most the fit renders) and every view.
    pub fn new(
        ctx: &'c Context,
        setup: FitterSetup,
        g: &GaussiansHost,
        views: &[ViewInputs],
    ) -> Result<Self> {
        let (w, h) = (setup.width, setup.height);
        let px = (w * h) as usize;
        let channels = g.channels;
        if views.is_empty() {
            return Err(Error::Invalid("fitter: no views".into()));
        }
        // Colour-only fits (no channels) render no codes; their codebook is not read.
        if channels > 0 && setup.codebook.len() != setup.codes * channels {
            return Err(Error::Invalid(format!(
                "fitter: the codebook holds {} values, expected {} codes × {channels} channels",
                setup.codebook.len(),
                setup.codes
            )));
        }
        for (i, v) in views.iter().enumerate() {
            if v.camera.width != w || v.camera.height != h || v.image.len() != 3 * px {
                return Err(Error::Invalid(format!(
                    "fitter: view {i} is {}x{} with {} image bytes, expected {w}x{h} and {}",
                    v.camera.width,
                    v.camera.height,
                    v.image.len(),
                    3 * px
                )));
            }
            if v.masks.len() != setup.masks_per_view * px || v.codes.len() != setup.masks_per_view {
                return Err(Error::Invalid(format!(
                    "fitter: view {i} has {} mask values and {} codes, expected {} masks of {px} pixels",
                    v.masks.len(),
                    v.codes.len(),
                    setup.masks_per_view
                )));
            }
        }
        g.validate()?;
        let n = g.len();
        let deg = g.sh_degree;
        let k = ((deg + 1) * (deg + 1)) as usize;
        let precision = Precision::for_device(ctx);
        let stride = [3usize, 3, 4, 1, 3 * k, channels];
        let buffers = GaussianBuffers::upload_with(ctx, g, precision)?;
        let master = match precision {
            Precision::F32 => None,
            Precision::F16 => Some(ctx.buffer_from("fit.features_f32", &g.features)?),
        };
        let states: Vec<AdamState> = GROUPS
            .iter()
            .zip(stride)
            .map(|(name, st)| AdamState::new(ctx, name, (st * n) as u32))
            .collect::<Result<_>>()?;
        let model = Model {
            n,
            buffers,
            master,
            states,
            stats: DensifyStats::new(ctx, n as u32)?,
        };
        let views = views
            .iter()
            .map(|v| {
                let f: Vec<f32> = v.image.iter().map(|&b| b as f32 / 255.0).collect();
                Ok(View {
                    camera: v.camera.clone(),
                    target: ctx.buffer_from("fit.target", &f)?,
                    masks: ctx.buffer_from("fit.masks", v.masks)?,
                    codes: ctx.buffer_from("fit.codes", v.codes)?,
                })
            })
            .collect::<Result<Vec<_>>>()?;
        let dev = Device {
            raster: Rasterizer::new(ctx, n as u32, (n as u32).saturating_mul(8).max(1 << 16))?,
            out: FrameBuffers::new(ctx, w, h, channels as u32, precision)?,
            g2: GradBuffers::new(ctx, n as u32, channels as u32)?,
            g3: ParamGrads::new(ctx, n as u32, deg)?,
            photo: PhotometricLoss::new(ctx, w, h)?,
            feat: FeatureLoss::new(ctx, px as u32, channels as u32)?,
            d_rgb: ctx.buffer("fit.d_rgb", px as u64 * 12, MemoryLocation::Device)?,
            d_feat: ctx.buffer(
                "fit.d_features",
                (px * crate::raster::feature_grad_stride(channels as u32) as usize).max(1) as u64
                    * 4,
                MemoryLocation::Device,
            )?,
        };
        // Empty arrays (no features, masks or codes) become unread 4-byte buffers.
        let codebook = ctx.buffer_from("fit.codebook", &setup.codebook)?;
        let nviews = views.len();
        Ok(Fitter {
            ctx,
            model,
            dev,
            views,
            codebook,
            channels,
            sh_degree_max: deg,
            sh: 0,
            stride,
            hyper: AdamHyper::new(ctx, 7)?,
            flags: ctx.buffer_from("fit.flags", &[0u32; 6])?,
            programs: (0..2 * nviews).map(|_| None).collect(),
            adam: None,
            adam_colour: None,
            reg: None,
            reg_ran: false,
            setup,
        })
    }

    /// The device context the fitter runs on.
    pub fn context(&self) -> &'c Context {
        self.ctx
    }

    /// Replaces view `v`'s mask codes (one per mask, as at construction): the feature
    /// target of its next steps is built from them.
    pub fn set_view_codes(&mut self, v: usize, codes: &[u32]) -> Result<()> {
        let n = self.views.len();
        let view = self
            .views
            .get(v)
            .ok_or_else(|| Error::Invalid(format!("fitter: view {v} of {n}")))?;
        if codes.len() != self.setup.masks_per_view {
            return Err(Error::Invalid(format!(
                "fitter: {} codes for view {v}, expected one for each of its {} masks",
                codes.len(),
                self.setup.masks_per_view
            )));
        }
        if let Some(&c) = codes.iter().find(|&&c| c as usize >= self.setup.codes) {
            return Err(Error::Invalid(format!(
                "fitter: code {c} for view {v}, the codebook has {}",
                self.setup.codes
            )));
        }
        self.ctx.upload(&view.codes, 0, bytemuck::cast_slice(codes))
    }

    /// Gaussians now.
    pub fn len(&self) -> usize {
        self.model.n
    }

    pub fn is_empty(&self) -> bool {
        self.model.n == 0
    }

    pub fn views(&self) -> usize {
        self.views.len()
    }

    /// The SH degree the view programs render with (at most the Gaussians' degree).
    pub fn set_sh_degree(&mut self, sh: u32) {
        let sh = sh.min(self.sh_degree_max);
        if sh != self.sh {
            self.sh = sh;
            self.programs.iter_mut().for_each(|p| *p = None);
        }
    }

    /// The rasterizer's list capacity (intersections).
    pub fn isect_capacity(&self) -> u32 {
        self.dev.raster.isect_capacity()
    }

    fn drop_programs(&mut self) {
        self.programs.iter_mut().for_each(|p| *p = None);
        self.adam = None;
        self.adam_colour = None;
    }

    fn build_view(&self, v: usize, identity: bool) -> Result<(Program, ReadBack)> {
        let (dev, model, view, s) = (&self.dev, &self.model, &self.views[v], &self.setup);
        let mut rec = Recording::new();
        let cam = &view.camera;
        // Colour only: the same buffers seen without channels, so that neither raster
        // kernel walks the features (most of an identity step's cost).
        let identity = identity && self.channels > 0;
        let plain = (
            model.buffers.without_features(),
            dev.out.without_features(),
            dev.g2.without_features(),
        );
        let (buffers, out, g2) = if identity {
            (&model.buffers, &dev.out, &dev.g2)
        } else {
            (&plain.0, &plain.1, &plain.2)
        };
        dev.raster
            .record_forward(&mut rec, buffers, cam, self.sh, [0.0; 3], out)?;
        dev.photo
            .record(&mut rec, &out.rgb, &view.target, &dev.d_rgb, s.loss)?;
        if identity {
            dev.feat.record(
                &mut rec,
                &out.features,
                buffers.precision == Precision::F16,
                &view.masks,
                &view.codes,
                s.masks_per_view as u32,
                &self.codebook,
                &dev.d_feat,
                s.lambda_feature,
            )?;
        }
        // Every gradient zeroed, the features' too: a colour-only step leaves them 0.
        dev.g2.record_zero(&mut rec);
        dev.raster.record_backward(
            &mut rec,
            buffers,
            cam,
            [0.0; 3],
            out,
            &dev.d_rgb,
            &dev.d_feat,
            g2,
            false,
        )?;
        dev.raster
            .record_project_backward(&mut rec, buffers, cam, self.sh, g2, &dev.g3)?;
        if s.densify {
            model.stats.record_update(
                &mut rec,
                dev.raster.radius(),
                &dev.g2.xy,
                s.width,
                s.height,
            )?;
        }
        let rb = rec.read_back(&dev.raster.totals().all());
        Ok((self.ctx.build(&rec)?, rb))
    }

    /// Phase 1, the view program: forward, photometric and identity losses, backward into
    /// the gradient buffers (and the densification statistics) for view `v`. When the
    /// intersection lists overflow they grow (every program is rebuilt) and the view is
    /// redone.
    pub fn view_step(&mut self, v: usize) -> Result<ViewStep> {
        self.step(v, true)
    }

    /// [`Self::view_step`] without the identity: forward, photometric loss and backward of
    /// colour alone, the feature gradients left 0 (the caller gives the features no step:
    /// a rate of 0), at the cost of a colour-only fit's step.
    pub fn colour_step(&mut self, v: usize) -> Result<ViewStep> {
        self.step(v, false)
    }

    fn step(&mut self, v: usize, identity: bool) -> Result<ViewStep> {
        if v >= self.views.len() {
            return Err(Error::Invalid(format!(
                "fitter: view {v} of {}",
                self.views.len()
            )));
        }
        loop {
            let i = 2 * v + identity as usize;
            if self.programs[i].is_none() {
                self.programs[i] = Some(self.build_view(v, identity)?);
            }
            let (prog, rb) = self.programs[i].as_ref().expect("built above");
            self.ctx.run(prog)?;
            let t: Vec<u32> = prog.read_vec(*rb)?;
            if t[1] == 0 {
                return Ok(ViewStep {
                    intersections: t[0],
                });
            }
            let want =
                (t[0] as u64 * 5 / 4).min(self.ctx.info().max_storage_buffer_range / 4) as u32;
            let cap = want.max(self.dev.raster.isect_capacity() * 2);
            self.dev.raster = Rasterizer::new(self.ctx, raster_capacity(self.model.n), cap)?;
            self.drop_programs();
        }
    }

    /// The Gaussians' means [N][3], for the caller's neighbour search.
    pub fn means(&self) -> Result<Vec<f32>> {
        self.ctx
            .download_vec(&self.model.buffers.means, 3 * self.model.n)
    }

    /// The 3D regulariser phase: adds λ_3D times its feature gradients, over the
    /// neighbourhoods `indices` (each a sample and its `reg3d_k` neighbours), to the view
    /// step's. Nothing without identity channels or samples.
    pub fn regularise(&mut self, indices: &[u32]) -> Result<()> {
        let k = self.setup.reg3d_k;
        if self.channels == 0 || k == 0 {
            return Ok(());
        }
        let m = (indices.len() / (k + 1)) as u32;
        if m == 0 {
            return Ok(());
        }
        if self.reg.as_ref().map(|(r, _)| r.samples) != Some(m) {
            self.reg = None;
        }
        if self.reg.is_none() {
            let r = Reg3d::new(self.ctx, m, k as u32)?;
            let mut rec = Recording::new();
            r.record(
                &mut rec,
                self.ctx,
                self.model.feat_params(),
                &self.codebook,
                self.setup.codes as u32,
                self.channels as u32,
                &self.dev.g2.features,
                self.setup.lambda_3d,
                false,
            )?;
            let prog = self.ctx.build(&rec)?;
            self.reg = Some((r, prog));
        }
        let (r, prog) = self.reg.as_ref().expect("built above");
        r.set_indices(&indices[..(m as usize) * (k + 1)])?;
        self.ctx.run(prog)?;
        self.reg_ran = true;
        Ok(())
    }

    fn build_adam(&self, features: bool) -> Result<Program> {
        let (dev, model) = (&self.dev, &self.model);
        let mut rec = Recording::new();
        let params = model.params();
        let grads = [
            &dev.g3.means,
            &dev.g3.log_scales,
            &dev.g3.quats,
            &dev.g3.opacity_logits,
            &dev.g3.sh,
            &dev.g2.features,
        ];
        let hyper_index = [0u32, 1, 2, 3, 4, 6];
        let k = self.stride[4] / 3;
        for i in 0..if features { 6 } else { 5 } {
            let step = AdamStep {
                params: params[i],
                grads: grads[i],
                state: &model.states[i],
                hyper: &self.hyper,
                group: hyper_index[i],
                selective: self
                    .setup
                    .selective_adam
                    .then_some((dev.raster.radius(), self.stride[i].max(1) as u32)),
                flags: (&self.flags, i as u32),
                f16_copy: if i == 5 && model.master.is_some() {
                    Some(&model.buffers.features)
                } else {
                    None
                },
                split: if i == 4 {
                    Some((3 * k as u32, 3))
                } else {
                    None
                },
                clip: None,
                label: GROUPS[i],
            };
            record_adam(&mut rec, &step, &self.setup.adam)?;
        }
        self.ctx.build(&rec)
    }

    /// The optimiser phase: one Adam step of every group at step `t` (1-based) with
    /// learning rates `lrs` (means, log-scales, quaternions, opacity, SH DC, SH rest,
    /// features). A group whose update is NaN or Inf is an error naming it.
    pub fn optimiser_step(&mut self, t: u32, lrs: [f32; 7]) -> Result<()> {
        for (i, lr) in lrs.iter().enumerate() {
            self.hyper.set(i as u32, *lr, t, &self.setup.adam)?;
        }
        if self.adam.is_none() {
            self.adam = Some(self.build_adam(true)?);
        }
        self.ctx.run(self.adam.as_ref().expect("built above"))?;
        self.check_flags()
    }

    /// [`Self::optimiser_step`] of every group but the identity features, which keep their
    /// values and Adam moments: the update after a [`Self::colour_step`] (`lrs[6]` unused).
    pub fn colour_optimiser_step(&mut self, t: u32, lrs: [f32; 7]) -> Result<()> {
        for (i, lr) in lrs.iter().enumerate() {
            self.hyper.set(i as u32, *lr, t, &self.setup.adam)?;
        }
        if self.adam_colour.is_none() {
            self.adam_colour = Some(self.build_adam(false)?);
        }
        self.ctx
            .run(self.adam_colour.as_ref().expect("built above"))?;
        self.check_flags()
    }

    /// The NaN flags of the last Adam step: an error naming the first group they mark.
    fn check_flags(&self) -> Result<()> {
        let f: Vec<u32> = self.ctx.download_vec(&self.flags, 6)?;
        if let Some(bad) = f.iter().position(|&x| x != 0) {
            return Err(Error::Invalid(format!(
                "the Adam update of `{}` produced NaN or Inf",
                GROUPS[bad]
            )));
        }
        Ok(())
    }

    /// The densification phase: clone, split and prune by the statistics since the last
    /// one (decision and scan on the device, then, once the new count is known, a 4-byte
    /// read-back, every group and moment compacted into new arrays). Beyond `max_gaussians`
    /// (0: no limit) the step is redone as prune-only. Returns the new count.
    pub fn densify(&mut self, p: &DensifyParams, max_gaussians: usize) -> Result<usize> {
        let ctx = self.ctx;
        let model = &mut self.model;
        let n = model.n as u32;
        let den = Densifier::new(ctx, n)?;
        let mark = |model: &Model, p: &DensifyParams| -> Result<u32> {
            let mut rec = Recording::new();
            den.record_mark(
                &mut rec,
                &model.stats,
                &model.buffers.log_scales,
                &model.buffers.opacity_logits,
                p,
            )?;
            ctx.run(&ctx.build(&rec)?)?;
            Ok(ctx.download_vec::<u32>(&den.total, 1)?[0])
        };
        let mut total = mark(model, p)?;
        if max_gaussians > 0 && total as usize > max_gaussians.max(model.n) {
            total = mark(model, &DensifyParams { grow: false, ..*p })?;
        }
        let m = total as usize;
        let alloc = |name: &str, scalars: usize, bytes: usize| {
            ctx.buffer(
                name,
                (scalars * bytes).max(4) as u64,
                MemoryLocation::Device,
            )
        };
        let stride = self.stride;
        let b = &model.buffers;
        let f16 = model.master.is_some();
        let new: Vec<Buffer> = (0..6)
            .map(|i| {
                let bytes = if i == 5 && f16 { 2 } else { 4 };
                alloc(
                    &format!("gaussians.{}", GROUP_NAMES[i]),
                    stride[i] * m,
                    bytes,
                )
            })
            .collect::<Result<_>>()?;
        let new_master = match f16 {
            true => Some(alloc("fit.features_f32", stride[5] * m, 4)?),
            false => None,
        };
        let mut rec = Recording::new();
        let src = model.params();
        for i in 0..6 {
            let kind = match i {
                0 => GroupKind::Means {
                    log_scales: &b.log_scales,
                    quats: &b.quats,
                },
                1 => GroupKind::LogScale,
                _ => GroupKind::Param,
            };
            let st = stride[i] as u32;
            if i == 5 {
                if let Some(nm) = &new_master {
                    den.record_apply(
                        &mut rec,
                        src[5],
                        nm,
                        st,
                        kind,
                        false,
                        p.seed,
                        "features_f32",
                    )?;
                }
            }
            den.record_apply(
                &mut rec,
                src[i],
                &new[i],
                st,
                kind,
                i == 5 && f16,
                p.seed,
                GROUP_NAMES[i],
            )?;
        }
        let mut states = vec![];
        for (i, old) in model.states.iter().enumerate() {
            let count = stride[i] * m;
            let st = AdamState {
                m: alloc(&format!("adam.{}.m", GROUPS[i]), count, 4)?,
                v: alloc(&format!("adam.{}.v", GROUPS[i]), count, 4)?,
                count: count as u32,
            };
            for (from, to) in [(&old.m, &st.m), (&old.v, &st.v)] {
                den.record_apply(
                    &mut rec,
                    from,
                    to,
                    stride[i] as u32,
                    GroupKind::Moment,
                    false,
                    p.seed,
                    "moments",
                )?;
            }
            states.push(st);
        }
        ctx.run(&ctx.build(&rec)?)?;
        drop(rec);
        let mut it = new.into_iter();
        let mut next = || it.next().expect("six groups");
        model.buffers = GaussianBuffers {
            len: total,
            sh_degree: b.sh_degree,
            channels: b.channels,
            precision: b.precision,
            means: next(),
            log_scales: next(),
            quats: next(),
            opacity_logits: next(),
            sh: next(),
            features: next(),
        };
        model.master = new_master;
        model.states = states;
        model.n = m;
        model.stats = DensifyStats::new(ctx, total)?;
        self.dev.g2 = GradBuffers::new(ctx, total, stride[5] as u32)?;
        self.dev.g3 = ParamGrads::new(ctx, total, self.sh_degree_max)?;
        if self.dev.raster.gaussian_capacity() < total {
            self.dev.raster =
                Rasterizer::new(ctx, raster_capacity(m), self.dev.raster.isect_capacity())?;
        }
        self.drop_programs();
        self.reg = None;
        Ok(m)
    }

    /// σ(o) ← min(σ(o), `max`) for every Gaussian, with the opacity moments reset (SPEC §4).
    pub fn reset_opacity(&mut self, max: f32) -> Result<()> {
        let mut rec = Recording::new();
        let st = &self.model.states[3];
        record_opacity_reset(
            &mut rec,
            &self.model.buffers.opacity_logits,
            &st.m,
            &st.v,
            self.model.n as u32,
            max,
        )?;
        self.ctx.run(&self.ctx.build(&rec)?)
    }

    /// The last view step's losses, with the regulariser's last run.
    pub fn losses(&self) -> Result<Losses> {
        let pl = self.dev.photo.read(self.ctx, self.setup.loss)?;
        let fl = self.dev.feat.read(self.ctx, self.setup.lambda_feature)?;
        let r = match (&self.reg, self.reg_ran) {
            (Some((r, _)), true) => self.setup.lambda_3d as f64 * r.read(self.ctx)?,
            _ => 0.0,
        };
        Ok(Losses {
            photometric: pl.loss,
            feature: fl,
            reg3d: r,
        })
    }

    /// The last view step's render [H][W][3] in [0, 1] (before that step's update).
    pub fn last_render(&self) -> Result<Vec<f32>> {
        let (w, h) = (self.setup.width, self.setup.height);
        self.ctx
            .download_vec(&self.dev.out.rgb, (w * h * 3) as usize)
    }

    /// The evaluation phase: view `v` rendered with the current Gaussians at the current
    /// SH degree, [H][W][3] in [0, 1], and with `ids` each pixel's code (or
    /// [`crate::raster::BACKGROUND_ID`]) into that buffer of H·W u32.
    pub fn render(&mut self, v: usize, ids: Option<&Buffer>) -> Result<Vec<f32>> {
        let cam = self
            .views
            .get(v)
            .ok_or_else(|| Error::Invalid(format!("fitter: view {v} of {}", self.views.len())))?
            .camera
            .clone();
        let capacity = self.dev.raster.isect_capacity();
        self.dev
            .raster
            .render_into(&self.model.buffers, &cam, self.sh, [0.0; 3], &self.dev.out)?;
        // An overflow there replaced the rasterizer: the programs recorded with the old
        // one's lists are rebuilt on their next use.
        if self.dev.raster.isect_capacity() != capacity {
            self.drop_programs();
        }
        if let Some(ids) = ids {
            let mut rec = Recording::new();
            record_render_ids(
                &mut rec,
                &self.dev.out,
                &self.codebook,
                self.setup.codes as u32,
                ids,
            )?;
            self.ctx.run(&self.ctx.build(&rec)?)?;
        }
        let px = (self.setup.width * self.setup.height) as usize;
        self.ctx.download_vec(&self.dev.out.rgb, px * 3)
    }

    /// Each parameter group as it is now, flat and named as in [`GROUPS`] (the features
    /// are the f32 master copy, not the rendered one).
    pub fn param_arrays(&self) -> Result<Vec<(String, Vec<f32>)>> {
        let n = self.model.n;
        GROUPS
            .iter()
            .zip(self.model.params())
            .zip(self.stride)
            .map(|((name, buf), st)| Ok((name.to_string(), self.ctx.download_vec(buf, st * n)?)))
            .collect()
    }

    /// The Gaussians as they are now ([`Self::param_arrays`]).
    pub fn download(&self) -> Result<GaussiansHost> {
        let mut a = self.param_arrays()?.into_iter().map(|(_, v)| v);
        let mut next = || a.next().expect("six groups");
        let v3 = |a: Vec<f32>| a.chunks_exact(3).map(|c| [c[0], c[1], c[2]]).collect();
        Ok(GaussiansHost {
            means: v3(next()),
            log_scales: v3(next()),
            quats: next()
                .chunks_exact(4)
                .map(|c| [c[0], c[1], c[2], c[3]])
                .collect(),
            opacity_logits: next(),
            sh_degree: self.sh_degree_max,
            sh: next(),
            channels: self.channels,
            features: next(),
        })
    }

    /// Everything a fit continues from beyond the Gaussians: each group's Adam moments
    /// (`m.GROUP`, `v.GROUP`) and the densification statistics (`densify.grad_sum`,
    /// `densify.seen`, `densify.max_radius`, the last two as f32), in that order.
    pub fn state_arrays(&self) -> Result<Vec<(String, Vec<f32>)>> {
        let ctx = self.ctx;
        let n = self.model.n;
        let mut out = vec![];
        for (st, name) in self.model.states.iter().zip(GROUPS) {
            out.push((
                format!("m.{name}"),
                ctx.download_vec(&st.m, st.count as usize)?,
            ));
            out.push((
                format!("v.{name}"),
                ctx.download_vec(&st.v, st.count as usize)?,
            ));
        }
        let s = &self.model.stats;
        out.push(("densify.grad_sum".into(), ctx.download_vec(&s.grad_sum, n)?));
        for (name, b) in [
            ("densify.seen", &s.seen),
            ("densify.max_radius", &s.max_radius),
        ] {
            let u: Vec<u32> = ctx.download_vec(b, n)?;
            out.push((name.into(), u.iter().map(|&x| x as f32).collect()));
        }
        Ok(out)
    }

    /// Restores [`Self::state_arrays`]' arrays through `get` (None: absent). The moments
    /// must be there; densification statistics absent from older checkpoints start afresh.
    pub fn load_state<'a>(&mut self, get: &dyn Fn(&str) -> Option<&'a [f32]>) -> Result<()> {
        let ctx = self.ctx;
        for (st, name) in self.model.states.iter().zip(GROUPS) {
            let (m, v) = match (get(&format!("m.{name}")), get(&format!("v.{name}"))) {
                (Some(m), Some(v)) => (m, v),
                _ => {
                    return Err(Error::Invalid(format!(
                        "fitter state: no moments of `{name}`"
                    )))
                }
            };
            if m.len() != st.count as usize || v.len() != st.count as usize {
                return Err(Error::Invalid(format!(
                    "fitter state: the moments of `{name}` have the wrong size"
                )));
            }
            if !m.is_empty() {
                ctx.upload(&st.m, 0, bytemuck::cast_slice(m))?;
                ctx.upload(&st.v, 0, bytemuck::cast_slice(v))?;
            }
        }
        let n = self.model.n;
        let st = &self.model.stats;
        for (name, buf, as_u32) in [
            ("densify.grad_sum", &st.grad_sum, false),
            ("densify.seen", &st.seen, true),
            ("densify.max_radius", &st.max_radius, true),
        ] {
            if let Some(a) = get(name) {
                if a.len() != n {
                    return Err(Error::Invalid(format!(
                        "fitter state: array `{name}` has the wrong size"
                    )));
                }
                if n > 0 {
                    let bytes: Vec<u8> = if as_u32 {
                        let u: Vec<u32> = a.iter().map(|&x| x as u32).collect();
                        bytemuck::cast_slice(&u).to_vec()
                    } else {
                        bytemuck::cast_slice(a).to_vec()
                    };
                    ctx.upload(buf, 0, &bytes)?;
                }
            }
        }
        Ok(())
    }
}
