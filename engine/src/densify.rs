//! Adaptive density control on the device (SPEC §3.2 step 11, §4): per-view statistics
//! (`densify_stats`), the clone / split / prune decision (`densify_mark`), an exclusive scan
//! of the output slots, and compaction of every parameter group and Adam moment into new
//! arrays (`densify_apply`); plus the opacity reset (`opacity_reset`). The host reads back
//! one u32, the new Gaussian count, to size the new arrays.

use crate::error::{Error, Result};
use crate::kernels::{
    DENSIFY_APPLY, DENSIFY_APPLY_F16, DENSIFY_APPLY_MEANS, DENSIFY_MARK, DENSIFY_STATS,
    OPACITY_RESET,
};
use crate::ops::scan::{Count, Scan};
use crate::recording::{grid, Dispatch, Recording};
use crate::vk::{Buffer, Context, MemoryLocation};

crate::push_constants! {
    /// Mirror of `Push` in kernels/densify_stats.comp.
    pub struct DensifyStatsPush {
        pub count: u32,
        pub half_w: f32,
        pub half_h: f32,
    }
}

crate::push_constants! {
    /// Mirror of `Push` in kernels/densify_mark.comp.
    pub struct DensifyMarkPush {
        pub count: u32,
        pub grow: u32,
        pub size_tests: u32,
        pub max_radius: u32,
        pub grad_threshold: f32,
        pub clone_scale: f32,
        pub big_scale: f32,
        pub min_opacity_logit: f32,
        pub split_log_shrink: f32,
    }
}

crate::push_constants! {
    /// Mirror of `Push` in kernels/densify_apply.comp.
    pub struct DensifyApplyPush {
        pub count: u32,
        pub stride: u32,
        pub mode: u32,
        pub seed: u32,
        pub split_log_shrink: f32,
    }
}

crate::push_constants! {
    /// Mirror of `Push` in kernels/opacity_reset.comp.
    pub struct OpacityResetPush {
        pub count: u32,
        pub max_logit: f32,
    }
}

/// Decision bits written by `densify_mark` (the kernels hold the same constants).
pub const KIND_MASK: u32 = 3;
pub const KIND_CLONE: u32 = 1;
pub const KIND_SPLIT: u32 = 2;
pub const KEEP_A: u32 = 4;
pub const KEEP_B: u32 = 8;

/// Split children's scales are the parent's ÷ 1.6 (the original 3DGS: 0.8 · 2 children).
pub const SPLIT_SHRINK: f32 = 1.6;
/// The parameter groups compacted by `densify_apply`, in its binding order (the names of the
/// reallocated buffers).
pub const GROUP_NAMES: [&str; 6] = [
    "means",
    "log_scales",
    "quats",
    "opacity_logits",
    "sh",
    "features",
];

/// One densification step's thresholds (world units already scaled by the scene extent).
#[derive(Clone, Copy, Debug)]
pub struct DensifyParams {
    /// Clone or split when the mean NDC position-gradient norm reaches this.
    pub grad_threshold: f32,
    /// Clone when the largest scale is at most this, else split.
    pub clone_scale: f32,
    /// Prune when the opacity σ(o) is below this.
    pub min_opacity: f32,
    /// `Some((max screen radius px, max world scale))`: the size-based pruning.
    pub size_tests: Option<(u32, f32)>,
    /// `false`: prune only (e.g. at the Gaussian budget).
    pub grow: bool,
    /// Seed of the split children's positions.
    pub seed: u32,
}

fn logit(p: f32) -> f32 {
    let p = p.clamp(1e-7, 1.0 - 1e-7);
    (p / (1.0 - p)).ln()
}

/// Per-Gaussian statistics accumulated between densifications.
pub struct DensifyStats {
    pub len: u32,
    /// [N] f32 Σ over views of the NDC position-gradient norm
    pub grad_sum: Buffer,
    /// [N] u32 views in which the Gaussian was visible
    pub seen: Buffer,
    /// [N] u32 largest screen radius, px
    pub max_radius: Buffer,
}

impl DensifyStats {
    pub fn new(ctx: &Context, len: u32) -> Result<Self> {
        let b = |name: &str| ctx.buffer(name, len.max(1) as u64 * 4, MemoryLocation::Device);
        let s = DensifyStats {
            len,
            grad_sum: b("densify.grad_sum")?,
            seen: b("densify.seen")?,
            max_radius: b("densify.max_radius")?,
        };
        let mut rec = Recording::new();
        s.record_zero(&mut rec);
        ctx.run(&ctx.build(&rec)?)?;
        Ok(s)
    }

    pub fn record_zero(&self, rec: &mut Recording) {
        rec.fill(&self.grad_sum, 0);
        rec.fill(&self.seen, 0);
        rec.fill(&self.max_radius, 0);
    }

    /// Adds one view: `radius` [N] u32 from the projection, `grad_xy` [N][2] ∂L/∂mean2D in px.
    pub fn record_update(
        &self,
        rec: &mut Recording,
        radius: &Buffer,
        grad_xy: &Buffer,
        width: u32,
        height: u32,
    ) -> Result<()> {
        let n = self.len;
        if n == 0 {
            return Ok(());
        }
        if radius.size() < n as u64 * 4 || grad_xy.size() < n as u64 * 8 {
            return Err(Error::Invalid(format!(
                "densify stats of {n} Gaussians: `{}` or `{}` is too small",
                radius.name(),
                grad_xy.name()
            )));
        }
        rec.dispatch(
            Dispatch::new(&DENSIFY_STATS)
                .groups(grid(n.div_ceil(256)))
                .bind("radius", radius)
                .bind("grad_xy", grad_xy)
                .bind("grad_sum", &self.grad_sum)
                .bind("seen", &self.seen)
                .bind("max_radius", &self.max_radius)
                .push(&DensifyStatsPush {
                    count: n,
                    half_w: width as f32 * 0.5,
                    half_h: height as f32 * 0.5,
                })
                .label("densify_stats")
                .items(n as u64),
        );
        Ok(())
    }
}

/// How a group's values move into the compacted arrays.
#[derive(Clone, Copy, Debug)]
pub enum GroupKind<'a> {
    /// Copied to the original's slot and to the clone's / both children's.
    Param,
    /// Adam moments: kept for an original, zero for clones and children.
    Moment,
    /// Log-scales: split children shrink by ln 1.6.
    LogScale,
    /// Means: split children are sampled around the parent (its log-scales and quaternions).
    Means {
        log_scales: &'a Buffer,
        quats: &'a Buffer,
    },
}

/// Decision, slot counts and offsets for `len` Gaussians.
pub struct Densifier {
    pub len: u32,
    pub decision: Buffer,
    pub slots: Buffer,
    pub offsets: Buffer,
    /// [0] the Gaussian count after this step (u32)
    pub total: Buffer,
    scan: Scan,
}

impl Densifier {
    pub fn new(ctx: &Context, len: u32) -> Result<Self> {
        let scan = Scan::new(ctx, len)?;
        let b = |name: &str, n: u32| ctx.buffer(name, n.max(1) as u64 * 4, MemoryLocation::Device);
        Ok(Densifier {
            len,
            decision: b("densify.decision", len)?,
            slots: b("densify.slots", len.max(scan.capacity()))?,
            offsets: b("densify.offsets", len.max(scan.capacity()))?,
            total: b("densify.total", 1)?,
            scan,
        })
    }

    /// Records the decision and the scan; afterwards `total[0]` holds the new count.
    pub fn record_mark(
        &self,
        rec: &mut Recording,
        stats: &DensifyStats,
        log_scales: &Buffer,
        opacity_logits: &Buffer,
        p: &DensifyParams,
    ) -> Result<()> {
        let n = self.len;
        if stats.len != n {
            return Err(Error::Invalid(format!(
                "densify: statistics of {} Gaussians for {n}",
                stats.len
            )));
        }
        if n == 0 {
            rec.fill(&self.total, 0);
            return Ok(());
        }
        if log_scales.size() < n as u64 * 12 || opacity_logits.size() < n as u64 * 4 {
            return Err(Error::Invalid(format!(
                "densify of {n} Gaussians: `{}` or `{}` is too small",
                log_scales.name(),
                opacity_logits.name()
            )));
        }
        let (size_tests, max_radius, big_scale) = match p.size_tests {
            Some((r, s)) => (1, r, s.max(f32::MIN_POSITIVE)),
            None => (0, u32::MAX, f32::MAX),
        };
        rec.dispatch(
            Dispatch::new(&DENSIFY_MARK)
                .groups(grid(n.div_ceil(256)))
                .bind("grad_sum", &stats.grad_sum)
                .bind("seen", &stats.seen)
                .bind("max_radius", &stats.max_radius)
                .bind("log_scales", log_scales)
                .bind("opacity", opacity_logits)
                .bind("decision", &self.decision)
                .bind("slots", &self.slots)
                .push(&DensifyMarkPush {
                    count: n,
                    grow: p.grow as u32,
                    size_tests,
                    max_radius,
                    grad_threshold: p.grad_threshold,
                    clone_scale: p.clone_scale.max(f32::MIN_POSITIVE),
                    big_scale,
                    min_opacity_logit: logit(p.min_opacity),
                    split_log_shrink: SPLIT_SHRINK.ln(),
                })
                .label("densify_mark")
                .items(n as u64),
        );
        self.scan.record(
            rec,
            &self.slots.all(),
            &self.offsets.all(),
            &Count::Host(n),
            Some((&self.total, 0)),
        )
    }

    /// Records the compaction of one group of `stride` scalars per Gaussian from `src` into
    /// `dst` (which must hold the new count × stride). `dst_f16`: `dst` holds f16.
    #[allow(clippy::too_many_arguments)]
    pub fn record_apply(
        &self,
        rec: &mut Recording,
        src: &Buffer,
        dst: &Buffer,
        stride: u32,
        kind: GroupKind,
        dst_f16: bool,
        seed: u32,
        label: &str,
    ) -> Result<()> {
        let count = self.len as u64 * stride as u64;
        if count == 0 {
            return Ok(());
        }
        if count > u32::MAX as u64 || src.size() < count * 4 {
            return Err(Error::Invalid(format!(
                "densify {label}: `{}` holds {} bytes, {} Gaussians × {stride} need {}",
                src.name(),
                src.size(),
                self.len,
                count * 4
            )));
        }
        let info = match (kind, dst_f16) {
            (GroupKind::Means { .. }, true) => {
                return Err(Error::Invalid(format!(
                    "densify {label}: means are not stored in f16"
                )))
            }
            (GroupKind::Means { .. }, false) => &DENSIFY_APPLY_MEANS,
            (_, true) => &DENSIFY_APPLY_F16,
            (_, false) => &DENSIFY_APPLY,
        };
        let mode = match kind {
            GroupKind::Moment => 1,
            GroupKind::LogScale => 2,
            GroupKind::Param | GroupKind::Means { .. } => 0,
        };
        let mut d = Dispatch::new(info)
            .groups(grid((count as u32).div_ceil(256)))
            .bind("src", src)
            .bind("decision", &self.decision)
            .bind("offsets", &self.offsets)
            .bind("dst", dst)
            .push(&DensifyApplyPush {
                count: count as u32,
                stride,
                mode,
                seed,
                split_log_shrink: SPLIT_SHRINK.ln(),
            })
            .label(format!("densify_apply.{label}"))
            .items(count);
        if let GroupKind::Means { log_scales, quats } = kind {
            d = d.bind("log_scales", log_scales).bind("quats", quats);
        }
        rec.dispatch(d);
        Ok(())
    }
}

/// Records σ(o) ← min(σ(o), `max_opacity`) for `n` Gaussians, zeroing the opacity moments.
pub fn record_opacity_reset(
    rec: &mut Recording,
    opacity_logits: &Buffer,
    m: &Buffer,
    v: &Buffer,
    n: u32,
    max_opacity: f32,
) -> Result<()> {
    if n == 0 {
        return Ok(());
    }
    for b in [opacity_logits, m, v] {
        if b.size() < n as u64 * 4 {
            return Err(Error::Invalid(format!(
                "opacity reset of {n} Gaussians: `{}` is too small",
                b.name()
            )));
        }
    }
    rec.dispatch(
        Dispatch::new(&OPACITY_RESET)
            .groups(grid(n.div_ceil(256)))
            .bind("opacity", opacity_logits)
            .bind("m1", m)
            .bind("m2", v)
            .push(&OpacityResetPush {
                count: n,
                max_logit: logit(max_opacity),
            })
            .label("opacity_reset")
            .items(n as u64),
    );
    Ok(())
}
