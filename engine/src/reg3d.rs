//! The 3D identity regulariser on the device (SPEC §1.3, `kernels/reg3d.comp`): for m sampled
//! Gaussians and their k nearest neighbours (found on the host, positions detached), the KL
//! between their code distributions p = softmax_c(cos(f, e_c)), with its gradient added to
//! the feature gradients. The neighbour indices live in a host-visible buffer rewritten
//! before each submission, so one recorded program serves every regularised iteration.

use crate::error::{Error, Result};
use crate::kernels::{REG3D, REG3D_CAS};
use crate::recording::{grid, Dispatch, Recording};
use crate::vk::{Buffer, Context, MemoryLocation};

crate::push_constants! {
    /// Mirror of `Push` in kernels/reg3d.comp.
    pub struct Reg3dPush {
        pub samples: u32,
        pub k: u32,
        pub codes: u32,
        pub channels: u32,
        pub scale: f32,
    }
}

/// Kernel limits (`MAX_VEC`, `MAX_CODES`, `MAX_DIM` in kernels/reg3d.comp).
pub const MAX_NEIGHBOURS: u32 = 10;
pub const MAX_CODES: u32 = 128;
pub const MAX_CHANNELS: u32 = 128;

pub struct Reg3d {
    pub samples: u32,
    pub k: u32,
    /// [m][1 + k] u32: each sample, then its neighbours (host-visible).
    pub indices: Buffer,
    /// [m] f32 per-sample Σ_j Σ_c p_ic (log p_ic − log p_jc), unscaled.
    pub partial: Buffer,
}

impl Reg3d {
    pub fn new(ctx: &Context, samples: u32, k: u32) -> Result<Self> {
        if k == 0 || k > MAX_NEIGHBOURS {
            return Err(Error::Invalid(format!(
                "reg3d: {k} neighbours; the kernel takes 1..={MAX_NEIGHBOURS}"
            )));
        }
        let m = samples.max(1) as u64;
        Ok(Reg3d {
            samples,
            k,
            indices: ctx.buffer(
                "reg3d.indices",
                m * (k as u64 + 1) * 4,
                MemoryLocation::Upload,
            )?,
            partial: ctx.buffer("reg3d.partial", m * 4, MemoryLocation::Device)?,
        })
    }

    /// Writes the neighbour lists: `indices[s]` = sample, then its k neighbours.
    pub fn set_indices(&self, indices: &[u32]) -> Result<()> {
        let want = self.samples as usize * (self.k as usize + 1);
        if indices.len() != want {
            return Err(Error::Invalid(format!(
                "reg3d: {} indices for {} samples × (1 + {})",
                indices.len(),
                self.samples,
                self.k
            )));
        }
        if want == 0 {
            return Ok(());
        }
        self.indices.write_mapped(0, bytemuck::cast_slice(indices))
    }

    /// Records the loss and adds λ_3D · ∂L_3D/∂f to `grads` ([N][channels] f32).
    #[allow(clippy::too_many_arguments)]
    pub fn record(
        &self,
        rec: &mut Recording,
        ctx: &Context,
        features: &Buffer,
        codebook: &Buffer,
        codes: u32,
        channels: u32,
        grads: &Buffer,
        lambda: f32,
        cas: bool,
    ) -> Result<()> {
        if self.samples == 0 {
            return Ok(());
        }
        if codes == 0 || codes > MAX_CODES || channels == 0 || channels > MAX_CHANNELS {
            return Err(Error::Invalid(format!(
                "reg3d: {codes} codes of {channels} channels; the kernel takes 1..={MAX_CODES} codes and 1..={MAX_CHANNELS} channels"
            )));
        }
        if codebook.size() < codes as u64 * channels as u64 * 4 {
            return Err(Error::Invalid(format!(
                "reg3d: codebook `{}` holds fewer than {codes} × {channels} floats",
                codebook.name()
            )));
        }
        let cas = cas || !ctx.info().buffer_float32_atomic_add;
        rec.dispatch(
            Dispatch::new(if cas { &REG3D_CAS } else { &REG3D })
                .groups(grid(self.samples))
                .bind("features", features)
                .bind("codebook", codebook)
                .bind("indices", &self.indices)
                .bind("grads", grads)
                .bind("partial", &self.partial)
                .push(&Reg3dPush {
                    samples: self.samples,
                    k: self.k,
                    codes,
                    channels,
                    scale: lambda / (self.samples as f32 * self.k as f32),
                })
                .label("reg3d")
                .items(self.samples as u64),
        );
        Ok(())
    }

    /// L_3D of the last run (the mean over samples and neighbours, before λ_3D).
    pub fn read(&self, ctx: &Context) -> Result<f64> {
        if self.samples == 0 {
            return Ok(0.0);
        }
        let p: Vec<f32> = ctx.download_vec(&self.partial, self.samples as usize)?;
        Ok(p.iter().map(|&x| x as f64).sum::<f64>() / (self.samples as f64 * self.k as f64))
    }
}
