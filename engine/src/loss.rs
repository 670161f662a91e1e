//! The photometric loss on the device: L = w_l1 · mean|x − y| + w_ssim · (1 − mean SSIM),
//! SSIM with the 11×11 Gaussian window, and ∂L/∂x written straight into the gradient image
//! the raster backward reads. Passes: `loss_terms` → `blur` (x, y) → `loss_ssim` → `blur`
//! (x, y) of the partials → `loss_grad`. The loss value stays on the device as per-workgroup
//! sums; [`PhotometricLoss::read`] adds them when the host wants to log it.

use crate::error::{Error, Result};
use crate::kernels::{BLUR, BLUR_PAIRS, LOSS_GRAD, LOSS_SSIM, LOSS_TERMS};
use crate::recording::{grid, Dispatch, Recording};
use crate::vk::{Buffer, Context, MemoryLocation};

crate::push_constants! {
    /// Mirror of `Push` in kernels/loss_terms.comp and kernels/loss_ssim.comp.
    pub struct PixelsPush {
        pub pixels: u32,
    }
}

/// Outputs per invocation of kernels/blur.comp (its `RUN`).
const BLUR_RUN: u32 = 8;

crate::push_constants! {
    /// Mirror of `Push` in kernels/blur.comp.
    pub struct BlurPush {
        pub width: u32,
        pub height: u32,
        pub planes: u32,
        pub dir: u32,
    }
}

crate::push_constants! {
    /// Mirror of `Push` in kernels/loss_grad.comp.
    pub struct LossGradPush {
        pub pixels: u32,
        pub w_l1: f32,
        pub w_ssim: f32,
    }
}

/// Loss weights (3DGS: 0.8 L1 + 0.2 (1 − SSIM)).
#[derive(Clone, Copy, Debug, serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields)]
pub struct LossWeights {
    #[serde(serialize_with = "crate::serde_f32_short")]
    pub l1: f32,
    #[serde(serialize_with = "crate::serde_f32_short")]
    pub ssim: f32,
}

impl Default for LossWeights {
    fn default() -> Self {
        LossWeights { l1: 0.8, ssim: 0.2 }
    }
}

/// Scratch of the photometric loss for one image size.
pub struct PhotometricLoss {
    width: u32,
    height: u32,
    terms: Buffer,
    tmp: Buffer,
    blurred: Buffer,
    dterms: Buffer,
    dblurred: Buffer,
    sums: Buffer,
    groups: u32,
    /// The blur's `pairs` variant: even widths on CPU devices with shaderInt64, where a
    /// 64-bit load costs one loop over the lanes like a 32-bit one (measured there only).
    blur_pairs: bool,
}

/// The loss value and its parts.
#[derive(Clone, Copy, Debug)]
pub struct LossValue {
    pub loss: f64,
    pub l1: f64,
    pub ssim: f64,
}

impl PhotometricLoss {
    pub fn new(ctx: &Context, width: u32, height: u32) -> Result<Self> {
        let p = width as u64 * height as u64;
        if p == 0 {
            return Err(Error::Invalid("photometric loss of an empty image".into()));
        }
        let groups = (3 * p).div_ceil(256) as u32;
        let b = |name: &str, floats: u64| ctx.buffer(name, floats * 4, MemoryLocation::Device);
        Ok(PhotometricLoss {
            width,
            height,
            terms: b("loss.terms", 15 * p)?,
            tmp: b("loss.tmp", 15 * p)?,
            blurred: b("loss.blurred", 15 * p)?,
            dterms: b("loss.dterms", 9 * p)?,
            dblurred: b("loss.dblurred", 9 * p)?,
            sums: ctx.buffer("loss.sums", groups as u64 * 8, MemoryLocation::Device)?,
            groups,
            blur_pairs: width.is_multiple_of(2) && ctx.info().shader_int64 && ctx.info().is_cpu(),
        })
    }

    fn blur(&self, rec: &mut Recording, src: &Buffer, dst: &Buffer, planes: u32) {
        let n = planes * self.width * self.height;
        for (dir, (a, b)) in [(0u32, (src, &self.tmp)), (1, (&self.tmp, dst))] {
            // One invocation per run of BLUR_RUN outputs along the direction (along y, of
            // two columns with `pairs`).
            let runs = match (dir, self.blur_pairs) {
                (0, _) => self.width.div_ceil(BLUR_RUN) * self.height,
                (_, false) => self.width * self.height.div_ceil(BLUR_RUN),
                (_, true) => self.width / 2 * self.height.div_ceil(BLUR_RUN),
            };
            rec.dispatch(
                Dispatch::new(if self.blur_pairs { &BLUR_PAIRS } else { &BLUR })
                    .groups(grid((planes * runs).div_ceil(256)))
                    .bind("src", a)
                    .bind("dst", b)
                    .push(&BlurPush {
                        width: self.width,
                        height: self.height,
                        planes,
                        dir,
                    })
                    .items(n as u64),
            );
        }
    }

    /// Records the loss of `render` against `target` (both [H][W][3] f32) and writes ∂L/∂render
    /// into `d_rgb` ([H][W][3] f32).
    pub fn record(
        &self,
        rec: &mut Recording,
        render: &Buffer,
        target: &Buffer,
        d_rgb: &Buffer,
        w: LossWeights,
    ) -> Result<()> {
        let p = self.width * self.height;
        for (name, b) in [("render", render), ("target", target), ("d_rgb", d_rgb)] {
            if b.size() < p as u64 * 12 {
                return Err(Error::Invalid(format!(
                    "photometric loss: {name} `{}` holds {} bytes, a {}x{} RGB f32 image needs {}",
                    b.name(),
                    b.size(),
                    self.width,
                    self.height,
                    p as u64 * 12
                )));
            }
        }
        let g = grid((3 * p).div_ceil(256));
        rec.dispatch(
            Dispatch::new(&LOSS_TERMS)
                .groups(g)
                .bind("render", render)
                .bind("target", target)
                .bind("terms", &self.terms)
                .push(&PixelsPush { pixels: p }),
        );
        self.blur(rec, &self.terms, &self.blurred, 15);
        rec.dispatch(
            Dispatch::new(&LOSS_SSIM)
                .groups(g)
                .bind("blurred", &self.blurred)
                .bind("dterms", &self.dterms)
                .bind("sums", &self.sums)
                .push(&PixelsPush { pixels: p }),
        );
        self.blur(rec, &self.dterms, &self.dblurred, 9);
        rec.dispatch(
            Dispatch::new(&LOSS_GRAD)
                .groups(g)
                .bind("render", render)
                .bind("target", target)
                .bind("blurred_d", &self.dblurred)
                .bind("d_rgb", d_rgb)
                .bind("sums", &self.sums)
                .push(&LossGradPush {
                    pixels: p,
                    w_l1: w.l1,
                    w_ssim: w.ssim,
                }),
        );
        Ok(())
    }

    /// Reads the last recorded loss back (a few hundred floats).
    pub fn read(&self, ctx: &Context, w: LossWeights) -> Result<LossValue> {
        let s: Vec<[f32; 2]> = ctx.download_vec(&self.sums, self.groups as usize)?;
        let m = 3.0 * self.width as f64 * self.height as f64;
        let ssim = s.iter().map(|v| v[0] as f64).sum::<f64>() / m;
        let l1 = s.iter().map(|v| v[1] as f64).sum::<f64>() / m;
        Ok(LossValue {
            loss: w.l1 as f64 * l1 + w.ssim as f64 * (1.0 - ssim),
            l1,
            ssim,
        })
    }
}

crate::push_constants! {
    /// Mirror of `Push` in kernels/loss_features.comp.
    pub struct FeatureLossPush {
        pub pixels: u32,
        pub channels: u32,
        pub masks: u32,
        pub weight: f32,
    }
}

/// The identity feature loss λ · (1/P) Σ_u ||F_u − F*_u||², F* = Σ_k M_k e[code_k], on the
/// device; ∂L/∂F goes into the feature-gradient image the raster backward reads.
pub struct FeatureLoss {
    pixels: u32,
    channels: u32,
    sums: Buffer,
    groups: u32,
}

impl FeatureLoss {
    pub fn new(ctx: &Context, pixels: u32, channels: u32) -> Result<Self> {
        let groups = (pixels as u64 * channels as u64).div_ceil(256).max(1) as u32;
        Ok(FeatureLoss {
            pixels,
            channels,
            sums: ctx.buffer(
                "feature_loss.sums",
                groups as u64 * 4,
                MemoryLocation::Device,
            )?,
            groups,
        })
    }

    /// `rendered` [P][D] (f16 or f32 as `f16`), `masks` [K][P] f32, `codes` [K] u32,
    /// `codebook` [C][D] f32, `d_features` [P][DS] f32 with DS =
    /// [`crate::raster::feature_grad_stride`]`(D)` (the padding channel is written 0).
    #[allow(clippy::too_many_arguments)]
    pub fn record(
        &self,
        rec: &mut Recording,
        rendered: &Buffer,
        f16: bool,
        masks: &Buffer,
        codes: &Buffer,
        num_masks: u32,
        codebook: &Buffer,
        d_features: &Buffer,
        weight: f32,
    ) -> Result<()> {
        let n = self.pixels as u64 * self.channels as u64;
        if n == 0 {
            return Ok(());
        }
        let padded = self.pixels as u64 * crate::raster::feature_grad_stride(self.channels) as u64;
        if d_features.size() < padded * 4
            || masks.size() < num_masks as u64 * self.pixels as u64 * 4
        {
            return Err(Error::Invalid(format!(
                "feature loss: `{}` or `{}` is smaller than {} pixels × {} channels / {num_masks} masks need",
                d_features.name(),
                masks.name(),
                self.pixels,
                self.channels
            )));
        }
        rec.dispatch(
            Dispatch::new(if f16 {
                &crate::kernels::LOSS_FEATURES_F16
            } else {
                &crate::kernels::LOSS_FEATURES
            })
            .groups(grid(n.div_ceil(256) as u32))
            .bind("rendered", rendered)
            .bind("masks", masks)
            .bind("codes", codes)
            .bind("codebook", codebook)
            .bind("d_features", d_features)
            .bind("sums", &self.sums)
            .push(&FeatureLossPush {
                pixels: self.pixels,
                channels: self.channels,
                masks: num_masks,
                weight,
            })
            .items(n),
        );
        Ok(())
    }

    /// λ-weighted loss value of the last run.
    pub fn read(&self, ctx: &Context, weight: f32) -> Result<f64> {
        let s: Vec<f32> = ctx.download_vec(&self.sums, self.groups as usize)?;
        Ok(weight as f64 * s.iter().map(|&v| v as f64).sum::<f64>() / self.pixels.max(1) as f64)
    }
}
