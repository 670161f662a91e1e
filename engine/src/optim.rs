//! Fused Adam on the device (`kernels/adam.comp`), one dispatch per parameter group.
//! Learning rate and bias corrections live in a host-visible buffer ([`AdamHyper`]) written
//! before every submission, so one recorded program serves every iteration.

use crate::error::{Error, Result};
use crate::kernels::{ADAM, ADAM_F16};
use crate::recording::{grid, Dispatch, Recording};
use crate::vk::{Buffer, Context, MemoryLocation};

crate::push_constants! {
    /// Mirror of `Push` in kernels/adam.comp.
    pub struct AdamPush {
    pub beta1: f32,
    pub beta2: f32,
    pub eps: f32,
        pub hyper_index: u32,
        pub count: u32,
        pub stride: u32,
        pub selective: u32,
        pub flag_index: u32,
        pub split: u32,
        pub max_norm: f32,
    }
}

/// Adam constants (the original 3DGS uses β = (0.9, 0.999) and ε = 1e-15).
#[derive(Clone, Copy, Debug, serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields)]
pub struct AdamConfig {
    #[serde(serialize_with = "crate::serde_f32_short")]
    pub beta1: f32,
    #[serde(serialize_with = "crate::serde_f32_short")]
    pub beta2: f32,
    #[serde(serialize_with = "crate::serde_f32_short")]
    pub eps: f32,
}

impl Default for AdamConfig {
    fn default() -> Self {
        AdamConfig {
            beta1: 0.9,
            beta2: 0.999,
            eps: 1e-15,
        }
    }
}

/// Per-iteration scalars of every group: (lr, 1 − β₁ᵗ, 1 − β₂ᵗ), host-visible.
pub struct AdamHyper {
    pub buffer: Buffer,
    groups: u32,
}

impl AdamHyper {
    pub fn new(ctx: &Context, groups: u32) -> Result<Self> {
        Ok(AdamHyper {
            buffer: ctx.buffer(
                "adam.hyper",
                groups.max(1) as u64 * 12,
                MemoryLocation::Upload,
            )?,
            groups,
        })
    }

    /// Sets group `group`'s learning rate for step `t` (1-based).
    pub fn set(&self, group: u32, lr: f32, t: u32, cfg: &AdamConfig) -> Result<()> {
        if group >= self.groups || t == 0 {
            return Err(Error::Invalid(format!(
                "adam: group {group} of {}, step {t} (steps start at 1)",
                self.groups
            )));
        }
        let b1 = 1.0 - (cfg.beta1 as f64).powi(t as i32);
        let b2 = 1.0 - (cfg.beta2 as f64).powi(t as i32);
        let v = [lr, b1 as f32, b2 as f32];
        self.buffer
            .write_mapped(group as u64 * 12, bytemuck::cast_slice(&v))
    }
}

/// Moments of one parameter group.
pub struct AdamState {
    pub m: Buffer,
    pub v: Buffer,
    pub count: u32,
}

impl AdamState {
    pub fn new(ctx: &Context, name: &str, count: u32) -> Result<Self> {
        let bytes = count.max(1) as u64 * 4;
        let st = AdamState {
            m: ctx.buffer(&format!("adam.{name}.m"), bytes, MemoryLocation::Device)?,
            v: ctx.buffer(&format!("adam.{name}.v"), bytes, MemoryLocation::Device)?,
            count,
        };
        let mut rec = Recording::new();
        rec.fill(&st.m, 0);
        rec.fill(&st.v, 0);
        let p = ctx.build(&rec)?;
        ctx.run(&p)?;
        Ok(st)
    }
}

/// One group's update, as recorded by [`record_adam`].
pub struct AdamStep<'a> {
    pub params: &'a Buffer,
    pub grads: &'a Buffer,
    pub state: &'a AdamState,
    pub hyper: &'a AdamHyper,
    pub group: u32,
    /// (radius per Gaussian, scalars per Gaussian): skip invisible Gaussians.
    pub selective: Option<(&'a Buffer, u32)>,
    /// (flags buffer, index): bit 0 set when the update produced NaN or Inf.
    pub flags: (&'a Buffer, u32),
    /// An f16 copy of the parameters to refresh (f16 feature storage).
    pub f16_copy: Option<&'a Buffer>,
    /// (scalars per Gaussian, first scalar using hyper entry `group + 1`): two learning rates
    /// in one interleaved group, e.g. SH DC and rest. `None`: one rate.
    pub split: Option<(u32, u32)>,
    /// (∞-norm buffer written by nn_clip, bound): scale the gradient by
    /// min(1, bound / (norm + 1e-6)) before the update. `None`: no clipping.
    pub clip: Option<(&'a Buffer, f32)>,
    pub label: &'a str,
}

pub fn record_adam(rec: &mut Recording, s: &AdamStep, cfg: &AdamConfig) -> Result<()> {
    let n = s.state.count;
    if n == 0 {
        return Ok(());
    }
    if s.params.size() < n as u64 * 4 || s.grads.size() < n as u64 * 4 {
        return Err(Error::Invalid(format!(
            "adam {}: parameters `{}` or gradients `{}` hold fewer than {n} floats",
            s.label,
            s.params.name(),
            s.grads.name()
        )));
    }
    let (radius, sel_stride) = match s.selective {
        Some((r, st)) if st > 0 => (r, st),
        _ => (s.flags.0, 1),
    };
    let (stride, split) = match (s.split, s.selective) {
        (Some((st, _)), Some((_, sel))) if st != sel => {
            return Err(Error::Invalid(format!(
                "adam {}: split stride {st} differs from the selective stride {sel}",
                s.label
            )))
        }
        (Some((st, sp)), _) if st > 0 => (st, sp),
        _ => (sel_stride, u32::MAX),
    };
    let mut d = Dispatch::new(if s.f16_copy.is_some() {
        &ADAM_F16
    } else {
        &ADAM
    })
    .groups(grid(n.div_ceil(256)))
    .bind("params", s.params)
    .bind("grads", s.grads)
    .bind("m1", &s.state.m)
    .bind("m2", &s.state.v)
    .bind("radius", radius)
    .bind("flags", s.flags.0)
    .bind("hyper", &s.hyper.buffer)
    // Without clipping the binding is unused; any buffer satisfies it.
    .bind("clip_norm", s.clip.map_or(s.flags.0, |c| c.0))
    .push(&AdamPush {
        beta1: cfg.beta1,
        beta2: cfg.beta2,
        eps: cfg.eps,
        hyper_index: s.group,
        count: n,
        stride,
        selective: s.selective.is_some() as u32,
        flag_index: s.flags.1,
        split,
        max_norm: s.clip.map_or(0.0, |c| c.1),
    })
    .label(format!("adam.{}", s.label))
    .items(n as u64);
    if let Some(h) = s.f16_copy {
        d = d.bind("params_f16", h);
    }
    rec.dispatch(d);
    Ok(())
}
