//! The photometric loss on the device: L = w_l1 · mean|x − y| + w_ssim · (1 − mean SSIM),
//! SSIM with the 11×11 Gaussian window, and ∂L/∂x written straight into the gradient image
//! the raster backward reads. Passes: `loss_terms` → `blur` (x, y) → `loss_ssim` → `blur`
//! (x, y) of the partials → `loss_grad`. The loss value stays on the device as per-workgroup
//! sums; [`PhotometricLoss::read`] adds them when the host wants to log it.

use crate::error::{Error, Result};
use crate::kernels::{BLUR, LOSS_GRAD, LOSS_SSIM, LOSS_TERMS};
use crate::recording::{grid, Dispatch, Recording};
use crate::vk::{Buffer, Context, MemoryLocation};

crate::push_constants! {
    /// Mirror of `Push` in kernels/loss_terms.comp and kernels/loss_ssim.comp.
    pub struct PixelsPush {
        pub pixels: u32,
    }
}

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
pub struct LossWeights {
    pub l1: f32,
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
        })
    }

    fn blur(&self, rec: &mut Recording, src: &Buffer, dst: &Buffer, planes: u32) {
        let n = planes * self.width * self.height;
        for (dir, (a, b)) in [(0u32, (src, &self.tmp)), (1, (&self.tmp, dst))] {
            rec.dispatch(
                Dispatch::new(&BLUR)
                    .groups(grid(n.div_ceil(256)))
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
